"""The lightweight runtime: the `edge-observer` daemon (numpy, onnxruntime, zenoh, rerun).

Never imports torch, `train` or `export`.  Not yet available: see the `edge_runtime/` issue.
"""
