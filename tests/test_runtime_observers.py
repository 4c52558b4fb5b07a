"""Each runtime observer alone against offline onnxruntime / the classical solver."""
import numpy as np
import pytest

from edge_runtime.core.errors import rel_l2_global
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import Classical, make_observer
from edge_runtime.core.model import make_session


@pytest.fixture(scope="module")
def models(smoke):
    out = {kind: read_model(str(smoke.onnx("rd-pt", kind)[0])) for kind in ("recurrent", "feedforward")}
    return out, smoke.onnx("rd-pt", "recurrent")[1]


def test_recurrent_matches_offline_rollout(models):
    infos, test = models
    info = infos["recurrent"]
    data = np.load(test)
    y = data["y"][0]
    obs = make_observer(info)
    got = np.stack([obs.push(y[k])[0] for k in range(1, 11)])
    sess = make_session(info.path)
    state, ref = info.initial_estimate()[None], []
    for k in range(1, 11):
        state = sess.run(None, {"u_hat": state, "y": y[k][None], "t": np.array([(k - 1) * info.h], np.float32)})[0]
        ref.append(state[0])
    np.testing.assert_array_equal(got, np.stack(ref))
    assert obs.frame == 10


@pytest.mark.parametrize("hop", [None, 25])
def test_window_releases_hop_frames(models, hop):
    infos, test = models
    info = infos["feedforward"]
    y = np.load(test)["y"][0]
    obs = make_observer(info, hop=hop)
    released = []
    for k in range(1, 101):
        released += obs.push(y[k])
    w, h = info.window, hop or info.window
    assert len(released) == (100 - w) // h * h + h
    sess = make_session(info.path)
    ref = sess.run(None, {"u_hat0": info.initial_estimate()[None], "y": y[1:w + 1][None], "t": np.zeros(1, np.float32)})[0][0]
    np.testing.assert_array_equal(np.stack(released[:h]), ref[:h])


def test_classical_matches_sim(models):
    infos, test = models
    data = np.load(test)
    obs = Classical(infos["recurrent"])
    got = np.stack([obs.push(data["y"][0, k])[0] for k in range(1, 101)])
    np.testing.assert_allclose(got, data["u_hat"][0, 1:], rtol=1e-4, atol=1e-4 * np.abs(data["u_hat"][0]).max())


def test_reset_checks_the_shape(models):
    infos, _ = models
    obs = make_observer(infos["recurrent"])
    with pytest.raises(ValueError, match="shape"):
        obs.reset(np.zeros((3, 1)))
    obs.push(np.array([0.1], np.float32))
    obs.reset()
    assert obs.frame == 0 and np.all(obs.state == 0)


def test_resets_count_against_the_queue_bound(models):
    from edge_runtime.core.channel import PlantChannel, Reset
    from edge_runtime.wire.protocol import encode_frame

    infos, _ = models
    ch = PlantChannel("p", make_observer(infos["recurrent"]), 1, queue_limit=3)
    for k in range(1, 3):
        ch.offer(encode_frame(k, k * 0.006, [0.1]), 0.0)
    ch.offer_reset(b"")
    ch.offer_reset(b"")  # the fourth item: the oldest measurement goes, counted
    assert len(ch.queue) == 3 and ch.counters["dropped_overload"] == 1
    assert [isinstance(item, Reset) for item in ch.queue] == [False, True, True]


def test_classical_arz_takes_rho_star_from_the_stream():
    """The arz observer's gains depend on rho*, which the runtime learns from y_out / y_v."""
    from sim.generate import generate

    info = read_model("arz-recurrent")
    ds = generate("arz", 2, seed=11, overrides={"rho_star_low": 0.105, "rho_star_high": 0.106}, progress=False)
    for i in range(2):
        obs = Classical(info)
        obs.reset(ds.u_hat[i, 0])
        est = np.stack([obs.push(ds.y[i, k])[0] for k in range(1, len(ds.t))])
        assert rel_l2_global(est, ds.u_hat[i, 1:]) < 1e-2
        assert obs.stream.bench.rho_star[0, 0] == pytest.approx(ds.params["rho_star"][i], rel=1e-5)


