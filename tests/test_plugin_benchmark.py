"""A benchmark from outside the package goes through generate, a smoke fit, export and the
daemon, with no edit to sim/, train/, export/ or edge_runtime/ (registered at run time, as
an installed package's entry point would register it)."""
import sys
from pathlib import Path

import numpy as np
import pytest

import sim
from edge_runtime.core.errors import rel_l2_global
from edge_runtime.core.assurance import AssuranceConfig
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from export.onnx_export import export
from sim.dataset import load, save
from sim.generate import generate
from train.evaluate import evaluate
from train.fit import fit

sys.path.insert(0, str(Path(__file__).parent / "plugins"))  # the plug-in's own "installed" module
from heat_benchmark import Heat


@pytest.fixture(scope="module")
def heat(tmp_path_factory):
    sim.register_benchmark(Heat)
    yield tmp_path_factory.mktemp("heat")
    sim.BENCHMARKS.pop("toy-heat")


def test_the_toy_observer_converges_faster_than_the_open_loop(heat):
    errs = []
    for gain in (200.0, 0.0):
        ds = generate("toy-heat", 4, seed=0, overrides={"gain": gain}, progress=False)
        errs.append(np.linalg.norm((ds.u - ds.u_hat)[:, :, :, 0], axis=2))
    closed, open_loop = errs
    assert np.all(closed[:, -1] < 0.3 * closed[:, 0]) and np.all(closed[:, -1] < 0.9 * open_loop[:, -1])


def test_a_plugin_benchmark_runs_the_whole_pipeline(heat):
    train, test = heat / "tr.npz", heat / "te.npz"
    save(generate("toy-heat", 8, seed=1, progress=False), train)
    save(generate("toy-heat", 3, seed=2, progress=False), test)
    assert load(test).meta["benchmark"] == "toy-heat"
    fit("toy-heat", "recurrent", "smoke", train, test, heat / "run", progress=False)
    evaluate(heat / "run", test)
    path, parity = export(heat / "run", heat / "heat.onnx")
    assert max(r["rel_l2"] for r in parity) <= 1e-5
    info = read_model(str(path))
    assert (info.benchmark, info.nx, info.state_names) == ("toy-heat", 33, ["u"])
    ys = load(test).y[:, 1:]
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", shadow=True, assurance=AssuranceConfig(None),
                                           stale_after=60.0))
    out = d.stream(ys, info.h, ["a", "b", "c"])
    for i, p in enumerate("abc"):
        obs = make_observer(info)
        want = np.stack([obs.push(y)[0] for y in ys[i].astype(np.float32)]).reshape(40, -1)
        np.testing.assert_allclose(out[p]["estimates"], want, rtol=1e-5, atol=1e-6)  # batch of 3 vs 1
        assert out[p]["monitor"].shape == (40, 2) and np.all(np.isfinite(out[p]["monitor"][:, 0]))
    # the shadow is the plug-in's own PDE observer, through the runtime's classical backend
    ref = make_observer(info, "classical")
    pde = np.stack([ref.push(y)[0] for y in ys[0].astype(np.float32)])
    want = load(test).u_hat[0, 1:, :, 0]  # (the streaming form interpolates the measurements between frames)
    assert rel_l2_global(pde[:, :, 0], want) < 1e-2


