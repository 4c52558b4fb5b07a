"""Training and evaluation end to end on tiny data: the loss falls, resume is exact,
evaluation writes every key, bad inputs give one-line reasons."""
import json
import subprocess
import sys

import pytest
import torch

from sim.dataset import save
from sim.generate import generate
from train.evaluate import evaluate
from train.fit import fit
from train.run import RunError
from train.run import load_tensors as load_checkpoint
from train.report import render, report


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    paths = {}
    for name in ("rd-pt", "arz"):
        save(generate(name, 16, seed=1, progress=False), d / f"{name}-train.npz")
        save(generate(name, 4, seed=2, progress=False), d / f"{name}-test.npz")
        paths[name] = (d / f"{name}-train.npz", d / f"{name}-test.npz")
    return paths


@pytest.mark.parametrize("kind", ["feedforward", "recurrent", "lstm"])
def test_smoke_fit_lowers_the_loss_and_evaluates(data, tmp_path, kind):
    train, test = data["rd-pt"]
    run = tmp_path / kind
    fit("rd-pt", kind, "smoke", train, test, run, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and lines[-1]["train_loss"] < lines[0]["train_loss"]
    assert (run / "curve.png").stat().st_size > 1000
    result = evaluate(run, test)
    saved = json.loads((run / "eval.json").read_text())
    for key in ("params", "profile", "train_hours", "train_rel_l2", "test_rel_l2", "s_per_instance", "error_vs_truth"):
        assert key in saved and saved[key] == result[key]
    assert len(saved["error_vs_truth"]["neural_observer"]) == 100
    assert (kind == "feedforward") != ("one_step_rel_l2" in saved)
    assert (run / "figure.png").stat().st_size > 1000
    table = report([run], tmp_path / "results")
    doc = json.loads((tmp_path / "results" / "rd-pt.json").read_text())
    assert doc["benchmark"] == "rd-pt" and kind in doc["models"] and kind in table
    assert "Windowed chaining" not in table
    if kind == "feedforward":  # a chaining result beside the table: it gets its own section
        chained = dict(saved, windowed_chaining={"applicable": True, "windows": 3, "window": 33, "rel_l2": 0.25,
                                                 "per_window": [0.5, 0.125, 0.0625]})
        (tmp_path / "results" / "rd-pt-feedforward-window33-chaining.json").write_text(json.dumps(chained))
        table = render(tmp_path / "results")
        assert "| rd-pt | 33 | 3 |" in table and "| 2.50e-01 | 5.00e-01 | 1.25e-01 | 6.25e-02 |" in table


def test_resume_gives_the_same_weights(data, tmp_path):
    train, test = data["arz"]
    fit("arz", "recurrent", "smoke", train, test, tmp_path / "full", progress=False)
    assert fit("arz", "recurrent", "smoke", train, test, tmp_path / "cut", progress=False, stop_after=1)["status"] == "stopped"
    fit("arz", "recurrent", "smoke", train, test, tmp_path / "cut", progress=False, resume=True)
    a = load_checkpoint(tmp_path / "full" / "model.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "model.pt")["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_fixed_seed_repeats(data, tmp_path):
    train, test = data["rd-pt"]
    for name in ("a", "b"):
        fit("rd-pt", "feedforward", "smoke", train, test, tmp_path / name, progress=False)
    a, b = (load_checkpoint(tmp_path / n / "model.pt")["model"] for n in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "train.cli", *args], capture_output=True, text=True, timeout=300)


def test_bad_inputs_one_line_reason(data, tmp_path):
    train, test = data["rd-pt"]
    arz_train, _ = data["arz"]
    run = tmp_path / "run"
    fit("rd-pt", "recurrent", "smoke", train, test, run, progress=False)
    (run / "model.pt").write_bytes((run / "model.pt").read_bytes()[:100])  # a truncated checkpoint
    cases = [
        ("fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(arz_train), "--test", str(test),
         "--out", str(tmp_path / "x")),  # a dataset of another benchmark
        ("fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(tmp_path / "missing.npz"),
         "--test", str(test), "--out", str(tmp_path / "y")),
        ("fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(train), "--test", str(test),
         "--out", str(run)),  # a run already there without --resume
        ("evaluate", str(run), "--test", str(test)),  # the truncated checkpoint
        ("evaluate", str(tmp_path), "--test", str(test)),  # not a run directory
    ]
    for args in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr[-500:])
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("observer-train: error:"), (args, r.stderr[-500:])
    with pytest.raises(RunError, match="not a readable checkpoint"):
        load_checkpoint(run / "model.pt")


