"""Hostile input against the daemon's whole intake path, in process: the daemon runs on the
in-memory transport, with a recorder, so every test sees exactly what the daemon would publish where.
(The same paths over real zenoh on loopback are in test_daemon.py.)"""
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.sinks import SinkBase
from edge_runtime.testing.memory_bus import intersects
from edge_runtime.wire.keys import MAX_ID_BYTES, KeySpace, id_problem
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import decode_frame, encode_frame


@pytest.fixture(scope="module")
def info():
    return read_model("rd-exp-recurrent")


def make_daemon(info, extra_sinks=(), **config):
    return InProcessDaemon(info, DaemonConfig(**{"daemon_id": "t", **config}), extra_sinks)


def drain(d):
    d.drain()


def y_frames(n, start=1, value=0.3):
    return [encode_frame(k, k * 1.25e-3, [value + 0.01 * k]) for k in range(start, start + n)]


def offline(info, ys):
    obs = make_observer(info)
    return np.stack([obs.push(np.asarray(y, np.float32))[0] for y in ys])


def published(d, plant):
    return [decode_frame(p) for k, p in d.puts if k == f"edge-observer/{plant}/estimate"]


class TruthCounter(SinkBase):
    wants_truth = True

    def __init__(self):
        self.frames = 0

    def truth_frame(self, plant, seq, t, state):
        self.frames += 1


BAD_IDS = ["*", "**", "$*", "a*", "a$b", "a#b", "a?b", "", "x" * (MAX_ID_BYTES + 1), "@status", "a\nb"]


@pytest.mark.parametrize("plant", BAD_IDS)
@pytest.mark.parametrize("suffix", ["y", "reset", "truth"])
def test_a_plant_id_that_is_not_one_literal_chunk_is_refused(info, plant, suffix):
    d = make_daemon(info)
    d = make_daemon(info, extra_sinks=[TruthCounter()]) if suffix == "truth" else d  # truth is subscribed to for a sink
    key = f"edge-observer/{plant}/{suffix}"
    d.put(key, y_frames(1)[0] if suffix == "y" else b"")
    d.put(f"edge-observer/a/b/{suffix}", b"")  # two chunks: no subscription matches, no plant either
    drain(d)
    assert d.channels == {} and d.puts == []
    # refused and counted where the key reaches the daemon (zenoh's `*` never matches an @ chunk)
    assert d.status()["bad_plant_id"] == int(intersects(f"edge-observer/*/{suffix}", key))


def test_plant_ids_at_the_limits_are_served(info):
    d = make_daemon(info)
    for plant in ("a", "x" * MAX_ID_BYTES, "seg-17_b.c", "ü"):
        d.put(f"edge-observer/{plant}/y", y_frames(1)[0])
    drain(d)
    assert sorted(d.channels) == sorted(["a", "x" * MAX_ID_BYTES, "seg-17_b.c", "ü"])
    assert d.status()["bad_plant_id"] == 0 and len(d.puts) == 4
    assert id_problem("x" * MAX_ID_BYTES) is None and id_problem("x" * (MAX_ID_BYTES + 1))


def test_prefix_and_daemon_id_must_be_literal(info):
    for bad in ("edge/*", "**", "a//b", "a/$*"):
        with pytest.raises(ValueError, match="prefix"):
            KeySpace(bad)
    with pytest.raises(ValueError, match="daemon id"):
        make_daemon(info, daemon_id="x/*")
    with pytest.raises(ValueError, match="plant id"):
        make_daemon(info, plants=["a", "*"])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_reset_is_refused_and_changes_nothing(info, bad):
    d = make_daemon(info)
    frames = y_frames(6)
    for f in frames[:3]:
        d.put("edge-observer/a/y", f)
    state = np.full((info.nx, info.states), 0.5, np.float32)
    state[7, 0] = bad
    d.put("edge-observer/a/reset", encode_frame(0, 0.0, state))
    for f in frames[3:]:
        d.put("edge-observer/a/y", f)
    drain(d)
    s = d.status()["plants"]["a"]
    assert s["rejected"] == {"reset_non_finite": 1} and s["resets"] == 0
    got = np.stack([f.values.reshape(info.nx, info.states) for f in published(d, "a")])
    np.testing.assert_array_equal(got, offline(info, [decode_frame(f).values for f in frames]))


