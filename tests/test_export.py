"""export-onnx: parity torch vs onnxruntime for every exported kind on every benchmark,
the contract's metadata, and one-line refusals of bad inputs."""
import subprocess
import sys

import numpy as np
import onnx
import pytest

from edge_runtime.core.model import REQUIRED_KEYS, ModelError, read_model
from export.onnx_export import PARITY_TOLERANCE, export


@pytest.mark.parametrize("bench", ["rd-exp", "rd-pt", "arz"])
@pytest.mark.parametrize("kind", ["feedforward", "recurrent", "lstm"])
def test_parity_and_metadata(smoke, tmp_path, bench, kind):
    run, test = smoke.run(bench, kind)
    path, rows = export(run, tmp_path / "m.onnx", verify=test)
    assert {r["batch"] for r in rows} == {3, 1}  # batch > 1 (all 3 test instances) and batch 1
    assert all(r["rel_l2"] < PARITY_TOLERANCE for r in rows)
    proto = onnx.load(path)
    ops = {n.op_type for n in proto.graph.node}
    assert "DFT" not in ops and "MatMul" in ops
    meta = {p.key: p.value for p in proto.metadata_props}
    assert set(REQUIRED_KEYS) <= set(meta)
    info = read_model(str(path))
    assert info.benchmark == bench and info.kind == kind
    assert info.time_varying == (bench == "rd-pt")
    assert info.nx == {"rd-exp": 101, "rd-pt": 51, "arz": 101}[bench]  # odd grids
    assert info.initial_estimate().shape == (info.nx, info.states)
    if kind != "lstm":  # without a dataset the check draws inputs from the training statistics
        # (the same file checked again on those inputs: a second export would only repeat the
        # ~10 s torch.onnx.export, export() runs exactly this parity on the file it wrote)
        from export.onnx_export import load_run, parity
        from train.fno import FNO1d

        model, meta_run = load_run(run)
        for layer in model.modules():
            if isinstance(layer, FNO1d):
                layer.freeze_for_export()
        rows = parity(model.eval(), kind, meta_run, path, None)
        assert {r["batch"] for r in rows} == {8, 1} and all(r["rel_l2"] < PARITY_TOLERANCE for r in rows)


def _broadcasting_nodes(path) -> list:
    """The binary elementwise nodes on tensors of rank >= 3 whose inputs differ in shape: there
    onnxruntime's CPU kernels pay per row of the last axis (60x on an axis of size 1, 3-4x on a
    bias of 12 channels), which dominated a batched recurrent step."""
    from onnx import shape_inference

    graph = shape_inference.infer_shapes(onnx.load(path)).graph
    shapes = {i.name: tuple(i.dims) for i in graph.initializer}
    for v in [*graph.value_info, *graph.input, *graph.output]:
        shapes[v.name] = tuple(d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim)
    found = []
    for node in graph.node:
        if node.op_type in ("Add", "Sub", "Mul", "Div", "Pow"):
            ins = [shapes.get(i) for i in node.input]
            if len(shapes.get(node.output[0], ())) >= 3 and (None in ins or len(set(ins)) > 1):
                found.append((node.name, ins))
    return found


@pytest.mark.parametrize("bench,kind", [("rd-exp", "recurrent"), ("rd-pt", "recurrent"), ("arz", "recurrent"), ("arz-var", "recurrent"),
                                        ("rd-exp", "recurrent-control"), ("rd-var", "gains")])
def test_a_recurrent_graph_does_its_per_node_arithmetic_without_broadcasting(smoke, bench, kind):
    """States (S = 1 or 2), coefficients and biases are added and scaled on [B, nx * S] and on
    the [B nx, C] rows of a Gemm, not broadcast over [B, nx, C] (the gains operator's FNO1d too)."""
    path = smoke.gains()[0] if kind == "gains" else smoke.onnx(bench, kind)[0]
    assert _broadcasting_nodes(path) == []
    assert "Gemm" in {n.op_type for n in onnx.load(path).graph.node}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "export.cli", *args], capture_output=True, text=True, timeout=300)


def test_bad_inputs_exit_2(smoke, tmp_path):
    run, test = smoke.run("rd-pt", "recurrent")
    unevaluated = tmp_path / "uneval"
    unevaluated.mkdir()
    (unevaluated / "config.json").write_text((run / "config.json").read_text())
    truncated = tmp_path / "trunc"
    truncated.mkdir()
    for name in ("config.json", "eval.json"):
        (truncated / name).write_text((run / name).read_text())
    (truncated / "model.pt").write_bytes((run / "model.pt").read_bytes()[:200])
    cases = [(str(unevaluated), "--out", str(tmp_path / "a.onnx")),
             (str(truncated), "--out", str(tmp_path / "b.onnx")),
             (str(run), "--out", str(tmp_path / "c.onnx"), "--opset", "7"),
             (str(run), "--out", str(tmp_path / "no" / "dir" / "d.onnx"))]
    for args in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr[-400:])
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("export-onnx: error:"), (args, r.stderr[-400:])
    r = _cli(str(tmp_path / "missing"), "--out", str(tmp_path / "e.onnx"))  # issue 37: was "no eval.json"
    assert r.returncode == 2 and "no such run folder" in r.stderr


