"""Dataset files: generation determinism, round trip, and refusal of bad files."""
import json
import zipfile

import numpy as np
import pytest

from sim.dataset import FORMAT, DatasetError, file_hash, load, save
from sim.generate import generate


@pytest.fixture(scope="module")
def small():
    return {name: generate(name, 5, seed=11, progress=False) for name in ("rd-exp", "rd-pt", "arz")}


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt", "arz"])
def test_round_trip_and_layout(small, tmp_path, name):
    ds = small[name]
    path = tmp_path / "d.npz"
    save(ds, path)
    back = load(path)
    for key in ("x", "t", "u", "u_hat", "y"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ds, key))
    assert back.meta == json.loads(json.dumps(ds.meta))
    assert back.meta["format"] == FORMAT and back.benchmark == name
    s = 2 if name == "arz" else 1
    assert back.u.shape == (5, len(back.t), len(back.x), s) and back.u.dtype == np.float32
    assert back.y.shape[-1] == (3 if name == "arz" else 1)
    if name == "arz":
        assert set(back.params) == {"rho_star", "v_star"} and back.params["rho_star"].shape == (5,)
    np.testing.assert_allclose(back.t[1] - back.t[0], back.h)


def test_same_seed_same_bytes(tmp_path):
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"
    save(generate("arz", 3, seed=4, progress=False), a)
    save(generate("arz", 3, seed=4, progress=False, chunk=2, workers=1), b)
    save(generate("arz", 3, seed=5, progress=False), c)
    assert file_hash(a) == file_hash(b)
    assert file_hash(a) != file_hash(c)


def test_workers_do_not_change_results():
    one = generate("rd-exp", 6, seed=2, chunk=2, workers=1, progress=False)
    two = generate("rd-exp", 6, seed=2, chunk=2, workers=2, progress=False)
    np.testing.assert_array_equal(one.u_hat, two.u_hat)


def test_random_initial_estimate(small):
    ds = generate("rd-exp", 4, seed=3, random_initial_estimate=True, progress=False)
    assert np.abs(ds.u_hat[:, 0]).max() > 1 and np.all(small["rd-exp"].u_hat[:, 0] == 0)
    assert ds.meta["random_initial_estimate"] is True


def _write_raw(path, arrays):
    np.savez(path, **arrays)


def test_refuses_bad_files(small, tmp_path):
    good = small["rd-pt"].arrays()
    cases = {
        "missing key": {k: v for k, v in good.items() if k != "y"},
        "wrong dtype": {**good, "u": good["u"].astype(np.float64)},
        "wrong shape": {**good, "u_hat": good["u_hat"][:, :-1]},
        "bad format": {**good, "meta": np.array(json.dumps({**json.loads(str(good["meta"])), "format": "other/9"}))},
        "bad meta": {**good, "meta": np.array("{not json")},
        "nan": {**good, "y": np.full_like(good["y"], np.nan)},
        "names": {**good, "meta": np.array(json.dumps({**json.loads(str(good["meta"])), "benchmark": "arz"}))},
    }
    for label, arrays in cases.items():
        path = tmp_path / f"{label.replace(' ', '_')}.npz"
        _write_raw(path, arrays)
        with pytest.raises(DatasetError) as err:
            load(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value), label


def test_refuses_truncated_and_foreign_files(small, tmp_path):
    path = tmp_path / "d.npz"
    save(small["rd-exp"], path)
    data = path.read_bytes()
    truncated = tmp_path / "t.npz"
    truncated.write_bytes(data[: len(data) // 2])
    text = tmp_path / "x.npz"
    text.write_text("hello")
    for bad in (truncated, text, tmp_path / "missing.npz", tmp_path):
        with pytest.raises(DatasetError):
            load(bad)
    assert zipfile.is_zipfile(path)
