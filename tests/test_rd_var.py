"""rd-var (sim/rd_var.py): the parameter-varying reaction-diffusion benchmark, its family of
lam(x), gains from the kernel solver, drift, and its `coeffs` in dataset files."""
import dataclasses

import numpy as np
import pytest

from sim import make_benchmark
from sim.dataset import DatasetError, concatenate, load, save
from sim.generate import generate
from sim.rd_exp import RdExpParams, p1 as rd_exp_p1
from sim.rd_var import RdVarParams, gain_samples, sample_family
from sim.simulate import StreamingObserver, simulate


def _lams(n=12, seed=3, **overrides):
    p = RdVarParams(**overrides)
    return p, sample_family(p, np.random.default_rng(seed), n, np.linspace(0, 1, p.nx))


def test_the_family_is_positive_open_loop_unstable_and_has_its_stated_means():
    p, lam = _lams(40, sech2_fraction=0.0)
    x = np.linspace(0, 1, p.nx)
    means = np.trapezoid(lam, x, axis=1)
    assert np.all((means >= p.mean_low - 1e-9) & (means <= p.mean_high + 1e-9))
    assert lam.min() >= (1 - p.amp) * p.mean_low - 1e-9
    for row in lam[:5]:
        assert np.linalg.eigvals(make_benchmark("rd-var", lam=row).plant_operator()).real.max() > 1.0


def test_the_sech2_sub_family_is_rd_exps_lam_and_gets_rd_exps_explicit_gains():
    bench = make_benchmark("rd-var")  # default lam: rd-exp's alpha 4, beta 2, on the grid
    rd_exp = make_benchmark("rd-exp")
    assert np.allclose(bench.plant_operator(), rd_exp.plant_operator(), rtol=0, atol=1e-12)
    (g,) = bench.gains()
    exact = rd_exp_p1(RdExpParams(), bench.x)
    assert np.abs(g.p1 - exact).max() <= 1e-3 * np.abs(exact).max()  # lam from grid values (interpolated)
    assert g.p10 == pytest.approx(7.712220640606535, rel=1e-4)
    p, lam = _lams(6, sech2_fraction=1.0)
    assert np.all(lam.max(axis=1) <= 2 * p.alpha_high**2 + 1e-9)


def test_every_instance_gets_the_targets_error_eigenvalues():
    """The error system's three slowest eigenvalues equal those of the discretised target
    w_t = eps w_xx (lam = 0, no injection: -2.467, -22.20, -61.65) to 1.5 %: measured at most
    1.05 % over 12 instances, on the slowest mode of the steepest lam (the gains are exact to
    1e-5; the rest is the grid's discretisation of the injection)."""
    _, lam = _lams(12)
    target = np.sort(np.linalg.eigvals(make_benchmark("rd-var", lam=np.zeros(101)).plant_operator()).real)[::-1][:3]
    assert np.allclose(target, -((np.arange(3) + 0.5) ** 2) * np.pi**2, rtol=1e-3)
    for row in lam:
        bench = make_benchmark("rd-var", lam=row)
        ev = np.sort(np.linalg.eigvals(bench.error_operator()).real)[::-1][:3]
        assert np.allclose(ev, target, rtol=1.5e-2), ev