def test_run_dir_owns_the_file_names(data, tmp_path):
    from train.run import FILES, RunDir

    run = RunDir(tmp_path / "r")
    assert run.state() == "new"
    with pytest.raises(RunError, match="no eval.json; run `observer-train evaluate` first"):
        run.read("eval")
    tr, te = data["rd-pt"]
    fit("rd-pt", "recurrent", "smoke", tr, te, run.path, progress=False, stop_after=1)
    assert run.state() == "resume" and run.read("config")["benchmark"] == "rd-pt"
    assert not list(run.path.glob("*.tmp"))  # atomic writes leave no temporaries
    r = subprocess.run([sys.executable, "-m", "train.run", "path", str(run.path), "eval"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == str(run.path / FILES["eval"])


def test_size_flags_reach_the_model(data, tmp_path):
    """--width/--modes/--layers/--head override the profile (the Pareto study's sizes); 0 is refused."""
    train, test = data["rd-pt"]
    base = ["fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(train), "--test", str(test)]
    r = _cli(*base, "--out", str(tmp_path / "sized"), "--width", "6", "--modes", "3", "--layers", "1", "--head", "5")
    assert r.returncode == 0, r.stderr[-500:]
    model = json.loads((tmp_path / "sized" / "config.json").read_text())["profile"]["model"]
    assert (model["width"], model["modes"], model["layers"], model["head"]) == (6, 3, 1, 5)
    r = _cli(*base, "--out", str(tmp_path / "bad"), "--width", "0")
    assert r.returncode == 2 and "--width" in r.stderr.strip().splitlines()[-1]


def test_resolution_curriculum_trains_coarse_then_fine(data, tmp_path, monkeypatch):
    """--coarse-epochs: the first epochs see every other node and frame (odd node counts keep
    both ends), later epochs the full grid; the model is the same at both sizes."""
    import train.fit as fit_module
    from train.config import profile

    shapes = []
    real = fit_module._batches

    def spy(net, model, kind, data_, cfg, epoch, gen):
        for pred, target, n in real(net, model, kind, data_, cfg, epoch, gen):
            shapes.append((epoch, tuple(target.shape), model.net.padding))
            yield pred, target, n

    monkeypatch.setattr(fit_module, "_batches", spy)
    train, test = data["rd-pt"]
    prof = profile("smoke", "feedforward", "rd-pt")
    prof = type(prof)(prof.model, type(prof.train)(**{**vars(prof.train), "coarse_epochs": 2}), prof.notes)
    fit("rd-pt", "feedforward", "smoke", train, test, tmp_path / "run", progress=False, prof=prof)
    full = {s for e, s, _ in shapes if e == 2}
    coarse = {s for e, s, _ in shapes if e < 2}
    assert full and coarse
    padding = prof.model.padding  # the zero padding shrinks with the grid, and comes back
    assert {p for e, _, p in shapes} == {-(-padding // 2), padding} and {p for e, _, p in shapes if e == 2} == {padding}
    (w, nx, st), = {s[1:] for s in full}
    assert {s[1:] for s in coarse} == {(w // 2, (nx + 1) // 2, st)}
    r = _cli("fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(train), "--test", str(test),
             "--out", str(tmp_path / "bad"), "--coarse-epochs", "2")
    assert r.returncode == 2 and "--coarse-epochs" in r.stderr


def test_the_progress_bar_stays_out_of_a_log_file(tmp_path):
    # defect: `disable=(None if progress is None else not progress) or not lead` was always
    # False for the lead rank, so a non-terminal stderr got the bar (13.5 KB for 60 epochs)
    import subprocess
    import sys

    from train.fit import progress_disabled

    assert progress_disabled(None) is None and progress_disabled(True) is False and progress_disabled(False) is True
    assert progress_disabled(True, lead=False) is True
    code = ("from tqdm import tqdm; from train.fit import progress_disabled\n"
            "for _ in tqdm(range(50), disable=progress_disabled(None)): pass")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == ""


def test_a_fine_tune_starts_from_the_source_run(data, tmp_path):
    """--resume-from: the new run takes the source's sizes, weights and normaliser (its first
    epoch's test error is the source's last), records where it came from, and refuses
    another benchmark's or kind's run."""
    from dataclasses import replace

    from train.config import profile
    from train.fit import load_run

    train, test = data["rd-pt"]
    prof = profile("smoke", "recurrent", "rd-pt")
    fit("rd-pt", "recurrent", "smoke", train, test, tmp_path / "source", progress=False)
    source, _ = load_run(tmp_path / "source")
    # a fresh optimiser with a tiny learning rate: the fine-tuned weights stay the source's
    still = replace(prof, train=replace(prof.train, lr=1e-12, epochs=1))
    fit("rd-pt", "recurrent", "smoke", train, test, tmp_path / "tuned", progress=False, prof=still,
        init_from=tmp_path / "source")
    tuned, meta = load_run(tmp_path / "tuned")
    assert meta["fine_tuned_from"]["run"] == str(tmp_path / "source")
    for (name, a), (_, b) in zip(source.state_dict().items(), tuned.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), name
    def epochs(run):
        return [json.loads(x)["test_rel_l2_20"] for x in (run / "metrics.jsonl").read_text().splitlines()]

    assert epochs(tmp_path / "tuned")[0] == pytest.approx(epochs(tmp_path / "source")[-1], rel=1e-3)  # where it ended
    with pytest.raises(RunError, match="not rd-pt feedforward"):
        fit("rd-pt", "feedforward", "smoke", train, test, tmp_path / "ff", progress=False, init_from=tmp_path / "source")


def test_fit_lr_and_rollout_flags(data, tmp_path):
    """--lr and --rollout (a fine-tune's knobs) reach the run's recorded profile; bad values
    exit 2 in one line."""
    from train.cli import main

    train, test = data["rd-pt"]
    base = ["fit", "rd-pt", "--model", "recurrent", "--profile", "smoke", "--train", str(train), "--test", str(test)]
    assert main([*base, "--out", str(tmp_path / "r"), "--lr", "1e-4", "--rollout", "3", "--epochs", "1"]) == 0
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())["profile"]["train"]
    assert cfg["lr"] == 1e-4 and cfg["rollout"] == 3
    assert json.loads((tmp_path / "r" / "metrics.jsonl").read_text().splitlines()[0])["rollout"] == 3
    for bad in (["--lr", "0"], ["--rollout", "0"]):
        assert main([*base, "--out", str(tmp_path / "x"), *bad]) == 2
    assert not (tmp_path / "x").exists()


def test_a_fine_tune_resumes_from_a_shipped_models_run(tmp_path):
    """The field loop's path: the shipped rd-exp-recurrent's run rebuilt from its ONNX file and
    the regenerated training file (reproduce.sh's seeds), then `--resume-from` it: the run
    records its source, and at a vanishing learning rate it starts at the shipped test error."""
    from dataclasses import replace

    from edge_runtime.core.model import read_model
    from export.recover import recover
    from sim.dataset import file_hash
    from train.config import profile

    info = read_model("rd-exp-recurrent")
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    save(generate("rd-exp", 1000, seed=1, progress=False), train)
    save(generate("rd-exp", 100, seed=2, progress=False), test)
    r = recover(info.path, tmp_path / "shipped", train, test, results_dir="results")
    assert r["parity"] < 1e-5
    prof = profile("cpu", "recurrent", "rd-exp")
    prof = replace(prof, train=replace(prof.train, epochs=1, max_batches=2, lr=1e-9, rollout=8))
    fit("rd-exp", "recurrent", "cpu", train, test, tmp_path / "tuned", progress=False, prof=prof,
        init_from=tmp_path / "shipped")
    meta = json.loads((tmp_path / "tuned" / "config.json").read_text())
    assert meta["fine_tuned_from"]["run"] == str(tmp_path / "shipped")
    assert meta["fine_tuned_from"]["model_sha256"] == file_hash(tmp_path / "shipped" / "model.pt")
    first = json.loads((tmp_path / "tuned" / "metrics.jsonl").read_text().splitlines()[0])
    assert first["test_rel_l2_20"] == pytest.approx(info.test_rel_l2, rel=0.25)  # 20 of its 100 test instances


@pytest.mark.parametrize("kind", ["recurrent", "feedforward"])
def test_a_time_varying_model_holds_its_time_at_the_horizons_last_step(kind):
    """As the runtime holds it (edge_runtime.core.runner): past (K - 1) h the model's output no longer
    depends on t, so a window of a long loop (a dataset's t_start) trains what it sees there."""
    from train.config import ModelConfig
    from train.observers import FeedForwardObserver, RecurrentObserver

    torch.manual_seed(0)
    cls = RecurrentObserver if kind == "recurrent" else FeedForwardObserver
    model = cls("rd-pt", 51, 1, 1, ModelConfig(kind, modes=4, width=8, layers=1, head=8, padding=2), time_varying=True)
    model.norm.t_scale.fill_(0.6)
    model.norm.h.fill_(0.006)
    u, y = torch.randn(2, 51, 1), torch.randn(2, 1) if kind == "recurrent" else torch.randn(2, 5, 1)
    out = {t: model(u, y, torch.full((2,), t)) for t in (0.3, 0.7, 2.0)}
    assert torch.equal(out[0.7], out[2.0]) and not torch.allclose(out[0.3], out[0.7])


def test_a_packed_run_resumes_on_another_machine_close_to_the_unbroken_one(data, tmp_path):
    """train.portable (issue 38): a run packed (Adam's moments in bfloat16), unpacked into a
    new run directory and resumed ends within float noise of the unbroken run; a data file
    that is not the one trained on is refused."""
    from train import portable

    train, test = data["arz"]
    fit("arz", "recurrent", "smoke", train, test, tmp_path / "full", progress=False)
    fit("arz", "recurrent", "smoke", train, test, tmp_path / "cut", progress=False, stop_after=1)
    portable.pack(tmp_path / "cut", tmp_path / "carried")
    packed = (tmp_path / "carried" / portable.PACKED).stat().st_size
    assert packed < (tmp_path / "cut" / "checkpoint.pt").stat().st_size  # (a smoke model: mostly overhead)
    portable.unpack(tmp_path / "carried", tmp_path / "new")
    fit("arz", "recurrent", "smoke", train, test, tmp_path / "new", progress=False, resume=True)
    a = load_checkpoint(tmp_path / "full" / "model.pt")["model"]
    b = load_checkpoint(tmp_path / "new" / "model.pt")["model"]
    rel = max(float((a[k] - b[k]).norm() / (a[k].norm() + 1e-12)) for k in a if a[k].is_floating_point())
    assert rel < 1e-2, rel
    with pytest.raises(RunError, match="already holds"):
        portable.unpack(tmp_path / "carried", tmp_path / "new")
    info = json.loads((tmp_path / "carried" / portable.DATA).read_text())
    info["train"]["sha256"] = "0" * 64
    (tmp_path / "carried" / portable.DATA).write_text(json.dumps(info))
    with pytest.raises(RunError, match="sha256 differs"):
        portable.unpack(tmp_path / "carried", tmp_path / "other")


def test_a_fit_without_a_terminal_logs_a_line_per_epoch(data, tmp_path, capsys):
    """Issue 37: `observer-train fit` in a log file or under nohup printed nothing for an hour."""
    train, test = data["rd-pt"]
    fit("rd-pt", "recurrent", "smoke", train, test, tmp_path / "run")  # progress None, stderr is not a terminal
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("rd-pt recurrent: epoch ")]
    assert lines and lines[-1].startswith("rd-pt recurrent: epoch ") and "test rel. L2 (20)" in lines[-1]
    assert len(lines) == len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines())
