"""The closed loop in the runtime (issue 21): the contract's input `u`, the classical observer
given the applied input, `run --control`'s sink, the plant node's intake, and the loop over
loopback (plant node + daemon)."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from edge_runtime.control.sink import ControlSink
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import CLI, daemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import Classical
from edge_runtime.wire.protocol import encode_frame
from sim import make_benchmark
from sim.closed_loop import ActuatedPlant, simulate_loop


@pytest.fixture(scope="module")
def models(smoke):
    return {b: read_model(str(smoke.onnx(b, "recurrent-control")[0])) for b in ("rd-exp", "rd-pt")}


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_a_closed_loop_model_takes_u_and_carries_its_controller(models, name):
    info = models[name]
    assert list(info.inputs) == ["u_hat", "y", "t", "u"] if info.time_varying else ["u_hat", "y", "u"]
    assert info.inputs["u"] == [None, 1] and info.input_names == ["U"] and info.frame_width == 2
    np.testing.assert_allclose(info.control_gain, make_benchmark(name, "design").control_row(), rtol=1e-6)
    assert float(info.meta["parity_rel_l2"]) < 1e-5  # the export's parity check ran with u
    out = subprocess.run([*CLI, "info", str(info.path)], capture_output=True, text=True)
    assert "closed loop  boundary inputs U" in out.stdout


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_the_classical_observer_takes_the_applied_input(models, name):
    """Fed the closed loop's frames (y, then the input held), the runtime's PDE observer
    equals sim's streaming observer given the inputs, single and batched; and the closed
    loop's own PDE estimates (exactly for rd-pt; rd-exp's loop interpolates y from y(0),
    which a stream starting at frame 1 never sees: 2e-3 apart, decaying)."""
    from sim.simulate import StreamingObserver

    b = make_benchmark(name, "design")
    loop = simulate_loop(b, b.sample_initial_state(np.random.default_rng(1), 2, "paper"), "pde", 60)
    held = np.concatenate([np.zeros((2, 1)), loop.inputs[:, :-1]], axis=1)  # held over the interval before
    frames = np.stack([loop.y[:, :, 0], held], axis=-1).astype(np.float32)  # [B, K+1, 2]
    stream = StreamingObserver(b, np.zeros((2, b.nx, 1)))
    want = np.stack([stream.step(frames[:, k, :1].astype(np.float64), frames[:, k, 1:].astype(np.float64))[:, :, 0]
                     for k in range(1, 61)], axis=1)
    assert np.abs(want - loop.pde_estimates[:, 1:]).max() <= (1e-5 if name == "rd-pt" else 5e-3) * np.abs(want).max()
    for i in range(2):
        obs = Classical(models[name])
        obs.reset(np.zeros((b.nx, 1), np.float32))
        obs.from_stream = False
        got = np.stack([obs.push(v)[0][:, 0] for v in frames[i, 1:]])
        assert np.abs(got - want[i]).max() <= 1e-5 * np.abs(want[i]).max()
    batch = [Classical(models[name]) for _ in range(2)]
    for o in batch:
        o.reset(np.zeros((b.nx, 1), np.float32))
        o.from_stream = False
    for k in range(1, 61):
        outs = Classical.push_batch(batch, [frames[i, k] for i in range(2)])
    for i in range(2):
        assert np.abs(outs[i][0][:, 0] - want[i, -1]).max() <= 1e-5 * np.abs(want[i]).max()


def test_the_control_sink_puts_u_for_each_published_estimate(models):
    info = models["rd-exp"]
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend="classical", stale_after=600.0))
    sink = ControlSink(d.daemon.transport, d.daemon.keys, info, u_max=50.0)
    d.daemon.sinks.append(sink)
    b = make_benchmark("rd-exp", "design")
    loop = simulate_loop(b, b.sample_initial_state(np.random.default_rng(2), 1, "paper"), "pde", 30)
    for k in range(1, 31):
        d.put(d.daemon.keys.key("p", "y"), encode_frame(k, k * info.h, [loop.y[0, k, 0], loop.inputs[0, k - 1]]))
        d.drain()
    est = {f.seq: f.values for f in d.frames("p")}
    us = d.frames("p", "u")
    assert [f.seq for f in us] == sorted(est) and len(us) == 30
    for f in us:
        want = float(np.clip(info.control_gain.astype(np.float64) @ est[f.seq].astype(np.float64), -50, 50))
        assert f.values[0] == pytest.approx(want, rel=1e-5, abs=1e-4)
    s = d.status()["control"]
    assert s["published"] == 30 and s["saturated"] == sum(abs(f.values[0]) == 50 for f in us) > 0
    with pytest.raises(ValueError, match="not a closed-loop model"):
        ControlSink(d.daemon.transport, d.daemon.keys, read_model("rd-exp-recurrent"))


def test_the_plant_node_applies_only_answers_to_its_own_frames():
    """Intake rules: the U of a seq it sent and newer than the one it holds; a forged seq, an
    old one, a wrong size or a non-finite value is counted and the last U held."""
    from edge_runtime.control.plant_node import PlantNode
    from edge_runtime.testing.memory_bus import MemoryBus

    bus = MemoryBus()
    b = make_benchmark("rd-exp", "design")
    node = PlantNode(bus.session(), ActuatedPlant(b, b.sample_initial_state(np.random.default_rng(0), 1, "paper")), "p")
    node.sent.update({1: time.perf_counter(), 2: time.perf_counter()})
    sensor, key = bus.session(), "edge-observer/p/u"
    for seq, values in ((2, [3.0]), (1, [4.0]), (7, [5.0]), (2, [float("nan")]), (2, [1.0, 2.0])):
        sensor.put(key, encode_frame(seq, seq * b.h, values))
    sensor.put(key, b"junk")
    assert node.latest[0] == 2 and node._held()[0, 0] == 3.0
    assert (node.counters["u_accepted"], node.counters["u_refused"], node.counters["u_bad"]) == (1, 3, 2)
    node.sent[3] = time.perf_counter()
    sensor.put(key, encode_frame(3, 3 * b.h, [float("inf")]))
    assert node.counters["u_non_finite"] == 1 and node._held()[0, 0] == 3.0


def test_the_loop_over_loopback_stabilises_rd_exp(models, tmp_path):
    """`edge-observer plant` + `run --control` (the PDE observer of the closed-loop model's
    contract): rd-exp, open-loop unstable (x3,000 in 0.5 s), decays; every input the plant
    applied answered one of its frames; forged inputs from a third party are refused."""
    info = models["rd-exp"]
    d = daemon(str(info.path), "--backend", "classical", "--control", "--stale-after", "60", "--rerun-save",
               str(tmp_path / "loop.rrd"), daemon_id="loop", stderr=subprocess.PIPE)
    endpoint, client = d.endpoint, d.transport
    try:
        out = tmp_path / "traj.json"
        plant = subprocess.Popen([*CLI, "plant", "--benchmark", "rd-exp", "--plant", "p", "--seed", "3",
                                  "--rate", "100", "--horizon", "0.5", "-e", endpoint, "--out", str(out)],
                                 stdout=subprocess.PIPE, text=True)
        deadline = time.time() + 60
        while plant.poll() is None and time.time() < deadline:  # not seqs the plant sent, all along
            for seq in range(10**6, 10**6 + 20):
                client.put("edge-observer/p/u", encode_frame(seq, 0.0, [1e4]))
            time.sleep(0.05)
        assert plant.wait(60) == 0
        status = d.status()
    finally:
        assert d.stop() == 0
    traj = json.loads(out.read_text())
    # stabilised: the open loop grows x3,000 in 0.5 s; the loop's transient depends on its latency
    # (this machine under load), so: far below that, and decaying at the end
    assert traj["frames"] == 400 and traj["norm_ratio"] < 5.0 and traj["norms"][-1] < traj["norms"][-100], \
        {k: v for k, v in traj.items() if k not in ("norms", "inputs")}
    assert len(traj["inputs"]) == 401 and max(abs(v) for v in traj["inputs"]) > 1
    # every answer of the daemon's is accepted (zenoh keeps one publisher's samples in order);
    # how many steps each picks up depends on load: answers that land together share a step
    # (CI under -n 2 saw 288 of 400 steps take a fresh one), so that bound is loose
    assert traj["u_accepted"] >= 390 and traj["u_refused"] >= 20 and traj["u_applied"] >= 200, \
        {k: v for k, v in traj.items() if k not in ("norms", "inputs")}
    assert traj["latency_s"]["p50"] < 0.05
    assert status["control"]["published"] == status["plants"]["p"]["published"] == 400
    import collections

    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for chunk in RrdReader(str(tmp_path / "loop.rrd")).stream().collect().stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    assert rows["/plants/p/input/U"] == 400 and rows["/plants/p/y/y"] == 400  # Rerun shows U beside y
    assert rows["/plants/p/command/U"] == 400  # and the U commanded, one per estimate


def test_bad_control_usage_exits_2_in_one_line(models, tmp_path):
    for argv, words in ((["run", "--model", "rd-exp-recurrent", "--control"], "not a closed-loop model"),
                        (["run", "--model", str(models["rd-exp"].path), "--u-max", "5"], "--u-max"),
                        (["run", "--model", str(models["rd-exp"].path), "--innovation-gate", "2"], "needs --shadow"),
                        (["plant", "--benchmark", "arz-var", "--plant", "p"], "invalid choice"),
                        (["plant", "--benchmark", "arz", "--plant", "p", "--disturbance", "source"], "not modelled"),
                        (["plant", "--benchmark", "rd-exp", "--plant", "a/b"], "--plant"),
                        (["plant", "--benchmark", "rd-exp", "--plant", "p", "--data", str(tmp_path / "none.npz")],
                         "no such file")):
        r = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], (argv, r.stderr[-400:])


def test_neural_loop_data_are_windows_of_the_models_own_loop_labelled_by_the_pde_observer(models, tmp_path):
    """`observer-sim generate --control neural --model M` (DAgger's on-policy data): each instance
    is a window of the benchmark's horizon at a random offset into M's own closed loop; its labels
    are the PDE observer run on the window's own measurements and inputs, and those inputs came
    from M's estimates, not the PDE observer's; bad usage is one line, exit 2."""
    from sim.dataset import load
    from sim.simulate import StreamingObserver

    sim = [sys.executable, "-m", "sim.cli", "generate", "rd-exp", "--n", "4", "--seed", "3", "--control"]
    out = tmp_path / "neural.npz"
    r = subprocess.run([*sim, "neural", "--model", str(models["rd-exp"].path), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-400:]
    ds, bench = load(out), make_benchmark("rd-exp", "design")
    meta = ds.meta["closed_loop"]
    assert meta["model"] == models["rd-exp"].path.name and meta["loop_frames"] == 2400
    assert ds.u.shape[:2] == (4, bench.n_frames + 1) and ds.inputs.shape == (4, bench.n_frames + 1, 1)
    # windows at random offsets: not every one starts from the observer's initial estimate
    start = np.abs(ds.u_hat[:, 0, :, 0] - bench.default_initial_estimate(4)[:, :, 0]).max(axis=1)
    assert (start > 0).any()
    stream = StreamingObserver(bench, ds.u_hat[:, 0].astype(np.float64), y0=ds.y[:, 0])
    labels = np.stack([stream.step(ds.y[:, k], ds.inputs[:, k])[:, :, 0] for k in range(1, bench.n_frames + 1)], 1)
    want = ds.u_hat[:, 1:, :, 0]
    assert np.linalg.norm(labels - want) / np.linalg.norm(want) < 1e-4
    pde_feedback = ds.u_hat[:, :-1, :, 0].astype(np.float64) @ bench.control_row()
    gap = np.linalg.norm(ds.inputs[:, 1:, 0] - pde_feedback) / np.linalg.norm(pde_feedback)
    assert gap > 1e-3  # the smoke model's estimates, not the PDE observer's, drove the loop
    for argv, words in ((["neural", "--out", str(out)], "--control neural needs --model"),
                        (["pde", "--model", str(models["rd-exp"].path), "--out", str(out)], "--model goes with"),
                        (["neural", "--model", str(models["rd-pt"].path), "--out", str(out)], "a rd-pt model")):
        r = subprocess.run([*sim, *argv], capture_output=True, text=True, timeout=60)
        lines = [line for line in r.stderr.strip().splitlines() if "error" in line]
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], (argv, r.stderr[-400:])
    # a time-varying observer's window keeps its time: t_start, its first frame's time in the loop
    r = subprocess.run([*sim[:4], "rd-pt", *sim[5:], "neural", "--model", str(models["rd-pt"].path), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-400:]
    ds, bench = load(out), make_benchmark("rd-pt", "design")
    assert ds.meta["closed_loop"]["loop_frames"] == bench.closed_loop_frames and ds.u.shape[:2] == (4, bench.n_frames + 1)
    assert ds.t_start.shape == (4,) and (ds.t_start > 0).any()
    for i in range(4):  # the PDE observer from the window's first label, at the window's own time
        stream = StreamingObserver(bench, ds.u_hat[i:i + 1, 0].astype(np.float64), y0=ds.y[i:i + 1, 0])
        stream.n = int(round(ds.t_start[i] / bench.dt))
        labels = np.stack([stream.step(ds.y[i:i + 1, k], ds.inputs[i:i + 1, k])[0, :, 0]
                           for k in range(1, bench.n_frames + 1)])
        want = ds.u_hat[i, 1:, :, 0]
        assert np.linalg.norm(labels - want) / np.linalg.norm(want) < 1e-4, i
    pde_feedback = ds.u_hat[:, :-1, :, 0].astype(np.float64) @ bench.control_row()
    assert np.linalg.norm(ds.inputs[:, 1:, 0] - pde_feedback) / np.linalg.norm(pde_feedback) > 1e-3


def test_teacher_labels_start_where_the_model_went_and_follow_the_named_observer(models, tmp_path):
    """`generate --control neural --teacher freeze=0.5` (DAgger's corrective labels): the same
    windows of the same loop as without it, each labelled from the model's own estimate at its
    first frame by the PDE observer with those parameters, at the window's time; bad usage is
    one line, exit 2."""
    from sim.dataset import load
    from sim.simulate import StreamingObserver

    sim = [sys.executable, "-m", "sim.cli", "generate", "rd-pt", "--n", "3", "--seed", "4", "--control"]
    plain, taught = tmp_path / "plain.npz", tmp_path / "taught.npz"
    for out, extra in ((plain, []), (taught, ["--teacher", "freeze=0.5"])):
        r = subprocess.run([*sim, "neural", "--model", str(models["rd-pt"].path), *extra, "--out", str(out)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-400:]
    a, b = load(plain), load(taught)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.inputs, b.inputs) and np.array_equal(a.t_start, b.t_start)
    assert "freeze=0.5" in b.meta["closed_loop"]["labels"]
    assert np.abs(a.u_hat[:, 0] - b.u_hat[:, 0]).max() > 1e-3 * np.abs(a.u_hat[:, 0]).max()  # not the PDE observer's
    teacher = make_benchmark("rd-pt", "design", freeze=0.5)
    for i in range(3):
        stream = StreamingObserver(teacher, b.u_hat[i:i + 1, 0].astype(np.float64), y0=b.y[i:i + 1, 0])
        stream.n = int(round(b.t_start[i] / teacher.dt))
        labels = np.stack([stream.step(b.y[i:i + 1, k], b.inputs[i:i + 1, k])[0, :, 0] for k in range(1, teacher.n_frames + 1)])
        want = b.u_hat[i, 1:, :, 0]
        assert np.linalg.norm(labels - want) / np.linalg.norm(want) < 1e-4, i
    for argv, words in ((["pde", "--teacher", "freeze=0.5"], "--teacher goes with --control neural"),
                        (["neural", "--model", str(models["rd-pt"].path), "--teacher", "nope=1"], "no parameter 'nope'"),
                        (["neural", "--model", str(models["rd-pt"].path), "--teacher", "freeze"], "--teacher wants KEY=VALUE")):
        r = subprocess.run([*sim, *argv, "--out", str(tmp_path / "x.npz")], capture_output=True, text=True, timeout=60)
        lines = [line for line in r.stderr.strip().splitlines() if "error" in line]
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], (argv, r.stderr[-400:])


def test_under_access_control_only_the_daemon_puts_u(models, tmp_path):
    """daemon-acl.json5: the plant node (a sensor) gets the daemon's U; a second sensor's U
    with the plant's own seqs (accepted without access control) never reaches it."""
    from test_access_control import CONFIGS, _password, client

    (tmp_path / "credentials.txt").write_text(f"sensor:{_password('sensor.json5')}\n")
    d = daemon(str(models["rd-exp"].path), "--backend", "classical", "--control", "-c",
               str(CONFIGS / "daemon-acl.json5"), "--stale-after", "60", daemon_id="acl", wait=False, cwd=tmp_path,
               stderr=subprocess.PIPE)  # its status is the consumers' to query: reached as a sensor below
    endpoint = d.endpoint
    try:
        forger = d.client(endpoint, open_one=lambda ep: client("sensor.json5", ep))
        try:
            out = tmp_path / "traj.json"
            plant = subprocess.Popen([*CLI, "plant", "--benchmark", "rd-exp", "--plant", "p", "--rate", "100",
                                      "--horizon", "0.4", "-c", str(CONFIGS / "sensor.json5"), "-e", endpoint,
                                      "--out", str(out)], stdout=subprocess.PIPE, text=True)
            deadline = time.time() + 30
            while plant.poll() is None and time.time() < deadline:  # the plant's own seqs, ahead of the daemon
                for seq in range(1, 321, 4):
                    forger.put("edge-observer/p/u", encode_frame(seq, seq * 1.25e-3, [1e4]))
                time.sleep(0.05)
            assert plant.wait(60) == 0
        finally:
            forger.close()
    finally:
        assert d.stop() == 0
    traj = json.loads(out.read_text())
    # (open loop: x600 in 0.4 s; forged inputs of 1e4 would blow it up)
    # the daemon's every answer accepted; the steps that take a fresh one depend on load (answers
    # that land together share a step: see the loopback test above), so that bound is loose
    assert traj["u_accepted"] >= 310 and traj["u_applied"] >= 160 and traj["u_refused"] == 0 and \
        traj["norm_ratio"] < 5.0, \
        {k: v for k, v in traj.items() if k not in ("norms", "inputs")}


def test_demo_control_draws_the_open_and_closed_loop(models, tmp_path):
    r = subprocess.run([*CLI, "demo", "--control", "--benchmark", "rd-pt", "--model", str(models["rd-pt"].path),
                        "--rate", "400", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    assert "closed loop" in r.stdout and "open loop" in r.stdout and "inputs applied" in r.stdout
    assert (tmp_path / "control-demo.png").stat().st_size > 5000 and (tmp_path / "control-demo.rrd").stat().st_size > 1000
