"""Robustness (issue #8): a clear one-line error for bad input, nothing lost when a run is
interrupted or killed, bit-identical resumed and repeated runs on the CPU, no NaN checkpoints."""
import dataclasses
import json
import os
import random
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import checkpoints
import config
import evaluate
import trainer
from checkpoints import load_checkpoint
from config import TrainConfig
from evaluate import evaluate_model
from shapes import check_shape_set
from toy_data import make_toy_set
from trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(branches=4, hidden=8, encoder_width=2, iters_per_era=2, eras=2, batch_size=4,
            points_per_shape=64, iou_points_per_shape=128, n_train=8, n_test=4, minutes=None,
            device="cpu")
TINY_ARGS = ["--branches", "4", "--hidden", "8", "--encoder-width", "2", "--batch-size", "4",
             "--points-per-shape", "64", "--iou-points-per-shape", "128", "--n-train", "8",
             "--n-test", "4", "--iters-per-era", "2", "--minutes", "none", "--device", "cpu",
             "--no-figures"]


@pytest.fixture(scope="module")
def data():
    train = make_toy_set("chair", "train", n_shapes=8, n_surface=64, base_resolution=32)
    test = make_toy_set("chair", "test", n_shapes=4, n_surface=64, base_resolution=32)
    return train, test


def fit(out, data, **kw) -> Trainer:
    t = Trainer(TrainConfig(**{**TINY, **kw}, out=str(out)), *data)
    t.fit()
    return t


