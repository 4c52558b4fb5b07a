"""Each shipped model: a valid ONNX file with every metadata key, and on freshly simulated
instances (a seed not used in training) within 1.5x of its recorded test error, evaluated
with onnxruntime only."""
import numpy as np
import pytest

from edge_runtime.model import REQUIRED_KEYS, read_model, shipped_models
from edge_runtime.observers import make_session
from edge_runtime.offline import predict_horizon, rel_l2
from sim.generate import generate

MODELS = shipped_models()


def test_the_zoo_is_small():
    assert sum(p.stat().st_size for p in MODELS) < 25e6


@pytest.mark.skipif(not MODELS, reason="no models shipped in this build")
@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_shipped_model(path):
    onnx = pytest.importorskip("onnx")
    onnx.checker.check_model(str(path), full_check=True)
    info = read_model(str(path))
    assert set(REQUIRED_KEYS) <= set(info.meta)
    assert path.stem == f"{info.benchmark}-{info.kind}"
    ds = generate(info.benchmark, 20, seed=9001, variant=info.meta["variant"], progress=False)
    pred = predict_horizon(info, make_session(path), ds.u_hat[:, 0], ds.y)
    err = rel_l2(pred, ds.u_hat[:, 1:pred.shape[1] + 1])
    assert np.isfinite(err) and err <= 1.5 * info.test_rel_l2, (err, info.test_rel_l2)
