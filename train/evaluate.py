"""Evaluation of a trained run: the paper's metrics, speed, convergence to the true state,
windowed chaining, and a figure like the paper's Fig. 4."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from train.data import ObserverData, rel_l2_per_field
from train.fit import load_run
from train.observers import count_parameters
from train.rollout import chain_windows, predict_horizon
from train.run import RunDir


def _per_field(err: torch.Tensor, names) -> dict:
    """err [N, S] -> mean (over fields) plus each field."""
    out = {"mean": float(err.mean())}
    if len(names) > 1:
        out.update({name: float(err[:, i].mean()) for i, name in enumerate(names)})
    return out


@torch.no_grad()
def _predict(model, kind, data: ObserverData, sl=slice(None), batch: int = 50):
    n = data.u_hat[sl].shape[0]
    c, ts = data.coeffs_of(sl), data.t_start[sl]
    outs = [predict_horizon(model, kind, data.u_hat[sl][b:b + batch, 0], data.y[sl][b:b + batch], data.h,
                            None if c is None else c[b:b + batch], ts[b:b + batch]) for b in range(0, n, batch)]
    return torch.cat(outs)


@torch.no_grad()
def one_step_error(model, kind, data: ObserverData, limit: int = 100) -> dict:
    """Recurrent: each step from the PDE observer's own previous frame (teacher forcing)."""
    n = min(limit, data.n)
    if kind == "recurrent":
        k = data.frames
        u = data.u_hat[:n, :-1].reshape(n * k, *data.u_hat.shape[2:])
        y = data.y[:n, 1:].reshape(n * k, -1)
        t = (torch.arange(k, dtype=torch.float32)[None] * data.h + data.t_start[:n, None]).reshape(-1)
        c = data.coeffs_of(slice(n))
        c = None if c is None else c[:, 1:].reshape(n * k, *c.shape[2:])
        pred = torch.cat([model(u[b:b + 500], y[b:b + 500], t[b:b + 500], *(() if c is None else (c[b:b + 500],)))
                          for b in range(0, n * k, 500)])
        pred = pred.reshape(n, k, *pred.shape[1:])
    else:  # lstm
        pred = model(data.u_hat[:n, 0], data.y[:n, 1:], teacher=data.u_hat[:n, 1:])
    return _per_field(rel_l2_per_field(pred, data.u_hat[:n, 1:]), data.meta["state_names"])


