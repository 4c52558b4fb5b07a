"""The daemon end to end, in subprocesses on loopback: replay in, our own subscriber out."""
import collections
import json
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import wait_for

from edge_runtime.commands.launch import daemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import decode_frame, encode_frame
from sim.dataset import load, save
from sim.generate import generate

zenoh = pytest.importorskip("zenoh")
NO_TORCH = ("import sys; sys.modules['torch'] = None; sys.modules['train'] = None; sys.modules['export'] = None; "
            "from edge_runtime.cli import main; sys.exit(main(sys.argv[1:]))")


@pytest.fixture(scope="module")
def model(smoke):
    return smoke.onnx("rd-exp", "recurrent")


class Daemon:
    """The daemon as a subprocess (torch made unimportable), stopped by its PID."""

    def __init__(self, model_path, tmp_path, *extra):
        self.rrd = tmp_path / "rec.rrd"
        self.proc = daemon(str(model_path), "--rerun-save", str(self.rrd), *extra, daemon_id="test",
                           argv=[sys.executable, "-c", NO_TORCH], stderr=subprocess.PIPE)
        self.endpoint = self.proc.endpoint
        self.session = self.proc.transport.session  # raw zenoh: these tests check the daemon over zenoh itself
        self.estimates = collections.defaultdict(list)
        self.sub = self.session.declare_subscriber("edge-observer/*/estimate", self._collect)

    def _collect(self, sample):
        plant = str(sample.key_expr).split("/")[1]
        self.estimates[plant].append(decode_frame(sample.payload.to_bytes()))

    def status(self):
        for reply in self.session.get("edge-observer/@status/test", timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def put(self, plant, payload):
        self.session.put(f"edge-observer/{plant}/y", payload)

    def stop(self):
        self.sub.undeclare()
        return self.proc.stop()  # (its transport holds the session)



def replay(daemon, test, plant, *extra):
    code = NO_TORCH
    return subprocess.run([sys.executable, "-c", code, "replay", str(test), "--instance", "0", "--plant", plant,
                           "-e", daemon.endpoint, "--rate", "400", *extra], capture_output=True, text=True, timeout=60)


def offline(model_path, ys):
    obs = make_observer(read_model(str(model_path)))
    return np.stack([obs.push(y)[0] for y in ys])


def test_end_to_end_equals_offline_and_recording_is_complete(model, tmp_path):
    path, test = model
    d = Daemon(path, tmp_path)
    try:
        r = replay(d, test, "a", "--truth")
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: len(d.estimates["a"]) == 100)
        ys = load(test).y[0, 1:]
        got = np.stack([f.values.reshape(-1, 1) for f in sorted(d.estimates["a"], key=lambda f: f.seq)])
        np.testing.assert_array_equal(got, offline(path, ys))
        assert [f.seq for f in d.estimates["a"]] == list(range(1, 101))
        s = d.status()["plants"]["a"]
        assert s["accepted"] == 100 and s["published"] == 100 and s["rejected_total"] == 0
        assert s["latency_us"]["n"] == 100
    finally:
        assert d.stop() == 0
    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for chunk in RrdReader(str(d.rrd)).stream().collect().stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    assert rows["/plants/a/estimate/u"] == 100 and rows["/plants/a/y/y"] == 100 and rows["/plants/a/truth/u"] == 100