def assert_one_line_error(err: str, *expected: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for text in expected:
        assert text in lines[0], (text, lines[0])


# ----------------------------------------------------------------------------- bad data
def _with(shapes, **fields):
    return dataclasses.replace(shapes, **fields)


def _set_voxel(shapes, s, value):
    voxels = shapes.voxels.clone()
    voxels[s, 3, 4, 5] = value
    return _with(shapes, voxels=voxels)


def _set_point(shapes, s, value):
    points = shapes.points.clone()
    points[s, 7, 1] = value
    return _with(shapes, points=points)


def _empty_shape(shapes):
    voxels = shapes.voxels.clone()
    voxels[2] = 0
    return _with(shapes, voxels=voxels)


def _set_value(shapes, value):
    values = shapes.values.clone()
    values[1, 5] = value
    return _with(shapes, values=values)


def _short_labels(shapes):
    labels = list(shapes.surface_labels)
    labels[3] = labels[3][:-1]
    return _with(shapes, surface_labels=labels)


def _label(shapes, value):
    labels = [label.copy() for label in shapes.surface_labels]
    labels[1][0] = value
    return _with(shapes, surface_labels=labels)


BAD_SETS = {
    "resolution 24": (lambda s: _with(s, voxels=torch.zeros(8, 24, 24, 24)), "R in [16, 32, 64], got (8, 24, 24, 24)"),
    "not cubic": (lambda s: _with(s, voxels=s.voxels[:, :, :, :8]), "(S, R, R, R)"),
    "no shape axis": (lambda s: _with(s, voxels=s.voxels[0]), "4 dimensions"),
    "uint8 voxels": (lambda s: _with(s, voxels=s.voxels.to(torch.uint8)), "float tensor"),
    "numpy voxels": (lambda s: _with(s, voxels=s.voxels.numpy()), "got ndarray"),
    "non-binary voxel": (lambda s: _set_voxel(s, 1, 0.5), "voxels must be 0 or 1, shape 1 holds 0.5"),
    "NaN voxel": (lambda s: _set_voxel(s, 4, float("nan")), "shape 4 holds nan"),
    "empty shape": (_empty_shape, "shape 2 is empty (no occupied voxel)"),
    "point outside": (lambda s: _set_point(s, 5, 0.7), "query point 7 of shape 5"),
    "NaN point": (lambda s: _set_point(s, 0, float("nan")), "outside [-0.5, 0.5]^3 (or not finite)"),
    "fewer shapes of points": (lambda s: _with(s, points=s.points[:7], values=s.values[:7]), "(8, P, 3)"),
    "values of other points": (lambda s: _with(s, values=s.values[:, :-1]), "to match the query points"),
    "value above 1": (lambda s: _set_value(s, 255.0), "values must lie in [0, 1] (occupancies), shape 1 holds 255.0"),
    "negative value": (lambda s: _set_value(s, -0.5), "shape 1 holds -0.5"),
    "NaN value": (lambda s: _set_value(s, float("nan")), "shape 1 holds nan"),
    "labels shorter than points": (_short_labels, "shape 3 has 64 surface points but labels of shape (63,)"),
    "label beyond the parts": (lambda s: _label(s, 4), "integers in 0..3 (4 parts"),
    "negative label": (lambda s: _label(s, -1), "in -1..3"),
    "a shape without points": (lambda s: _with(s, surface_points=s.surface_points[:-1]), "one entry per shape (8)"),
    "labels without part names": (lambda s: _with(s, part_names=None), "part names None"),
    "names": (lambda s: _with(s, names=s.names[:3]), "3 shape names for 8 shapes"),
}


def test_toy_sets_pass_the_check(data):
    for shapes in data:
        check_shape_set(shapes, "toy", voxel_resolution=16)
    # round-off just outside the cube is tolerated
    check_shape_set(_set_point(data[0], 0, 0.5 + 1e-6), "toy")
    # a fraction of a cell is an occupancy too (toy_data's cells="fraction")
    check_shape_set(_set_value(data[0], 0.3), "toy")


@pytest.mark.parametrize("case", list(BAD_SETS))
def test_bad_shape_sets_are_refused_with_what_is_wrong(data, case):
    spoil, expected = BAD_SETS[case]
    with pytest.raises(ValueError) as e:
        check_shape_set(spoil(data[0]), "my file.hdf5")
    assert str(e.value).startswith("my file.hdf5: ") and expected in str(e.value)
    assert "\n" not in str(e.value)


def test_voxels_must_match_the_models_resolution(data):
    with pytest.raises(ValueError, match=r"voxels are 16\^3 but the model expects 32\^3"):
        check_shape_set(data[0], "toy", voxel_resolution=32)


def test_trainer_checks_training_and_test_data(tmp_path, data):
    cfg = TrainConfig(**TINY, out=str(tmp_path))
    with pytest.raises(ValueError, match=r"training data \(toy 'chair'\): shape 2 is empty"):
        Trainer(cfg, _empty_shape(data[0]), data[1])
    with pytest.raises(ValueError, match=r"test data \(toy 'chair'\): .*integers in 0..3"):
        Trainer(cfg, data[0], _label(data[1], 9))


def test_cli_prints_bad_data_as_one_line_and_exits_2(tmp_path, data, capsys, monkeypatch):
    monkeypatch.setattr(trainer, "load_data", lambda cfg: (_set_voxel(data[0], 6, 2.0), data[1]))
    assert trainer.main(TINY_ARGS + ["--out", str(tmp_path)]) == 2
    assert_one_line_error(capsys.readouterr().err, "trainer.py: training data",
                          "voxels must be 0 or 1, shape 6 holds 2.0")


@pytest.mark.parametrize("argv, expected", [
    (["--branches", "0"], "--branches must be at least 1, got 0"),
    (["--branches", "-3"], "--branches must be at least 1, got -3"),
    (["--gamma", "-0.1"], "--gamma must be a finite number >= 0, got -0.1"),
    (["--gamma", "nan"], "--gamma must be a finite number >= 0, got nan"),
    (["--beta", "inf"], "--beta must be a finite number >= 0, got inf"),
    (["--lr", "0"], "--lr must be a finite number > 0, got 0.0"),
    (["--iters-per-era", "0"], "--iters-per-era must be at least 1, got 0"),
    (["--eras", "-1"], "--eras must be at least 1, got -1"),
    (["--minutes", "0"], "--minutes must be > 0"),
    (["--dead-threshold", "1.5"], "--dead-threshold must be in [0, 1], got 1.5"),
    (["--outside-clamp", "2"], "--outside-clamp must be in [0, 1)"),
    (["--keep-tolerance", "0"], "--keep-tolerance must be a finite number > 0"),
    (["--translation-bound", "-1"], "--translation-bound must be a finite number > 0"),
    (["--affine-bound", "inf"], "--affine-bound must be a finite number > 0"),
    (["--voxel-resolution", "24"], "--voxel-resolution must be 16, 32 or 64, got 24"),
    (["--category", "spaceship"], "unknown toy category 'spaceship'"),
    (["--data", "/no/such.hdf5"], "--data: no such file /no/such.hdf5"),
])
def test_nonsensical_options_exit_2_with_the_option_named(argv, expected, capsys):
    with pytest.raises(SystemExit) as e:
        config.parse_args(argv + ["--device", "cpu"])
    assert e.value.code == 2 and expected in capsys.readouterr().err


def test_unwritable_run_folder_fails_before_the_data_is_made(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(trainer, "load_data", lambda cfg: pytest.fail("made data for nothing"))
    out = str(blocker / "run")
    assert trainer.main(TINY_ARGS + ["--out", out]) == 2
    assert_one_line_error(capsys.readouterr().err, "cannot write to the run folder", out)


# ----------------------------------------------------------------------------- bad checkpoints
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, data):
    """A finished 2-era tiny run; tests copy it before changing anything."""
    out = tmp_path_factory.mktemp("run")
    fit(out, data)
    return out


def test_resume_with_other_settings_names_the_differences(run_dir, tmp_path, capsys, monkeypatch):
    (tmp_path / "checkpoint.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes())
    args = TINY_ARGS + ["--out", str(tmp_path), "--resume", "--eras", "3"]
    with monkeypatch.context() as m:  # the checkpoint is checked before the data is made
        m.setattr(trainer, "load_data", lambda cfg: pytest.fail("made data for nothing"))
        assert trainer.main(args + ["--branches", "6", "--no-deform"]) == 2
        assert_one_line_error(capsys.readouterr().err, "trainer.py: cannot resume:",
                              "--branches 4 in the checkpoint, 6 now",
                              "--deform True in the checkpoint, False now")
        assert trainer.main(args + ["--category", "lamp"]) == 2
        assert "--category 'chair' in the checkpoint, 'lamp' now" in capsys.readouterr().err
    # settings that do not make the run may change: lr, gamma, eras
    assert trainer.main(args + ["--lr", "5e-4", "--gamma", "0.01"]) == 0


def test_resume_without_a_checkpoint(tmp_path, capsys):
    assert trainer.main(TINY_ARGS + ["--out", str(tmp_path), "--resume"]) == 2
    assert_one_line_error(capsys.readouterr().err, "cannot resume: no checkpoint at")


def _checkpoint_variants(run_dir, tmp_path):
    good = (run_dir / "checkpoint.pt").read_bytes()
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 2])
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    torch.save({**ckpt, "config": {**ckpt["config"], "branches": 6}}, tmp_path / "misfit.pt")
    torch.save({**ckpt, "config": {**ckpt["config"], "colour": "red"}}, tmp_path / "future.pt")
    nan = {k: v.clone() for k, v in ckpt["model"].items()}
    nan["encoder.pose_head.bias"][0] = float("nan")
    torch.save({**ckpt, "model": nan}, tmp_path / "nan.pt")


