"""arz-var: arz with rho*, v* and tau per instance (issue 22's heterogeneous traffic fleet)."""
import numpy as np
import pytest

from sim import make_benchmark
from sim.arz import Arz
from sim.arz_var import ArzVar
from sim.dataset import load, save
from sim.generate import generate
from sim.simulate import StreamingObserver, simulate

CORNERS = dict(rho_star=np.array([0.10, 0.13, 0.115, 0.12]), v_star=np.array([10.0, 13.0, 10.0, 13.0]),
               tau=np.array([70.0, 40.0, 40.0, 70.0]))


def test_at_arzs_constants_it_is_arz_bitwise():
    rho = np.array([0.11, 0.115, 0.12])
    a, b = Arz(rho_star=rho), ArzVar(rho_star=rho)  # v* = arz's V(rho*), tau = 60
    u0 = a.sample_initial_state(np.random.default_rng(1), 3, "paper")
    ta, tb = simulate(a, u0, a.default_initial_estimate(3)), simulate(b, u0, b.default_initial_estimate(3))
    assert np.array_equal(ta.u, tb.u) and np.array_equal(ta.u_hat, tb.u_hat) and np.array_equal(ta.y, tb.y)


def test_each_instances_equilibrium_is_its_own_and_stays():
    bench = ArzVar(**CORNERS)
    np.testing.assert_allclose(bench.V(bench.rho_star), CORNERS["v_star"][None], rtol=1e-14)
    eq = bench.default_initial_estimate(4)
    np.testing.assert_allclose(eq[:, 0], np.stack([CORNERS["rho_star"], CORNERS["v_star"]], -1), rtol=1e-14)
    traj = simulate(bench, eq, eq)
    assert np.abs(traj.u / eq[:, None] - 1).max() < 1e-12
    assert np.abs(traj.u_hat / eq[:, None] - 1).max() < 1e-12


def _error(u, u_hat, rho_star, v_star):
    """|| ((rho - hat rho) / rho*, (v - hat v) / v*) || over x; u, u_hat [..., nx, 2]."""
    return np.sqrt((((u[..., 0] - u_hat[..., 0]) / rho_star) ** 2 + ((u[..., 1] - u_hat[..., 1]) / v_star) ** 2).sum(-1))


def test_the_observer_needs_its_own_instances_constants():
    """With its own (v*, tau) every corner's observer converges (1e-3 of its initial error);
    with another road's it diverges or ends at least 100x further off."""
    bench = ArzVar(**CORNERS)
    u0 = bench.sample_initial_state(np.random.default_rng(4), 4, "paper")
    traj = simulate(bench, u0, bench.default_initial_estimate(4))
    rho, v = (CORNERS[k][:, None, None] for k in ("rho_star", "v_star"))
    e = _error(traj.u, traj.u_hat, rho, v)  # [4, K+1]
    assert np.all(e[:, -1] < 1e-3 * e[:, 0]), e[:, -1] / e[:, 0]
    assert traj.cfl_max < 0.9
    for i in range(4):  # each plant with the observer of another road's (v*, tau)
        j = 3 - i
        wrong = ArzVar(rho_star=CORNERS["rho_star"][i:i + 1], v_star=CORNERS["v_star"][j:j + 1], tau=CORNERS["tau"][j:j + 1])
        obs = StreamingObserver(wrong, wrong.default_initial_estimate(1), y0=traj.y[i:i + 1, 0])
        try:
            with np.errstate(all="ignore"):  # a diverging observer overflows before sim stops it
                for k in range(1, traj.y.shape[1]):
                    est = obs.step(traj.y[i:i + 1, k])[0]
        except (ValueError, FloatingPointError):  # it diverged (past the CFL limit)
            continue
        assert _error(traj.u[i, -1], est, rho[i, 0, 0], v[i, 0, 0]) > 100 * e[i, -1], i


