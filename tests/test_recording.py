"""Recording the field and labelling it: `edge-observer record` (MCAP) round-trips what went
over the prefix bit for bit, rotates by size, and `observer-sim info` / `label` read it;
the labels are the PDE observer's."""
import hashlib
import subprocess
import sys
import time

import numpy as np
import pytest

from edge_runtime.commands.launch import CLI, Process, daemon
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.operations.record import Recorder
from edge_runtime.testing.memory_bus import MemoryBus
from sim import make_benchmark, recording
from sim.dataset import TRUTH_ABSENT, load, save
from sim.generate import generate
from sim.simulate import observe

SIM = [sys.executable, "-m", "sim.cli"]


def test_the_recorder_keeps_every_frame_bit_for_bit_in_process(tmp_path):
    bus = MemoryBus()
    sensor = bus.session()
    rec = Recorder(bus.session(), tmp_path / "r.mcap", "edge-observer")
    rec.start()
    sent = []
    for k in range(1, 201):
        for key, payload in (("edge-observer/a/y", encode_frame(k, k * 0.1, [0.1 * k])),
                             ("edge-observer/a/estimate", encode_frame(k, k * 0.1, np.arange(5.0) * k, flags=k % 2)),
                             ("edge-observer/b/monitor", encode_frame(k, k * 0.1, [1e-3 * k, k % 2]))):
            sensor.put(key, payload)
            sent.append((key, payload))
    sensor.put("edge-observer/a/y", b"junk")  # a consumer records what it sees, malformed or not
    sent.append(("edge-observer/a/y", b"junk"))
    sensor.put("edge-observer/*/y", encode_frame(1, 0.0, [0.0]))  # no plant id: not recorded
    files = rec.stop()
    assert files == [tmp_path / "r.mcap"] and rec.counters["dropped_queue_full"] == 0
    got = recording.read(tmp_path / "r.mcap")
    assert [(key, payload) for _, key, _, _, payload in got.messages] == sent
    assert {p for _, _, p, _, _ in got.messages} == {"a", "b"}
    assert got.meta["prefix"] == "edge-observer" and got.meta["model"] == ""  # no daemon answered


def test_rotation_by_size_keeps_the_order_across_parts(tmp_path):
    w = recording.RecordingWriter(tmp_path / "big.mcap", {"prefix": "p"}, max_bytes=20_000)
    payloads = [encode_frame(k, k * 1.0, np.random.default_rng(k).standard_normal(50)) for k in range(2000)]
    for k, p in enumerate(payloads):
        w.write("p/x/estimate", "x", "estimate", p, 1_000_000 + k, k)
    files = w.close()
    assert len(files) > 5 and files == recording.parts(tmp_path / "big.mcap")
    assert all(f.stat().st_size < 20_000 + 8192 for f in files[:-1])  # rotated within a chunk of the limit
    assert [m[4] for m in recording.read(tmp_path / "big.mcap").messages] == payloads


@pytest.mark.parametrize("name, overrides", [("rd-exp", {"steps_per_frame": 1}), ("rd-pt", {})])
def test_labels_reproduce_the_datasets_own_pde_observer(name, overrides):
    """Fed a dataset's measurements, the labeller reproduces its labels to 1e-6 where the
    benchmark steps once per frame (arz and rd-exp take 20 / 4 internal steps a frame; there
    the measurement inside a frame is interpolated and the labels differ by what it does)."""
    ds = generate(name, 3, seed=4, overrides=overrides, progress=False)
    u_hat = observe(make_benchmark(name, "design", **overrides), ds.y)
    assert np.linalg.norm(u_hat - ds.u_hat) <= 1e-6 * np.linalg.norm(ds.u_hat)