@pytest.mark.parametrize("with_state", [False, True])
def test_a_reset_clears_the_sequence(info, with_state):
    d = make_daemon(info)
    for f in y_frames(5):
        d.put("edge-observer/a/y", f)
    state = np.full((info.nx, info.states), 0.25, np.float32)
    d.put("edge-observer/a/reset", encode_frame(0, 0.0, state) if with_state else b"")
    again = y_frames(4)  # a restarted sensor: seq 1 again, the same times
    for f in again:
        d.put("edge-observer/a/y", f)
    drain(d)
    s = d.status()["plants"]["a"]
    assert s["rejected_total"] == 0 and s["published"] == 9 and s["resets_requested"] == 1 and s["gaps"] == 0
    obs = make_observer(info)
    obs.reset(state if with_state else None)
    want = np.stack([obs.push(decode_frame(f).values)[0] for f in again])
    got = np.stack([f.values.reshape(info.nx, info.states) for f in published(d, "a")[5:]])
    np.testing.assert_array_equal(got, want)


class _BlowsUpAt:
    """An onnxruntime stand-in: the real model, except that a measurement of `trigger` gives
    `value` everywhere (a model driven outside its range)."""

    def __init__(self, info, trigger, value):
        from edge_runtime.core.model import make_session

        self.real, self.trigger, self.value = make_session(info.path), trigger, value

    def run(self, names, feed):
        out = self.real.run(names, feed)
        hit = np.isclose(feed["y"][:, 0], self.trigger)
        out[0][hit] = self.value
        return out


@pytest.mark.parametrize("value, counter", [(np.nan, "non_finite_estimate"), (3e38, "out_of_range_estimate")])
def test_an_estimate_that_is_not_finite_or_absurd_is_withheld_and_the_observer_restarts(info, value, counter):
    from edge_runtime.core.runner import OnnxRunner

    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"), runner=OnnxRunner(info, _BlowsUpAt(info, 0.77, value)))
    frames = y_frames(3) + [encode_frame(4, 5e-3, [0.77])] + y_frames(3, start=5)
    for f in frames:
        d.put("edge-observer/a/y", f)
    drain(d)
    s = d.status()["plants"]["a"]
    assert s[counter] == 1 and s["accepted"] == 7 and s["published"] == 6 and s["resets"] == 1
    pub = published(d, "a")
    assert [f.seq for f in pub] == [1, 2, 3, 5, 6, 7]
    assert all(np.all(np.isfinite(f.values)) and np.abs(f.values).max() < 1e6 for f in pub)
    # after the withheld estimate the observer starts again from the model's initial estimate
    want = offline(info, [decode_frame(f).values for f in frames[4:]])
    np.testing.assert_array_equal(np.stack([f.values.reshape(info.nx, info.states) for f in pub[3:]]), want)


def test_finite_but_absurd_input_and_reserved_flag_bits_are_rejected_and_counted(info):
    # defect: a reset state of 3e38 was accepted and ~2e38 estimates went out unflagged; a
    # sensor frame with reserved flag bits set was accepted
    d = make_daemon(info)
    d.put("edge-observer/a/y", y_frames(1)[0])
    d.put("edge-observer/a/reset", encode_frame(0, 0.0, np.full(info.nx, 3e38)))
    d.put("edge-observer/a/reset", encode_frame(0, 0.0, np.zeros(info.nx), flags=0x01))
    d.put("edge-observer/a/y", encode_frame(2, 2.5e-3, [3e38]))
    d.put("edge-observer/a/y", encode_frame(3, 3.75e-3, [0.3], flags=0x80))
    for f in y_frames(2, start=4):
        d.put("edge-observer/a/y", f)
    drain(d)
    s = d.status()["plants"]["a"]
    assert s["rejected"] == {"reset_out_of_range": 1, "reserved_flags": 2, "out_of_range": 1}
    assert s["received"] == s["accepted"] + s["rejected_total"] + s["dropped_overload"] + s["queued"]
    assert s["resets_requested"] == 0 and [f.seq for f in published(d, "a")] == [1, 4, 5]
    assert all(np.abs(f.values).max() < 1e6 for f in published(d, "a"))