@pytest.mark.parametrize("name, expected", [
    ("truncated.pt", "not a readable DAE-Net checkpoint (truncated"),
    ("empty.pt", "not a readable DAE-Net checkpoint (truncated"),
    ("foreign.pt", "it holds no ['model', 'config']"),
    ("misfit.pt", "do not fit its own config (--branches 6"),
    ("future.pt", "fields this trainer.py does not know: ['colour']"),
    ("nan.pt", "weights are not all finite"),
])
def test_broken_checkpoints_give_one_line_errors(run_dir, tmp_path, capsys, name, expected):
    _checkpoint_variants(run_dir, tmp_path)
    with pytest.raises(ValueError) as e:
        load_checkpoint(str(tmp_path / name))
    assert expected in str(e.value) and "\n" not in str(e.value)
    assert evaluate.main(["--checkpoint", str(tmp_path / name)]) == 2
    assert_one_line_error(capsys.readouterr().err, "evaluate.py:", expected)


def test_evaluate_refuses_a_missing_file_and_device(run_dir, capsys):
    ckpt = str(run_dir / "checkpoint.pt")
    assert evaluate.main(["--checkpoint", ckpt, "--data", "/no/such.hdf5"]) == 2
    assert_one_line_error(capsys.readouterr().err, "evaluate.py: /no/such.hdf5: no such file")
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit) as e:
            evaluate.main(["--checkpoint", ckpt, "--device", "cuda"])
        assert e.value.code == 2 and "no CUDA device" in capsys.readouterr().err


