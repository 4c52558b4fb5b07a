"""The installable artifact: the wheel `make dist` builds holds the shipped models and configs,
installs into a fresh venv without torch, and runs `edge-observer models` and a 20-frame
loopback replay from there; the systemd unit passes `systemd-analyze verify`."""
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from helpers import wait_for

from edge_runtime.commands.launch import daemon
from edge_runtime.core.model import shipped_models

ROOT = Path(__file__).parents[1]
UNIT = ROOT / "packaging" / "edge-observer@.service"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--wheel", "--outdir", str(out), str(ROOT)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (path,) = out.glob("edge_observer-*.whl")
    return path


def test_the_wheel_holds_the_shipped_models_and_configs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for model in shipped_models():
        assert f"edge_runtime/models/{model.name}" in names
    from edge_runtime.core.gains import GAINS_DIR

    gains = sorted(GAINS_DIR.glob("*.onnx"))
    assert gains and all(f"edge_runtime/models/gains/{g.name}" in names for g in gains)  # the gains contract's models
    for conf in (ROOT / "edge_runtime" / "configs").iterdir():
        assert f"edge_runtime/configs/{conf.name}" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "results/")) for n in names)


def test_the_license_is_an_spdx_expression(wheel):
    """Issue 37: `project.license` as a table is deprecated and stops building in setuptools
    from February 2027; the wheel's metadata carries the SPDX expression instead."""
    z = zipfile.ZipFile(wheel)
    (meta,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
    text = z.read(meta).decode()
    assert "License-Expression: MIT" in text, text[:600]


def test_the_wheel_runs_in_a_fresh_venv_without_torch(wheel, tmp_path):
    from sim.dataset import load, save
    from sim.generate import generate

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py, cli = venv / "bin" / "python", venv / "bin" / "edge-observer"
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-compile",
                        "-c", str(ROOT / "constraints.txt"), str(wheel)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([str(py), "-c", "import importlib.util as u; print(u.find_spec('torch') is None)"],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60)
    assert r.stdout.strip() == "True", "torch came along with the runtime"
    r = subprocess.run([str(cli), "models"], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 0 and len(r.stdout.splitlines()) == len(shipped_models()), r.stderr
    assert str(venv) in subprocess.run([str(cli), "info", "rd-exp-recurrent"], capture_output=True, text=True,
                                       cwd=tmp_path, env=env, timeout=120).stdout  # its own copy of the model
    # the systemd unit's Documentation= names <venv>/share/doc/edge-observer/install.md (issue 37)
    unit = (ROOT / "packaging" / "edge-observer@.service").read_text()
    named = re.search(r"^Documentation=file:///opt/edge-observer/(\S+)$", unit, re.M).group(1)
    assert (venv / named).is_file(), named

    ds = generate("rd-exp", 1, seed=3, progress=False)
    short = dataclasses.replace(ds, t=ds.t[:21], u=ds.u[:, :21], u_hat=ds.u_hat[:, :21], y=ds.y[:, :21])
    data = tmp_path / "twenty.npz"
    save(short, data)
    assert load(data).y.shape[1] == 21  # frame 0 and 20 measured frames

    d = daemon("rd-exp-recurrent", daemon_id="wheel", argv=[str(cli)], cwd=tmp_path, env=env, stderr=subprocess.PIPE)
    endpoint, client = d.endpoint, d.transport
    try:
        got = []
        client.subscribe("edge-observer/w1/estimate", lambda k, v: got.append(v))
        r = subprocess.run([str(cli), "replay", str(data), "--instance", "0", "--plant", "w1", "-e", endpoint,
                            "--rate", "100"], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
        assert r.returncode == 0 and "20 frames sent" in r.stdout, r.stderr[-1000:]
        assert wait_for(lambda: len(got) == 20), len(got)
    finally:
        assert d.stop() == 0  # stopped by its PID


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_the_systemd_unit_verifies(tmp_path):
    """`systemd-analyze verify` on an instance of the template, its ExecStart pointed at this
    venv's edge-observer (verify checks that the binary exists); any warning fails."""
    text = UNIT.read_text()
    for option in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes", "ProtectSystem=strict",
                   "NoNewPrivileges=yes", "MemoryMax=", "--config /etc/edge-observer/%i.toml"):
        assert option in text, option
    exe = Path(sys.executable).parent / "edge-observer"
    assert exe.exists()
    unit = tmp_path / "edge-observer@test.service"
    unit.write_text(text.replace("/opt/edge-observer/bin/edge-observer", str(exe)))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and unit.name not in r.stderr, r.stderr
    broken = tmp_path / "edge-observer@broken.service"
    broken.write_text(unit.read_text().replace("Type=notify", "Type=notifyy"))
    r = subprocess.run(["systemd-analyze", "verify", str(broken)], capture_output=True, text=True, timeout=60)
    assert broken.name in r.stderr  # the check can fail: a bad option is reported


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_the_systemd_unit_is_hardened_to_an_exposure_under_2(tmp_path):
    """Issue 37: `systemd-analyze security` rated the shipped unit 3.7; the sandboxing it adds
    (system-call filter, private users and mounts, protected clock, logs, hostname and /proc,
    umask 077) brings it under 2.  The 0.4 unit's score is shown failing the same bound."""
    import re

    def exposure(text: str) -> float:
        unit = tmp_path / "edge-observer@score.service"
        unit.write_text(text)
        r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True,
                           text=True, timeout=60)
        return float(re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout).group(1))
    text = UNIT.read_text()
    assert exposure(text) < 2.0
    old = "\n".join(line for line in text.splitlines() if line.split("=")[0] not in (
        "PrivateUsers", "PrivateMounts", "ProtectClock", "ProtectKernelLogs", "ProtectHostname", "ProtectProc",
        "RestrictRealtime", "SystemCallArchitectures", "SystemCallFilter", "SystemCallErrorNumber", "UMask"))
    assert exposure(old) > 3.0


