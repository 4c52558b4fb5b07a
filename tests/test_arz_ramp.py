"""arz outlet ramp metering (issue 21): the metered plant, the minimum-time law, the closed loop."""
import collections
import json
import subprocess
import sys

import numpy as np
import pytest

from sim.arz import Arz
from sim.arz_ramp import MinimumTimeLaw, RampMeteredArz, deviation_norms, simulate_ramp_loop
from sim.simulate import simulate

ROADS = dict(rho_star=np.array([0.12, 0.10, 0.13, 0.115]), v_star=np.array([10.0, 13.0, 10.0, 11.5]),
             tau=np.array([60.0, 40.0, 70.0, 55.0]))


def test_the_metered_outlet_passes_the_flow_it_is_given_and_u_0_keeps_the_equilibrium():
    road = RampMeteredArz(**ROADS)
    eq = road.default_initial_estimate(4)
    traj = simulate(road, eq, eq)
    assert np.abs(traj.u / eq[:, None] - 1).max() < 1e-12  # U = 0: outflow q*, the equilibrium stays
    road.outlet_flow = np.array([0.01, -0.02, 0.0, 0.03])
    x = road.from_frame(road.sample_initial_state(np.random.default_rng(0), 4, "paper"))
    for n in range(5):
        x = road.plant_step(x, n)
    np.testing.assert_allclose(road.measure(x)[:, 2], road.q_star[0] + road.outlet_flow, rtol=1e-12)


def test_the_linearised_loop_comes_to_rest_after_its_minimum_time():
    """Small waves (the linear regime): with the law on the true state the road's deviation is
    1e-3 of its initial at t_f + 50 s (t_f = L/v* + 2 L/|lambda2|, 100-112 s here: in continuous
    time it is zero from t_f on; the scheme's diffusion leaves a tail), where the open road keeps
    more than 5 %; on smooth states the law of a finer predictor step gives the same outlet speed."""
    road = RampMeteredArz(**ROADS, ic_amplitude=1e-3)
    u0 = road.sample_initial_state(np.random.default_rng(1), 4, "paper")
    frames = int(np.ceil((road.rest_time().max() + 50) / road.h))
    closed = simulate_ramp_loop(road, u0, "state", frames)
    opened = simulate_ramp_loop(road, u0, "open", frames)
    ratio = closed.norms[:, -1] / closed.norms[:, 0]
    assert np.all(ratio < 1e-3), ratio
    assert np.all(opened.norms[:, -1] / opened.norms[:, 0] > 0.05)
    smooth = road.sample_initial_state(np.random.default_rng(7), 4, "smooth")
    coarse, fine = (MinimumTimeLaw(road, cfl=c).outlet_speed(smooth) for c in (0.25, 0.1))
    assert np.abs(fine - coarse).max() < 0.02 * np.abs(fine).max(), (coarse, fine)


def test_without_relaxation_the_law_has_nothing_to_cancel():
    """tau -> infinity: no in-domain coupling, v~ reaches the inlet as it leaves the outlet, so
    the minimum-time outlet speed is v~_L = 0 (the rows vanish)."""
    law = MinimumTimeLaw(RampMeteredArz(rho_star=[0.12], v_star=[10.0], tau=[1e12]))
    assert np.abs(law.k_rho).max() < 1e-6 and np.abs(law.k_v).max() < 1e-9


def test_observer_feedback_damps_the_stop_and_go_waves_that_the_open_road_keeps():
    """The paper's 10 % waves on four roads of the arz-var family: the PDE observer's estimate
    with the law ends at least 1e3 below the open road, within 3x of the state feedback; one
    frame of delay and a tau 20 % off the design keep it below 1e-3 of the initial deviation."""
    road = RampMeteredArz(**ROADS)
    u0 = road.sample_initial_state(np.random.default_rng(2), 4, "paper")
    runs = {fb: simulate_ramp_loop(road, u0, fb, 150) for fb in ("open", "state", "pde")}
    end = {fb: r.norms[:, -1] / r.norms[:, 0] for fb, r in runs.items()}
    assert np.all(end["pde"] < 1e-3 * end["open"]), end
    assert np.all(end["pde"] < 3 * end["state"]), end
    rates = {fb: np.array([s["decay_rate"] for s in r.summary()]) for fb, r in runs.items()}
    assert np.all(rates["pde"] > 4 * rates["open"]), rates
    for kw in ({"delay": 1}, {"disturbance": "mismatch"}):
        r = simulate_ramp_loop(road, u0, "pde", 150, **kw)
        assert np.all(r.diverged_at < 0) and np.all(r.norms[:, -1] / r.norms[:, 0] < 1e-3), (kw, r.norms[:, -1])
    assert np.allclose(deviation_norms(road, runs["state"].u[:, :1])[:, 0], runs["state"].norms[:, 0])


