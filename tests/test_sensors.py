"""Issue 39: real sensors (sim.sensors), the Kalman filter (sim.kalman) and noise-trained models."""
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from sim import make_benchmark
from sim.closed_loop import simulate_loop
from sim.dataset import DatasetError, load, save
from sim.generate import generate
from sim.kalman import KalmanFilter, family_prior, frame_matrices
from sim.sensors import LiveSensor, SensorSpec, deliver
from sim.simulate import observe


@pytest.mark.parametrize("text, words", [("noise=3", "KEY=VALUE"), ("snr_db=abc", "snr_db"), ("bits=0", "bits"),
                                         ("bits=40", "bits"), ("drop=1", "drop"), ("range=1:0,bits=8", "range"),
                                         ("range=0:1", "needs bits"), ("snr_db=30,snr_db=20", "twice"),
                                         ("jitter=-1", "jitter"), ("", "KEY=VALUE"), ("snr_db=nan", "snr_db")])
def test_a_bad_sensor_spec_is_one_line_naming_the_key(text, words):
    with pytest.raises(ValueError) as e:
        SensorSpec.parse(text)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_a_spec_reads_back_as_it_was_written():
    spec = SensorSpec.parse("snr_db=30,bits=12,range=-1:2,drop=0.01,jitter=0.0001,seed=4")
    assert SensorSpec.parse(spec.describe()) == spec and spec.range == (-1.0, 2.0) and spec.bits == 12


@pytest.fixture(scope="module")
def rd_exp():
    return generate("rd-exp", 30, seed=3, progress=False)


def test_the_noise_has_the_stated_snr_and_the_adc_its_levels(rd_exp):
    y = rd_exp.y.astype(np.float64)
    got = deliver(SensorSpec.parse("snr_db=20"), y, 1.25e-3, seed=0)
    rms = np.sqrt(np.mean(y[:, 1:] ** 2))
    noise = got.y - y
    assert abs(np.std(noise) / (rms / 10) - 1) < 0.03 and got.resolved["sigma"][0] == pytest.approx(rms / 10)
    q = deliver(SensorSpec.parse("bits=6"), y, 1.25e-3, seed=0)
    lo, hi = q.resolved["range"][0]
    levels = np.unique(q.y)
    assert len(levels) <= 2**6 and lo <= levels.min() and levels.max() <= hi + 1e-9
    assert np.max(np.abs(q.y - y)) <= q.resolved["step"][0] / 2 + 1e-9  # rounding, no clipping inside the range
    c = deliver(SensorSpec.parse("bits=8,range=0:100"), y, 1.25e-3, seed=0)
    assert c.y.max() <= 100 and (y > 100).any()  # the ADC saturates at its range


def test_lost_frames_are_whole_never_frame_0_and_at_the_stated_rate(rd_exp):
    got = deliver(SensorSpec.parse("drop=0.2"), rd_exp.y, 1.25e-3, seed=1)
    assert not got.lost[:, 0].any() and np.isnan(got.y[got.lost]).all() and np.isfinite(got.y[~got.lost]).all()
    assert abs(got.lost[:, 1:].mean() - 0.2) < 0.03 and got.resolved["lost_frames"] == int(got.lost.sum())


def test_jitter_moves_a_sample_at_most_half_a_frame_towards_its_neighbour(rd_exp):
    y = rd_exp.y.astype(np.float64)
    got = deliver(SensorSpec.parse("jitter=1e-3"), y, 1.25e-3, seed=2)
    lo = np.minimum(np.minimum(y, np.roll(y, 1, axis=1)), np.roll(y, -1, axis=1))
    hi = np.maximum(np.maximum(y, np.roll(y, 1, axis=1)), np.roll(y, -1, axis=1))
    inner = slice(1, -1)
    assert np.all(got.y[:, inner] >= lo[:, inner] - 1e-9) and np.all(got.y[:, inner] <= hi[:, inner] + 1e-9)
    assert np.array_equal(got.y[:, 0], y[:, 0]) and not np.allclose(got.y, y)


