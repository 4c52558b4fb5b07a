"""Issue 34, items 1, 8 and 9: what serves after a restart, which bytes a model's identity
names, and which of a poll's new files is tried.  Each test failed on 0.4: a refused file
served after a restart (`run --model-dir` took the newest readable file), the sha256 was
computed lazily from the path (a status read after an overwrite named the new bytes), a model
with external data loaded and its hash covered the .onnx only, and a valid file was superseded
by newer junk in the same poll."""
import os
import shutil
import time

import onnx
from helpers import wait_for
from test_lifecycle import SERVING, _daemon, _feed, perturbed, streams  # noqa: F401 - fixture

from edge_runtime.cli import main
from edge_runtime.lifecycle.gate import ModelDir, RefusedModels, gate, start_model
from edge_runtime.core.model import ModelError, read_model
from edge_runtime.core.slot import ModelSlot


def _chosen(capsys, *argv) -> str:
    rc = main(["run", *argv, "--print-config"])
    out = capsys.readouterr().out
    assert rc == 0, out
    return next(line.split("=", 1)[1].strip().strip('"') for line in out.splitlines() if line.startswith("model ="))


def _aged(path, seconds_ago):
    t = time.time() - seconds_ago
    os.utime(path, (t, t))


def test_a_file_the_gate_refuses_is_not_served_at_start_and_stays_refused(tmp_path, capsys):
    info = read_model(SERVING)
    folder, state = tmp_path / "models", tmp_path / "state"
    folder.mkdir(), state.mkdir()
    shutil.copy(info.path, folder / "v1.onnx")
    _aged(folder / "v1.onnx", 60)
    perturbed(info.path, folder / "v2.onnx", 0.1)  # newer, valid metadata, the probe refuses it
    assert _chosen(capsys, "--model-dir", str(folder), "--state-dir", str(state)).endswith("v1.onnx")
    refused = RefusedModels(state)
    sha = read_model(str(folder / "v2.onnx")).sha256
    assert "probe rollout error" in refused.reason(sha)
    # with --model given, the same: its contract and the probe (v1 holds its bytes: either names them)
    assert read_model(_chosen(capsys, "--model", SERVING, "--model-dir", str(folder))).sha256 == info.sha256


def test_a_rolled_back_candidate_is_not_served_after_a_restart(tmp_path, streams):  # noqa: F811
    info = read_model(SERVING)
    folder, state = tmp_path / "models", tmp_path / "state"
    folder.mkdir(), state.mkdir()
    shutil.copy(info.path, folder / "v1.onnx")
    _aged(folder / "v1.onnx", 60)
    worse = perturbed(info.path, folder / "v2.onnx", 0.01)  # passes the gate, loses the canary
    _, d = _daemon(canary_frames=30)
    watcher = ModelDir(d.daemon, folder, poll_s=0.05, refused=RefusedModels(state))
    d.daemon.swaps.attach(watcher)
    cand, runner, err = gate(worse, info)
    d.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    _feed(d, info, streams, 0, 60)
    assert d.status()["last_swap"]["outcome"] == "rolled_back"
    # the restart: a fresh process reads the state directory
    assert start_model(folder, None, RefusedModels(state)).path.name == "v1.onnx"
    # without the state, the rolled-back file would pass the gate again
    assert start_model(folder, None, RefusedModels(None)).path.name == "v2.onnx"


def test_the_identity_is_of_the_bytes_that_run(tmp_path):
    src = read_model(SERVING)
    path = tmp_path / "m.onnx"
    shutil.copy(src.path, path)
    info = read_model(str(path))
    perturbed(src.path, path, 0.1)  # overwritten in place after the load
    assert info.identity()["sha256"] == src.sha256  # the loaded bytes, not the file now
    assert read_model(str(path)).sha256 != src.sha256


def test_a_model_with_external_data_is_refused(tmp_path):
    proto = onnx.load(str(read_model(SERVING).path))
    onnx.save(proto, str(tmp_path / "ext.onnx"), save_as_external_data=True, all_tensors_to_one_file=True,
              location="ext.data", size_threshold=0)
    try:
        read_model(str(tmp_path / "ext.onnx"))
    except ModelError as e:
        assert "external data" in str(e)
    else:
        raise AssertionError("a model with external data was loaded")


def test_the_served_file_overwritten_in_place_is_a_candidate(tmp_path, streams):  # noqa: F811
    info = read_model(SERVING)
    folder = tmp_path / "models"
    folder.mkdir()
    served = folder / "v1.onnx"
    shutil.copy(info.path, served)
    _, d = _daemon(canary_frames=10)
    d.daemon.slot = ModelSlot.build(read_model(str(served)))
    watcher = ModelDir(d.daemon, folder, poll_s=0.05)
    d.daemon.swaps.attach(watcher)
    watcher.start()
    try:
        _feed(d, info, streams, 0, 3)
        perturbed(info.path, served, 0.1)  # the probe refuses it: the swap says so
        assert wait_for(lambda: (d.status()["last_swap"] or {}).get("candidate") == "v1.onnx")
        assert "probe rollout error" in d.status()["last_swap"]["reason"]
        assert d.status()["model"]["sha256"] == info.sha256
    finally:
        watcher.stop()


def test_newer_junk_does_not_hide_a_valid_candidate(tmp_path, streams):  # noqa: F811
    info = read_model(SERVING)
    folder = tmp_path / "models"
    folder.mkdir()
    _, d = _daemon(canary_frames=10)
    watcher = ModelDir(d.daemon, folder, poll_s=3600)  # polled by hand below
    d.daemon.swaps.attach(watcher)
    shutil.copy(info.path, folder / "good.onnx")
    _aged(folder / "good.onnx", 30)
    (folder / "junk.onnx").write_bytes(b"not a model")
    watcher._poll()
    assert d.status()["candidate"] is not None and d.status()["candidate"]["name"] == "good"
    assert d.daemon.swaps.counters["swaps_refused"] == 1