def test_saturation_bounds_the_metered_flow():
    road = RampMeteredArz(**ROADS)
    u0 = road.sample_initial_state(np.random.default_rng(3), 4, "paper")
    free = simulate_ramp_loop(road, u0, "state", 40)
    capped = simulate_ramp_loop(road, u0, "state", 40, u_max=0.05 * float(road.q_star.min()))
    assert capped.inputs.max() <= 0.05 * road.q_star.min() * (1 + 1e-12) < free.inputs.max()


def test_closed_loop_cli_runs_arz_and_refuses_what_it_cannot(tmp_path):
    out = tmp_path / "arz.json"
    cli = [sys.executable, "-m", "sim.cli", "closed-loop", "arz"]
    r = subprocess.run([*cli, "--feedback", "pde", "--n", "2", "--seed", "4", "--horizon", "120", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert len(res["instances"]) == 2 and {"norm_ratio", "decay_rate", "effort"} <= set(res["instances"][0])
    assert res["mean"]["norm_ratio"] < 0.1 and res["frames"] == 60
    for args, msg in ((["--feedback", "neural"], "needs --model"),
                      (["--feedback", "neural", "--model", "rd-exp-recurrent"], "takes an arz-var model"),
                      (["--feedback", "pde", "--disturbance", "source"], "not modelled")):
        r = subprocess.run([*cli, *args, "--n", "1", "--seed", "0", "--out", str(tmp_path / "x.json")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert Arz().p.tau == 60.0  # arz itself is untouched


def test_metered_road_data_are_closed_loops_labelled_by_the_pde_observer(tmp_path):
    """`observer-sim generate arz-var --control pde`: the roads' loops under the law on the PDE
    observer's estimate (the meter moves the outflow: y_out leaves q*), the labels that
    observer's estimates, the constants as coefficients; the same seed gives the same bytes."""
    out = [tmp_path / f"{k}.npz" for k in "ab"]
    for path in out:
        r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "arz-var", "--control", "pde", "--n", "2",
                            "--seed", "5", "--out", str(path)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    assert out[0].read_bytes() == out[1].read_bytes()
    from sim.dataset import load

    ds = load(out[0])
    assert ds.coeffs.shape == (2, 101, 3) and ds.meta["closed_loop"]["feedback"] == "pde" and ds.inputs is None
    q_star = ds.params["rho_star"] * ds.params["v_star"]
    assert np.abs(ds.y[:, 1:, 2] / q_star[:, None] - 1).max() > 1e-3  # the meter acted
    road = RampMeteredArz(**{k: ds.params[k][:1] for k in ("rho_star", "v_star", "tau")})
    np.testing.assert_allclose(ds.u_hat[0, 0], road.default_initial_estimate(1)[0], rtol=1e-6)
    err = np.linalg.norm(ds.u[:, -1] - ds.u_hat[:, -1]) / np.linalg.norm(ds.u[:, 0] - ds.u_hat[:, 0])
    assert err < 1e-3  # the labels are a converging observer of these very loops
    from edge_runtime.control.loop_observers import RoadObserver
    from edge_runtime.core.model import read_model
    from sim.arz_ramp import metered_dataset

    on_policy = metered_dataset(1, 5, "neural", neural=RoadObserver(read_model("arz-var-recurrent")))
    assert on_policy.meta["closed_loop"]["model"] == "arz-var-recurrent.onnx"
    assert not np.allclose(on_policy.y, ds.y[:1])  # the neural loop's own measurements
    err = np.linalg.norm(on_policy.u[0, -1] - on_policy.u_hat[0, -1]) / np.linalg.norm(on_policy.u[0, 0] - on_policy.u_hat[0, 0])
    assert err < 1e-2  # labelled by the PDE observer of those measurements (streamed at frame rate)
    r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "arz-var", "--control", "open", "--n", "1",
                        "--seed", "5", "--out", str(tmp_path / "c.npz")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "choose pde or neural" in r.stderr


def test_the_shipped_road_model_closes_the_metered_loop():
    """arz-var-recurrent.onnx in the loop (anchored at each road's equilibrium), 3 fresh roads of
    the family: stable and at least 1e3 below the open road at 300 s (measured here: 5e-6 to
    2e-4, the PDE-observer loop 1e-6 to 2e-6; the study has 20 roads); not anchored, its median
    ends more than 10x higher."""
    from edge_runtime.control.loop_observers import RoadObserver
    from edge_runtime.core.model import read_model
    from sim.arz_var import ArzVar

    info = read_model("arz-var-recurrent")
    rng = np.random.default_rng(9007)
    roads = RampMeteredArz(**ArzVar.sample_instance_params(rng, 3))
    u0 = roads.sample_initial_state(rng, 3, "paper")
    end = {}
    for label, fb, kw in (("open", "open", {}), ("neural", "neural", {"neural": RoadObserver(info)}),
                          ("plain", "neural", {"neural": RoadObserver(info, anchored=False)})):
        r = simulate_ramp_loop(roads, u0, fb, 150, **kw)
        assert np.all(r.diverged_at < 0), label
        end[label] = r.norms[:, -1] / r.norms[:, 0]
    assert np.all(end["neural"] < 1e-3 * end["open"]), end
    assert np.median(end["plain"]) > 10 * np.median(end["neural"]), end


def test_the_ramp_metering_gymnasium_environment_is_the_loops_plant():
    """check_env passes; the minimum-time law acting through the environment's own step ends
    where `simulate_ramp_loop`'s state feedback ends on the same road (the same plant and meter;
    20x below its start after 100 s), and the environment registers."""
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    from sim.gym_env import RampMeteringEnv, register

    env = RampMeteringEnv(horizon=100.0)
    check_env(env, skip_render_check=True)
    y, info = env.reset(seed=3)
    u0, law = info["state"][None], MinimumTimeLaw(env.road)
    norms, done = [info["state_norm"]], False
    while not done:
        y, reward, terminated, truncated, info = env.step(law.outlet_speed(info["state"][None]).astype(np.float32))
        assert y.shape == (3,) and reward <= 0 and not terminated
        norms.append(info["state_norm"])
        done = truncated
    ref = simulate_ramp_loop(env.road, u0, "state", env.frames)
    np.testing.assert_allclose(norms, ref.norms[0], rtol=1e-6)  # (the action space is float32)
    assert norms[-1] < 0.05 * norms[0]
    register()
    import gymnasium

    assert isinstance(gymnasium.make("edge_observer/arz-ramp").unwrapped, RampMeteringEnv)


def test_the_metered_road_node_steps_the_loops_plant():
    """`edge-observer plant --benchmark arz`'s road (`MeteredRoad`, the meter's local loop at
    every solver step) given the law's target each frame ends where `simulate_ramp_loop`'s state
    feedback ends on the same road; under `mismatch` it states the drawn constants and runs with
    tau 1.2 times theirs."""
    from sim.arz_ramp import metered_road

    node = metered_road(seed=5)
    road = node.bench
    assert node.coeffs.shape == (road.nx, 3) and np.allclose(node.coeffs[:, 2], road.tau[0, 0])
    want = simulate_ramp_loop(road, road.to_frame(node.x), "state", 60)
    law = MinimumTimeLaw(road)
    norms = [node.norm(None)[0]]
    for _ in range(60):
        held = law.outlet_speed(node.frame(None))[:, None]
        for _ in range(road.steps_per_frame):
            node.substep(held)
        norms.append(node.norm(held)[0])
    assert np.allclose(norms, want.norms[0], rtol=1e-9), (norms[-1], want.norms[0, -1])
    assert norms[-1] < 0.05 * norms[0]
    off = metered_road(seed=5, disturbance="mismatch")
    assert np.array_equal(off.coeffs, node.coeffs) and np.isclose(off.bench.tau[0, 0], 1.2 * road.tau[0, 0])
    with pytest.raises(ValueError, match="disturbance"):
        metered_road(seed=5, disturbance="source")


def test_the_ramp_loop_over_loopback_damps_the_road(tmp_path):
    """`edge-observer plant --benchmark arz` + `run --model arz-var-recurrent --control`: the
    node states its road's constants until the first U answers, the daemon's U is that road's
    outlet-speed target (its law built once), and over 300 s of road time (25x real time) the
    loop ends far below the open road (measured: 1.7e-3 against 0.2); Rerun draws each U the
    daemon commanded, though the road's frames carry none."""
    from helpers import loopback_daemon

    from edge_runtime.commands.launch import CLI
    from sim.arz_ramp import metered_road

    road = metered_road(seed=3)
    opened = simulate_ramp_loop(road.bench, road.frame(None), "open", 150)
    open_ratio = opened.norms[0, -1] / opened.norms[0, 0]
    out = tmp_path / "traj.json"
    rrd = tmp_path / "ramp.rrd"
    with loopback_daemon("arz-var-recurrent", "ramp", "--control", "--stale-after", "600",
                         "--rerun-save", str(rrd)) as (endpoint, client):
        r = subprocess.run([*CLI, "plant", "--benchmark", "arz", "--plant", "road", "--seed", "3", "--rate", "25",
                            "-e", endpoint, "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-600:]
        status = json.loads(client.get("edge-observer/@status/ramp")[0][1])
    traj = json.loads(out.read_text())
    assert traj["frames"] == 150 and traj["diverged"] is None and traj["u_applied"] >= 100, traj
    assert traj["norm_ratio"] < 0.1 * open_ratio, (traj["norm_ratio"], open_ratio)
    plant = status["plants"]["road"]
    assert plant["published"] == status["control"]["published"] == 150 and status["control"]["laws_built"] == 1
    assert plant["received"] > 150 and plant["rejected_total"] == 0  # the constants, sent until answered
    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for chunk in RrdReader(str(rrd)).stream().collect().stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    assert rows["/plants/road/command/U"] == 150 and "/plants/road/input/U" not in rows


def test_the_daemons_anchored_road_observer_is_the_loops():
    """`run --anchor` (onnx, arz-var-recurrent): a road fed its equilibrium's measurement stays
    at its equilibrium (1e-6; not anchored the model's bias moves it), and on a metered loop's
    measurements the daemon's estimates are `RoadObserver`'s anchored steps (1e-5); a model that
    is not conditioned on its plant's coefficients is refused in one line."""
    from edge_runtime.control.loop_observers import RoadObserver
    from edge_runtime.serve.daemon import DaemonConfig
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.core.model import read_model
    from edge_runtime.wire.protocol import encode_frame
    from sim.arz_ramp import metered_road

    info = read_model("arz-var-recurrent")
    node = metered_road(seed=7)
    road = node.bench
    eq = road.default_initial_estimate(1)
    y_eq = road.measure(road.from_frame(eq))[0]
    loop = simulate_ramp_loop(road, road.to_frame(node.x), "pde", 30)
    ends = {}
    for anchored in (True, False):
        d = InProcessDaemon(info, DaemonConfig(daemon_id="a", anchor=anchored, stale_after=600.0))
        for plant, ys in (("still", np.repeat(y_eq[None], 30, axis=0)), ("loop", loop.y[0, 1:])):
            d.put(d.daemon.keys.key(plant, "coeffs"), encode_frame(0, 0.0, node.coeffs.reshape(-1)))
            d.drain()
            for k, y in enumerate(ys, start=1):
                d.put(d.daemon.keys.key(plant, "y"), encode_frame(k, k * road.h, y))
            d.drain()
        ends[anchored] = {p: np.stack([f.values for f in d.frames(p, "estimate")]) for p in ("still", "loop")}
    still = ends[True]["still"].reshape(30, road.nx, 2)
    assert np.abs(still - eq).max() < 1e-6 * np.abs(eq).max()
    assert np.abs(ends[False]["still"].reshape(30, road.nx, 2) - eq).max() > 1e-5 * np.abs(eq).max()
    ref = RoadObserver(info)
    ref.start(eq, node.coeffs[None])
    want = np.stack([ref.step(y[None])[0] for y in loop.y[0, 1:]])
    got = ends[True]["loop"].reshape(30, road.nx, 2)
    assert np.abs(got - want).max() < 1e-5 * np.abs(want).max()
    with pytest.raises(ValueError, match="--anchor"):
        DaemonConfig(daemon_id="a", anchor=True).check_model(read_model("arz-recurrent"))