def test_generate_keeps_the_truth_and_labels_with_the_observer_on_the_delivered_y(tmp_path, rd_exp):
    noisy = generate("rd-exp", 30, seed=3, progress=False, sensor=SensorSpec.parse("snr_db=30,drop=0.05"))
    np.testing.assert_array_equal(noisy.u, rd_exp.u)  # the plant is the same; only the sensor differs
    assert noisy.meta["sensor"]["spec"] == "snr_db=30,drop=0.05" and noisy.meta["sensor"]["lost_frames"] > 0
    want = observe(make_benchmark("rd-exp"), noisy.y, rd_exp.u_hat[:, 0].astype(np.float64))
    np.testing.assert_allclose(noisy.u_hat, want, rtol=1e-5, atol=1e-4)
    save(noisy, tmp_path / "n.npz")
    back = load(tmp_path / "n.npz")
    assert back.meta["sensor"] == noisy.meta["sensor"] and np.isnan(back.y).sum() == noisy.meta["sensor"]["lost_frames"]
    forged = noisy.y.copy()
    forged[0, 3, 0] = np.nan  # one more NaN than its sensor says
    import dataclasses

    with pytest.raises(DatasetError, match="lost frames"):
        save(dataclasses.replace(noisy, y=forged), tmp_path / "f.npz")


def test_a_lost_frame_is_carried_on_the_model_alone(rd_exp):
    from sim.simulate import StreamingObserver

    bench = make_benchmark("rd-exp")
    y = rd_exp.y[:1].astype(np.float64).copy()
    y[0, 5] = np.nan
    got = observe(bench, y)
    s = StreamingObserver(bench, bench.default_initial_estimate(1), y0=y[:, 0])
    for k in range(1, 5):
        s.step(y[:, k])
    np.testing.assert_allclose(got[0, 5], s.predict()[0][0], rtol=1e-12)


def test_the_steady_kalman_gain_solves_its_riccati_equation_and_the_frame_model_is_the_plant():
    bench = make_benchmark("rd-exp")
    f, g, c, d = frame_matrices(bench)
    kf = KalmanFilter(bench, r=4.0, q=0.5)
    p = solve_discrete_are(f.T, c[:, None], kf.q + 1e-12 * np.eye(len(c)), np.array([[4.0]]))
    np.testing.assert_allclose(kf.k_steady, p @ c / (c @ p @ c + 4.0), rtol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(f - np.outer(f @ kf.k_steady, c)))) < 1  # the error dynamics are stable
    x0 = bench.from_frame(bench.sample_initial_state(np.random.default_rng(0), 1, "paper"))
    x = x0
    for j in range(bench.steps_per_frame):  # frame 1's internal steps
        x = bench.plant_step(x, bench.steps_per_frame + j)
    np.testing.assert_allclose(x0 @ f.T, x, rtol=1e-10)
    lost = KalmanFilter(bench, r=4.0, q=0.5)  # every frame lost: the model alone
    lost.reset(1)
    lost.x = x0.copy()
    lost.step(np.full(1, np.nan))
    np.testing.assert_allclose(lost.x, x0 @ f.T, rtol=1e-12)


def test_through_a_20_db_sensor_the_kalman_filters_beat_the_backstepping_observer(rd_exp):
    bench = make_benchmark("rd-exp")
    noisy = generate("rd-exp", 30, seed=3, progress=False, sensor=SensorSpec.parse("snr_db=20"))
    truth = noisy.u[..., 0].astype(np.float64)

    def err(est):
        e = (est[:, 50:, :, 0] - truth[:, 50:]).reshape(len(est), -1)
        return float(np.mean(np.linalg.norm(e, axis=1) / np.linalg.norm(truth[:, 50:].reshape(len(est), -1), axis=1)))
    r = noisy.meta["sensor"]["sigma"][0] ** 2
    prior = family_prior(bench)
    spread = float(np.sqrt(np.mean(np.diag(prior[1]))))
    pde = err(noisy.u_hat)
    steady = err(KalmanFilter(bench, r, 0.3 * spread).run(noisy.y[..., 0]))
    informed = err(KalmanFilter(bench, r, 0.001 * spread, prior=prior).run(noisy.y[..., 0]))
    assert informed < steady < pde, (informed, steady, pde)


def test_a_loop_through_a_sensor_that_delivers_everything_is_the_loop_without_one():
    bench = make_benchmark("rd-exp")
    u0 = bench.sample_initial_state(np.random.default_rng(4), 2, "paper")
    plain = simulate_loop(bench, u0, "pde", 200)
    through = simulate_loop(bench, u0, "pde", 200, sensor=lambda y, k: y)
    np.testing.assert_array_equal(plain.norms, through.norms)
    # 5 % of the frames lost, each carried on the model: the loop decays, slower (3 s: the horizon)
    lossy = LiveSensor(SensorSpec.parse("drop=0.05"), rms=1.0, lo=0.0, hi=1.0, seed=5)
    clean, held = (simulate_loop(bench, u0, "pde", 2400, sensor=s).summary() for s in (None, lossy))
    for c, h in zip(clean, held):
        assert c["norm_ratio"] < h["norm_ratio"] < 0.05, (clean, held)


