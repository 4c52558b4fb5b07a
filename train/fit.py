"""Training: `fit` runs one model on one benchmark, checkpointing every epoch.

A run directory holds config.json, checkpoint.pt (everything needed to resume exactly:
model, optimiser, scheduler, the torch generator that drives shuffling, the epoch),
model.pt (the final weights), metrics.jsonl (one JSON line per epoch) and curve.png.
Checkpoints are plain tensors and numbers, loaded with torch.load(weights_only=True).
"""
from __future__ import annotations

import contextlib
import os
import resource
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from train.config import ModelConfig, Profile, TrainConfig, profile as get_profile
from train.data import ObserverData, rel_l2_per_field
from train.observers import build, count_parameters
from train.rollout import predict_horizon, recurrent_rollout
from sim import BENCHMARKS
from sim.dataset import file_hash
from train.run import RunDir, RunError



def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_model(benchmark: str, data: ObserverData, model_cfg: ModelConfig):
    nx, s, m = data.shape
    return build(benchmark, nx, s, m, model_cfg, data.time_varying, len(data.input_names), len(data.coeff_names))


def fit_normalizer(model, data: ObserverData):
    model.norm.fit(data.u_hat, data.y, model.derive(data.y), horizon=data.frames * data.h, h=data.h,
                   coeffs=data.coeffs)


def run_config(benchmark: str, kind: str, profile_name: str, prof: Profile, model, train: ObserverData,
               test: ObserverData) -> dict:
    """The run directory's config.json: what `load_run` needs to rebuild the model."""
    return {"benchmark": benchmark, "kind": kind, "profile_name": profile_name, "profile": prof.to_dict(),
            "train": train.path, "test": test.path, "train_meta": train.meta,
            "params": count_parameters(model), "n_train": train.n, "n_test": test.n,
            "shape": list(train.shape), "frames": train.frames, "h": train.h, "input_names": train.input_names,
            "coeff_names": train.coeff_names,
            # the values each coefficient took in training: the runtime refuses a plant outside them
            "coeff_range": {name: [float(train.coeffs[..., i].min()), float(train.coeffs[..., i].max())]
                            for i, name in enumerate(train.coeff_names)}}




def rollout_length(cfg: TrainConfig, epoch: int, frames: int) -> int:
    length = cfg.rollout if not cfg.rollout_growth else cfg.rollout + epoch // cfg.rollout_growth
    return max(1, min(length, frames))


class _Predict(torch.nn.Module):
    """One training prediction as one forward call, so that DistributedDataParallel sees one
    forward per backward (a recurrent rollout calls the model many times)."""

    def __init__(self, model, kind: str, h: float):
        super().__init__()
        self.model, self.kind, self.h = model, kind, h

    def forward(self, u0, y, t0, teacher=None, coeffs=None):
        if self.kind == "recurrent":
            return recurrent_rollout(self.model, u0, y, t0, self.h, coeffs)
        if self.kind == "lstm":
            return self.model(u0, y, teacher=teacher)
        return self.model(u0, y, t0)