@pytest.mark.parametrize("name", ["rd-exp-recurrent", "rd-pt-recurrent", "arz-recurrent"])
def test_classical_plants_step_as_one_batch_as_they_would_alone(name, monkeypatch):
    """push_batch over plants at different points of their streams equals stepping each alone."""
    from edge_runtime.core.observers import push_many
    from sim.generate import generate
    from sim.simulate import StreamingObserver

    sizes, step = [], StreamingObserver.step
    monkeypatch.setattr(StreamingObserver, "step", lambda self, y: sizes.append(len(y)) or step(self, y))

    info = read_model(name)
    ds = generate(info.benchmark, 5, seed=3, variant=info.meta["variant"], progress=False)
    alone = [Classical(info) for _ in range(5)]
    batched = [Classical(info) for _ in range(5)]
    for obs in (alone[4], batched[4]):  # a plant that starts later: another step count
        obs.push(ds.y[4, 1])
    for k in range(1, 12):
        want = [o.push(ds.y[i, k])[0] for i, o in enumerate(alone)]
        got = [r[0] for r in push_many(batched, [ds.y[i, k] for i in range(5)])]
        np.testing.assert_allclose(np.stack(got), np.stack(want), rtol=1e-5, atol=1e-6)
    assert [o.frame for o in batched] == [o.frame for o in alone]
    # the first 4 plants share their step count: one batch of 4 a frame (arz too: rho* is a row)
    assert 4 in sizes


@pytest.mark.parametrize("name", ["rd-exp-recurrent", "arz-recurrent"])
def test_a_failing_plant_in_a_classical_batch_fails_alone(name):
    """One plant whose step diverges gets its exception; the others step as they would alone."""
    from edge_runtime.core.observers import push_many
    from sim.generate import generate

    info = read_model(name)
    ds = generate(info.benchmark, 4, seed=5, variant=info.meta["variant"], progress=False)
    alone = [Classical(info) for _ in range(4)]
    batched = [Classical(info) for _ in range(4)]
    for k in (1, 2):
        for i, o in enumerate(alone):
            o.push(ds.y[i, k])
        push_many(batched, [ds.y[i, k] for i in range(4)])
    hostile = ds.y[2, 3] * (1e300 if info.benchmark == "rd-exp" else 40.0)  # overflow / CFL or density
    got = push_many(batched, [hostile if i == 2 else ds.y[i, 3] for i in range(4)])
    assert isinstance(got[2], Exception)
    for i in (0, 1, 3):
        np.testing.assert_allclose(got[i][0], alone[i].push(ds.y[i, 3])[0], rtol=1e-5, atol=1e-6)
    assert batched[2].frame == 2  # the failed plant did not advance


def test_arz_plants_start_from_their_own_equilibrium():
    """Without a reset state, an arz plant's observer starts where its training data start: the
    equilibrium at the plant's rho* (from its first frame), not the metadata's one rho*."""
    from edge_runtime.core.observers import stream_initial_estimate
    from edge_runtime.core.runner import OnnxRunner
    from sim.generate import generate

    info = read_model("arz-recurrent")
    ds = generate("arz", 3, seed=13, overrides={"rho_star_low": 0.104, "rho_star_high": 0.106}, progress=False)
    for i in range(3):
        np.testing.assert_allclose(stream_initial_estimate(info, ds.y[i, 1]), ds.u_hat[i, 0], rtol=1e-5)
    obs = [make_observer(info) for _ in range(3)]
    got = np.stack([np.stack([o.push(ds.y[i, k])[0] for k in range(1, 11)]) for i, o in enumerate(obs)])
    want = OnnxRunner(info).rollout(ds.u_hat[:, 0].astype(np.float32), ds.y[:, 1:11])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    rd = read_model("rd-exp-recurrent")  # a stream-independent observer keeps the metadata's estimate
    np.testing.assert_array_equal(stream_initial_estimate(rd, np.array([0.3])), rd.initial_estimate())