def test_installed_plugins_register_through_the_entry_point_group(monkeypatch):
    import importlib.metadata as md

    eps = [md.EntryPoint("toy-heat-ep", "heat_benchmark:Heat", sim.ENTRY_POINT_GROUP),
           md.EntryPoint("broken", "no_such_module:Nothing", sim.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(md, "entry_points", lambda group: eps if group == sim.ENTRY_POINT_GROUP else [])
    try:
        with pytest.warns(UserWarning, match="broken"):
            sim._load_plugins()
        assert sim.BENCHMARKS["toy-heat-ep"] is Heat and "broken" not in sim.BENCHMARKS
        assert sim.make_benchmark("toy-heat-ep").nx == 33
    finally:
        sim.BENCHMARKS.pop("toy-heat-ep", None)


def test_the_built_ins_are_declared_in_the_entry_point_group():
    import importlib.metadata as md

    declared = {ep.name: ep.load() for ep in md.entry_points(group=sim.ENTRY_POINT_GROUP)}
    assert {name: cls for name, cls in declared.items() if name in ("rd-exp", "rd-pt", "arz")} == \
        {"rd-exp": sim.RdExp, "rd-pt": sim.RdPt, "arz": sim.Arz}


@pytest.mark.parametrize("flag", [["--shadow"], ["--backend", "classical"]])
def test_a_model_whose_benchmark_is_not_installed_is_refused_at_start_where_it_needs_the_pde(heat, monkeypatch,
                                                                                            capsys, flag):
    # defect: it started, then logged a full `unknown benchmark` traceback for every frame
    from edge_runtime.cli import main
    from edge_runtime.core.observers import _shared_benchmark

    path = heat / "heat.onnx"
    if not path.exists():
        pytest.skip("needs the exported plug-in model of the pipeline test")
    monkeypatch.delitem(sim.BENCHMARKS, "toy-heat")
    _shared_benchmark.cache_clear()
    try:
        assert main(["run", "--model", str(path), *flag]) == 2
    finally:
        _shared_benchmark.cache_clear()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "toy-heat" in err[0] and "not usable here" in err[0], err


def test_an_installed_plugin_reaches_the_plain_command_line(tmp_path):
    """An installed package's entry point (a dist-info folder on the path, as pip leaves it)
    makes `observer-sim generate toy-heat` work in a new process: the choices are built from
    the entry-point group at import.  register_benchmark in another process would not."""
    import subprocess

    dist = tmp_path / "toy_heat_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-heat-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{sim.ENTRY_POINT_GROUP}]\ntoy-heat = heat_benchmark:Heat\n")
    env = {**__import__("os").environ, "PYTHONPATH": f"{tmp_path}:{Path(__file__).parent / 'plugins'}"}
    out = tmp_path / "h.npz"
    r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "toy-heat", "--n", "2", "--seed", "0", "--out",
                        str(out)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-800:]
    r = subprocess.run([sys.executable, "-m", "sim.cli", "info", str(out)], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and "toy-heat" in r.stdout, r.stderr[-800:]
    r = subprocess.run([sys.executable, "-m", "sim.cli", "generate", "toy-heat", "--n", "2", "--seed", "0", "--out",
                        str(out)], capture_output=True, text=True, timeout=120)  # not installed: refused
    assert r.returncode == 2 and "toy-heat" in r.stderr


def test_a_plugin_benchmark_closes_a_loop_over_loopback(tmp_path):
    """The plug-in's worked example closes a loop with no edit to the runtime: its class's hooks
    (`closes_loop`, `actuated_plant`, `safe_input`) make `edge-observer plant --benchmark
    toy-heat-loop` in an installed-package process, and a daemon's `--control` (the PDE observer
    of a closed-loop model exported from the plug-in's own data) stabilises a plant that grows
    4x open loop, as the in-process loop from the same state does."""
    import json
    import os
    import subprocess

    from edge_runtime.commands.launch import CLI, daemon
    from heat_benchmark import HeatLoop
    from sim.closed_loop import simulate_loop
    from sim.generate import generate_closed_loop

    sim.register_benchmark(HeatLoop)
    try:
        for name, n, seed in (("tr", 8, 1), ("te", 3, 2)):
            save(generate_closed_loop("toy-heat-loop", n, seed, "pde"), tmp_path / f"{name}.npz")
        fit("toy-heat-loop", "recurrent", "smoke", tmp_path / "tr.npz", tmp_path / "te.npz", tmp_path / "run",
            progress=False)
        evaluate(tmp_path / "run", tmp_path / "te.npz")
        path, _ = export(tmp_path / "run", tmp_path / "heat-loop.onnx")
        bench = sim.make_benchmark("toy-heat-loop")
        u0 = bench.sample_initial_state(np.random.default_rng(3), 1, "paper")  # the plant node's --seed 3
        want = {fb: simulate_loop(bench, u0, fb, bench.closed_loop_frames, delay=1).summary()[0]["norm_ratio"]
                for fb in ("open", "pde")}
    finally:
        sim.BENCHMARKS.pop("toy-heat-loop")
    assert want["open"] > 4 and want["pde"] < 0.1  # the plug-in's loop, in process: unstable open, closed by U
    dist = tmp_path / "toy_heat_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-heat-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{sim.ENTRY_POINT_GROUP}]\ntoy-heat-loop = heat_benchmark:HeatLoop\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{Path(__file__).parent / 'plugins'}"}
    d = daemon(str(path), "--backend", "classical", "--control", "--stale-after", "60", daemon_id="heat", env=env,
               stderr=subprocess.PIPE)
    try:
        r = subprocess.run([*CLI, "plant", "--benchmark", "toy-heat-loop", "--plant", "p", "--seed", "3", "--rate", "50",
                            "-e", d.endpoint, "--out", str(tmp_path / "traj.json")], capture_output=True, text=True,
                           env=env, timeout=120)
    finally:
        assert d.stop() == 0
    assert r.returncode == 0, r.stderr[-800:]
    traj = json.loads((tmp_path / "traj.json").read_text())
    assert traj["frames"] == bench.closed_loop_frames and traj["u_applied"] >= 0.9 * traj["frames"], traj["u_applied"]
    # every U in time (frame actuation at 50 Hz: the in-process loop with one frame of delay), so
    # the same decay; a late U would show as a higher ratio, a lost loop as the open one's 4x
    assert traj["norm_ratio"] < 1.5 * want["pde"], (traj["norm_ratio"], want)