def test_bad_input_is_counted_and_leaves_the_stream_unchanged(model, tmp_path):
    path, test = model
    ys = load(test).y[0, 1:]
    d = Daemon(path, tmp_path)
    try:
        good = [encode_frame(k, k * 1e-3, ys[k - 1]) for k in range(1, 21)]
        bad = [b"short", encode_frame(3, 0.0, [1.0, 2.0]), b"XXXX" + good[0][4:], encode_frame(99, 0.0, [np.nan]),
               good[0][:-1] + bytes([good[0][-1] ^ 1])]
        for k, frame in enumerate(good, start=1):
            d.put("b", frame)
            if k == 5:
                for b in bad:
                    d.put("b", b)
                d.put("b", good[3])  # duplicate of seq 4... and out of order
                d.put("b", good[4])  # duplicate of seq 5
            time.sleep(0.003)
        d.put("b", encode_frame(21, 0.0, ys[20]))  # time going backwards
        d.session.put("edge-observer/b/reset", encode_frame(0, 0.0, [1.0, 2.0]))  # a reset of the wrong shape
        assert wait_for(lambda: (d.status() or {}).get("plants", {}).get("b", {}).get("rejected_total", 0) >= 9)
        s = d.status()["plants"]["b"]
        assert s["rejected"] == {"short": 1, "count": 1, "magic": 1, "non_finite": 1, "checksum": 1, "out_of_order": 1,
                                 "duplicate": 1, "time_backwards": 1, "reset_shape": 1}, s
        assert s["accepted"] == 20 and s["gaps"] == 0 and s["resets"] == 0
        got = np.stack([f.values.reshape(-1, 1) for f in d.estimates["b"]])
        np.testing.assert_array_equal(got, offline(path, ys[:20]))
    finally:
        assert d.stop() == 0


def test_gap_restarts_and_publisher_restart_is_served(model, tmp_path):
    path, test = model
    ys = load(test).y[0, 1:]
    d = Daemon(path, tmp_path)
    try:
        for k in (1, 2, 3, 7, 8):  # frames 4..6 missing: a gap
            d.put("c", encode_frame(k, k * 1e-3, ys[k - 1]))
            time.sleep(0.01)
        assert wait_for(lambda: len(d.estimates["c"]) == 5)
        s = d.status()["plants"]["c"]
        assert s["gaps"] == 1 and s["resets"] == 1
        after_gap = offline(path, ys[6:8])  # restarted from the initial estimate at frame 7
        np.testing.assert_array_equal(np.stack([f.values.reshape(-1, 1) for f in d.estimates["c"][3:]]), after_gap)
        # a sensor that disappears and comes back (a new replay process) is served again; two plants stay apart
        assert replay(d, test, "d").returncode == 0
        assert replay(d, test, "e").returncode == 0
        assert wait_for(lambda: len(d.estimates["d"]) == 100 and len(d.estimates["e"]) == 100)
        np.testing.assert_array_equal(np.stack([f.values for f in d.estimates["d"]]),
                                      np.stack([f.values for f in d.estimates["e"]]))
        assert set(d.status()["plants"]) == {"c", "d", "e"}
    finally:
        assert d.stop() == 0


def test_burst_beyond_the_queue_is_dropped_and_counted(model, tmp_path):
    path, test = model
    ys = load(test).y[0, 1:]
    d = Daemon(path, tmp_path, "--queue", "4")
    try:
        for k in range(1, 101):  # all at once, far faster than 1/h
            d.put("f", encode_frame(k, k * 1e-3, ys[k - 1]))
        assert wait_for(lambda: (s := (d.status() or {}).get("plants", {}).get("f")) and s["queued"] == 0
                        and s["received"] == 100)
        s = d.status()["plants"]["f"]
        assert s["dropped_overload"] > 0 and s["accepted"] + s["dropped_overload"] == 100
        assert s["published"] == s["accepted"] and s["gaps"] <= s["dropped_overload"]
    finally:
        assert d.stop() == 0


def test_bad_flags_and_models_exit_2(model, tmp_path):
    path, _ = model
    bad = tmp_path / "bad.onnx"
    bad.write_text("nope")
    cases = [["run", "--model", str(bad), "-l", "tcp/127.0.0.1:1"], ["run", "--model", "rd-exp-missing"],
             ["run", "--model", str(path), "--hop", "3"], ["run", "--model", str(path), "-c", str(tmp_path / "none.json5")],
             ["replay", str(tmp_path / "none.npz"), "--instance", "0", "--plant", "x"]]
    for args in cases:
        r = subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr[-300:])
        assert r.stderr.strip().splitlines()[-1].startswith("edge-observer: error:"), (args, r.stderr[-300:])