@contextlib.contextmanager
def _grid_for_epoch(model, kind: str, cfg: TrainConfig, epoch: int):
    """Coarse epochs of the resolution curriculum: the FNO2d's zero padding shrinks with the
    grid, so that its Fourier modes keep their physical wavenumbers (a fixed padding of 9
    cells lengthens a 51-node domain by 18%, a 101-node one by 9%)."""
    net = getattr(model, "net", None)
    if kind != "feedforward" or epoch >= cfg.coarse_epochs or not hasattr(net, "padding"):
        yield
        return
    full = net.padding
    net.padding = -(-full // cfg.coarse_stride)
    try:
        yield
    finally:
        net.padding = full


def _batches(net, model, kind, data: ObserverData, cfg: TrainConfig, epoch: int, gen: torch.Generator):
    """Yield (prediction closure, target, global batch size) for one epoch.  Batches are drawn
    over all instances with the shared generator (the same on every rank); under DDP each
    rank computes the entries of its shard (`data.local`)."""
    n, k = data.global_n, data.frames
    perm = torch.randperm(n, generator=gen)
    if kind == "feedforward":
        window = model.config.window or k
        starts = list(range(0, k - window + 1, max(1, window // 2)))
        pairs = [(i, s) for i in perm.tolist() for s in starts]
        order = torch.randperm(len(pairs), generator=gen).tolist()
        pairs = [pairs[j] for j in order]
        for b in range(0, len(pairs), cfg.batch):
            idx = torch.tensor([p[0] for p in pairs[b:b + cfg.batch]])
            st = torch.tensor([p[1] for p in pairs[b:b + cfg.batch]])
            mask, rows = data.local(idx)
            st = st[mask]
            ar = st[:, None] + torch.arange(1, window + 1)[None]
            u0 = data.u_hat[rows, st]
            if epoch < cfg.coarse_epochs:  # resolution curriculum: the same window on a coarser grid
                s = cfg.coarse_stride
                ar, u0 = ar[:, s - 1::s], u0[:, ::s]
                y, target = data.y[rows[:, None], ar], data.target[rows[:, None], ar][:, :, ::s]
            else:
                y, target = data.y[rows[:, None], ar], data.target[rows[:, None], ar]
            t0 = data.start_times(rows, st)
            yield (lambda u0=u0, y=y, t0=t0: net(u0, y, t0)), target, len(idx)
    elif kind == "recurrent":
        length = rollout_length(cfg, epoch, k)
        per_instance = max(1, k // length)  # the same number of model steps per epoch for any length
        idx_all = perm.repeat(per_instance)
        idx_all = idx_all[torch.randperm(len(idx_all), generator=gen)]
        starts_all = torch.randint(0, k - length + 1, (len(idx_all),), generator=gen)
        for b in range(0, len(idx_all), cfg.batch):
            idx, st = idx_all[b:b + cfg.batch], starts_all[b:b + cfg.batch]
            mask, rows = data.local(idx)
            st = st[mask]
            ar = st[:, None] + torch.arange(1, length + 1)[None]
            u0, y, target = data.u_hat[rows, st], data.y[rows[:, None], ar], data.target[rows[:, None], ar]
            c = data.coeffs_of(rows[:, None], ar)
            t0 = data.start_times(rows, st)
            yield (lambda u0=u0, y=y, t0=t0, c=c: net(u0, y, t0, None, c)), target, len(idx)
    else:  # lstm: whole sequences from frame 0, teacher-forced (the paper) unless rollout > 1
        teacher = cfg.rollout <= 1
        for b in range(0, n, cfg.batch):
            idx = perm[b:b + cfg.batch]
            _, rows = data.local(idx)
            u0, y, target = data.u_hat[rows, 0], data.y[rows, 1:], data.target[rows, 1:]
            yield (lambda u0=u0, y=y, target=target: net(u0, y, None, target if teacher else None)), target, len(idx)


@torch.no_grad()
def horizon_error(model, kind, data: ObserverData, limit: int | None = None, batch: int = 50) -> float:
    """The paper's test metric over the whole horizon (rollouts for recurrent and LSTM)."""
    model.eval()
    n = data.n if limit is None else min(limit, data.n)
    errs = []
    for b in range(0, n, batch):
        sl = slice(b, min(n, b + batch))
        pred = predict_horizon(model, kind, data.u_hat[sl, 0], data.y[sl], data.h, data.coeffs_of(sl), data.t_start[sl])
        errs.append(rel_l2_per_field(pred, data.target[sl, 1:1 + pred.shape[1]]))
    model.train()
    return float(torch.cat(errs).mean())


def distributed() -> tuple[int, int]:
    """(rank, world size).  Under torchrun (WORLD_SIZE > 1 in the environment) the process
    group is initialised here from its variables: NCCL on GPUs, gloo on CPU; a group the
    caller initialised is used as it is; otherwise (1 process) (0, 1)."""
    import torch.distributed as dist

    if not dist.is_available():
        return 0, 1
    if not dist.is_initialized() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def progress_disabled(progress: bool | None, lead: bool = True) -> bool | None:
    """tqdm's `disable` for a progress flag: None (tqdm's own choice: off unless stderr is a
    terminal) when not asked either way; always off on a non-lead DDP rank.  (`None or
    False` was False: the bar wrote 13.5 KB into a log for 60 epochs.)"""
    if not lead:
        return True
    return None if progress is None else not progress


def fit(benchmark: str, kind: str, profile_name: str, train_path, test_path, out_dir, resume: bool = False,
        stop_after: int | None = None, progress: bool | None = None, prof: Profile | None = None,
        threads: int | None = None, init_from=None) -> dict:
    """Train; returns a summary.  `stop_after` ends this call after that many epochs (as a
    kill would), leaving a checkpoint that `resume=True` continues exactly.

    `init_from`: a finished run of the same benchmark and kind (`--resume-from`, a fine-tune):
    the new run takes its model sizes, its weights and its normaliser (the model keeps the
    input scaling it was trained with), and trains them on `train_path` with this profile's
    schedule and a fresh optimiser.

    Distributed (torchrun, or a process group the caller set up): every rank draws the same
    global batches, computes the entries of its shard of the training set and
    DistributedDataParallel averages the gradients, weighted so that the step equals one
    process's on the same global batch; only rank 0 writes the run directory."""
    rank, world = distributed()
    lead = rank == 0
    out = Path(out_dir)
    prof = prof or get_profile(profile_name, kind, benchmark)
    cfg = prof.train
    if threads:
        torch.set_num_threads(threads)
    train = ObserverData(train_path, benchmark, cfg.max_train, label=cfg.label)
    test = ObserverData(test_path, benchmark, label=cfg.label)
    train.check_compatible(test)
    run = RunDir(out)
    if resume:
        if not run.has("checkpoint"):
            raise RunError(f"{out}: nothing to resume (no checkpoint.pt)")
        saved = run.read("config")
        prof = Profile(ModelConfig(**saved["profile"]["model"]), TrainConfig(**saved["profile"]["train"]),
                       saved["profile"]["notes"])
        cfg = prof.train
    elif run.has("checkpoint"):
        raise RunError(f"{out}: already holds a run; use --resume or another --out")
    source = None
    if init_from is not None and not resume:
        source_model, source_meta = load_run(init_from)
        if (source_meta["benchmark"], source_meta["kind"]) != (benchmark, kind):
            raise RunError(f"--resume-from {init_from}: a {source_meta['benchmark']} {source_meta['kind']} run, "
                           f"not {benchmark} {kind}")
        prof = Profile(ModelConfig(**source_meta["profile"]["model"]), cfg, prof.notes)
        source = (source_model.state_dict(), str(init_from), RunDir(init_from).file("model"))
    if world > 1:
        torch.distributed.barrier()  # every rank has checked the directory before rank 0 writes to it
    if lead:
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    model = make_model(benchmark, train, prof.model)
    fit_normalizer(model, train)  # on the whole training set, on every rank
    if source is not None:
        model.load_state_dict(source[0])  # the source's weights and normaliser
    net = _Predict(model, kind, train.h)
    if world > 1:
        train.keep_shard(rank, world)
        net = torch.nn.parallel.DistributedDataParallel(net)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.scheduler == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    else:
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    gen = torch.Generator().manual_seed(cfg.seed)
    start_epoch, elapsed = 0, 0.0
    if resume:
        state = run.load_tensors("checkpoint")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        start_epoch, elapsed = state["epoch"] + 1, state["elapsed"]
    elif lead:
        meta = run_config(benchmark, kind, profile_name, prof, model, train, test)
        meta["n_train"], meta["world_size"] = train.global_n, world
        if source is not None:
            meta["fine_tuned_from"] = {"run": source[1], "model_sha256": file_hash(source[2])}
        run.write("config", meta)

    ran = 0
    started = time.perf_counter()
    bar = tqdm(range(start_epoch, cfg.epochs), desc=f"{benchmark} {kind}", unit="epoch",
               disable=progress_disabled(progress, lead))
    status = "done"
    # no terminal (a log file, nohup, CI) and no --progress/--no-progress: a line per epoch instead of the bar
    lines = lead and progress is None and bool(bar.disable)
    for epoch in bar:
        t0 = time.perf_counter()
        losses = []
        with _grid_for_epoch(model, kind, cfg, epoch):
            for i, (predict, target, global_batch) in enumerate(_batches(net, model, kind, train, cfg, epoch, gen)):
                if cfg.max_batches is not None and i >= cfg.max_batches:
                    break
                pred = predict()
                # the sum over this rank's entries, x world / global batch: DDP's average over the
                # ranks then gives the global batch's mean, however the entries fall on the ranks
                loss = rel_l2_per_field(pred, target).mean(dim=1).sum() * (world / global_batch)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
        sched.step()
        elapsed += time.perf_counter() - t0
        if world > 1:  # the global mean loss, and one clock for the time budget (rank 0's)
            stats = torch.tensor([sum(losses) / world, elapsed])
            torch.distributed.all_reduce(stats[:1])
            torch.distributed.broadcast(stats[1:], 0)
            losses, elapsed = [float(stats[0]) / len(losses)] * len(losses), float(stats[1])
        test_err = horizon_error(model, kind, test, limit=20) if lead else float("nan")
        line = {"epoch": epoch, "train_loss": sum(losses) / len(losses), "test_rel_l2_20": test_err,
                "lr": opt.param_groups[0]["lr"], "elapsed_s": round(elapsed, 2), "peak_rss_mb": round(peak_rss_mb(), 1),
                "rollout": rollout_length(cfg, epoch, train.frames) if kind == "recurrent" else None}
        if lead:
            run.append_metrics(line)
            run.save_tensors("checkpoint", {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                            "scheduler": sched.state_dict(), "generator": gen.get_state(),
                                            "epoch": epoch, "elapsed": elapsed})
        bar.set_postfix(loss=f"{line['train_loss']:.3e}", test=f"{test_err:.3e}")
        if lines:
            done = epoch + 1 - start_epoch
            left = (time.perf_counter() - started) / done * (cfg.epochs - epoch - 1)
            print(f"{benchmark} {kind}: epoch {epoch + 1}/{cfg.epochs}, train loss {line['train_loss']:.3e}, "
                  f"test rel. L2 (20) {test_err:.3e}, lr {line['lr']:.2e}, about {left / 60:.0f} min left",
                  file=sys.stderr, flush=True)
        ran += 1
        if stop_after is not None and ran >= stop_after and epoch + 1 < cfg.epochs:
            return {"status": "stopped", "epochs": epoch + 1}
        if cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes:
            status = "time budget reached"
            break
    bar.close()
    summary = {"status": status, "epochs": epoch + 1 if cfg.epochs > start_epoch else start_epoch,
               "train_seconds": elapsed, "peak_rss_mb": peak_rss_mb(), "world_size": world}
    if lead:
        run.save_tensors("model", {"model": model.state_dict()})
        run.write("summary", summary)
        plot_curve(out)
    if world > 1:
        torch.distributed.barrier()  # the run directory is complete before any rank returns
    return summary


def plot_curve(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = RunDir(out)
    lines = run.metrics()
    minutes = [x["elapsed_s"] / 60 for x in lines]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(minutes, [x["train_loss"] for x in lines], label="train loss (rel. L2)")
    ax.semilogy(minutes, [x["test_rel_l2_20"] for x in lines], label="test rel. L2 (20 inst.)")
    ax.set_xlabel("training time (min)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(run.file("curve"), dpi=90)
    plt.close(fig)


def load_run(run_dir):
    """(model, config) of a finished run, for evaluation and export."""
    run = RunDir(run_dir)
    if not run.has("config"):
        raise RunError(f"{run}: not a run directory (no config.json)")
    meta = run.read("config")
    state = run.weights()
    cfg = ModelConfig(**meta["profile"]["model"])
    nx, s, m = meta["shape"]
    model = build(meta["benchmark"], nx, s, m, cfg, BENCHMARKS[meta["benchmark"]].time_varying,
                  len(meta.get("input_names") or []), len(meta.get("coeff_names") or []))
    try:
        model.load_state_dict(state["model"])
    except (KeyError, RuntimeError) as e:
        raise RunError(f"{run}: weights do not fit the run's model ({str(e).splitlines()[0][:120]})") from None
    model.eval()
    return model, meta