def test_closed_loop_data_through_a_sensor_keeps_the_plant_true_and_the_noise_at_the_familys_floor():
    from sim.generate import family_reference, generate_closed_loop

    spec = SensorSpec.parse("snr_db=20")
    clean = generate_closed_loop("rd-exp", 6, seed=7, feedback="open")
    noisy = generate_closed_loop("rd-exp", 6, seed=7, feedback="open", sensor=spec)
    # open loop: the input does not depend on the estimate, so the plant is the same one
    np.testing.assert_array_equal(noisy.u, clean.u)
    np.testing.assert_array_equal(noisy.inputs, clean.inputs)
    sigma = family_reference("rd-exp")[0] / 10
    noise = (noisy.y - clean.y)[:, :, 0].astype(np.float64)
    assert abs(noise.std() / sigma - 1) < 0.1 and noisy.meta["sensor"]["sigma"] == [pytest.approx(sigma)]
    assert noisy.meta["sensor"]["spec"] == "snr_db=20"
    # the labels: the PDE observer on what was delivered, not on the clean y
    assert not np.allclose(noisy.u_hat, clean.u_hat)
    # under the PDE feedback the noise reaches the plant through U: another trajectory
    fed = generate_closed_loop("rd-exp", 6, seed=7, feedback="pde", sensor=spec)
    assert not np.allclose(fed.u, generate_closed_loop("rd-exp", 6, seed=7, feedback="pde").u)
    with pytest.raises(ValueError, match="drop"):
        generate_closed_loop("rd-exp", 2, seed=7, feedback="pde", sensor=SensorSpec.parse("snr_db=20,drop=0.1"))


def test_the_command_line_takes_a_spec_and_refuses_a_bad_one_with_exit_2(tmp_path):
    out = tmp_path / "s.npz"
    r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "rd-pt", "--n", "2", "--seed", "0", "--out",
                        str(out), "--sensor", "snr_db=30,bits=12"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "sim.cli", "info", str(out)], capture_output=True, text=True, timeout=60)
    assert "sensor      snr_db=30,bits=12" in r.stdout
    r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "rd-pt", "--n", "2", "--seed", "0", "--out",
                        str(out), "--sensor", "bits=99"], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "bits" in lines[0]


def test_a_noise_trained_model_learns_the_truth_and_ships_its_sensor(tmp_path):
    from edge_runtime.core.model import read_model
    from export.onnx_export import export
    from train.data import ObserverData
    from train.evaluate import evaluate
    from train.fit import fit

    spec = SensorSpec.parse("snr_db=30")
    for name, n, seed in (("tr", 8, 1), ("te", 3, 2)):
        save(generate("rd-pt", n, seed, progress=False, sensor=spec), tmp_path / f"{name}.npz")
    data = ObserverData(tmp_path / "te.npz", "rd-pt", label="truth")
    assert data.target is data.u and ObserverData(tmp_path / "te.npz", "rd-pt").target is not data.u
    from dataclasses import replace

    from train.config import profile

    prof = profile("smoke", "recurrent", "rd-pt")
    fit("rd-pt", "recurrent", "smoke", tmp_path / "tr.npz", tmp_path / "te.npz", tmp_path / "run", progress=False,
        prof=replace(prof, train=replace(prof.train, label="truth")))
    assert evaluate(tmp_path / "run", tmp_path / "te.npz")["label"] == "truth"
    path, _ = export(tmp_path / "run", tmp_path / "m.onnx")
    sensor = read_model(str(path)).sensor
    assert sensor["spec"] == "snr_db=30" and sensor["label"] == "truth" and len(sensor["sigma"]) == 1
    assert json.loads(read_model("rd-pt-recurrent").meta.get("sensor", "null")) is None  # the shipped: clean
    save(generate("rd-pt", 2, 5, progress=False, sensor=SensorSpec.parse("drop=0.2")), tmp_path / "lossy.npz")
    with pytest.raises(DatasetError, match="lost frames"):
        ObserverData(tmp_path / "lossy.npz", "rd-pt")