def test_demo_with_the_daemon_in_its_own_process(model, tmp_path):
    from edge_runtime.commands.demo import demo, summary_text

    path, _ = model
    r = demo(str(path), seed=3, out_dir=str(tmp_path), rate=200)  # below real time: CI may be busy
    assert r["estimates"] == 100 and r["counters"]["published"] == 100 and r["counters"]["rejected_total"] == 0
    assert (tmp_path / "demo.png").stat().st_size > 1000 and (tmp_path / "demo.rrd").stat().st_size > 1000
    assert r["rel_l2_vs_truth_pde"]["u"] < 1 and "latency" in summary_text(r)


def test_wildcard_plant_keys_cannot_spoof_estimates(model, tmp_path):
    path, test = model
    ys = load(test).y[0, 1:]
    d = Daemon(path, tmp_path)
    only_a = []
    sub = d.session.declare_subscriber("edge-observer/a/estimate", lambda s: only_a.append(s))
    try:
        for key in ("edge-observer/*/y", "edge-observer/**/y", "edge-observer/a$*/y"):
            d.session.put(key, encode_frame(1, 1e-3, ys[0]))
        d.session.put("edge-observer/*/reset", b"")
        d.session.put("edge-observer/*/truth", encode_frame(1, 1e-3, np.zeros(101)))
        assert wait_for(lambda: (d.status() or {}).get("bad_plant_id") == 5), d.status()
        time.sleep(0.3)
        s = d.status()
        assert only_a == [] and s["plants"] == {}
        d.put("a", encode_frame(1, 1e-3, ys[0]))  # the consumer does hear its own plant
        assert wait_for(lambda: len(only_a) == 1)
    finally:
        sub.undeclare()
        assert d.stop() == 0


def test_resets_and_huge_measurements_over_zenoh(model, tmp_path):
    """A non-finite reset is refused; a reset clears the sequence; y = 3e38 is refused at intake
    (out of the benchmark's bounds: the shipped model would overflow on it), its seq then a gap."""
    _, test = model
    path = read_model("rd-exp-recurrent").path
    ys = load(test).y[0, 1:]
    d = Daemon(path, tmp_path)
    try:
        for k in range(1, 4):
            d.put("g", encode_frame(k, k * 1e-3, ys[k - 1]))
        nan_state = np.zeros(101, np.float32)
        nan_state[3] = np.nan
        time.sleep(0.1)  # zenoh does not order samples across keys in a burst (docs/daemon.md): let each arrive
        d.session.put("edge-observer/g/reset", encode_frame(0, 0.0, nan_state))
        time.sleep(0.1)
        d.session.put("edge-observer/g/reset", b"")
        time.sleep(0.1)
        for k in range(1, 4):  # a restarted sensor, seq from 1 again
            d.put("g", encode_frame(k, k * 1e-3, ys[k - 1]))
        d.put("g", encode_frame(4, 4e-3, [3e38]))
        d.put("g", encode_frame(5, 5e-3, ys[4]))
        assert wait_for(lambda: (d.status() or {}).get("plants", {}).get("g", {}).get("accepted") == 8), d.status()["plants"]
        s = d.status()["plants"]["g"]
        assert s["rejected"] == {"reset_non_finite": 1, "out_of_range": 1}, s
        assert s["non_finite_estimate"] == 0 and s["gaps"] == 1 and s["published"] == 7 and s["resets_requested"] == 1
        got = d.estimates["g"]
        assert [f.seq for f in got] == [1, 2, 3, 1, 2, 3, 5] and all(np.all(np.isfinite(f.values)) for f in got)
        np.testing.assert_array_equal(np.stack([f.values.reshape(-1, 1) for f in got[3:6]]), offline(path, ys[:3]))
        np.testing.assert_array_equal(got[6].values.reshape(-1, 1), offline(path, ys[4:5])[0])
    finally:
        assert d.stop() == 0


