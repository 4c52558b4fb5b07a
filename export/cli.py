"""`export-onnx`: not yet available (its issue has not landed)."""
import sys


def main() -> None:
    print("export-onnx: not yet available in this version of edge-observer", file=sys.stderr)
    sys.exit(2)
