"""Export side (torch, onnx): checkpoint -> ONNX with metadata and a parity check.

Not yet available: see the `export/` issue.  Nothing here is implemented yet.
"""