def test_misfit_checkpoint_names_the_tensor(run_dir, tmp_path):
    _checkpoint_variants(run_dir, tmp_path)
    with pytest.raises(ValueError, match=r"encoder.existence_head.weight is \(4, 32\), not \(6, 32\)"):
        load_checkpoint(str(tmp_path / "misfit.pt"))


def test_stale_temporary_files_do_not_break_resume_and_are_removed(run_dir, tmp_path, data):
    (tmp_path / "checkpoint.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes())
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    live = f"config.json.tmp{os.getpid()}"
    for name in (f"checkpoint.pt.tmp{dead}", f"history.json.tmp{dead}", live, f"notes.tmp{dead}"):
        (tmp_path / name).write_bytes(b"half a fi")  # a killed run's half files, a live one's, not ours
    t = Trainer(TrainConfig(**{**TINY, "eras": 3}, out=str(tmp_path)), *data)
    if os.name == "posix":
        assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", live, f"notes.tmp{dead}"]
    t.resume(str(tmp_path / "checkpoint.pt"))
    t.fit()
    assert load_checkpoint(str(tmp_path / "checkpoint.pt"))[2]["era"] == 3


# ----------------------------------------------------------------------------- same results
def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def without_times(history):
    return [{k: v for k, v in r.items() if k not in ("seconds", "elapsed_s")} for r in history]


@pytest.mark.parametrize("kw", [dict(fine_from_era=0),
                                dict(fine_from_era=2),  # resumed after the first era on the 32^3 points
                                dict(weight_average=0.9),  # eras that end on their average weights
                                dict(keep_adam=True)])  # one Adam: its moments in the checkpoint
def test_resumed_run_ends_bit_identical_to_an_uninterrupted_one(tmp_path, data, kw):
    straight = fit(tmp_path / "straight", data, eras=4, iters_per_era=3, **kw)
    fit(tmp_path / "resumed", data, eras=2, iters_per_era=3, **kw)
    resumed = Trainer(TrainConfig(**{**TINY, "eras": 4, "iters_per_era": 3}, **kw,
                                  out=str(tmp_path / "resumed")), *data)
    resumed.resume(str(tmp_path / "resumed" / "checkpoint.pt"))
    resumed.fit()
    assert_same_weights(straight.model.state_dict(), resumed.model.state_dict())
    assert without_times(straight.history) == without_times(resumed.history)
    assert sum(len(r["revived"]) for r in straight.history[2:]) > 0  # revives drew from the RNG
    a, b = (load_checkpoint(str(tmp_path / d / "checkpoint.pt"))[2] for d in ("straight", "resumed"))
    assert torch.equal(a["rng_torch"], b["rng_torch"]) and torch.equal(a["rng_batches"], b["rng_batches"])


def scripted_keep_rule(monkeypatch, answers):
    """Make trainer.keep_era answer `answers` in turn, whatever the IoUs."""
    answers = iter(answers)
    monkeypatch.setattr(trainer, "keep_era", lambda iou, kept_iou, tolerance: next(answers))


def stopped_after(out, data, era: int, **kw) -> Trainer:
    """A run of `kw` stopped after `era` eras as Ctrl-C stops one (its checkpoint written)."""
    t = Trainer(TrainConfig(**{**TINY, **kw}, out=str(out)), *data)
    run_era = t.run_era

    def run_era_then_maybe_stop():
        record = run_era()
        t.stop_requested = t.era == era
        return record
    t.run_era = run_era_then_maybe_stop
    with pytest.raises(trainer.Interrupted):
        t.fit()
    return t


# with keep_adam the grace era trains on with the judged era's moments, which its checkpoint
# must hold
@pytest.mark.parametrize("keep_adam", [False, True])
def test_a_run_resumed_in_its_grace_era_ends_bit_identical(tmp_path, data, monkeypatch, keep_adam):
    kw = dict(eras=4, iters_per_era=3, revive_grace=True, keep_adam=keep_adam)
    scripted_keep_rule(monkeypatch, [True, False, True, False])  # keep, grace, keep, revert
    straight = fit(tmp_path / "straight", data, **kw)
    assert [r["decision"] for r in straight.history] == ["keep", "grace", "keep", "revert"]
    scripted_keep_rule(monkeypatch, [True, False])
    stopped_after(tmp_path / "resumed", data, 2, **kw)  # its checkpoint: in the grace era
    scripted_keep_rule(monkeypatch, [True, False])
    resumed = Trainer(TrainConfig(**{**TINY, **kw}, out=str(tmp_path / "resumed")), *data)
    resumed.resume(str(tmp_path / "resumed" / "checkpoint.pt"))
    assert resumed.on_grace
    resumed.fit()
    assert_same_weights(straight.model.state_dict(), resumed.model.state_dict())
    assert without_times(straight.history) == without_times(resumed.history)


def test_a_run_resumed_in_a_grace_era_with_revert_ages_ends_bit_identical(tmp_path, data, monkeypatch):
    # in a grace era's checkpoint the ages (the revived branch's 0) differ from the kept
    # weights' ages (kept_ages), which the revert after the grace era restores: the resumed
    # run must revive the same branch again as the uninterrupted run does
    kw = dict(eras=4, iters_per_era=3, revive_grace=True, revert_ages=True)
    scripted_keep_rule(monkeypatch, [True, False, False, True])  # keep, grace, revert, keep
    straight = fit(tmp_path / "straight", data, **kw)
    assert [r["decision"] for r in straight.history] == ["keep", "grace", "revert", "keep"]
    assert set(straight.history[1]["revived"]) <= set(straight.history[3]["revived"])  # again
    scripted_keep_rule(monkeypatch, [True, False])
    stopped_after(tmp_path / "resumed", data, 2, **kw)  # its checkpoint: in the grace era
    scripted_keep_rule(monkeypatch, [False, True])
    resumed = Trainer(TrainConfig(**{**TINY, **kw}, out=str(tmp_path / "resumed")), *data)
    resumed.resume(str(tmp_path / "resumed" / "checkpoint.pt"))
    resumed.fit()
    assert_same_weights(straight.model.state_dict(), resumed.model.state_dict())
    assert without_times(straight.history) == without_times(resumed.history)


def test_a_run_that_ends_before_its_grace_era_scores_the_kept_weights(tmp_path, data, monkeypatch,
                                                                      capsys):
    kw = dict(eras=4, iters_per_era=3, revive_grace=True)
    scripted_keep_rule(monkeypatch, [True, False])
    first = stopped_after(tmp_path, data, 2, **kw)
    resumed = Trainer(TrainConfig(**{**TINY, **kw, "eras": 2}, out=str(tmp_path)), *data)
    resumed.resume(str(tmp_path / "checkpoint.pt"))
    resumed.fit()  # era 2 of 2 is done: no grace era runs
    assert "grace era did not run" in capsys.readouterr().out
    assert_same_weights(resumed.model.state_dict(), first.kept_state)


def test_same_seed_same_weights_and_miou(tmp_path, data):
    first, second = fit(tmp_path / "a", data), fit(tmp_path / "b", data)
    assert_same_weights(first.model.state_dict(), second.model.state_dict())
    assert evaluate_model(first.model, data[1])["miou"] == evaluate_model(second.model, data[1])["miou"]
    other = fit(tmp_path / "c", data, seed=1)  # the comparison can tell runs apart
    assert not torch.equal(first.model.state_dict()["encoder.pose_head.weight"],
                           other.model.state_dict()["encoder.pose_head.weight"])


# ----------------------------------------------------------------------------- numerics
def test_extreme_legal_settings_stay_finite(tmp_path, data):
    """N = 32, gamma = 0.1 without warm-up, beta = 0: 2 eras of 300 steps (~4 s)."""
    t = fit(tmp_path, (data[0], None), branches=32, gamma=0.1, beta=0.0, warmup=False,
            iters_per_era=300)
    assert len(t.history) == 2
    for record in t.history:
        assert all(np.isfinite(v) for v in record["losses"].values()), record["losses"]
    assert all(torch.isfinite(v).all() for v in t.model.state_dict().values())


def poison_total_loss(monkeypatch, at_call: int, weights_of=None):
    """From call `at_call` on, total_loss returns NaN (or, with `weights_of`, a model whose
    weights it fills with NaN while the loss stays finite)."""
    real, calls = trainer.total_loss, [0]

    def poisoned(*args, **kw):
        loss, terms = real(*args, **kw)
        calls[0] += 1
        if calls[0] >= at_call and weights_of is None:
            return loss * float("nan"), {**terms, "recon_sum": float("nan")}
        if calls[0] >= at_call:
            with torch.no_grad():
                weights_of().branches.template.biases[0].fill_(float("nan"))
        return loss, terms

    monkeypatch.setattr(trainer, "total_loss", poisoned)


def test_nan_loss_stops_naming_era_step_and_term_and_keeps_the_checkpoint(run_dir, tmp_path, capsys,
                                                                           monkeypatch):
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes((run_dir / "checkpoint.pt").read_bytes())
    before = ckpt.read_bytes()
    poison_total_loss(monkeypatch, at_call=2)  # step 2 of era 3
    assert trainer.main(TINY_ARGS + ["--out", str(tmp_path), "--resume", "--eras", "3"]) == 2
    assert_one_line_error(capsys.readouterr().err, "trainer.py: era 3, step 2 of 2: the loss is nan",
                          "'recon_sum': nan", "the checkpoint of era 2 is left as it was")
    assert ckpt.read_bytes() == before
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


@pytest.mark.parametrize("average, which", [(0.0, "after its last step the weights"),
                                             (0.5, "its averaged weights \\(--weight-average\\)")])
def test_nan_weights_at_era_end_are_never_kept(tmp_path, data, monkeypatch, average, which):
    t = Trainer(TrainConfig(**TINY, out=str(tmp_path), weight_average=average), *data)
    poison_total_loss(monkeypatch, at_call=2, weights_of=lambda: t.model)  # era 1's last step
    with pytest.raises(FloatingPointError, match=rf"era 1: {which} "
                                                 r"\['branches.template.biases.0'\] are not finite"):
        t.fit()
    assert not os.path.exists(tmp_path / "checkpoint.pt")


# ----------------------------------------------------------------------------- interruption
def start_training(out, *extra):
    cmd = [sys.executable, "trainer.py", *TINY_ARGS, "--threads", "1", "--out", str(out), *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_new_checkpoint(path, proc, older_than=None, timeout=60.0):
    """Wait until `path` exists (and differs from the mtime `older_than`)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if os.path.exists(path) and os.stat(path).st_mtime_ns != older_than:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)
    proc.kill()
    pytest.fail(f"no checkpoint at {path} after {timeout} s")


def check_run_folder(out) -> int:
    """Everything left in the folder reads; the checkpoint holds whole eras only. -> its era."""
    model, cfg, ckpt = load_checkpoint(str(out / "checkpoint.pt"))
    assert [r["era"] for r in ckpt["history"]] == list(range(ckpt["era"]))
    assert ckpt["step"] == ckpt["era"] * cfg.iters_per_era  # no half era
    assert json.loads((out / "config.json").read_text())["branches"] == 4
    history = json.loads((out / "history.json").read_text())
    assert ckpt["era"] - 1 <= len(history) <= ckpt["era"]  # at most one era behind
    return ckpt["era"]


def test_while_the_run_is_saved_the_old_files_stay_whole(run_dir, tmp_path, data, monkeypatch):
    """A kill in the middle of a write, made certain: the old files still read at that moment."""
    for name in ("checkpoint.pt", "history.json", "config.json"):
        (tmp_path / name).write_bytes((run_dir / name).read_bytes())
    t = Trainer(TrainConfig(**{**TINY, "eras": 3}, out=str(tmp_path)), *data)
    t.resume(str(tmp_path / "checkpoint.pt"))
    seen = []

    def killed_while_writing(what, f):
        f.write("{half" if what == "json" else b"PK\x03\x04half")
        seen.append(json.loads((tmp_path / "config.json").read_text())["branches"] if what == "json"
                    else load_checkpoint(str(tmp_path / "checkpoint.pt"))[2]["era"])
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoints.json, "dump", lambda obj, f, **kw: killed_while_writing("json", f))
    with pytest.raises(KeyboardInterrupt):
        t.fit()  # cut short while writing config.json
    monkeypatch.undo()
    monkeypatch.setattr(checkpoints.torch, "save", lambda obj, f: killed_while_writing("pt", f))
    with pytest.raises(KeyboardInterrupt):
        t.fit()  # cut short while writing the checkpoint of era 3
    assert seen == [4, 2]
    assert check_run_folder(tmp_path) == 2
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_sigkill_at_random_moments_leaves_a_loadable_run(tmp_path):
    """4 SIGKILLs 0.5-3 s after a new checkpoint appears, each run resuming the last (~20 s)."""
    rng, path, era, mtime = random.Random(8), tmp_path / "checkpoint.pt", 0, None
    for kill in range(4):
        proc = start_training(tmp_path, "--eras", "100000", "--iters-per-era", "1",
                              *(["--resume"] if kill else []))
        wait_for_new_checkpoint(path, proc, older_than=mtime)
        time.sleep(rng.uniform(0.5, 3.0))
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        new_era = check_run_folder(tmp_path)
        assert new_era > era  # the resumed run went on from where the killed one stopped
        left = [f for f in os.listdir(tmp_path) if ".tmp" in f]  # the last run's, if any: the
        assert all(f.endswith(f".tmp{proc.pid}") for f in left), left  # earlier ones are removed
        era, mtime = new_era, os.stat(path).st_mtime_ns


def test_ctrl_c_stops_at_a_safe_point_and_the_printed_command_resumes(tmp_path):
    proc = start_training(tmp_path, "--eras", "30", "--iters-per-era", "5")
    wait_for_new_checkpoint(tmp_path / "checkpoint.pt", proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in err and "stopping before the next step" in err
    assert "trainer.py: interrupted;" in err and "keeps the last finished era" in err
    era = check_run_folder(tmp_path)
    assert era < 30, "the run finished before Ctrl-C: nothing was tested"
    command = shlex.split(err.strip().splitlines()[-1])
    assert command[:2] == ["python", "trainer.py"] and command[-1] == "--resume"
    done = subprocess.run([sys.executable, *command[1:]], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"resuming {tmp_path / 'checkpoint.pt'} after era {era}" in done.stdout
    assert check_run_folder(tmp_path) == 30


def test_a_checkpoint_from_before_bf16_existed_reads_as_float32(run_dir, tmp_path):
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    del ckpt["config"]["bf16"]
    torch.save(ckpt, tmp_path / "old.pt")
    assert load_checkpoint(str(tmp_path / "old.pt"))[1].bf16 is False


def test_a_chair_checkpoint_from_before_the_late_gamma_reads_as_one_gamma(run_dir, tmp_path):
    """Runs saved before session 13 trained with one gamma throughout; the chair's own late
    gamma (config.CATEGORY_SETTINGS) must not be read into them."""
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["config"]["category"] == "chair"
    del ckpt["config"]["late_gamma_from_era"], ckpt["config"]["late_gamma"]
    torch.save(ckpt, tmp_path / "old.pt")
    cfg = load_checkpoint(str(tmp_path / "old.pt"))[1]
    assert (cfg.late_gamma_from_era, cfg.late_gamma) == (0, 0.01)


@pytest.mark.parametrize("buffer, name, released", [
    ("encoder.existence_temperature", "existence_temperature", lambda cfg: torch.ones(cfg.branches)),
    ("branches.template_temperature", "template_temperature", lambda cfg: torch.tensor(1.0))])
def test_a_checkpoint_from_before_a_temperature_loads_and_resumes_at_1(run_dir, tmp_path, buffer, name, released):
    """Weights saved before session 26 hold no encoder.existence_temperature (T_i), before
    session 28 no branches.template_temperature (T_G): they load, and resume, with the
    release's and the paper's 1 (checkpoints.with_later_buffers), what they computed."""
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    del ckpt["model"][buffer]
    del ckpt["config"][f"{name}_from_era"], ckpt["config"][name]
    torch.save(ckpt, tmp_path / "checkpoint.pt")
    model, cfg, _ = load_checkpoint(str(tmp_path / "checkpoint.pt"))
    assert torch.equal(model.state_dict()[buffer], released(cfg))
    assert getattr(cfg, f"{name}_from_era") == 0
    assert trainer.main(TINY_ARGS + ["--out", str(tmp_path), "--resume", "--eras", "3"]) == 0