def test_the_status_names_the_model(info):
    m = make_daemon(info).status()["model"]
    assert m["name"] == "rd-exp-recurrent" and len(m["sha256"]) == 64
    assert m["benchmark"] == "rd-exp" and m["measurement_names"] == info.measurement_names and m["nx"] == info.nx


# --- property: arbitrary bytes and valid-but-hostile frames through the whole intake ------
_values = st.one_of(st.floats(width=32), st.sampled_from([0.0, 3e38, -3e38, 1e-45, math.nan, math.inf]))
_frame = st.builds(lambda seq, t, vals: encode_frame(seq, t, vals), st.integers(0, 2**64 - 1),
                   st.floats(allow_nan=True, allow_infinity=True), st.lists(_values, min_size=0, max_size=3))
_state = st.builds(lambda v, n: encode_frame(0, 0.0, [v] * n), _values, st.sampled_from([0, 1, 101, 102]))
_payload = st.one_of(st.binary(max_size=64), _frame, _state, st.just(b""))
_key = st.sampled_from(["edge-observer/a/y", "edge-observer/b/y", "edge-observer/*/y", "edge-observer/**/y",
                        "edge-observer/a/reset", "edge-observer/$*/reset", "edge-observer/a/truth",
                        "elsewhere/a/y", "edge-observer/a/b/y"])


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(_key, _payload), min_size=1, max_size=60))
def test_intake_never_raises_counts_add_up_and_publishes_only_finite(info, messages):
    d = make_daemon(info, queue_limit=8)
    expected_bad = 0
    for key, payload in messages:
        suffix = key.rsplit("/", 1)[-1]
        d.put(key, payload)  # the transport catches and logs what a handler raises; the recorder sees what went out
        delivered = suffix in ("y", "reset") and intersects(f"edge-observer/*/{suffix}", key)  # no sink wants truth
        expected_bad += delivered and KeySpace().plant_of(key, suffix)[1] == "bad_plant_id"
    drain(d)
    s = d.status()
    assert s["bad_plant_id"] == expected_bad
    assert set(d.channels) <= {"a", "b"}
    for plant, c in s["plants"].items():
        assert c["received"] == c["accepted"] + c["rejected_total"] + c["dropped_overload"] + c["queued"], c
        assert c["queued"] == 0 and c["internal"] == 0
    for key, payload in d.puts:
        assert key in ("edge-observer/a/estimate", "edge-observer/b/estimate")
        assert np.all(np.isfinite(decode_frame(payload).values))


def test_batches_are_capped_and_every_plant_is_served(info, monkeypatch):
    import edge_runtime.serve.worker as daemon_module  # (the worker steps the observers since issue 35)

    sizes = []
    real = daemon_module.push_many
    monkeypatch.setattr(daemon_module, "push_many", lambda obs, ys: sizes.append(len(obs)) or real(obs, ys))
    d = make_daemon(info, max_batch=3, max_plants=10)
    for p in range(7):
        d.put(f"edge-observer/p{p}/y", y_frames(1)[0])
    drain(d)
    # at most --max-batch per call (fewer once the measured cost per plant says h/2 is reached)
    assert sizes[0] == 3 and max(sizes) <= 3 and sum(sizes) == 7 and len(d.puts) == 7


def test_the_batch_cap_follows_the_measured_cost_of_calls(info, monkeypatch):
    """One observer call never holds the worker for more than h/2 at the measured cost of calls
    of its size (issue 36: not the cost per plant of small calls, which a batch amortises)."""
    import edge_runtime.serve.worker as daemon_module  # (the worker steps the observers since issue 35)

    sizes = []
    real = daemon_module.push_many
    monkeypatch.setattr(daemon_module, "push_many", lambda obs, ys: sizes.append(len(obs)) or real(obs, ys))
    d = make_daemon(info, max_batch=256, max_plants=300)
    cost, now = d.daemon.worker.cost, time.monotonic()
    for size in (1, 2, 4):  # as if calls of up to 4 plants took h/8 .. h/3, 8 plants h: 4 fit in h/2
        cost.observe(size, info.h / 8 + info.h * size / 20, now)
    cost.observe(8, info.h, now)
    for p in range(10):
        d.put(f"edge-observer/p{p}/y", y_frames(1)[0])
    d.work_once()
    assert sizes[0] == 4 and sum(sizes) == 10
    assert d.status()["batch_cap"] >= 1