def test_runtime_loader_refuses_bad_models(smoke, tmp_path):
    run, _ = smoke.run("rd-exp", "recurrent")
    good, _ = export(run, tmp_path / "good.onnx")
    not_onnx = tmp_path / "text.onnx"
    not_onnx.write_text("not a model")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        read_model(str(not_onnx))
    proto = onnx.load(good)
    kept = [p for p in proto.metadata_props if p.key != "measurement_names"]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    missing = tmp_path / "missing.onnx"
    onnx.save(proto, missing)
    with pytest.raises(ModelError, match="measurement_names"):
        read_model(str(missing))
    with pytest.raises(ModelError, match="neither a file nor a shipped model"):
        read_model("rd-exp-nonexistent")


def test_runtime_cli_without_torch(smoke, tmp_path):
    run, _ = smoke.run("arz", "feedforward")
    path, _ = export(run, tmp_path / "arz.onnx")
    code = ("import sys; sys.modules['torch'] = None; sys.modules['train'] = None; sys.modules['export'] = None\n"
            "from edge_runtime.cli import main; sys.exit(main(['info', sys.argv[1]]))")
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "arz" in r.stdout and "u_hat0" in r.stdout
    assert np.isfinite(read_model(str(path)).test_rel_l2)


@pytest.mark.parametrize("bench", ["rd-pt", "arz"])
def test_recover_rebuilds_the_run_from_the_onnx_file(smoke, tmp_path, bench):
    import torch

    from export.recover import main as recover_main, recover
    from train.fit import load_run

    run, test = smoke.run(bench, "recurrent")
    path, _ = export(run, tmp_path / "m.onnx", verify=test)
    train = run.parent / f"{bench}-recurrent-train.npz"
    r = recover(path, tmp_path / "rebuilt", train, test, results_dir=tmp_path)
    # the Gemm layout keeps every weight's name (files exported before it are matched by shape)
    assert r["parity"] < PARITY_TOLERANCE and r["matched_by_shape"] == []
    original, _ = load_run(run)
    rebuilt, meta = load_run(tmp_path / "rebuilt")
    assert meta["recovered_from"] == str(path)
    for (name, a), (_, b) in zip(original.state_dict().items(), rebuilt.state_dict().items()):
        assert torch.equal(a, b), name
    assert r["same_train_file"]
    # another training file than the model's: refused in one line (its normaliser differs)
    assert recover_main([str(path), "--out", str(tmp_path / "x"), "--train", str(test), "--test", str(test)]) == 2
    # the same data regenerated by another package version (other bytes, other sha256): accepted
    from sim.dataset import load, save

    copy = load(train)
    copy.meta["package_version"] = "0.0-other"
    save(copy, tmp_path / "regenerated.npz")
    r = recover(path, tmp_path / "rebuilt2", tmp_path / "regenerated.npz", test, results_dir=tmp_path)
    assert not r["same_train_file"] and r["parity"] < PARITY_TOLERANCE
    assert load_run(tmp_path / "rebuilt2")[1]["model_train_data_sha256"] == read_model(str(path)).meta["train_data_sha256"]
    # a feed-forward model: refused, not half-rebuilt
    ff_run, ff_test = smoke.run(bench, "feedforward")
    ff, _ = export(ff_run, tmp_path / "ff.onnx", verify=ff_test)
    assert recover_main([str(ff), "--out", str(tmp_path / "y")]) == 2 and not (tmp_path / "y").exists()


def test_flush_tiny_weights_zeroes_only_the_denormal_makers():
    import onnx
    from onnx import helper, numpy_helper

    from export.onnx_export import DENORMAL_FLOOR, flush_tiny_weights

    w = np.array([1.0, 1e-13, -5e-20, 0.0, 2e-12, -1e-3], np.float32)
    graph = helper.make_graph([helper.make_node("Identity", ["w"], ["out"])], "g", [],
                              [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, [6])],
                              [numpy_helper.from_array(w, "w"), numpy_helper.from_array(np.array([3], np.int64), "i")])
    proto = helper.make_model(graph)
    assert flush_tiny_weights(proto) == 2 and DENORMAL_FLOOR == 1e-12
    got = numpy_helper.to_array(proto.graph.initializer[0])
    np.testing.assert_array_equal(got, np.array([1.0, 0.0, 0.0, 0.0, 2e-12, -1e-3], np.float32))
    assert numpy_helper.to_array(proto.graph.initializer[1]).tolist() == [3]


def test_export_records_the_flushed_weights(smoke, tmp_path):
    run, _ = smoke.run("rd-exp", "recurrent")
    path, _ = export(run, tmp_path / "m.onnx")
    assert read_model(str(path)).meta["flushed_weights"].isdigit()
    # the network's own sizes, not its profile's name (a -fast model shares the cpu profile's name)
    import json

    config = json.loads(read_model(str(path)).meta["model_config"])
    assert (config["kind"], config["width"], config["modes"], config["layers"], config["head"]) == ("recurrent", 8, 4, 2, 16)
    assert read_model(str(path)).horizon_frames == 100
