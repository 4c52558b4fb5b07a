"""Export side (torch, onnx): checkpoint -> ONNX with metadata and a parity check.

`export-onnx` (cli.py, onnx_export.py), the shipped model zoo (zoo.py) and the rebuilding of a
run from a shipped recurrent model (recover.py).
"""
