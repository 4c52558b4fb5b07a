"""Parameter-varying plants in the runtime (issue 22): the conditioned model's `coeffs` input,
the gains contract, the three backends (onnx, classical, neural-gains), the `coeffs` key's
intake and a coefficient update mid-stream."""
import json
import subprocess

import time

import numpy as np
import pytest

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.gains import GainsRunner, read_gains
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import CLI
from edge_runtime.core.model import ModelError, read_model
from edge_runtime.core.observers import make_observer, push_many
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.runner import OnnxRunner
from sim.dataset import load
from sim.kernels import observer_gains

BACKENDS = ("onnx", "classical", "neural-gains")


@pytest.fixture(scope="module")
def rdvar(smoke):
    path, test = smoke.onnx("rd-var", "recurrent")
    gains_path, gains_run = smoke.gains()
    run, _ = smoke.run("rd-var", "recurrent")
    train = load(json.loads((run / "config.json").read_text())["train"])  # lam inside the training range
    return read_model(str(path)), read_gains(str(gains_path)), train, load(test)


def _inside(info, gains, train, n: int) -> list[int]:
    """n training instances whose lam lies inside both models' ranges (what neural-gains admits)."""
    low = max(info.coeff_range["lam"][0], gains.coeff_range["lam"][0])
    high = min(info.coeff_range["lam"][1], gains.coeff_range["lam"][1])
    ok = [i for i in range(train.n) if low <= train.coeffs[i].min() and train.coeffs[i].max() <= high]
    assert len(ok) >= n, "the smoke models' ranges share too few training plants"
    return ok[:n]


def _observer(info, backend, gains):
    runner = OnnxRunner(info) if backend == "onnx" else None
    return make_observer(info, backend, runner=runner, gains_runner=GainsRunner(gains) if backend == "neural-gains" else None)


