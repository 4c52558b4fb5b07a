"""Model lifecycle: the candidate's gate, the canary's promote / roll back decision, a swap
under load, the model folder the daemon watches, and the admin key under access control."""
import json
import shutil
import subprocess
import time

import numpy as np
import onnx
import pytest
from helpers import wait_for
from onnx import numpy_helper

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.lifecycle.gate import CandidateRefused, ModelDir, gate
from edge_runtime.core.errors import rel_l2_global
from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.slot import ModelSlot
from sim.generate import generate

SERVING = "rd-exp-recurrent"


def perturbed(src, out, eps, seed=0):
    """The model with its large weight tensors scaled by (1 + eps N(0, 1)), metadata kept:
    eps 0.01 makes it ~3x worse (and still inside the probe's bound), 0.1 ~30x."""
    proto = onnx.load(str(src))
    rng = np.random.default_rng(seed)
    for t in proto.graph.initializer:
        a = numpy_helper.to_array(t)
        if a.dtype == np.float32 and a.size > 1000:
            scaled = a * (1 + eps * rng.standard_normal(a.shape))
            t.CopyFrom(numpy_helper.from_array(scaled.astype(np.float32), t.name))
    onnx.save(proto, str(out))
    return out


@pytest.fixture(scope="module")
def streams():
    ds = generate("rd-exp", 3, seed=77, progress=False)
    return ds.y[:, 1:].astype(np.float32)  # [3, K, 1]


def test_every_shipped_model_passes_its_own_gate():
    for path in shipped_models():
        info = read_model(str(path))
        _, _, err = gate(path, info)
        assert err is not None and err <= max(5 * info.test_rel_l2, 5e-3), (path.name, err)


def test_a_broken_mismatched_or_mislabelled_candidate_is_refused(tmp_path):
    serving = read_model(SERVING)
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(serving.path.read_bytes()[:5000])
    cases = [(broken, "not a valid model"), (read_model("rd-pt-recurrent").path, "contract mismatch: benchmark"),
             (read_model("rd-exp-feedforward").path, "contract mismatch: kind"),
             (perturbed(serving.path, tmp_path / "bad.onnx", 0.1), "probe rollout error")]
    for path, why in cases:
        with pytest.raises(CandidateRefused, match=why):
            gate(path, serving)


def _daemon(**kw):
    info = read_model(SERVING)
    return info, InProcessDaemon(info, DaemonConfig(daemon_id="t", stale_after=60.0, **kw))


def _feed(d, info, ys, start, stop, plants=("a", "b", "c")):
    for k in range(start, stop):
        for i, p in enumerate(plants):
            d.put(d.daemon.keys.key(p, "y"), encode_frame(k + 1, (k + 1) * info.h, ys[i, k]))
        d.drain()


def test_the_same_model_is_promoted_and_every_plant_continues(tmp_path, streams):
    """Under load (three plants streaming through the canary and the switch): no frame lost,
    no restart, the estimates continuous to float noise, the generation counted."""
    info, d = _daemon(canary_frames=20)
    same = shutil.copy(info.path, tmp_path / "same.onnx")
    _feed(d, info, streams, 0, 10)
    cand, runner, err = gate(same, info)
    d.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    assert d.daemon.swaps.busy()
    _feed(d, info, streams, 10, 60)
    s = d.status()
    assert s["last_swap"]["outcome"] == "promoted", s["last_swap"]
    assert s["generation"] == 2 and s["model"]["name"] == "same" and s["candidate"] is None
    by_gen = s["estimates_by_generation"]
    assert set(by_gen) == {"1", "2"} and sum(by_gen.values()) == 3 * 60
    for i, p in enumerate("abc"):
        ps = s["plants"][p]
        assert ps["received"] == ps["accepted"] == ps["published"] == 60 and ps["resets"] == 0 and ps["gaps"] == 0
        got = np.stack([f.values for f in d.frames(p)])
        ref = make_observer(info)
        want = np.stack([ref.push(y)[0] for y in streams[i, :60]]).reshape(got.shape)
        assert [f.seq for f in d.frames(p)] == list(range(1, 61))
        assert rel_l2_global(got, want) < 1e-5