def test_mistyped_and_out_of_range_flags_exit_2_naming_the_flag(model, tmp_path, capsys):
    """In process (cli.main, as the console script calls it: ~55 cases); the subprocess path
    and its torch-free imports are the other tests' (test_bad_flags_and_models_exit_2)."""
    from edge_runtime.cli import main

    def cli(*args):
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = e.code
        return rc, capsys.readouterr().err

    path, test = model
    run = ["run", "--model", str(path), "-l", "tcp/127.0.0.1:1"]
    rep = ["replay", str(test), "--instance", "0", "--plant", "x", "-e", "tcp/127.0.0.1:1"]
    cases = [(run + ["--lisen", "tcp/127.0.0.1:2"], "--lisen"), (run + ["--backendd", "classical"], "--backendd"),
             (run + ["--plantt", "a"], "--plantt"), (rep + ["--rat", "5"], "--rat"), (run + ["--rat", "5"], "--rat"),
             (run + ["--back", "classical"], "--back")]  # an abbreviation is not guessed either
    for flag, values in {"--queue": ["0", "-1", "nan", "1.5"], "--max-plants": ["0", "-3", "inf"],
                         "--threads": ["0", "-1", "nan"], "--hop": ["0", "-2"], "--log-every": ["0", "-1", "nan", "inf"],
                         "--plant": ["a#b", "*", ""], "--id": ["x/y", "**"], "--prefix": ["a/*", "$*"],
                         "--cluster-warmup": ["-1", "nan", "0.5"]}.items():  # 0.5 without --cluster
        cases += [(run + [flag, v], flag) for v in values]
    for flag, values in {"--rate": ["0", "-5", "nan", "inf"], "--noise": ["-0.1", "nan", "inf"],
                         "--drop": ["-0.1", "1", "nan"], "--instance": ["-1", "nan"], "--wait": ["0", "-1", "nan", "inf"],
                         "--plant": ["a#b", "**"], "--seed": ["-1"], "--stuck-after": ["100000"]}.items():
        cases += [(rep + [flag, v], flag) for v in values]
    # finite but absurd: a rate that never finishes, faults that overflow a float32 frame
    cases += [(rep + ["--rate", "1e-300"], "--rate"), (rep + ["--scale", "1e308"], "--scale"),
              (rep + ["--bias", "1e39"], "--bias"), (rep + ["--noise", "1e308"], "--noise")]
    cases += [(run + ["--rerun-save", str(tmp_path / "missing" / "x.rrd")], "--rerun-save"),
              (run + ["--cluster", "--plant", "a"], "--cluster")]
    for args, flag in cases:
        rc, err = cli(*args)
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and flag in lines[0] and "error" in lines[0], (args, err[-400:])


def test_shadow_fallback_over_zenoh(tmp_path):
    """A stream replayed at 10x falls back: estimates carry the classical flag and equal the
    PDE observer's; monitor frames come with the estimate's seq; the status says fallback."""
    from edge_runtime.core.observers import Classical

    info = read_model("rd-exp-recurrent")
    data = tmp_path / "one.npz"
    save(generate("rd-exp", 1, seed=21, progress=False), data)
    # --queue: the replay bursts 100 frames at 400 Hz; on a loaded machine (two test workers) the
    # default 64 can overflow, and an overload drop is not what this test is about
    d = Daemon(info.path, tmp_path, "--shadow", "--fallback-threshold", "0.015", "--stale-after", "60",
               "--queue", "1024")
    monitor = []
    sub = d.session.declare_subscriber("edge-observer/a/monitor", lambda s: monitor.append(decode_frame(s.payload.to_bytes())))
    try:
        r = replay(d, data, "a", "--scale", "10")
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: len(d.estimates["a"]) == 100 and len(monitor) == 100), \
            (len(d.estimates["a"]), len(monitor), d.status()["plants"].get("a"))
        s = d.status()["plants"]["a"]
        assert s["health"] == "fallback" and s["monitor"]["alarms"] == 1 and s["monitor"]["fallback_frames"] > 50
        est = sorted(d.estimates["a"], key=lambda f: f.seq)
        flagged = [f for f in est if f.flags & 1]
        assert flagged and [f.seq for f in flagged] == list(range(flagged[0].seq, 101))
        obs = Classical(info)
        want = np.stack([obs.push(10 * y)[0] for y in load(data).y[0, 1:].astype(np.float64).astype(np.float32)])
        np.testing.assert_allclose(np.stack([f.values for f in flagged]), want[flagged[0].seq - 1:].reshape(len(flagged), -1),
                                   rtol=1e-6, atol=1e-6)
        mon = {f.seq: f.values for f in monitor}
        assert all(mon[f.seq][1] == 1 for f in flagged[1:]) and mon[1][1] == 0
    finally:
        sub.undeclare()
        assert d.stop() == 0


