"""Dataset files: generation determinism, round trip, and refusal of bad files."""
import json
import subprocess
import sys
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


def test_merge_concatenates_instances_and_refuses_mismatches(small, tmp_path):
    """`observer-sim merge A B:N --out M` (a fine-tune's field + synthetic mix): the instances
    in order, arz's per-instance parameters along; another benchmark or grid is refused in one
    line, exit 2."""
    import subprocess
    import sys

    for name in ("rd-exp", "arz"):
        save(small[name], tmp_path / f"{name}.npz")
    save(generate("arz", 3, seed=12, progress=False), tmp_path / "arz2.npz")
    sim = [sys.executable, "-m", "sim.cli", "merge"]
    r = subprocess.run([*sim, str(tmp_path / "arz.npz"), f"{tmp_path / 'arz2.npz'}:2", "--out", str(tmp_path / "m.npz")],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "7 x arz instances" in r.stdout, r.stderr
    m, a, b = load(tmp_path / "m.npz"), small["arz"], load(tmp_path / "arz2.npz")
    np.testing.assert_array_equal(m.u_hat, np.concatenate([a.u_hat, b.u_hat[:2]]))
    np.testing.assert_array_equal(m.y, np.concatenate([a.y, b.y[:2]]))
    np.testing.assert_array_equal(m.params["rho_star"], np.concatenate([a.params["rho_star"], b.params["rho_star"][:2]]))
    assert m.meta["merged"] == [{"name": str(tmp_path / "arz.npz"), "n": 5}, {"name": f"{tmp_path / 'arz2.npz'}:2", "n": 2}]
    save(generate("rd-exp", 2, seed=3, overrides={"n_frames": 50, "T": 0.0625}, progress=False), tmp_path / "short.npz")
    for files, words in (([tmp_path / "rd-exp.npz", tmp_path / "arz.npz"], "benchmark arz does not match"),
                         ([tmp_path / "rd-exp.npz", tmp_path / "short.npz"], "grid"),
                         ([f"{tmp_path / 'arz2.npz'}:9"], "N must be in 1..3")):
        r = subprocess.run([*sim, *map(str, files), "--out", str(tmp_path / "x.npz")], capture_output=True, text=True)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], r.stderr
        assert not (tmp_path / "x.npz").exists()


def test_instance_start_times_round_trip_merge_as_zeros_and_are_validated(small, tmp_path):
    """`t_start` (a window of a long loop of a time-varying observer): saved and loaded as
    given; merged with a file without one, that file's instances start at 0; negative or
    misshapen start times are refused; `merge FILE:N` keeps the first N start times."""
    import dataclasses

    from sim.dataset import concatenate

    base = small["rd-pt"]
    late = dataclasses.replace(base, t_start=np.array([0.0, 0.6, 1.2, 2.4, 3.0]))
    save(late, tmp_path / "late.npz")
    back = load(tmp_path / "late.npz")
    assert np.array_equal(back.t_start, late.t_start) and load_plain_has_none(base, tmp_path)
    merged = concatenate([("late", back), ("plain", base)])
    assert np.array_equal(merged.t_start, np.concatenate([late.t_start, np.zeros(5)]))
    r = subprocess.run([sys.executable, "-m", "sim.cli", "merge", f"{tmp_path / 'late.npz'}:3", str(tmp_path / "late.npz"),
                        "--out", str(tmp_path / "m.npz")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert np.array_equal(load(tmp_path / "m.npz").t_start, np.concatenate([late.t_start[:3], late.t_start]))
    for bad in (np.array([0.0, -1.0, 0, 0, 0]), np.zeros(4), np.zeros(5, np.float32)):
        with pytest.raises(DatasetError, match="t_start"):
            save(dataclasses.replace(base, t_start=bad), tmp_path / "bad.npz")


def load_plain_has_none(ds, tmp_path) -> bool:
    save(ds, tmp_path / "plain.npz")
    return load(tmp_path / "plain.npz").t_start is None
