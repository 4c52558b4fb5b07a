"""A training run in progress, carried between machines in git (issue 38): the run's
config.json and metrics.jsonl, and its checkpoint with the optimiser's moments in bfloat16
(the weights stay float32), about two thirds of checkpoint.pt.  A session's machine is new
each time; the data are regenerated from their seeds (the config names the files and their
sha256, which `unpack` checks), the run is resumed from the unpacked checkpoint.

    python -m train.portable pack runs/long-rd-exp-feedforward results/runs-in-progress/rd-exp-feedforward
    python -m train.portable unpack results/runs-in-progress/rd-exp-feedforward runs/long-rd-exp-feedforward

Resuming from a packed checkpoint is not bit-exact (Adam's moments lose their low bits); the
weights, the schedule, the generator and the epoch count are exact.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import torch

from sim.dataset import file_hash
from train.run import RunDir, RunError, load_tensors

PACKED = "checkpoint-packed.pt"
DATA = "data.json"  # the data files' paths and sha256 (checked before a resume)
MOMENTS = ("exp_avg", "exp_avg_sq")


def pack(run_dir, dest) -> Path:
    run, dest = RunDir(run_dir), Path(dest)
    state = run.load_tensors("checkpoint")
    opt = state["optimizer"]
    packed_opt = {"param_groups": opt["param_groups"],
                  "state": {k: {n: (v.to(torch.bfloat16) if n in MOMENTS else v) for n, v in s.items()}
                            for k, s in opt["state"].items()}}
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / (PACKED + ".tmp")
    torch.save({**state, "optimizer": packed_opt}, tmp)
    tmp.replace(dest / PACKED)
    for name in ("config", "metrics"):
        shutil.copyfile(run.file(name), dest / run.file(name).name)
    config = run.read("config")
    (dest / DATA).write_text(json.dumps({w: {"path": config[w], "sha256": file_hash(config[w])}
                                         for w in ("train", "test")}, indent=1))
    return dest / PACKED


def unpack(src, run_dir) -> Path:
    src, run = Path(src), RunDir(run_dir)
    if run.has("checkpoint"):
        raise RunError(f"{run}: already holds a checkpoint (resume it, or remove it first)")
    state = load_tensors(src / PACKED)
    for which, d in json.loads((src / DATA).read_text()).items():
        if not Path(d["path"]).exists():
            raise RunError(f"{d['path']}: missing (regenerate the {which} set with the seed in {src}/config.json)")
        if file_hash(d["path"]) != d["sha256"]:
            raise RunError(f"{d['path']}: sha256 differs from the one the run was trained on (regenerate it with "
                           f"the seed in {src}/config.json)")
    opt = state["optimizer"]
    opt["state"] = {k: {n: (v.to(torch.float32) if n in MOMENTS else v) for n, v in s.items()}
                    for k, s in opt["state"].items()}
    run.path.mkdir(parents=True, exist_ok=True)
    for name in ("config", "metrics"):
        shutil.copyfile(src / run.file(name).name, run.file(name))
    run.save_tensors("checkpoint", state)
    return run.file("checkpoint")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3 or argv[0] not in ("pack", "unpack"):
        print("usage: python -m train.portable pack RUN_DIR DEST | unpack SRC RUN_DIR", file=sys.stderr)
        return 2
    try:
        print((pack if argv[0] == "pack" else unpack)(argv[1], argv[2]))
    except (RunError, OSError) as e:
        print(f"train.portable: error: {e}".splitlines()[0], file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
