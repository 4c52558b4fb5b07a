"""The field loop, end to end: a stream family the shipped model handles badly is replayed to
a daemon and recorded, labelled by the PDE observer, fine-tuned into a new model, and
hot-swapped through the canary; before and after, the error on that family, on the original
test set (forgetting) and the fallback rate.

    python benchmarks/field_loop.py [--work runs/field-loop] [--n-field 60] [--n-eval 20] [--epochs 12]

The family: rd-exp's own initial states at x3 to x10 amplitude (the shipped rd-exp-recurrent
is 4.5e-2 off at x3 and 0.23 at x10; results/monitor.md), each stream 200 frames (two
horizons), replayed with `--scale k` semantics (measurements and truth times k).  Each stage
writes into --work and is skipped when its output is there, so an interrupted study resumes;
the fine-tune resumes from its checkpoint.

Stages:
 1. the shipped model's run, rebuilt from its ONNX file (`export.recover`; the training file
    is regenerated with the seeds of scripts/reproduce.sh);
 2. record (loopback): router, daemon (`run --shadow --fallback-threshold D`, D from
    results/monitor.json) and `edge-observer record`, while this script replays the field
    streams; `observer-sim label` makes the labelled dataset of the recording;
 3. fine-tune: `observer-sim merge` of the labelled field data and --synthetic instances of the
    original training set, `observer-train fit --resume-from` the rebuilt run, `export-onnx
    --verify` on the original test set (after `observer-train evaluate` on it);
 4. swap (loopback): a daemon with `--model-dir` serves the shipped model while fresh family
    streams flow; the fine-tuned file is moved into the folder; the canary (judged by its own
    PDE observer) decides; a second pass of fresh streams runs on what then serves;
 5. before / after, through the daemon's own path in process (`edge_runtime.testing.inprocess`):
    error against the PDE observer fed the same stream (neural estimates only), fallback
    frames per frame with fallback at D, on --n-eval fresh family streams and on the 100
    original test instances.
Writes results/field-loop.md and results/field-loop.json.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from edge_runtime.core.assurance import FLAG_CLASSICAL, AssuranceConfig
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import Process, daemon, loopback_endpoint
from edge_runtime.core.errors import rel_l2_paper
from edge_runtime.core.model import read_model
from edge_runtime.commands.replay import Faults, replay
from monitor import pde_reference  # a sibling module: the PDE observer fed the same streams
from sim.dataset import load
from sim.generate import generate

BIN = Path(sys.executable).parent
MODEL = "rd-exp-recurrent"
SCALES = (3.0, 10.0)
STREAM_FRAMES = 200  # two horizons: `label` cuts one instance of the horizon from each
WARMUP = 20
FORGETTING_MARGIN = 1.5  # the fine-tune may make the original test error at most this much worse


def sh(*argv: str, log: Path | None = None) -> None:
    """A project command; its output goes to `log` (appended) or through."""
    out = open(log, "a") if log else None
    try:
        r = subprocess.run([str(BIN / argv[0]), *argv[1:]], stdout=out, stderr=subprocess.STDOUT if out else None)
    finally:
        if out:
            out.close()
    if r.returncode:
        raise SystemExit(f"{' '.join(argv)}: exit {r.returncode}" + (f" (see {log})" if log else ""))


def family(n: int, seed: int, frames: int = STREAM_FRAMES):
    """n fresh rd-exp instances of `frames` frames and a scale in SCALES per instance."""
    ds = generate("rd-exp", n, seed=seed, overrides={"n_frames": frames, "T": frames * 1.25e-3}, progress=False)
    return ds, np.random.default_rng(seed).uniform(*SCALES, n)


def threshold() -> float:
    rows = json.loads(Path("results/monitor.json").read_text())
    return next(r["threshold"] for r in rows if r["model"] == MODEL)


def status(client, daemon_id: str) -> dict:
    return json.loads(client.get(f"edge-observer/@status/{daemon_id}")[0][1])


def wait(cond, timeout: float, what: str) -> None:
    deadline = time.time() + timeout
    while not cond():
        if time.time() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.2)


def stream_all(endpoint: str, ds, scales, prefix_plant: str, rate: float, threads: int = 4) -> None:
    """Replay every instance of `ds` (instance i on plant `<prefix_plant><i>`, its truth too),
    `threads` at a time, each thread with its own zenoh client."""
    from edge_runtime.wire.zenoh_transport import open_client

    todo = list(range(ds.n))
    lock = threading.Lock()

    def worker():
        t = open_client(endpoint)
        try:
            while True:
                with lock:
                    if not todo:
                        return
                    i = todo.pop(0)
                replay(t, ds, i, f"{prefix_plant}{i}", rate=rate, truth=True, faults=Faults(scale=float(scales[i])))
        finally:
            t.close()

    pool = [threading.Thread(target=worker) for _ in range(threads)]
    for th in pool:
        th.start()
    for th in pool:
        th.join()


def record_stage(work: Path, n: int, d_threshold: float) -> Path:
    """Stage 2: the field recording and its labels."""
    labelled = work / "field-labelled.npz"
    if labelled.exists():
        return labelled
    ds, scales = family(n, seed=21)
    endpoint = loopback_endpoint()
    router = Process("router", "-l", endpoint)
    try:
        client = router.client(endpoint)
        field = daemon(MODEL, "-m", "client", "--shadow", "--fallback-threshold", f"{d_threshold:g}", "--stale-after",
                       "600", "--max-plants", str(2 * n), "--queue", "1024", daemon_id="field", endpoint=endpoint,
                       connect=True)
        rec = None
        try:
            # after the daemon answers: the recording keeps the serving model's identity (for label)
            rec = Process("record", "--out", str(work / "field.mcap"), "-e", endpoint, stdout=subprocess.DEVNULL)
            time.sleep(2.0)  # the recorder subscribed
            stream_all(endpoint, ds, scales, "f", rate=100.0)
            want = n * STREAM_FRAMES
            wait(lambda: sum(p["published"] for p in status(client, "field")["plants"].values()) >= want, 60,
                 "every estimate")
            s = status(client, "field")
            time.sleep(1.0)
        finally:
            if rec is not None:
                rec.stop()
            field.stop()
            client.close()
    finally:
        router.stop()
    (work / "record-status.json").write_text(json.dumps(s, indent=1))
    sh("observer-sim", "info", str(work / "field.mcap"), log=work / "log.txt")
    sh("observer-sim", "label", str(work / "field.mcap"), "--out", str(labelled), log=work / "log.txt")
    return labelled


def tune_stage(work: Path, labelled: Path, synthetic: int, epochs: int, lr: float, rollout: int) -> Path:
    """Stages 1 and 3: the shipped run rebuilt, the mix, the fine-tune, its export."""
    model = work / "models-new" / f"{MODEL}-field.onnx"
    if model.exists():
        return model
    for split, n, seed in (("train", 1000, 1), ("test", 100, 2)):
        if not Path(f"data/rd-exp-{split}.npz").exists():
            sh("observer-sim", "generate", "rd-exp", "--n", str(n), "--seed", str(seed), "--out", f"data/rd-exp-{split}.npz")
    shipped_run = work / "shipped-run"
    if not (shipped_run / "model.pt").exists():
        subprocess.run([sys.executable, "-m", "export.recover", str(read_model(MODEL).path), "--out", str(shipped_run),
                        "--train", "data/rd-exp-train.npz", "--test", "data/rd-exp-test.npz"], check=True)
    mix = work / "mix.npz"
    if not mix.exists():
        sh("observer-sim", "merge", str(labelled), f"data/rd-exp-train.npz:{synthetic}", "--out", str(mix))
    run = work / "tuned-run"
    state = subprocess.run([sys.executable, "-m", "train.run", "state", str(run)], capture_output=True, text=True,
                           check=True).stdout.strip()
    if state != "done":
        sh("observer-train", "fit", "rd-exp", "--model", "recurrent", "--profile", "cpu", "--train", str(mix),
           "--test", "data/rd-exp-test.npz", "--out", str(run), "--epochs", str(epochs), "--lr", f"{lr:g}",
           "--rollout", str(rollout),
           *(["--resume"] if state == "resume" else ["--resume-from", str(shipped_run)]), log=work / "fit.log")
    model.parent.mkdir(exist_ok=True)
    sh("observer-train", "evaluate", str(run), "--test", "data/rd-exp-test.npz", log=work / "log.txt")
    tmp = work / "export.onnx"
    sh("export-onnx", str(run), "--out", str(tmp), "--verify", "data/rd-exp-test.npz", log=work / "log.txt")
    tmp.rename(model)
    return model


def swap_stage(work: Path, candidate: Path, n: int, d_threshold: float, canary_frames: int) -> dict:
    """Stage 4: the hot swap on loopback, under family traffic."""
    out = work / "swap.json"
    if out.exists():
        return json.loads(out.read_text())
    folder = work / "model-dir"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    first, s1 = family(n, seed=23)
    second, s2 = family(n, seed=24)
    swap = daemon(MODEL, "--model-dir", str(folder), "--model-poll", "0.5", "--shadow", "--fallback-threshold",
                  f"{d_threshold:g}", "--canary-frames", str(canary_frames), "--canary-plants", str(n), "--stale-after",
                  "600", "--max-plants", str(4 * n), "--queue", "1024", daemon_id="swap")
    endpoint, client = swap.endpoint, swap.transport
    try:
        feeder = threading.Thread(target=stream_all, args=(endpoint, first, s1, "a", 100.0, n))
        feeder.start()
        wait(lambda: len(status(client, "swap")["plants"]) == n, 30, "the first pass's plants")
        time.sleep(0.3)
        shutil.copy(candidate, work / "incoming.onnx")
        (work / "incoming.onnx").rename(folder / candidate.name)  # atomic, as the docs ask
        proposed = time.time()
        wait(lambda: status(client, "swap")["last_swap"] is not None, 120, "the canary's decision")
        decided = time.time() - proposed
        feeder.join()
        stream_all(endpoint, second, s2, "b", 100.0, n)
        total = 2 * n * STREAM_FRAMES
        wait(lambda: sum(p["published"] for p in status(client, "swap")["plants"].values()) >= total, 60,
             "every estimate")
        s = status(client, "swap")
    finally:
        swap.stop()
    plants = s["plants"]

    def fallback_rate(prefix):
        mine = [p for name, p in plants.items() if name.startswith(prefix)]
        return sum(p["monitor"]["fallback_frames"] for p in mine) / sum(p["published"] for p in mine)

    result = {"last_swap": s["last_swap"], "generation": s["generation"], "decided_s": decided,
              "estimates_by_generation": s["estimates_by_generation"],
              "received": sum(p["received"] for p in plants.values()),
              "published": sum(p["published"] for p in plants.values()),
              "resets": sum(p["resets"] for p in plants.values()), "gaps": sum(p["gaps"] for p in plants.values()),
              "fallback_rate_first_pass": fallback_rate("a"), "fallback_rate_second_pass": fallback_rate("b")}
    out.write_text(json.dumps(result, indent=1))
    return result


def measure(info, ys, d_threshold: float) -> dict:
    """Error against the PDE observer (neural estimates only) and fallback frames per frame."""
    plants = [f"p{i}" for i in range(len(ys))]
    shape = (len(ys), ys.shape[1], info.nx, info.states)
    ref = pde_reference(info, ys)
    rows = {}
    for fallback in (False, True):
        cfg = AssuranceConfig(d_threshold if fallback else None, warmup=WARMUP)
        d = InProcessDaemon(info, DaemonConfig(daemon_id="study", shadow=True, assurance=cfg, max_plants=len(ys),
                                               queue_limit=4))
        res = list(d.stream(ys, info.h, plants).values())
        est = np.stack([r["estimates"] for r in res]).reshape(shape)
        if fallback:
            rows["fallback_rate"] = float(np.mean([np.mean(r["flags"] & FLAG_CLASSICAL != 0) for r in res]))
            rows["err_with_fallback"] = rel_l2_paper(est, ref)
        else:
            rows["err"] = rel_l2_paper(est, ref)
    return rows


def evaluate_stage(work: Path, models: dict, n_eval: int, d_threshold: float) -> dict:
    ev, scales = family(n_eval, seed=22, frames=100)
    ys_family = (scales[:, None, None] * ev.y[:, 1:]).astype(np.float32)
    test = load("data/rd-exp-test.npz")
    ys_test = test.y[:, 1:].astype(np.float32)
    out = {}
    for label, path in models.items():
        info = read_model(str(path))
        out[label] = {"family": measure(info, ys_family, d_threshold), "test": measure(info, ys_test, d_threshold),
                      "test_rel_l2_meta": float(info.meta["test_rel_l2"])}
        print(label, json.dumps(out[label]), flush=True)
    return out


def table(res: dict) -> str:
    b, a, sw = res["before"], res["after"], res["swap"]
    ls = sw["last_swap"]
    forgetting = a["test"]["err"] / b["test"]["err"]
    lines = [
        f"rd-exp-recurrent (shipped) against its fine-tune on the field (`benchmarks/field_loop.py`): the family is "
        f"rd-exp's own initial states at x{SCALES[0]:g}-x{SCALES[1]:g} amplitude; fallback threshold D = {res['D']:.3g} "
        f"(results/monitor.json), warm-up {WARMUP} frames.  Field data: {res['n_field']} recorded streams of "
        f"{STREAM_FRAMES} frames, labelled by the PDE observer into {res['n_labelled']} instances, mixed with "
        f"{res['synthetic']} instances of the original training set; fine-tune {res['epochs']} epochs "
        f"({res['tune_minutes']:.1f} min on one core) from the shipped model's rebuilt run.", "",
        "| | shipped | fine-tuned | ratio |", "|---|---|---|---|",
        f"| family ({res['n_eval']} fresh streams): rel. L2 vs PDE observer | {b['family']['err']:.2e} | "
        f"{a['family']['err']:.2e} | {a['family']['err'] / b['family']['err']:.2f} |",
        f"| family: fallback frames / frames (with fallback at D) | {b['family']['fallback_rate']:.1%} | "
        f"{a['family']['fallback_rate']:.1%} | |",
        f"| original test set (100): rel. L2 vs PDE observer | {b['test']['err']:.2e} | {a['test']['err']:.2e} | "
        f"{forgetting:.2f} |",
        f"| original test set: fallback frames / frames | {b['test']['fallback_rate']:.1%} | "
        f"{a['test']['fallback_rate']:.1%} | |",
        f"| recorded test rel. L2 (metadata, export --verify) | {b['test_rel_l2_meta']:.2e} | "
        f"{a['test_rel_l2_meta']:.2e} | |", "",
        f"Forgetting: the original test error may grow by at most {FORGETTING_MARGIN:g}x; it changed {forgetting:.2f}x: "
        f"{'met' if forgetting <= FORGETTING_MARGIN else 'NOT met'}.", "",
        f"Hot swap on loopback (fresh family streams on {res['n_swap']} plants at 100 Hz, the candidate moved into "
        f"`--model-dir` mid-stream): **{ls['outcome']}** after {sw['decided_s']:.1f} s ({ls['reason']}); "
        f"generation {sw['generation']}; frames received {sw['received']:,}, published {sw['published']:,}, "
        f"resets {sw['resets']}, gaps {sw['gaps']}; estimates per generation {sw['estimates_by_generation']}; "
        f"fallback frames / frames: {sw['fallback_rate_first_pass']:.1%} in the pass the swap happened in, "
        f"{sw['fallback_rate_second_pass']:.1%} in the next pass.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/field-loop")
    ap.add_argument("--n-field", type=int, default=60, help="recorded family streams")
    ap.add_argument("--synthetic", type=int, default=200, help="original training instances in the mix")
    ap.add_argument("--n-eval", type=int, default=20, help="fresh family streams for the before/after")
    ap.add_argument("--n-swap", type=int, default=8, help="plants streaming through the swap")
    ap.add_argument("--epochs", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-4, help="the fine-tune's learning rate (cosine to 0)")
    ap.add_argument("--rollout", type=int, default=8,
                    help="the rollout curriculum's first length: where the shipped run's ended (1 + 31 // 4)")
    ap.add_argument("--canary-frames", type=int, default=100, help="per sampled plant (each stream is 200 frames)")
    ap.add_argument("--out", default="results/field-loop")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    d_threshold = threshold()
    labelled = record_stage(work, args.n_field, d_threshold)
    candidate = tune_stage(work, labelled, args.synthetic, args.epochs, args.lr, args.rollout)
    swap = swap_stage(work, candidate, args.n_swap, d_threshold, args.canary_frames)
    print("swap", json.dumps(swap), flush=True)
    ev = evaluate_stage(work, {"before": read_model(MODEL).path, "after": candidate}, args.n_eval, d_threshold)
    metrics = [json.loads(line) for line in (work / "tuned-run" / "metrics.jsonl").read_text().splitlines()]
    res = {"D": d_threshold, "n_field": args.n_field, "synthetic": args.synthetic, "n_eval": args.n_eval, "n_labelled": load(labelled).n, "epochs": len(metrics),
           "tune_minutes": metrics[-1]["elapsed_s"] / 60, "n_swap": args.n_swap, "swap": swap, **ev}
    Path(args.out + ".json").write_text(json.dumps(res, indent=1))
    Path(args.out + ".md").write_text(table(res))
    print(table(res))


if __name__ == "__main__":
    main()
