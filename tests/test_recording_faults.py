"""Issue 34, items 3 and 7: `observer-sim label` judges frames as the daemon does and keeps
the first of a duplicated seq; a recording's parts are read one by one, each to its last
whole chunk.  On 0.4: a forged duplicate replaced the real frame (labels 9.3e4 off, exit 0),
a NaN duplicate or a one-frame plant failed the run, and a truncated or missing-footer part
made the whole recording unreadable."""
import subprocess
import sys

import numpy as np
import pytest

from sim import make_benchmark, recording
from sim.dataset import load
from sim.frames import decode_frame, encode_frame, measurement_problem
from sim.generate import generate
from sim.simulate import observe

SIM = [sys.executable, "-m", "sim.cli"]


def _write(path, frames, chunk_bytes=4096, max_bytes=None):
    w = recording.RecordingWriter(path, {"prefix": "edge-observer"}, max_bytes=max_bytes, chunk_bytes=chunk_bytes)
    for i, (plant, payload) in enumerate(frames):
        w.write(f"edge-observer/{plant}/y", plant, "y", payload, 1_000 + i, decode_frame(payload).seq)
    return w.close()


@pytest.fixture(scope="module")
def stream():
    ds = generate("rd-exp", 1, seed=8, progress=False)
    return ds.y[0].astype(np.float32)  # [K+1, 1]


def _clean(stream, plant="a"):
    return [(plant, encode_frame(k, k * 1.25e-3, stream[k])) for k in range(len(stream))]


def test_forged_duplicates_and_stray_frames_do_not_change_the_labels(tmp_path, stream):
    clean = _clean(stream)
    _write(tmp_path / "clean.mcap", clean)
    want = recording.label(recording.read(tmp_path / "clean.mcap"), "rd-exp")
    forged = list(clean)
    forged.insert(40, ("a", encode_frame(50, 50 * 1.25e-3, [1e4])))  # a forged seq 50 before the real one...
    forged.append(("a", encode_frame(60, 60 * 1.25e-3, [3e4])))  # ...and after it
    forged.append(("a", encode_frame(61, 61 * 1.25e-3, [float("nan")])))  # a NaN duplicate
    forged.append(("a", encode_frame(62, 62 * 1.25e-3, [0.1, 0.2])))  # a frame of the wrong width
    forged.append(("a", encode_frame(63, 63 * 1.25e-3, [0.1], flags=4)))  # reserved flags
    forged.append(("stray", encode_frame(1, 0.0, [0.1])))  # one frame on a new plant id
    _write(tmp_path / "forged.mcap", forged)
    got = recording.label(recording.read(tmp_path / "forged.mcap"), "rd-exp")
    # the forged seq 50 came first and is kept (as the daemon would): it is what a first-wins
    # rule can do; the labels differ from the clean ones only from frame 50 on
    assert got.n == want.n == 1
    np.testing.assert_array_equal(got.u_hat[:, :50], want.u_hat[:, :50])
    sk = got.meta["skipped"]
    assert sk == {"conflicting_duplicate": 2, "non_finite": 1, "count": 1, "reserved_flags": 1, "short_segments": 1}, sk


def test_a_later_forgery_leaves_the_labels_exact(tmp_path, stream):
    frames = _clean(stream) + [("a", encode_frame(k, k * 1.25e-3, [9e4])) for k in (10, 20, 30)]
    _write(tmp_path / "r.mcap", frames)
    got = recording.label(recording.read(tmp_path / "r.mcap"), "rd-exp")
    bench = make_benchmark("rd-exp", "design")
    np.testing.assert_allclose(got.u_hat[0], observe(bench, stream[None])[0], rtol=1e-5, atol=1e-6)
    assert got.meta["skipped"] == {"conflicting_duplicate": 3}


def test_the_daemon_and_the_labeller_share_one_judgement():
    bounds = [(-1.0, 1.0)]
    assert measurement_problem(decode_frame(encode_frame(1, 0.0, [0.5])), 1, bounds) is None
    assert measurement_problem(decode_frame(encode_frame(1, 0.0, [2.0])), 1, bounds) == "out_of_range"
    assert measurement_problem(decode_frame(encode_frame(1, float("inf"), [0.5])), 1, bounds) == "non_finite"
    assert measurement_problem(decode_frame(encode_frame(1, 0.0, [0.5, 0.5])), 1, bounds) == "count"
    from edge_runtime.core import channel as plant

    assert plant.measurement_problem is measurement_problem


def test_a_truncated_part_is_read_to_its_last_whole_chunk(tmp_path, stream):
    frames = [("a", encode_frame(k, k * 1e-3, [0.1])) for k in range(4000)]
    (path,) = _write(tmp_path / "r.mcap", frames)
    data = path.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[:len(data) // 2])
    rec = recording.read(half)
    assert 1000 < len(rec.messages) < 2100 and rec.damaged and rec.damaged[0]["messages_recovered"] == len(rec.messages)
    assert [decode_frame(m[4]).seq for m in rec.messages] == list(range(len(rec.messages)))
    tail = tmp_path / "tail.mcap"
    tail.write_bytes(data[:-100])  # the footer and summary cut: every message is still there
    assert len(recording.read(tail).messages) == 4000
    r = subprocess.run([*SIM, "info", str(half)], capture_output=True, text=True)
    assert r.returncode == 0 and "damaged" in r.stdout and "messages recovered" in r.stdout


def test_a_recorder_killed_after_a_rotation_loses_only_its_last_part(tmp_path, stream):
    frames = [("a", encode_frame(k, k * 1.25e-3, stream[k % len(stream)])) for k in range(3000)]
    files = _write(tmp_path / "run.mcap", frames, max_bytes=20_000)
    assert len(files) > 3
    per_part = [recording._read_part(f, recording.Recording(meta={}))[0] for f in files]
    assert sum(per_part) == 3000
    last = files[-1]
    last.write_bytes(last.read_bytes()[:200])  # the recorder killed right after it rotated
    rec = recording.read(tmp_path / "run.mcap")
    assert len(rec.messages) == 3000 - per_part[-1] and len(rec.damaged) == 1
    out = tmp_path / "l.npz"
    r = subprocess.run([*SIM, "label", str(tmp_path / "run.mcap"), "--benchmark", "rd-exp", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "damaged part" in r.stdout and load(out).n >= 1
