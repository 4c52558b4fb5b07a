"""A training run's directory: the one owner of its file names, atomic writes and reads.

    config.json      what rebuilds the model (benchmark, kind, profile, data, shape)
    checkpoint.pt    everything to resume exactly (model, optimiser, scheduler, generator, epoch)
    model.pt         the final weights
    metrics.jsonl    one JSON line per epoch
    summary.json     how training ended
    eval.json        the evaluation (`observer-train evaluate`)
    parity.json      the export's parity rows (the zoo)
    curve.png, figure.png
    gains-data.npz   a neural-gains run's training and test lam with their exact gains (train.gains)

`python -m train.run state RUN` prints done / resume / new (for scripts), and
`python -m train.run path RUN NAME` the path of one file (NAME: eval, curve, ...).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

FILES = {"config": "config.json", "checkpoint": "checkpoint.pt", "model": "model.pt", "metrics": "metrics.jsonl",
         "summary": "summary.json", "eval": "eval.json", "parity": "parity.json", "curve": "curve.png",
         "figure": "figure.png", "gains_data": "gains-data.npz"}


class RunError(ValueError):
    """A run directory or checkpoint that cannot be used; one-line message."""


class RunDir:
    def __init__(self, path):
        self.path = Path(path)

    def __str__(self) -> str:
        return str(self.path)

    def file(self, name: str) -> Path:
        return self.path / FILES[name]

    def has(self, name: str) -> bool:
        return self.file(name).exists()

    def state(self) -> str:
        return "done" if self.has("model") else "resume" if self.has("checkpoint") else "new"

    # --- JSON files --------------------------------------------------------------------
    def read(self, name: str, default=None):
        path = self.file(name)
        if not path.exists():
            if default is not None:
                return default
            raise RunError(f"{self.path}: no {FILES[name]}" + (
                "; run `observer-train evaluate` first" if name == "eval" else ""))
        return json.loads(path.read_text())

    def write(self, name: str, obj) -> Path:
        """Atomically: a reader never sees half a file."""
        path = self.file(name)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(obj, indent=1))
        os.replace(tmp, path)
        return path

    def append_metrics(self, line: dict) -> None:
        with open(self.file("metrics"), "a") as f:
            f.write(json.dumps(line) + "\n")

    def metrics(self) -> list[dict]:
        return [json.loads(x) for x in self.file("metrics").read_text().splitlines() if x.strip()]

    # --- tensors -------------------------------------------------------------------------
    def save_tensors(self, name: str, obj) -> None:
        import torch

        path = self.file(name)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(obj, tmp)
        os.replace(tmp, path)

    def load_tensors(self, name: str) -> dict:
        return load_tensors(self.file(name))

    def weights(self) -> dict:
        """The final weights, or the last checkpoint's of a run that has not finished."""
        return self.load_tensors("model" if self.has("model") else "checkpoint")


def load_tensors(path) -> dict:
    """A checkpoint file: tensors and numbers only (`weights_only`), or a one-line RunError."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise RunError(f"{path}: no such checkpoint") from None
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file: zip, pickle and storage errors
        raise RunError(f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120]})") \
            from None


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "state":
        print(RunDir(argv[1]).state())
        return 0
    if len(argv) == 3 and argv[0] == "path" and argv[2] in FILES:
        print(RunDir(argv[1]).file(argv[2]))
        return 0
    print("usage: python -m train.run state RUN | path RUN " + "|".join(FILES), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