@torch.no_grad()
def seconds_per_instance(model, kind, data: ObserverData, repeats: int = 5) -> float:
    """Batch 1, one thread: the whole horizon (feed-forward: one call per window; recurrent: K steps)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        u0, y, c = data.u_hat[:1, 0], data.y[:1], data.coeffs_of(slice(1))
        predict_horizon(model, kind, u0, y, data.h, c)
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            predict_horizon(model, kind, u0, y, data.h, c)
            best = min(best, time.perf_counter() - start)
        return best
    finally:
        torch.set_num_threads(threads)


def error_against_truth(pred: torch.Tensor, data: ObserverData) -> dict:
    """Relative error against the TRUE plant state per frame (1..K), averaged over instances."""
    n = pred.shape[1]
    truth = data.u[:, 1:1 + n]

    def curve(est):
        d = (est - truth).square().sum(dim=(2, 3)).sqrt()
        return (d / truth.square().sum(dim=(2, 3)).sqrt().clamp_min(1e-12)).mean(0)

    pde, neural = curve(data.u_hat[:, 1:1 + n]), curve(pred)
    return {"t": [float(x) for x in data.t[1:1 + n]], "pde_observer": pde.tolist(), "neural_observer": neural.tolist()}


@torch.no_grad()
def windowed_chaining(model, kind, data: ObserverData, windows: int = 3):
    """Feed-forward only: 3 consecutive windows, each from the previous window's last estimate,
    against the PDE observer over the same frames."""
    w = model.config.window
    if kind != "feedforward":
        return None
    if not w or w * windows > data.frames:
        return {"applicable": False, "why": f"window {w or data.frames} frames x {windows} exceeds the horizon"}
    if not data.meta.get("random_initial_estimate"):
        return {"applicable": False, "why": "test data has no random initial estimates"}
    outs = chain_windows(model, data.u_hat[:, 0], data.y, data.h, windows)
    pred = torch.cat(outs, dim=1)
    err = rel_l2_per_field(pred, data.u_hat[:, 1:windows * w + 1])
    per_window = [float(rel_l2_per_field(o, data.u_hat[:, i * w + 1:(i + 1) * w + 1]).mean()) for i, o in enumerate(outs)]
    return {"applicable": True, "windows": windows, "window": w, "rel_l2": float(err.mean()), "per_window": per_window}


def evaluate(run_dir, test_path, figure=None) -> dict:
    run = Path(run_dir)
    model, meta = load_run(run)
    kind, bench = meta["kind"], meta["benchmark"]
    label = meta["profile"]["train"].get("label", "pde")  # (runs from before issue 39: the PDE observer)
    test = ObserverData(test_path, bench, label=label)
    train = ObserverData(meta["train"], bench, max_instances=100, label=label)
    names = meta["train_meta"]["state_names"]
    pred_test = _predict(model, kind, test)
    pred_train = _predict(model, kind, train)
    summary = RunDir(run).read("summary", default={})
    result = {
        "benchmark": bench, "kind": kind, "profile": meta["profile_name"], "params": count_parameters(model),
        "train_hours": summary.get("train_seconds", float("nan")) / 3600, "epochs": summary.get("epochs"),
        "status": summary.get("status", "unfinished"),
        "train_rel_l2": float(rel_l2_per_field(pred_train, train.target[:, 1:1 + pred_train.shape[1]]).mean()),
        "test_rel_l2": float(rel_l2_per_field(pred_test, test.target[:, 1:1 + pred_test.shape[1]]).mean()),
        "test_rel_l2_fields": _per_field(rel_l2_per_field(pred_test, test.target[:, 1:1 + pred_test.shape[1]]), names),
        "label": label,
        "test_metric": "rollout over the whole horizon" if kind != "feedforward" else "feed-forward over the horizon",
        "s_per_instance": seconds_per_instance(model, kind, test),
        "n_test": test.n, "test_file": str(test_path),
        "error_vs_truth": error_against_truth(pred_test, test),
        "windowed_chaining": windowed_chaining(model, kind, test),
        "peak_rss_mb": summary.get("peak_rss_mb"),
    }
    if kind != "feedforward":
        result["one_step_rel_l2"] = one_step_error(model, kind, test)
    RunDir(run).write("eval", result)
    plot_figure(pred_test, test, Path(figure) if figure else RunDir(run).file("figure"), f"{bench} {kind}")
    return result


def plot_figure(pred, data: ObserverData, path: Path, title: str, instance: int = 0) -> None:
    from sim.figure import observer_figure

    n = pred.shape[1] + 1
    pde = data.u_hat[instance, :n].numpy()
    neural = np.concatenate([pde[:1], pred[instance].numpy()])
    observer_figure(path, data.x, data.t[:n], data.u[instance, :n].numpy(), pde, neural, data.meta["state_names"],
                    f"{title}, test instance {instance}")


def format_table(r: dict) -> str:
    rows = [("benchmark / kind", f"{r['benchmark']} / {r['kind']} ({r['profile']} profile, {r['status']})"),
            ("parameters", f"{r['params']:,}"), ("training time", f"{r['train_hours']:.3f} h ({r['epochs']} epochs)"),
            ("train rel. L2", f"{r['train_rel_l2']:.3e}"),
            (f"test rel. L2 ({r['test_metric']})", f"{r['test_rel_l2']:.3e}  {r['test_rel_l2_fields']}"),
            ("s per instance (batch 1, 1 thread)", f"{r['s_per_instance']:.2e}")]
    if "one_step_rel_l2" in r:
        rows.append(("one-step rel. L2 (teacher forced)", f"{r['one_step_rel_l2']['mean']:.3e}"))
    e = r["error_vs_truth"]
    for frac in (0.25, 0.5, 1.0):
        i = max(0, int(round(frac * len(e["t"]))) - 1)
        rows.append((f"error vs truth at t = {e['t'][i]:g}", f"PDE {e['pde_observer'][i]:.3e}, neural {e['neural_observer'][i]:.3e}"))
    if r.get("windowed_chaining"):
        rows.append(("windowed chaining", json.dumps(r["windowed_chaining"])))
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{width}}  {b}" for a, b in rows)
