"""`observer-sim` as a user runs it: a subprocess, exit codes, one-line errors."""
import subprocess
import sys

import numpy as np

from sim.dataset import load


def run(*args):
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, timeout=120)


def test_generate_and_info(tmp_path):
    out = tmp_path / "pt.npz"
    r = run("generate", "rd-pt", "--n", "4", "--seed", "7", "--out", str(out), "--ic", "smooth",
            "--random-initial-estimate", "--param", "series_terms=12")
    assert r.returncode == 0, r.stderr
    ds = load(out)
    assert ds.n == 4 and ds.meta["params"]["series_terms"] == 12 and ds.meta["ic"] == "smooth"
    assert np.abs(ds.u_hat[:, 0]).max() > 0
    r = run("info", str(out))
    assert r.returncode == 0 and "rd-pt" in r.stdout and "[4, 101, 51, 1]" in r.stdout


def test_bad_usage_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("not a dataset")
    cases = [
        ("info", str(bad)),
        ("info", str(tmp_path / "nope.npz")),
        ("generate", "rd-exp", "--n", "0", "--seed", "1", "--out", str(tmp_path / "a.npz")),
        ("generate", "rd-exp", "--n", "2", "--seed", "1", "--out", str(tmp_path / "a.npz"), "--variant", "wrong"),
        ("generate", "rd-exp", "--n", "2", "--seed", "1", "--out", str(tmp_path / "a.npz"), "--param", "nope=1"),
        ("generate", "arz", "--n", "2", "--seed", "1", "--out", str(tmp_path / "a.npz"), "--param", "dt=0.25"),
        ("generate", "rd-pt", "--n", "2", "--seed", "1", "--out", str(tmp_path / "no" / "dir" / "a.npz")),
    ]
    for args in cases:
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("observer-sim: error:"), (args, r.stderr)
    r = run("generate", "heat", "--n", "2", "--seed", "1", "--out", "x.npz")  # argparse's own refusal
    assert r.returncode == 2 and "invalid choice" in r.stderr