def test_generation_is_reproducible_and_stores_the_coefficients(tmp_path):
    a = generate("rd-var", 6, seed=11, chunk=4)
    b = generate("rd-var", 6, seed=11, chunk=6, workers=1)
    for key in ("u", "u_hat", "y", "coeffs"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert a.coeffs.shape == (6, 101, 1) and a.meta["coeff_names"] == ["lam"] and a.params == {}
    save(a, tmp_path / "a.npz"), save(b, tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = load(tmp_path / "a.npz")
    assert np.array_equal(back.coeffs, a.coeffs)
    e = np.linalg.norm(a.u - a.u_hat, axis=(2, 3))
    assert np.all(e[:, -1] < e[:, 0])  # every observer converges
    with pytest.raises(ValueError, match="amp"):
        generate("rd-var", 2, seed=0, overrides={"amp": 1.5})


def test_a_batch_steps_each_instance_as_it_steps_alone():
    _, lam = _lams(3)
    rng = np.random.default_rng(0)
    batch = make_benchmark("rd-var", lam=lam)
    u0 = batch.sample_initial_state(rng, 3, "paper")
    together = simulate(batch, u0, batch.default_initial_estimate(3))
    for i in range(3):
        alone = simulate(make_benchmark("rd-var", lam=lam[i]), u0[i:i + 1], batch.default_initial_estimate(1))
        assert np.allclose(alone.u_hat[0], together.u_hat[i], rtol=0, atol=1e-9 * np.abs(alone.u_hat).max())
    # given gains (the neural-gains backend) run the same observer as the solver's
    (g,) = make_benchmark("rd-var", lam=lam[0]).gains()
    given = make_benchmark("rd-var", lam=lam[0], gains=(g.p1, [g.p10]))
    alone = simulate(make_benchmark("rd-var", lam=lam[0]), u0[:1], batch.default_initial_estimate(1))
    assert np.array_equal(simulate(given, u0[:1], batch.default_initial_estimate(1)).u_hat, alone.u_hat)
    with pytest.raises(ValueError, match="gains must be finite"):
        make_benchmark("rd-var", lam=lam[0], gains=(g.p1 * np.nan, [g.p10]))


@pytest.mark.parametrize("drift", [0.0, 1.0])
def test_a_whole_frame_at_once_equals_its_steps_alone_and_in_a_stack(drift):
    """`observer_frame` composes a frame's internal steps (y interpolated in between): the same
    estimates as stepping, for one plant, a batch, and a fleet's stack of single plants."""
    p, lam = _lams(3, drift=drift, n_frames=12)
    rng = np.random.default_rng(1)
    batch = make_benchmark("rd-var", lam=lam, n_frames=12)
    traj = simulate(batch, batch.sample_initial_state(rng, 3, "paper"), batch.default_initial_estimate(3))
    stepped = make_benchmark("rd-var", lam=lam, n_frames=12)
    stepped.observer_frame = lambda *a: None  # the reference: internal step by internal step
    ref, whole = (StreamingObserver(b, traj.u_hat[:, 0], y0=traj.y[:, 0]) for b in (stepped, batch))
    singles = [StreamingObserver(make_benchmark("rd-var", lam=lam[i:i + 1], n_frames=12), traj.u_hat[i:i + 1, 0],
                                 y0=traj.y[i:i + 1, 0]) for i in range(3)]
    for k in range(1, 13):
        a, b = ref.step(traj.y[:, k]), whole.step(traj.y[:, k])
        c = np.stack(StreamingObserver.step_together(singles, [traj.y[i:i + 1, k] for i in range(3)]))
        scale = np.abs(a).max()
        assert np.abs(b - a).max() < 1e-12 * scale and np.abs(c - a).max() < 1e-12 * scale
    # and the observer it composes is the datasets' (measured 1.4e-3 off after 12 frames: the
    # streaming floor, y interpolated between frames)
    assert np.linalg.norm(b - traj.u_hat[:, -1]) < 1e-2 * np.linalg.norm(traj.u_hat[:, -1])


def test_drift_moves_lam_at_the_stated_rate_and_the_observer_follows():
    p, lam = _lams(8, drift=1.0, n_frames=20, T=0.125)
    assert lam.shape == (8, 21, p.nx)
    step = np.abs(np.diff(lam, axis=1)).max(axis=2) / lam[:, :-1].max(axis=2)
    # relative step per frame ~ drift sqrt(h) = 0.079: far below 1, never zero
    assert 0 < step.mean() < 0.3 and step.max() < 1.0
    _, held = _lams(3, drift=1.0, n_frames=20, drift_every=5)  # re-sent every 5 frames: held in between
    changes = np.flatnonzero(np.abs(np.diff(held, axis=1)).max(axis=(0, 2)) > 0) + 1
    assert list(changes) == [5, 10, 15, 20]
    ds = generate("rd-var", 4, seed=2, overrides={"drift": 1.0, "n_frames": 20})
    assert ds.coeffs.shape == (4, 21, 101, 1)
    e = np.linalg.norm(ds.u - ds.u_hat, axis=(2, 3))
    assert np.all(e[:, -1] < 0.9 * e[:, 0])


def test_bad_coefficient_arrays_are_refused(tmp_path):
    ds = generate("rd-var", 3, seed=1, overrides={"n_frames": 10})
    with pytest.raises(DatasetError, match="'coeffs' has shape"):
        save(dataclasses.replace(ds, coeffs=ds.coeffs[:, :50]), tmp_path / "x.npz")
    with pytest.raises(DatasetError, match="NaN"):
        bad = ds.coeffs.copy()
        bad[0, 3] = np.nan
        save(dataclasses.replace(ds, coeffs=bad), tmp_path / "x.npz")
    with pytest.raises(DatasetError, match="come together"):
        save(dataclasses.replace(ds, coeffs=None), tmp_path / "x.npz")
    merged = concatenate([("a", ds), ("b", ds)])
    assert merged.coeffs.shape == (6, 101, 1)
    with pytest.raises(ValueError, match="lam must be"):
        make_benchmark("rd-var", lam=np.ones(50))


def test_gain_samples_are_seeded_and_exact():
    a, b = gain_samples(3, seed=4), gain_samples(3, seed=4)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    x = np.linspace(0, 1, a["lam"].shape[1])
    # p10 = int lam / (2 eps): the kernel's diagonal
    assert np.allclose(a["p10"], np.trapezoid(a["lam"], x, axis=1) / 2, rtol=1e-10)