@pytest.mark.parametrize("backend", ["classical", "onnx"])
def test_one_plant_with_a_bad_first_frame_fails_alone(backend):
    # defect: the classical stream's start ran outside the per-plant capture, so one arz plant
    # whose first frame has y_v = 0 restarted the whole batch and lost every plant's frame
    from sim.generate import generate

    arz = read_model("arz-recurrent")
    ys = generate("arz", 3, seed=5, progress=False).y[:, 1:11].astype(np.float32).copy()
    ys[1, 0, 1] = 0.0  # plant b: y_v = 0, rho* = y_out / y_v is not a number
    d = InProcessDaemon(arz, DaemonConfig(daemon_id="t", backend=backend))
    out = d.stream(ys, arz.h, ["a", "b", "c"])
    status = d.daemon.status()["plants"]
    for p in ("a", "c"):
        assert list(out[p]["seq"]) == list(range(1, 11))
        assert status[p]["internal"] == status[p]["resets"] == 0
    assert list(out["b"]["seq"]) == list(range(2, 11))  # b restarts at its next frame


@pytest.mark.parametrize("field, value, flag", [("max_batch", 0, "--max-batch"), ("threads", 0, "--threads"),
                                                ("queue_limit", -1, "--queue"), ("max_plants", 0, "--max-plants"),
                                                ("stale_after", float("nan"), "--stale-after"),
                                                ("log_every", 0.0, "--log-every"), ("backend", "gpu", "--backend"),
                                                ("hop", 0, "--hop"), ("evict_after", -1.0, "--evict-after")])
def test_the_daemon_config_refuses_what_the_cli_refuses(field, value, flag):
    # defect: only the CLI validated; DaemonConfig(max_batch=0) made work_once hang
    with pytest.raises(ValueError, match=flag):
        DaemonConfig(**{field: value})


def test_the_cli_and_the_api_refuse_the_same_cross_field_mistakes(info):
    from edge_runtime.cli import main

    for kwargs, argv, match in (({"shadow": True, "backend": "classical"}, ["--shadow", "--backend", "classical"],
                                 "not with --backend classical"),
                                ({"cluster_warmup": 1.0}, ["--cluster-warmup", "1"], "needs --cluster")):
        with pytest.raises(ValueError, match=match):
            DaemonConfig(**kwargs)
        assert main(["run", "--model", "rd-exp-recurrent", *argv]) == 2
    with pytest.raises(ValueError, match="feed-forward models only"):
        make_daemon(info, hop=2)


def test_threads_reach_the_runner(info):
    # defect: the loader's one-thread session was preferred over DaemonConfig.threads
    from edge_runtime.core.runner import session_threads

    assert session_threads(make_daemon(info, threads=2).runner.session) == 2
    assert session_threads(make_daemon(info).runner.session) == 1


def test_a_quiet_plant_is_evicted_when_a_new_plant_needs_its_slot(info):
    # defect: with --max-plants 3, three plants gone quiet blocked a 4th plant for good
    d = make_daemon(info, max_plants=3, stale_after=0.05)
    for p in "abc":
        d.put(f"edge-observer/{p}/y", y_frames(1)[0])
    drain(d)
    d.put("edge-observer/d/y", y_frames(1)[0])  # all three are fresh: d waits outside
    assert "d" not in d.channels and d.status()["plants_unserved"] == 1 and d.status()["unserved"] == ["d"]
    import time

    time.sleep(0.1)
    d.tick()
    for f in y_frames(2):
        d.put("edge-observer/d/y", f)
    drain(d)
    s = d.status()
    assert "d" in d.channels and len(d.channels) == 3 and s["evicted"] == 1 and s["plants_unserved"] == 0
    assert s["plants"]["d"]["published"] == 2


def test_evict_after_drops_stale_plants_and_a_plant_with_no_frame_is_waiting(info):
    import time

    d = make_daemon(info, stale_after=0.02, evict_after=0.02)
    d.put("edge-observer/a/y", encode_frame(1, 0.0, [np.nan]))  # rejected: no frame accepted yet
    d.put("edge-observer/b/y", y_frames(1)[0])
    drain(d)
    assert d.status()["plants"]["a"]["health"] == "waiting" and d.status()["plants"]["b"]["health"] == "ok"
    time.sleep(0.06)
    d.tick()
    assert d.channels == {} and d.status()["evicted"] == 2