def _can_sandbox() -> bool:
    """Root with mount namespaces (unshare -m): what a read-only system needs here."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c",
                        "mount --rbind / / && mount -o remount,bind,ro /"], capture_output=True, timeout=30)
    return r.returncode == 0


@pytest.mark.skipif(not _can_sandbox(), reason="needs root and mount namespaces (unshare -m) to make / read-only")
def test_the_example_config_starts_on_a_read_only_system_as_the_unit_makes_it(tmp_path):
    """Issue 37: the unit restart-looped (exit 2, "Read-only file system") where ProtectSystem=strict
    made the example's paths read-only.  Here the whole file system is read-only as the unit makes
    it, but for the state directory (StateDirectory=, `$STATE_DIRECTORY`): the shipped example
    with a relative `rerun_save` starts, serves and writes its recording there; without
    `$STATE_DIRECTORY` the same file refuses to start in one line (the sandbox is real)."""
    import signal

    from edge_runtime.commands.launch import free_port
    from edge_runtime.wire.zenoh_transport import open_client

    example = (ROOT / "edge_runtime" / "configs" / "daemon.example.toml").read_text()
    port = free_port()
    conf = tmp_path / "etc" / "line-a.toml"
    conf.parent.mkdir()
    conf.write_text(re.sub(r"^listen = .*$", f'listen = ["tcp/127.0.0.1:{port}"]', example, flags=re.M)
                    .replace('# rerun_save = "run.rrd"', 'rerun_save = "run.rrd"') + 'id = "ro"\n')
    state, cache = tmp_path / "state", tmp_path / "cache"  # the unit's StateDirectory= and CacheDirectory=
    state.mkdir()
    cache.mkdir()
    unit = UNIT.read_text()
    assert "CacheDirectory=edge-observer/%i" in unit and "Environment=XDG_CACHE_HOME=%C/edge-observer/%i" in unit
    exe = Path(sys.executable).parent / "edge-observer"

    def sandboxed(with_state: bool) -> subprocess.Popen:
        dirs = [state, cache] if with_state else [cache]
        writable = "".join(f"mount --bind {d} {d} && mount -o remount,bind,rw {d} && " for d in dirs)
        env = (f"STATE_DIRECTORY={state} " if with_state else "") + f"XDG_CACHE_HOME={cache} "
        script = (f"mount --rbind / / && mount -o remount,bind,ro / && {writable}cd {tmp_path} && "
                  f"{env}exec {exe} run --config {conf}")
        return subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                                stderr=subprocess.PIPE, text=True)
    proc = sandboxed(True)  # unshare and sh exec: this PID is the daemon's
    try:
        client = open_client(f"tcp/127.0.0.1:{port}", timeout=30)
        try:
            assert wait_for(lambda: client.get("edge-observer/@status/ro", timeout=1.0), 30)
        finally:
            client.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    err = proc.stderr.read()
    assert rc == 0 and "Failed to persist" not in err, err[-500:]
    assert (state / "run.rrd").stat().st_size > 1000 and not (conf.parent / "run.rrd").exists()
    refused = sandboxed(False)
    _, err = refused.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert refused.returncode == 2 and len(lines) == 1 and "read-only" in lines[0].lower(), err[-500:]