def test_generation_is_reproducible_in_range_and_stores_the_constants_as_coefficients(tmp_path):
    a = generate("arz-var", 6, seed=11, chunk=4)
    b = generate("arz-var", 6, seed=11, chunk=6, workers=1)
    for key in ("u", "u_hat", "y", "coeffs"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert a.coeffs.shape == (6, 101, 3) and a.meta["coeff_names"] == ["rho_star", "v_star", "tau"]
    for i, name in enumerate(a.meta["coeff_names"]):
        np.testing.assert_array_equal(a.coeffs[:, :, i], np.repeat(a.params[name][:, None], 101, 1))
        lo, hi = a.meta["params"][f"{name}_low"], a.meta["params"][f"{name}_high"]
        assert np.all((lo <= a.params[name]) & (a.params[name] <= hi)), name
    assert np.ptp(a.params["tau"]) > 1 and np.ptp(a.params["v_star"]) > 0.1  # they do differ per instance
    save(a, tmp_path / "a.npz"), save(b, tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert np.array_equal(load(tmp_path / "a.npz").coeffs, a.coeffs)
    with pytest.raises(ValueError, match="v_star_high must stay below v_m"):
        generate("arz-var", 2, seed=0, overrides={"v_star_high": 45.0})


def test_coefficient_fields_build_the_same_plant_and_a_varying_field_is_refused():
    fields = {k: np.repeat(v[:, None], 101, 1) for k, v in CORNERS.items()}
    a, b = ArzVar(**CORNERS), make_benchmark("arz-var", **fields)
    for name in ("rho_star", "v_star", "tau", "rho_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    bad = dict(fields, tau=fields["tau"] * np.linspace(0.9, 1.1, 101))
    with pytest.raises(ValueError, match="tau is a constant of the road"):
        ArzVar(**bad)
    with pytest.raises(ValueError, match="below the free-flow speed"):
        ArzVar(rho_star=[0.12], v_star=[40.0])
    with pytest.raises(ValueError, match="positive and finite"):
        ArzVar(rho_star=[0.12], tau=[np.nan])


def test_streams_of_different_roads_step_together_as_they_step_alone():
    bench = ArzVar(**CORNERS)
    u0 = bench.sample_initial_state(np.random.default_rng(5), 4, "paper")
    traj = simulate(bench, u0, bench.default_initial_estimate(4))
    alone = [ArzVar(**{k: v[i:i + 1] for k, v in CORNERS.items()}) for i in range(4)]
    assert len({b.stack_key() for b in alone}) == 1
    together = [StreamingObserver(b, b.default_initial_estimate(1), y0=traj.y[i:i + 1, 0]) for i, b in enumerate(alone)]
    single = [StreamingObserver(b, b.default_initial_estimate(1), y0=traj.y[i:i + 1, 0]) for i, b in enumerate(alone)]
    for k in range(1, 30):
        frames = StreamingObserver.step_together(together, [traj.y[i, k] for i in range(4)])
        for i in range(4):
            np.testing.assert_allclose(frames[i], single[i].step(traj.y[i:i + 1, k])[0], rtol=1e-12, atol=0)


# --- the runtime: a heterogeneous traffic fleet (onnx and classical backends) -------------------

@pytest.fixture(scope="module")
def arzvar(smoke):
    from edge_runtime.core.model import read_model

    import json

    path, _ = smoke.onnx("arz-var", "recurrent")
    run, _ = smoke.run("arz-var", "recurrent")
    # training plants: their constants lie inside the model's training range, which the daemon admits
    return read_model(str(path)), load(json.loads((run / "config.json").read_text())["train"])


def _plant(ds, i):
    """Instance i's own benchmark (its stated constants) and its coefficient frame [nx, 3]."""
    return ArzVar(**{k: ds.params[k][i:i + 1] for k in ("rho_star", "v_star", "tau")}), ds.coeffs[i]


def test_the_conditioned_model_takes_the_three_constants_and_starts_at_each_plants_equilibrium(arzvar):
    from edge_runtime.core.observers import make_observer

    info, ds = arzvar
    assert info.coeff_names == ["rho_star", "v_star", "tau"] and info.inputs["coeffs"] == [None, 101, 3]
    assert float(info.meta["parity_rel_l2"]) < 1e-5
    starts = []
    for i in range(2):
        o = make_observer(info, "onnx")
        o.set_coeffs(ds.coeffs[i])
        o._start(ds.y[i, 1])  # the estimate its first step starts from: the training data's
        np.testing.assert_allclose(o.state, ds.u_hat[i, 0], rtol=1e-6)
        starts.append(o.state)
    assert np.abs(starts[0] - starts[1]).max() > 1e-3  # two roads, two equilibria (not the metadata's one)


def test_the_classical_backend_is_each_plants_own_pde_observer_alone_and_in_a_batch(arzvar):
    from edge_runtime.core.observers import make_observer, push_many

    info, ds = arzvar
    plants = range(3)
    batch, alone = [make_observer(info, "classical") for _ in plants], [make_observer(info, "classical") for _ in plants]
    ref = []
    for i in plants:
        batch[i].set_coeffs(ds.coeffs[i]), alone[i].set_coeffs(ds.coeffs[i])
        bench, _ = _plant(ds, i)
        ref.append(StreamingObserver(bench, bench.default_initial_estimate(1), y0=ds.y[i:i + 1, 1]))
    for k in range(1, 21):
        together = push_many(batch, [ds.y[i, k] for i in plants])
        for i in plants:
            single = alone[i].push(ds.y[i, k])[0]
            assert np.abs(together[i][0] - single).max() <= 1e-6 * np.abs(single).max(), k
            np.testing.assert_allclose(single, ref[i].step(ds.y[i:i + 1, k])[0], rtol=1e-5)


@pytest.mark.parametrize("backend", ["onnx", "classical"])
def test_a_new_roads_constants_mid_stream_change_the_estimate_without_a_gap(arzvar, backend):
    from edge_runtime.serve.daemon import DaemonConfig
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.wire.protocol import encode_frame

    info, ds = arzvar
    runs = {}
    for name, second in (("kept", 0), ("updated", 1)):
        d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend=backend))
        d.put(d.keys.key("p", "coeffs"), encode_frame(0, 0.0, ds.coeffs[0].reshape(-1)))
        for k in range(1, 61):
            if k == 31:
                d.put(d.keys.key("p", "coeffs"), encode_frame(k, (k - 1) * info.h, ds.coeffs[second].reshape(-1)))
            d.put(d.keys.key("p", "y"), encode_frame(k, k * info.h, ds.y[0, k]))
            d.drain()
        st = d.status()["plants"]["p"]
        assert st["published"] == 60 and st["gaps"] == 0 and st["resets"] == 0 and st["rejected_total"] == 0, st["rejected"]
        assert st["coeffs"]["updates"] == 2
        if backend == "classical":  # closed-form gains: a build, no kernel solve
            assert "solve_ms" not in st["coeffs"]["last_ms"] and st["coeffs"]["last_ms"]["build_ms"] > 0
        runs[name] = np.stack([f.values for f in d.frames("p")])
    assert np.array_equal(runs["kept"][:30], runs["updated"][:30])
    assert np.abs(runs["kept"][30:] - runs["updated"][30:]).max() > 1e-4 * np.abs(runs["kept"][30:]).max()


def test_bad_constants_are_refused_and_counted_and_neural_gains_is_refused(arzvar):
    import subprocess

    from edge_runtime.serve.daemon import DaemonConfig
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.commands.launch import CLI
    from edge_runtime.wire.protocol import encode_frame

    info, ds = arzvar
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend="classical"))
    key = d.keys.key("p", "coeffs")
    varying = ds.coeffs[0].copy()
    varying[:, 2] *= np.linspace(1.0, 1.0001, 101)  # tau along x: inside the range, not a road's constant
    lo, hi = info.coeff_range["tau"]
    if hi > lo * 1.0001:
        d.put(key, encode_frame(0, 0.0, varying.reshape(-1)))
    out = ds.coeffs[0].copy()
    out[:, 1] = info.coeff_range["v_star"][1] * 1.2
    d.put(key, encode_frame(0, 0.0, out.reshape(-1)))
    d.put(key, encode_frame(0, 0.0, ds.coeffs[0, :, :2].reshape(-1)))  # two constants, not three
    d.drain()
    p = d.status()["plants"]["p"]
    assert p["rejected"] == {"coeffs_out_of_range": 1, "coeffs_shape": 1, **({"coeffs_failed": 1} if hi > lo * 1.0001 else {})}
    assert p["coeffs"]["waiting"] and p["published"] == 0
    r = subprocess.run([*CLI, "run", "--model", str(info.path), "--backend", "neural-gains", "--print-config"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "closed form" in r.stderr, r.stderr


def test_over_loopback_replay_sends_a_roads_constants_and_the_classical_daemon_runs_its_own_observer(arzvar, tmp_path):
    """`edge-observer replay` of a training road to a classical daemon on loopback: the constants
    arrive once before the frames, every frame is answered without a gap, and the estimates are
    that road's own PDE observer (sim's, streamed); `--drift` is refused (no drift model)."""
    import subprocess

    from edge_runtime.commands.launch import CLI
    from helpers import loopback_daemon, replay_collecting
    from sim.dataset import save

    info, ds = arzvar
    path = tmp_path / "roads.npz"
    save(ds, path)
    with loopback_daemon(str(info.path), "av", "--backend", "classical", "--stale-after", "60") as (endpoint, client):
        r, got, status = replay_collecting(client, endpoint, path, "road", 120, "av", "--instance", "2", "--rate", "200")
        assert r.returncode == 0 and "1 coefficient frames" in r.stdout, r.stderr
        r = subprocess.run([*CLI, "replay", str(path), "--instance", "2", "--plant", "road", "--drift", "1", "-e", endpoint],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "no drift model" in r.stderr, r.stderr
    assert status["published"] == 120 and status["gaps"] == 0 and status["rejected_total"] == 0, status
    assert status["coeffs"]["updates"] == 1
    bench, _ = _plant(ds, 2)
    ref = StreamingObserver(bench, bench.default_initial_estimate(1))
    want = np.stack([ref.step(ds.y[2:3, k])[0] for k in range(1, 121)])
    np.testing.assert_allclose(np.stack([got[k] for k in range(1, 121)]).reshape(want.shape), want, rtol=1e-5)


# --- a cluster of daemons serving roads with their own constants -------------------------------

def test_a_takeover_applies_the_coefficients_the_cluster_kept_before_its_frames(arzvar):
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.core.observers import make_observer
    from edge_runtime.core.channel import WarmStart
    from edge_runtime.wire.protocol import encode_frame

    info, ds = arzvar
    ref = make_observer(info)
    ref.set_coeffs(ds.coeffs[1])
    states = [ref.push(ds.y[1, k])[0] for k in range(1, 13)]
    coeffs = encode_frame(0, 0.0, ds.coeffs[1].reshape(-1))
    d = InProcessDaemon(info)
    replay = [(encode_frame(k, k * info.h, ds.y[1, k]), 0.0) for k in (11, 12)]
    d.daemon.table.take_over("road", WarmStart(states[9], 10, 10 * info.h, 10, replay, False, coeffs))
    d.drain()
    out = d.frames("road")
    assert [f.seq for f in out] == [11, 12]
    np.testing.assert_allclose(out[-1].values.reshape(states[11].shape), states[11], rtol=1e-5)
    s = d.daemon.status()["plants"]["road"]
    assert s["takeovers_warm"] == 1 and s["coeffs"]["updates"] == 1 and not s["coeffs"]["waiting"]
    bad = ds.coeffs[1].copy()
    bad[:, 2] = info.coeff_range["tau"][1] * 2
    d.daemon.table.take_over("other", WarmStart(None, None, None, 0, [], False, encode_frame(0, 0.0, bad.reshape(-1))))
    d.drain()
    s = d.daemon.status()["plants"]["other"]
    assert s["rejected"] == {"coeffs_out_of_range": 1} and s["coeffs"]["waiting"]


def test_cluster_failover_keeps_each_roads_constants(arzvar):
    """Two --cluster daemons; each road's constants sent once, to both.  The owner of some roads
    is killed: the survivor takes them over warm with their constants (it kept every road's),
    so they go on without waiting and without a cold start."""
    import time

    from edge_runtime.testing.localnet import LocalNet, owners
    from edge_runtime.wire.protocol import encode_frame
    from helpers import send_frames

    info, ds = arzvar
    net = LocalNet(str(info.path), ["--cluster-warmup", "0.3", "--stale-after", "60"])
    try:
        for d in ("dA", "dB"):
            net.start(d)
        net.wait_members(["dA", "dB"])
        plants = [f"road{i}" for i in range(8)]
        for i, p in enumerate(plants):
            net.put(p, "coeffs", encode_frame(0, 0.0, ds.coeffs[i % ds.n].reshape(-1)))
        time.sleep(0.3)
        k = send_frames(net, plants, ds.y, 1, 10, h=info.h)
        own = owners({d: net.status(d) for d in ("dA", "dB")})
        victims = [p for p, ds_ in own.items() if ds_ == ["dB"]]
        assert sorted(own) == sorted(plants) and victims and len(victims) < len(plants)
        net.kill("dB")
        t_kill = time.perf_counter()
        send_frames(net, plants, ds.y, k, 10, h=info.h)
        st = net.wait_members(["dA"])["dA"]
    finally:
        net.close()
    served = {p for p, _, _, _ in net.estimates(t_kill)}
    assert set(victims) <= served
    for p in victims:
        s = st["plants"][p]
        assert not s["coeffs"]["waiting"] and s["coeffs"]["updates"] >= 1 and s["takeovers_warm"] == 1, (p, s)
        assert "no_coeffs" not in s["rejected"], s["rejected"]
    assert st["cluster"]["coeffs_kept"] == len(plants)


def test_an_anchored_road_observer_keeps_the_roads_equilibrium_a_fixed_point(arzvar):
    from edge_runtime.control.loop_observers import RoadObserver

    info, ds = arzvar
    road = ArzVar(**{k: ds.params[k][:1] for k in ("rho_star", "v_star", "tau")})
    eq = road.default_initial_estimate(1)
    y_eq = road.measure(road.from_frame(eq))
    runs = {}
    for anchored in (True, False):
        obs = RoadObserver(info, anchored=anchored)
        obs.start(eq, ds.coeffs[:1])
        for _ in range(5):
            out = obs.step(y_eq)
        runs[anchored] = np.abs(out / eq - 1).max()
    assert runs[True] < 1e-6 < runs[False], runs  # (a smoke model's own drift at its equilibrium: far above)
