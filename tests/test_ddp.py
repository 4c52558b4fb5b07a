"""Distributed training on CPU: 2 processes with gloo on a smoke configuration match 1 process
with the same global batch (weights to a relative 1e-5), and --resume works under DDP.
Rendezvous through a file store and gloo on the loopback interface: no socket leaves lo."""
import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from helpers import SmokePipelines  # noqa: F401 - (tests/ on sys.path for the spawned workers)
from train.fit import fit
from train.run import RunDir, load_tensors

TOLERANCE = 1e-5  # relative L2 of the final weights, 2 ranks against 1 process


def _worker(rank, world, store, args, stop_after, resume):
    os.environ["GLOO_SOCKET_IFNAME"] = "lo"
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        fit(*args, progress=False, stop_after=stop_after, resume=resume)
    finally:
        dist.destroy_process_group()


def _ddp(tmp_path, name, args, stop_after=None, resume=False):
    store = tmp_path / f"store-{name}-{int(resume)}"
    mp.spawn(_worker, args=(2, str(store), args, stop_after, resume), nprocs=2, join=True)


def _rel(a, b):
    num = sum(float((a[k] - b[k]).float().square().sum()) for k in a)
    return (num / sum(float(b[k].float().square().sum()) for k in b)) ** 0.5


@pytest.mark.parametrize("kind", ["recurrent", "feedforward"])
def test_two_ranks_match_one_process(smoke, tmp_path, kind):
    run, test = smoke.run("rd-pt", kind)
    train = test.with_name(f"rd-pt-{kind}-train.npz")
    one, two = tmp_path / "one", tmp_path / "two"
    fit("rd-pt", kind, "smoke", train, test, one, progress=False)
    _ddp(tmp_path, kind, ("rd-pt", kind, "smoke", str(train), str(test), str(two)))
    a, b = load_tensors(RunDir(two).file("model"))["model"], load_tensors(RunDir(one).file("model"))["model"]
    assert _rel(a, b) < TOLERANCE
    assert RunDir(two).read("config")["world_size"] == 2 and len(RunDir(two).metrics()) == 3
    assert not (two / "model.pt.tmp").exists()


def test_resume_under_ddp(smoke, tmp_path):
    _, test = smoke.run("rd-pt", "recurrent")
    train = test.with_name("rd-pt-recurrent-train.npz")
    full, cut = tmp_path / "full", tmp_path / "cut"
    args = ("rd-pt", "recurrent", "smoke", str(train), str(test))
    _ddp(tmp_path, "full", args + (str(full),))
    _ddp(tmp_path, "cut", args + (str(cut),), stop_after=1)
    assert RunDir(cut).state() == "resume"
    _ddp(tmp_path, "cut", args + (str(cut),), resume=True)
    a, b = load_tensors(RunDir(cut).file("model"))["model"], load_tensors(RunDir(full).file("model"))["model"]
    assert _rel(a, b) < TOLERANCE