def test_a_worse_candidate_is_rolled_back_and_a_better_one_promoted(tmp_path, streams):
    info = read_model(SERVING)
    worse = perturbed(info.path, tmp_path / "worse.onnx", 0.01)
    _, d = _daemon(canary_frames=30)
    cand, runner, err = gate(worse, info)  # inside the probe's bound: only the canary can tell
    d.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    _feed(d, info, streams, 0, 60)
    s = d.status()
    assert s["last_swap"]["outcome"] == "rolled_back" and s["generation"] == 1 and s["model"]["name"] == SERVING
    assert "candidate" in s["last_swap"]["reason"]
    # the other way round: a daemon serving the worse model promotes the shipped one
    worse_info = read_model(str(worse))
    d2 = InProcessDaemon(worse_info, DaemonConfig(daemon_id="t2", stale_after=60.0, canary_frames=30))
    cand, runner, err = gate(info.path, worse_info)
    d2.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    _feed(d2, worse_info, streams, 0, 60)
    s2 = d2.status()
    assert s2["last_swap"]["outcome"] == "promoted" and s2["model"]["name"] == SERVING, s2["last_swap"]


def test_the_canary_judges_the_serving_model_on_a_free_copy_during_fallback(tmp_path, streams):
    """Under --shadow, a plant in fallback has its serving observer re-synchronised to the PDE
    estimate every few frames; the canary judges the serving model on its own free-running copy,
    so the same model as candidate, at 10x the training amplitude (fallback on every plant),
    scores exactly what the serving model scores and is promoted."""
    from edge_runtime.core.assurance import AssuranceConfig

    info = read_model(SERVING)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", stale_after=600.0, canary_frames=40, shadow=True,
                                           assurance=AssuranceConfig(0.0186)))
    loud = 10 * streams
    _feed(d, info, loud, 0, 30)
    assert all(p["health"] == "fallback" for p in d.status()["plants"].values())
    cand, runner, err = gate(shutil.copy(info.path, tmp_path / "same.onnx"), info)
    d.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    _feed(d, info, loud, 30, 90)
    s = d.status()
    assert s["last_swap"]["outcome"] == "promoted", s["last_swap"]
    reason = s["last_swap"]["reason"]
    cand_d, serv_d = (float(reason.split(f"{w} ")[1].split(",")[0].split(" ")[0]) for w in ("candidate", "serving"))
    assert cand_d == pytest.approx(serv_d, rel=1e-5) and cand_d > 0.0186  # out of range, and judged so


def test_the_model_folder_is_watched_and_a_bad_file_leaves_the_model_serving(tmp_path, streams):
    info, d = _daemon(canary_frames=10)
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(info.path, folder / "v1.onnx")
    watcher = ModelDir(d.daemon, folder, poll_s=0.05)
    d.daemon.swaps.attach(watcher)
    watcher.start()
    try:
        _feed(d, info, streams, 0, 5)
        (folder / "v2.onnx").write_bytes(b"not an onnx file")
        assert wait_for(lambda: (d.status()["last_swap"] or {}).get("outcome") == "refused")
        s = d.status()
        assert s["last_swap"]["candidate"] == "v2.onnx" and "not a valid model" in s["last_swap"]["reason"]
        assert s["model"]["name"] == SERVING and s["generation"] == 1
        shutil.copy(info.path, folder / "v3.onnx")
        assert wait_for(lambda: d.status()["candidate"] is not None)
        _feed(d, info, streams, 5, 40)
        s = d.status()
        assert s["last_swap"]["outcome"] == "promoted" and s["model"]["name"] == "v3" and s["generation"] == 2
        watcher.request("../etc/passwd")
        assert wait_for(lambda: "file name" in d.status()["last_swap"]["reason"])
    finally:
        watcher.stop()


def test_the_admin_key_is_refused_to_a_sensor_under_access_control(tmp_path):
    from test_access_control import CONFIGS, _password, client

    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(read_model(SERVING).path, folder / "v1.onnx")
    (tmp_path / "credentials.txt").write_text(
        f"sensor:{_password('sensor.json5')}\nconsumer:{_password('consumer.json5')}\n"
        f"admin:{_password('admin.json5')}\n")
    from edge_runtime.commands.launch import daemon, loopback_endpoint

    endpoint = loopback_endpoint()
    proc = daemon(None, "--model-dir", str(folder), "-c", str(CONFIGS / "daemon-acl.json5"), "--model-poll", "3600",
                  daemon_id="acl", endpoint=endpoint, wait=False, cwd=tmp_path,
                  stderr=subprocess.PIPE)  # reached below with a user's credentials
    sessions = []
    try:
        consumer = proc.client(endpoint, open_one=lambda ep: client("consumer.json5", ep))
        sensor, admin = client("sensor.json5", endpoint), client("admin.json5", endpoint)
        sessions += [consumer, sensor, admin]

        def status():
            replies = [r for r in consumer.get("edge-observer/@status/acl", timeout=3.0) if r.ok is not None]
            return json.loads(replies[0].ok.payload.to_bytes())

        time.sleep(0.5)
        sensor.put("edge-observer/@admin/acl/model", b"v1.onnx")  # refused by zenoh's access control
        time.sleep(1.0)
        assert status()["admin_requests"] == 0
        admin.put("edge-observer/@admin/acl/model", b"missing.onnx")
        assert wait_for(lambda: status()["admin_requests"] == 1)
        assert wait_for(lambda: "no such file" in ((status()["last_swap"] or {}).get("reason") or ""))
    finally:
        for s in sessions:
            s.close()
        assert proc.stop() == 0


