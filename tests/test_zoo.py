"""Each shipped model: a valid ONNX file with every metadata key, and on freshly simulated
instances (a seed not used in training) within 1.5x of its recorded test error, evaluated
with onnxruntime only."""
import numpy as np
import pytest

from edge_runtime.core.gains import GAINS_DIR, GainsRunner, read_gains
from edge_runtime.core.model import REQUIRED_KEYS, read_model, shipped_models
from edge_runtime.core.errors import rel_l2_paper
from edge_runtime.core.runner import OnnxRunner
from sim.generate import generate

MODELS = shipped_models()
GAINS = sorted(GAINS_DIR.glob("*.onnx"))


def test_the_zoo_is_small():
    # 28 MB until session 17's two noise-trained models (1.2 MB each, issue 39)
    assert sum(p.stat().st_size for p in [*MODELS, *GAINS]) < 30e6


@pytest.mark.skipif(not MODELS, reason="no models shipped in this build")
@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_shipped_model(path):
    onnx = pytest.importorskip("onnx")
    onnx.checker.check_model(str(path), full_check=True)
    info = read_model(str(path))
    assert set(REQUIRED_KEYS) <= set(info.meta)
    assert path.stem in (f"{info.benchmark}-{info.kind}", f"{info.benchmark}-recurrent-fast",
                         f"{info.benchmark}-recurrent-control", f"{info.benchmark}-recurrent-sensor")
    sensor = info.sensor
    if sensor is not None:  # a noise-trained model: fresh instances through its own sensor, against its label
        from sim.sensors import SensorSpec

        ds = generate(info.benchmark, 20, seed=9001, variant=info.meta["variant"], progress=False,
                      sensor=SensorSpec.parse(sensor["spec"]))
        pred = OnnxRunner(info).rollout(ds.u_hat[:, 0], ds.y[:, 1:])
        label = ds.u if sensor["label"] == "truth" else ds.u_hat
        err = rel_l2_paper(pred, label[:, 1:pred.shape[1] + 1])
        assert np.isfinite(err) and err <= 1.5 * info.test_rel_l2, (err, info.test_rel_l2)
        return
    if info.input_names:  # a closed-loop model: closed-loop data, the inputs after the measurements
        from sim.generate import generate_closed_loop

        ds = generate_closed_loop(info.benchmark, 20, seed=9001, variant=info.meta["variant"])
        frames = np.concatenate([ds.y, ds.inputs], axis=-1)
    else:
        ds = generate(info.benchmark, 20, seed=9001, variant=info.meta["variant"], progress=False)
        frames = ds.y
    coeffs = None
    if info.coeff_names:  # a conditioned model: its plants' coefficients at every frame
        coeffs = ds.coeffs[:, None].repeat(frames.shape[1] - 1, axis=1) if ds.coeffs.ndim == 3 else ds.coeffs[:, 1:]
    pred = OnnxRunner(info).rollout(ds.u_hat[:, 0], frames[:, 1:], coeffs)
    err = rel_l2_paper(pred, ds.u_hat[:, 1:pred.shape[1] + 1])
    assert np.isfinite(err) and err <= 1.5 * info.test_rel_l2, (err, info.test_rel_l2)


@pytest.mark.parametrize("path", GAINS, ids=[p.stem for p in GAINS])
def test_shipped_gains_model(path):
    """A gains model on fresh lam of its family: p1 within 1.5x of its recorded test error, p10
    exact (the kernel's diagonal, in the graph)."""
    import json

    from sim.rd_var import gain_samples

    info = read_gains(str(path))
    recorded = json.loads(info.meta["test_p1_rel_l2"])
    fresh = gain_samples(40, seed=9001)
    p1, p10 = GainsRunner(info).predict(fresh["lam"][..., None])
    err = np.linalg.norm(p1 - fresh["p1"], axis=1) / np.linalg.norm(fresh["p1"], axis=1)
    assert err.mean() <= 1.5 * recorded["p1_mean"], (err.mean(), recorded)
    np.testing.assert_allclose(p10, fresh["p10"], rtol=1e-5)


def test_zoo_exports_what_it_is_asked_and_renders_every_row_from_metadata(tmp_path, monkeypatch):
    import shutil

    import export.zoo as zoo
    from sim.dataset import save
    from train.evaluate import evaluate
    from train.fit import fit

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(MODELS[0], models / MODELS[0].name)  # a model exported earlier, its run gone
    (models / "README.md").write_text("# Shipped models\n\n| file |\n|---|\n| stale row |\n")
    train, test = tmp_path / "tr.npz", tmp_path / "te.npz"
    save(generate("rd-pt", 6, seed=1, progress=False), train)
    save(generate("rd-pt", 2, seed=2, progress=False), test)
    for kind in ("recurrent", "feedforward"):
        fit("rd-pt", kind, "smoke", train, test, tmp_path / "runs" / f"rd-pt-{kind}", progress=False)
        evaluate(tmp_path / "runs" / f"rd-pt-{kind}", test)
    monkeypatch.setattr(zoo, "MODELS_DIR", models)
    assert zoo.main(["--runs", str(tmp_path / "runs"), "--data", str(tmp_path), "--benchmarks", "rd-pt",
                     "--kinds", "recurrent"]) == 0
    assert sorted(p.name for p in models.glob("*.onnx")) == sorted({MODELS[0].name, "rd-pt-recurrent.onnx"})
    readme = (models / "README.md").read_text()
    assert "stale row" not in readme and "feedforward" not in readme.replace(MODELS[0].name, "")
    old, new = read_model(str(models / MODELS[0].name)).meta, read_model(str(models / "rd-pt-recurrent.onnx")).meta
    assert f"| {MODELS[0].name} | {int(old['params']):,} | {old['epochs']} |" in readme
    assert f"| rd-pt-recurrent.onnx | {int(new['params']):,} | {new['epochs']} |" in readme
    assert float(new["parity_rel_l2"]) <= 1e-5 and int(new["epochs"]) == 3


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_the_shipped_loop_ends_within_1_5x_of_the_pde_observers_loop(name):
    """Issue 21's final-norm goal on the shipped closed-loop models (their loops, simulated in
    process with onnxruntime, on fresh instances): within 1.5x of the PDE-observer loop's state
    norm at the horizon.  rd-exp's fitted on PDE-loop data alone ended 12.7x above; rd-pt's
    before its corrective-label round ended 1e14x above, its error decaying at 2.8/s where the
    PDE observer's frozen gain makes its loop's 10.8/s, down to 1e-22 of the initial norm."""
    from edge_runtime.control.loop_observers import LoopObserver
    from sim import make_benchmark
    from sim.closed_loop import simulate_loop

    bench = make_benchmark(name, "design")
    u0 = bench.sample_initial_state(np.random.default_rng(9002), 3, "paper")
    frames = bench.closed_loop_frames
    info = read_model(f"{name}-recurrent-control")
    final = {fb: simulate_loop(bench, u0, fb, frames, neural=LoopObserver(info) if fb == "neural" else None).norms[:, -1]
             for fb in ("pde", "neural")}
    assert np.all(final["neural"] < 1.5 * final["pde"]), final
