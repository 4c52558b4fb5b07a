"""Shared test helpers (imported by the tests; fixtures live in conftest.py)."""
from __future__ import annotations

import contextlib
import time

# the LSTM exports with its rollout unrolled over the horizon: short horizons keep it quick
SHORT_HORIZONS = {"rd-exp": {"n_frames": 10, "T": 0.0125}, "rd-pt": {"n_frames": 10, "T": 0.06}, "arz": {"T": 20.0}}


def wait_for(cond, timeout: float = 20.0) -> bool:
    """Poll `cond` every 50 ms until it holds or `timeout` seconds pass (generous: `make
    test` runs two workers on two cores, beside the daemons the tests start)."""
    end = time.time() + timeout
    while time.time() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


@contextlib.contextmanager
def loopback_daemon(model: str, daemon_id: str, *args: str):
    """`edge-observer run --model MODEL --id ID ARGS` on a free loopback endpoint: yields
    (endpoint, client session); closes the session, then stops the daemon by its PID and asserts
    it exited 0."""
    import subprocess

    from edge_runtime.commands.launch import daemon

    d = daemon(model, *args, daemon_id=daemon_id, stderr=subprocess.PIPE)
    try:
        yield d.endpoint, d.transport
    finally:
        assert d.stop() == 0


def replay_collecting(client, endpoint: str, dataset, plant: str, frames: int, daemon_id: str, *replay_args) -> tuple:
    """`edge-observer replay DATASET --plant PLANT REPLAY_ARGS` to a daemon on `endpoint` while
    `client` collects the plant's estimates: (the replay's CompletedProcess, {seq: values},
    the plant's status once `frames` estimates arrived or 30 s passed)."""
    import json
    import subprocess

    from edge_runtime.commands.launch import CLI
    from edge_runtime.wire.protocol import decode_frame

    got = {}

    def on_estimate(key, payload):
        frame = decode_frame(payload)
        got[frame.seq] = frame.values

    sub = client.subscribe(f"edge-observer/{plant}/estimate", on_estimate)
    r = subprocess.run([*CLI, "replay", str(dataset), "--plant", plant, *replay_args, "-e", endpoint],
                       capture_output=True, text=True, timeout=120)
    if r.returncode == 0:
        wait_for(lambda: len(got) >= frames, 30)
    status = json.loads(client.get(f"edge-observer/@status/{daemon_id}")[0][1])["plants"].get(plant)
    del sub
    return r, got, status


def send_frames(net, plants, ys, start: int, frames: int, h: float = 1.25e-3, period: float = 0.05) -> int:
    """Frames start..start+frames-1 of `ys` [P, K, M] for every plant (plant i plays row i mod
    P) through a LocalNet, one round every `period` s; returns the next seq."""
    from edge_runtime.wire.protocol import encode_frame

    for k in range(start, start + frames):
        for i, p in enumerate(plants):
            net.put(p, "y", encode_frame(k, k * h, ys[i % len(ys), k]))
        time.sleep(period)
    return start + frames


class SmokePipelines:
    """generate -> smoke fit -> evaluate (-> export) once per (benchmark, kind), on first use."""

    def __init__(self, root):
        self.root, self._runs, self._onnx = root, {}, {}

    def run(self, bench: str, kind: str):
        """(run directory, test dataset path)."""
        from sim.dataset import save
        from sim.generate import generate
        from train.evaluate import evaluate
        from train.fit import fit

        if (bench, kind) not in self._runs:
            overrides = SHORT_HORIZONS[bench] if kind == "lstm" else {}
            train, test = self.root / f"{bench}-{kind}-train.npz", self.root / f"{bench}-{kind}-test.npz"
            run = self.root / f"{bench}-{kind}"
            if kind == "recurrent-control":  # a closed-loop model: data with the input, homogeneous
                from dataclasses import replace

                from sim.generate import generate_closed_loop
                from train.config import profile

                save(generate_closed_loop(bench, 8, seed=1), train)
                save(generate_closed_loop(bench, 3, seed=2), test)
                prof = profile("smoke", "recurrent", bench)
                fit(bench, "recurrent", "smoke", train, test, run, progress=False,
                    prof=replace(prof, model=replace(prof.model, homogeneous=True)))
            else:
                save(generate(bench, 8, seed=1, overrides=overrides, progress=False), train)
                save(generate(bench, 3, seed=2, overrides=overrides, progress=False), test)
                fit(bench, kind, "smoke", train, test, run, progress=False)
            evaluate(run, test)
            self._runs[bench, kind] = (run, test)
        return self._runs[bench, kind]

    def gains(self):
        """(exported neural-gains model path, its run directory): rd-var's, smoke-sized."""
        if "gains" not in self._onnx:
            from export.gains import export_gains
            from train.gains import fit_gains

            run = self.root / "rd-var-gains"
            fit_gains(run, n_train=48, n_test=12, seed=5, epochs=3, batch=16, width=8, modes=6, layers=2, head=16)
            self._onnx["gains"] = (export_gains(run, self.root / "rd-var-gains.onnx")[0], run)
        return self._onnx["gains"]

    def onnx(self, bench: str, kind: str):
        """(exported model path, test dataset path)."""
        from export.onnx_export import export

        run, test = self.run(bench, kind)
        if (bench, kind) not in self._onnx:
            self._onnx[bench, kind] = export(run, self.root / f"{bench}-{kind}.onnx")[0]
        return self._onnx[bench, kind], test