def test_a_swap_on_loopback_while_a_replay_streams(tmp_path):
    """The real command line: `run --model-dir`, a replay at 50 Hz, a new model dropped in
    the folder mid-stream: promoted, and every frame published without a restart."""
    from sim.dataset import save

    from edge_runtime.commands.launch import CLI, daemon, loopback_endpoint

    info = read_model(SERVING)
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(info.path, folder / "v1.onnx")
    data = tmp_path / "one.npz"
    ds = generate("rd-exp", 1, seed=8, progress=False)
    save(ds, data)
    endpoint = loopback_endpoint()
    proc = daemon(None, "--model-dir", str(folder), "--model-poll", "0.1", "--canary-frames", "20", "--stale-after",
                  "60", daemon_id="swap", endpoint=endpoint, wait=False, stderr=subprocess.PIPE)
    try:
        client = proc.client(endpoint)
        try:
            got = []
            client.subscribe("edge-observer/p/estimate", lambda k, v: got.append(v))
            replay = subprocess.Popen([*CLI, "replay", str(data), "--instance", "0", "--plant", "p",
                                       "-e", endpoint, "--rate", "50"], stdout=subprocess.PIPE, text=True)
            time.sleep(0.5)
            shutil.copy(info.path, folder / "v2.onnx")
            assert replay.wait(60) == 0
            def status():
                return json.loads(client.get("edge-observer/@status/swap")[0][1])

            assert wait_for(lambda: status()["plants"]["p"]["published"] == ds.y.shape[1] - 1)
            s = status()
        finally:
            client.close()
    finally:
        assert proc.stop() == 0
    p = s["plants"]["p"]
    assert s["last_swap"]["outcome"] == "promoted" and s["generation"] == 2 and s["model"]["name"] == "v2", s
    assert p["received"] == p["accepted"] == p["published"] and p["resets"] == 0 and p["gaps"] == 0
    assert set(s["estimates_by_generation"]) == {"1", "2"}
    from edge_runtime.wire.protocol import decode_frame

    frames = sorted((decode_frame(v) for v in got), key=lambda f: f.seq)
    ref = make_observer(info)
    want = np.stack([ref.push(y)[0] for y in ds.y[0, 1:].astype(np.float32)])
    assert rel_l2_global(np.stack([f.values for f in frames]).reshape(want.shape), want) < 1e-5


def test_a_feed_forward_canary_joins_at_window_boundaries(tmp_path):
    """rd-exp-feedforward (window 100): proposed mid-window, the canary joins each plant at
    its next window and decides on whole windows; the same model is promoted, the estimates
    equal an uninterrupted observer's."""
    info = read_model("rd-exp-feedforward")
    base = generate("rd-exp", 2, seed=5, progress=False).y[:, 1:].astype(np.float32)
    ys = np.concatenate([base, 0.5 * base, 0.25 * base], axis=1)  # three windows
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", stale_after=600.0, canary_frames=50))
    _feed(d, info, ys, 0, 130, plants=("a", "b"))
    cand, runner, err = gate(shutil.copy(info.path, tmp_path / "same.onnx"), info)
    d.daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "test", err)
    _feed(d, info, ys, 130, 200, plants=("a", "b"))
    assert d.status()["candidate"]["frames_judged"] == 0  # still inside the second window
    _feed(d, info, ys, 200, 300, plants=("a", "b"))
    s = d.status()
    assert s["last_swap"]["outcome"] == "promoted" and "200 frames on 2 plants" in s["last_swap"]["reason"]
    for i, p in enumerate("ab"):
        ref = make_observer(info)
        want = np.stack([e for y in ys[i] for e in ref.push(y)])
        got = np.stack([f.values for f in d.frames(p)]).reshape(want.shape)
        assert rel_l2_global(got, want) < 1e-6