def test_the_conditioned_model_takes_coeffs_and_states_its_range(rdvar):
    info, gains, train, _ = rdvar
    assert list(info.inputs) == ["u_hat", "y", "coeffs"] and info.inputs["coeffs"] == [None, 101, 1]
    assert info.coeff_names == ["lam"]
    low, high = info.coeff_range["lam"]
    assert low == pytest.approx(train.coeffs.min(), rel=1e-6) and high == pytest.approx(train.coeffs.max(), rel=1e-6)
    assert float(info.meta["parity_rel_l2"]) < 1e-5  # the export's parity ran with coeffs
    with pytest.raises(ValueError, match="no coefficients given"):
        OnnxRunner(info).step(np.zeros((1, 101, 1)), np.zeros((1, 1)))
    out = subprocess.run([*CLI, "info", str(info.path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "coefficients lam in [" in out.stdout


def test_the_gains_contract_is_its_own(rdvar):
    info, gains, train, _ = rdvar
    assert gains.coeff_names == ["lam"] and gains.nx == 101 and float(gains.meta["parity_rel_l2"]) < 1e-5
    with pytest.raises(ModelError, match="not a gains model"):
        read_gains(str(info.path))
    with pytest.raises(ModelError, match="kind"):
        read_model(str(gains.path))
    lam = train.coeffs[:3, :, 0]
    p1, p10 = GainsRunner(gains).predict(lam[..., None])
    exact = [observer_gains(row, train.x) for row in lam]
    # p10 is the kernel's diagonal, computed in the graph: exact whatever the training did
    np.testing.assert_allclose(p10, [g.p10 for g in exact], rtol=1e-5)
    assert p1.shape == (3, 101) and np.all(np.isfinite(p1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_each_backend_steps_a_plant_alike_in_a_batch_and_alone(rdvar, backend):
    info, gains, train, _ = rdvar
    rows = _inside(info, gains, train, 3)
    plants = range(3)
    batch = [_observer(info, backend, gains) for _ in plants]
    alone = [_observer(info, backend, gains) for _ in plants]
    for i in plants:
        batch[i].set_coeffs(train.coeffs[rows[i]]), alone[i].set_coeffs(train.coeffs[rows[i]])
    for k in range(1, 21):
        ys = [train.y[rows[i], k] for i in plants]
        together = push_many(batch, ys)
        for i in plants:
            single = alone[i].push(ys[i])[0]
            scale = np.abs(single).max() + 1e-12
            assert np.abs(together[i][0] - single).max() <= (1e-5 if backend == "onnx" else 1e-9) * scale, (backend, k)


def _stream(d, plant, ys, start, h):
    for k, y in enumerate(ys, start):
        d.put(d.keys.key(plant, "y"), encode_frame(k, k * h, y))
        d.drain()


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_coeffs_update_mid_stream_changes_the_estimate_without_a_gap(rdvar, backend):
    info, gains, train, _ = rdvar
    extra = {"gains": str(gains.path)} if backend == "neural-gains" else {}
    a, b = _inside(info, gains, train, 2)
    runs = {}
    for name, second in (("kept", a), ("updated", b)):
        d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend=backend, **extra))
        d.put(d.keys.key("p", "coeffs"), encode_frame(0, 0.0, train.coeffs[a].reshape(-1)))
        _stream(d, "p", train.y[a, 1:31], 1, info.h)
        d.put(d.keys.key("p", "coeffs"), encode_frame(31, 30 * info.h, train.coeffs[second].reshape(-1)))
        _stream(d, "p", train.y[a, 31:61], 31, info.h)
        st = d.status()["plants"]["p"]
        assert st["published"] == 60 and st["gaps"] == 0 and st["resets"] == 0 and st["rejected_total"] == 0
        assert st["coeffs"]["updates"] == 2 and not st["coeffs"]["waiting"]
        if backend == "classical":
            assert st["coeffs"]["last_ms"]["solve_ms"] > 0 and st["coeffs"]["last_ms"]["build_ms"] > 0
        if backend == "neural-gains":
            assert st["coeffs"]["last_ms"]["predict_ms"] > 0
        runs[name] = np.stack([f.values for f in d.frames("p")])
    assert np.array_equal(runs["kept"][:30], runs["updated"][:30])  # nothing changes before the update
    after = np.abs(runs["kept"][30:] - runs["updated"][30:]).max()
    assert after > 1e-3 * np.abs(runs["kept"][30:]).max()  # the new coefficients act from the next frame


def test_bad_coeffs_frames_are_refused_and_counted(rdvar):
    info, _, train, _ = rdvar
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    key = d.keys.key("p", "coeffs")
    d.put(d.keys.key("p", "y"), encode_frame(1, info.h, train.y[0, 1]))  # before any coefficients
    d.put(key, encode_frame(0, 0.0, train.coeffs[0, :50].reshape(-1)))  # wrong shape
    bad = train.coeffs[0].reshape(-1).copy()
    bad[7] = np.nan
    d.put(key, encode_frame(0, 0.0, bad))
    d.put(key, encode_frame(0, 0.0, np.full(101, info.coeff_range["lam"][1] * 1.5)))  # outside the training range
    d.put(key, encode_frame(0, 0.0, train.coeffs[0].reshape(-1), flags=0x80))
    d.put(d.keys.prefix + "/*/coeffs", encode_frame(0, 0.0, train.coeffs[0].reshape(-1)))  # a wildcard plant
    d.drain()
    st = d.status()
    p = st["plants"]["p"]
    assert p["rejected"] == {"no_coeffs": 1, "coeffs_shape": 1, "coeffs_non_finite": 1, "coeffs_out_of_range": 1,
                             "reserved_flags": 1}
    assert p["published"] == 0 and p["coeffs"]["waiting"] and p["received"] == p["accepted"] + p["rejected_total"]
    assert st["bad_plant_id"] == 1 and set(st["plants"]) == {"p"}
    assert not [k for k, _ in d.puts if k.endswith("/estimate")]


def test_a_model_without_coefficients_refuses_a_coeffs_frame_and_runs_unchanged(smoke):
    info = read_model(str(smoke.onnx("rd-exp", "recurrent")[0]))
    assert info.coeff_names == [] and "coeffs" not in info.inputs
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    assert not [k for k, _ in d.daemon.subscriptions() if k.endswith("/coeffs")]  # not even subscribed


def test_the_cli_refuses_what_the_backends_cannot_do(rdvar, smoke):
    info, gains, _, _ = rdvar
    rd_exp = str(smoke.onnx("rd-exp", "recurrent")[0])
    for args, msg in ((["--model", rd_exp, "--backend", "neural-gains", "--gains", str(gains.path)], "takes no coefficients"),
                      (["--model", str(info.path), "--gains", str(gains.path)], "--gains names the gains model")):
        r = subprocess.run([*CLI, "run", *args, "--print-config"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)


def test_over_loopback_a_coeffs_update_mid_stream_changes_the_estimate_without_a_gap(rdvar, tmp_path):
    """`edge-observer replay` of a plant whose lam steps from one training plant's to another's at
    frame 50 (coefficients sent at frames 0 and 50: `--coeffs-every 50`), a classical daemon on
    loopback: every frame answered, no gap, two updates applied, and the estimates follow the
    exact-gain observer of that plant, which the plant with the first lam alone leaves."""
    import dataclasses

    from helpers import loopback_daemon, replay_collecting
    from sim import make_benchmark
    from sim.dataset import save
    from sim.simulate import simulate

    info, _, train, _ = rdvar
    lam = np.repeat(train.coeffs[:1, None, :, 0], 101, axis=1)
    lam[0, 50:] = train.coeffs[1, :, 0]
    bench = make_benchmark("rd-var", lam=lam)
    traj = simulate(bench, train.u[:1, 0].astype(np.float64), bench.default_initial_estimate(1))
    ds = dataclasses.replace(train, u=traj.u.astype(np.float32), u_hat=traj.u_hat.astype(np.float32),
                             y=traj.y.astype(np.float32), coeffs=lam[..., None], meta=dict(train.meta, n=1))
    save(ds, tmp_path / "step.npz")
    with loopback_daemon(str(info.path), "pv", "--backend", "classical", "--stale-after", "60") as (endpoint, client):
        r, got, status = replay_collecting(client, endpoint, tmp_path / "step.npz", "p", 100, "pv", "--instance", "0",
                                           "--rate", "200", "--coeffs-every", "50")
        assert r.returncode == 0 and "2 coefficient frames" in r.stdout, r.stderr
    assert status["published"] == 100 and status["gaps"] == 0 and status["resets"] == 0, status
    assert status["coeffs"]["updates"] == 2 and status["rejected_total"] == 0
    est = np.stack([got[k] for k in range(1, 101)]).reshape(100, 101)
    ref = ds.u_hat[0, 1:, :, 0]
    assert np.linalg.norm(est - ref) <= 2e-3 * np.linalg.norm(ref)  # the exact-gain observer, streamed
    kept = simulate(make_benchmark("rd-var", lam=lam[:, 0]), train.u[:1, 0].astype(np.float64),
                    bench.default_initial_estimate(1)).u_hat[0, 51:, :, 0]
    assert np.linalg.norm(est[50:] - ref[50:]) < 0.1 * np.linalg.norm(est[50:] - kept)


@pytest.mark.parametrize("backend", ["onnx", "neural-gains"])
def test_the_shadow_is_the_exact_gain_observer_of_each_plant(rdvar, backend):
    """--shadow beside a parameter-varying plant: the certified PDE observer gets the plant's
    coefficients too (its kernel solved for them), and judges every estimate."""
    info, gains, train, _ = rdvar
    extra = {"gains": str(gains.path)} if backend == "neural-gains" else {}
    (i,) = _inside(info, gains, train, 1)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend=backend, shadow=True, **extra))
    d.put(d.keys.key("p", "coeffs"), encode_frame(0, 0.0, train.coeffs[i].reshape(-1)))
    _stream(d, "p", train.y[i, 1:41], 1, info.h)
    st = d.status()["plants"]["p"]
    assert st["published"] == 40 and st["monitor"]["shadow_failed"] == 0, st
    assert len(d.frames("p", "monitor")) == 40
    shadow = d.channels["p"].shadow.pde
    assert np.array_equal(shadow.coeffs, train.coeffs[i].astype(np.float32))
    assert all(np.isfinite(f.values).all() for f in d.frames("p", "monitor"))  # (a smoke model's quality: the study's)


def test_replay_drift_resimulates_the_plant_from_the_instances_own_lam(rdvar):
    from edge_runtime.commands.replay import drifted

    _, _, _, test = rdvar
    d = drifted(test, 1, 1.0, seed=4, every=10)
    c = d.coeffs[0, :, :, 0]
    assert d.coeffs.shape == (1, 101, 101, 1) and np.array_equal(c[0], test.coeffs[1, :, 0])
    assert (np.abs(np.diff(c, axis=0)).max(axis=1) > 0).sum() == 10  # held between updates every 10 frames
    assert np.array_equal(d.u[0, 0], test.u[1, 0]) and not np.allclose(d.y[0, 50:], test.y[1, 50:])
    e = np.linalg.norm(d.u[0] - d.u_hat[0], axis=(1, 2))
    assert e[-1] < e[0]  # the exact-gain observer follows the drift
    import dataclasses

    with pytest.raises(ValueError, match="no coefficients"):
        drifted(dataclasses.replace(test, coeffs=None, meta=dict(test.meta, benchmark="rd-exp")), 0, 1.0)


def test_the_swap_gate_probes_a_conditioned_model_with_its_coefficients(rdvar):
    from edge_runtime.lifecycle.gate import CandidateRefused, gate

    info, _, _, _ = rdvar
    _, _, err = gate(info.path, info)
    assert err is not None and np.isfinite(err)
    with pytest.raises(CandidateRefused, match="benchmark"):
        gate("rd-exp-recurrent", info)


def test_a_coefficient_flood_is_rate_limited_and_the_newest_wins(rdvar):
    """Issue 34 item 5: on 0.4 every coefficient frame was a kernel solve on the worker (--backend
    classical: ~37 ms), so one plant flooding them starved every other plant.  Now each plant
    spends from a budget of solve time: the flood's updates are superseded (counted), the newest
    applies once the budget allows, and the other plant's frames are all served."""
    info, gains, train, _ = rdvar
    a, b = _inside(info, gains, train, 2)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend="classical"))
    for plant in ("flood", "quiet"):
        d.put(d.keys.key(plant, "coeffs"), encode_frame(0, 0.0, train.coeffs[a].reshape(-1)))
    for k in range(1, 41):
        for i in range(10):  # ten updates a frame, alternating between two fields
            d.put(d.keys.key("flood", "coeffs"), encode_frame(k, k * info.h, train.coeffs[(a, b)[i % 2]].reshape(-1)))
        d.put(d.keys.key("flood", "y"), encode_frame(k, k * info.h, train.y[a, k]))
        d.put(d.keys.key("quiet", "y"), encode_frame(k, k * info.h, train.y[a, k]))
        d.drain()
    flood, quiet = d.status()["plants"]["flood"], d.status()["plants"]["quiet"]
    assert quiet["published"] == 40 and flood["published"] == 40
    solves = flood["coeffs"]["updates"]
    assert solves < 200, solves  # 401 updates were sent
    assert flood["rejected"].get("coeffs_superseded", 0) >= 401 - solves - 1
    assert flood["received"] == flood["accepted"] + flood["rejected_total"] + flood["coeffs"]["pending"]
    # the newest wins: after a pause that refills the budget, the last update sent is the one in force
    time.sleep(1.0)
    d.put(d.keys.key("flood", "y"), encode_frame(41, 41 * info.h, train.y[a, 41]))
    d.drain()
    in_force = d.daemon.channels["flood"].coeffs
    np.testing.assert_array_equal(in_force, train.coeffs[b].astype(np.float32).reshape(info.nx, -1))
