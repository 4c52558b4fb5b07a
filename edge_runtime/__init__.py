"""The lightweight runtime: the `edge-observer` daemon (numpy, onnxruntime, zenoh, rerun).

Never imports torch, `train` or `export` (the tests run the CLI with them made unimportable).
"""