def test_feed_forward_with_a_hop_shorter_than_the_window(smoke, tmp_path):
    path, test = smoke.onnx("rd-exp", "feedforward")
    info = read_model(str(path))
    ys = np.concatenate([load(test).y[0, 1:], load(test).y[1, 1:41]])  # 140 frames: windows end at 100, 120, 140
    d = Daemon(path, tmp_path, "--hop", "20")
    try:
        for k, y in enumerate(ys, start=1):
            d.put("ff", encode_frame(k, k * info.h, y))
            time.sleep(0.002)
        assert wait_for(lambda: len(d.estimates["ff"]) == 60), len(d.estimates["ff"])
        obs = make_observer(info, hop=20)
        want = [e for y in ys for e in obs.push(y)]
        got = sorted(d.estimates["ff"], key=lambda f: f.seq)
        assert [f.seq for f in got] == list(range(1, 61))
        np.testing.assert_array_equal(np.stack([f.values for f in got]), np.stack(want).reshape(60, -1))
    finally:
        assert d.stop() == 0


def test_shadow_over_zenoh_clean_return_and_stale(tmp_path):
    """Over loopback: a clean plant never alarms; a sensor stuck for 20 frames alarms once and
    returns (hysteresis); a plant gone silent is reported stale with its monitor state kept."""
    info = read_model("rd-exp-recurrent")
    ds = generate("rd-exp", 2, seed=21, progress=False)
    # --queue: no frame dropped for overload when this machine is busy (the test counts estimates)
    d = Daemon(info.path, tmp_path, "--shadow", "--fallback-threshold", "0.015", "--stale-after", "1.0",
               "--queue", "1024")
    try:
        clean, stuck = ds.y[0, 1:], ds.y[1, 1:].copy()
        stuck[25:45] = stuck[24]
        for k in range(1, 101):
            d.put("clean", encode_frame(k, k * info.h, clean[k - 1]))
            d.put("stuck", encode_frame(k, k * info.h, stuck[k - 1]))
            time.sleep(0.004)
        assert wait_for(lambda: len(d.estimates["clean"]) == 100 and len(d.estimates["stuck"]) == 100)
        s = d.status()["plants"]
        assert s["clean"]["monitor"]["alarms"] == 0 and not any(f.flags for f in d.estimates["clean"])
        assert s["stuck"]["monitor"]["alarms"] == 1 and s["stuck"]["monitor"]["returns"] == 1, s["stuck"]["monitor"]
        flagged = [f.seq for f in sorted(d.estimates["stuck"], key=lambda f: f.seq) if f.flags & 1]
        assert flagged == list(range(flagged[0], flagged[-1] + 1)) and flagged[-1] < 100
        assert s["clean"]["health"] == "ok" and s["stuck"]["health"] == "ok"
        assert wait_for(lambda: d.status()["plants"]["stuck"]["health"] == "stale", timeout=5)
        s = d.status()["plants"]["stuck"]
        assert s["stale"] == 1 and s["monitor"]["alarms"] == 1 and s["monitor"]["fallback_frames"] > 0
    finally:
        assert d.stop() == 0


def test_the_demo_summary_says_what_got_no_estimate():
    """Issue 37: under load the demo's figure showed a white band and a jump with nothing said."""
    from edge_runtime.commands.demo import missing_text

    r = {"frames_sent": 100, "estimates": 88, "counters": {"dropped_overload": 10, "rejected_total": 0, "gaps": 2}}
    (line,) = missing_text(r)
    assert "12 of 100 frames got no estimate: 10 dropped by overload" in line and "2 gaps" in line
    assert missing_text({**r, "estimates": 100}) == []