def test_record_a_replay_on_loopback_then_info_and_label(tmp_path):
    """A daemon, `edge-observer record` and a replay with the true state, on loopback: the
    recording holds the replay's frames bit for bit and every estimate the daemon published;
    `observer-sim info` shows it; `observer-sim label` makes a dataset with the recorded truth."""
    ds = generate("rd-exp", 1, seed=6, overrides={"steps_per_frame": 1}, progress=False)
    data = tmp_path / "one.npz"
    save(ds, data)
    d = daemon("rd-exp-recurrent", "--stale-after", "60", daemon_id="d")
    endpoint = d.endpoint
    recorder = None
    try:
        recorder = Process("record", "--out", str(tmp_path / "field.mcap"), "-e", endpoint, stderr=subprocess.PIPE)
        time.sleep(1.5)  # subscribed (the recorder asks the daemon's status first)
        r = subprocess.run([*CLI, "replay", str(data), "--instance", "0", "--plant", "p1", "--truth", "-e", endpoint,
                            "--rate", "200"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        time.sleep(1.0)
    finally:
        if recorder is not None:
            assert recorder.stop() == 0  # SIGTERM: the queue is written, the file closed
        assert d.stop() == 0
    rec = recording.read(tmp_path / "field.mcap")
    y = [p for _, _, plant, sfx, p in rec.messages if (plant, sfx) == ("p1", "y")]
    assert y == [encode_frame(k, float(ds.t[k]), ds.y[0, k]) for k in range(1, len(ds.t))]  # bit for bit
    assert len([m for m in rec.messages if m[3] == "estimate"]) == len(ds.t) - 1
    assert len([m for m in rec.messages if m[3] == "truth"]) == len(ds.t) - 1
    info = subprocess.run([*SIM, "info", str(tmp_path / "field.mcap")], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "rd-exp-recurrent" in info.stdout and "y 100" in info.stdout, info.stderr
    out = tmp_path / "labelled.npz"
    r = subprocess.run([*SIM, "label", str(tmp_path / "field.mcap"), "--out", str(out), "--param", "steps_per_frame=1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "sha256" in r.stdout, r.stderr
    lab = load(out)
    assert lab.n == 1 and lab.y.shape[1] == len(ds.t) - 1  # frames 1..K: frame 1 becomes the instance's frame 0
    np.testing.assert_array_equal(lab.y[0], ds.y[0, 1:])
    np.testing.assert_array_equal(lab.u[0], ds.u[0, 1:])  # the recorded truth
    want = observe(make_benchmark("rd-exp", "design", steps_per_frame=1), ds.y[:, 1:])
    assert np.abs(lab.u_hat - want).max() <= 1e-5 * np.abs(want).max()


def test_bad_recordings_and_arguments_exit_2_with_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    empty = recording.RecordingWriter(tmp_path / "empty.mcap", {"prefix": "p", "model": ""})
    empty.close()
    cases = [([*SIM, "info", str(tmp_path / "none.mcap")], "no such file"),
             ([*SIM, "label", str(junk), "--out", str(tmp_path / "x.npz"), "--benchmark", "rd-exp"], "junk.mcap"),
             ([*SIM, "label", str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "x.npz")], "--benchmark"),
             ([*SIM, "label", str(tmp_path / "empty.mcap"), "--out", str(tmp_path / "x.npz"), "--benchmark", "rd-exp"],
              "no measurement frames"),
             ([*CLI, "record", "--out", str(tmp_path / "no" / "r.mcap"), "-e", "tcp/127.0.0.1:1"], "does not exist")]
    for argv, words in cases:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], (argv[-4:], r.stderr[-500:])


def test_fallback_episodes_are_recorded_for_labelling(tmp_path):
    """--record-fallbacks, as a sink of the in-process daemon: a stream at 10x the training
    amplitude falls back; the episode's file holds the measurements before the switch and
    every one after, bit for bit, with the monitor frames; `label` makes a dataset of it."""
    from edge_runtime.core.assurance import AssuranceConfig
    from edge_runtime.serve.daemon import DaemonConfig
    from edge_runtime.operations.fallback_recorder import FallbackRecorder
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.wire.keys import KeySpace
    from edge_runtime.core.model import read_model

    info = read_model("rd-exp-recurrent")
    ys = (10 * generate("rd-exp", 2, seed=21, progress=False).y[:, 1:]).astype(np.float32)
    folder = tmp_path / "fallbacks"
    folder.mkdir()
    sink = FallbackRecorder(folder, KeySpace(), info.identity(), frames_around=30)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", shadow=True, assurance=AssuranceConfig(0.015),
                                           stale_after=60.0), extra_sinks=[sink])
    out = d.stream(ys, info.h, ["a", "b"])
    d.daemon.stop()  # closes the sinks: an episode still open is finished
    assert sink.counters["episodes"] == 2 and sorted(p.name.split("-")[0] for p in sink.files) == ["a", "b"]
    for i, plant in enumerate("ab"):
        (path,) = [p for p in sink.files if p.name.startswith(plant)]
        first_fallback = int(out[plant]["seq"][np.argmax(out[plant]["flags"] & 1)])
        digest = hashlib.sha256(plant.encode()).hexdigest()[:12]  # issue 34: ids that sanitise alike never share a file
        assert path.name == f"{plant}-{digest}-{first_fallback}.mcap"
        rec = recording.read(path)
        y = [(f.seq, f.values) for _, f in rec.frames("y")[plant]]
        seqs = [s for s, _ in y]
        assert seqs == list(range(max(1, first_fallback - 29), len(ys[i]) + 1))  # 30 before (incl.), all after
        for s, values in y:
            np.testing.assert_array_equal(values, ys[i, s - 1])
        assert rec.frames("monitor")[plant] and rec.meta["first_fallback_seq"] == str(first_fallback)
        lab = recording.label(rec, "rd-exp", frames=10)
        assert lab.n >= 1 and np.isfinite(lab.u_hat).all()
        # no truth in an episode: u is NaN, and the file saves and loads all the same
        assert lab.meta["truth"] == TRUTH_ABSENT and np.isnan(lab.u).all()
        save(lab, tmp_path / f"{plant}.npz")
        np.testing.assert_array_equal(load(tmp_path / f"{plant}.npz").u_hat, lab.u_hat)
