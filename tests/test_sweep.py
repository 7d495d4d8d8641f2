"""sweep.py: the results table over categories and seeds."""
import json

import pytest

import sweep


def fake_run(root, category, seed, miou, post):
    folder = root / f"{category}-{seed}"
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(json.dumps(
        {"miou": miou, "protocol": "held-out", "postprocessed": {"miou": post}}))
    (folder / "history.json").write_text(json.dumps([{"step": 8000, "elapsed_s": 360.0}]))


def test_finished_runs_are_read_not_trained_and_tabled(tmp_path):
    fake_run(tmp_path, "chair", 0, 0.8, 0.85)
    fake_run(tmp_path, "chair", 1, 0.9, 0.95)
    runs = sweep.run_all([("chair", 0), ("chair", 1)], str(tmp_path), [], parallel=2)
    assert [r["miou"] for r in runs] == [0.8, 0.9] and runs[0]["minutes"] == 6.0
    text = sweep.table(runs, {"chair": 0.5})
    # mean 0.85, sample sd of (0.8, 0.9) = 0.0707
    assert "| chair | 0.850 ± 0.071 | 0.800, 0.900 | 0.900 ± 0.071 | 0.500 | 6.0 |" in text
    # one seed has no spread: its mean is shown alone, not as "± 0.000"
    assert "| chair | 0.800 | 0.800 | 0.850 | 0.500 | 6.0 |" in sweep.table(runs[:1], {"chair": 0.5})


def test_a_finished_run_with_other_settings_is_refused_not_reused(tmp_path):
    from dataclasses import asdict

    from config import TrainConfig

    fake_run(tmp_path, "chair", 0, 0.8, 0.85)
    folder = tmp_path / "chair-0"
    saved = asdict(TrainConfig(category="chair", minutes=1.0, out=str(folder), threads=1))
    del saved["affine"]  # a run folder from before the field existed ran with its default
    (folder / "config.json").write_text(json.dumps(saved))
    same = ["--category", "chair", "--minutes", "1", "--threads", "2"]  # threads: not a result
    assert sweep.settings_changed(str(folder), same) == []
    assert sweep.settings_changed(str(folder), [*same, "--no-affine", "--minutes", "2"]) == [
        "--affine True there, False now", "--minutes 1.0 there, 2.0 now"]
    with pytest.raises(ValueError, match="other settings"):
        sweep.run_all([sweep.Job("chair", 0, "", ("--minutes", "2"))], str(tmp_path), [], 1)
    # ... unless the field's old behaviour was not today's default: runs from before `bf16`
    # existed trained in float32, whatever this machine's default is now
    del saved["bf16"]
    (folder / "config.json").write_text(json.dumps(saved))
    assert sweep.settings_changed(str(folder), [*same, "--no-bf16"]) == []
    assert sweep.settings_changed(str(folder), [*same, "--bf16"]) == ["--bf16 False there, True now"]


def test_an_interrupted_run_is_continued_not_restarted(tmp_path):
    job = sweep.Job("chair", 0)
    assert "--resume" not in sweep.trainer_args(job, str(tmp_path), ["--threads", "1"])
    (tmp_path / job.folder()).mkdir()
    (tmp_path / job.folder() / "checkpoint.pt").write_bytes(b"")  # killed after an era
    assert sweep.trainer_args(job, str(tmp_path), ["--threads", "1"])[-1] == "--resume"
    fake_run(tmp_path, "chair", 1, 0.8, 0.85)  # finished: not run at all
    assert sweep.trainer_args(sweep.Job("chair", 1), str(tmp_path), []) is None


def test_the_table_at_earlier_eras_reads_each_runs_history(tmp_path):
    for seed, curve in enumerate([[0.5, 0.7, 0.8], [0.6, 0.9, 0.9]]):
        fake_run(tmp_path, "lamp", seed, curve[-1], curve[-1])
        (tmp_path / f"lamp-{seed}" / "history.json").write_text(json.dumps(
            [{"step": 10 * (k + 1), "elapsed_s": 60.0, "test_miou": m} for k, m in enumerate(curve)]))
    runs = sweep.run_all([("lamp", 0), ("lamp", 1)], str(tmp_path), [], parallel=1)
    text = sweep.table_at_eras(runs, [2, 3, 4])
    # after era 2: mean of 0.7 and 0.9 = 0.8, sample sd 0.1414; no run has an era 4
    assert "| lamp | 0.800 ± 0.141 (0.700, 0.900) | 0.850 ± 0.071 (0.800, 0.900) | - |" in text


def test_the_baseline_is_scored_on_the_runs_own_shapes_and_branch_count():
    from baseline import spatial_baseline
    from toy_data import make_toy_set

    extra = ["--n-train", "6", "--n-test", "3", "--branches", "5", "--threads", "1"]
    train = make_toy_set("table", "train", n_shapes=6)
    test = make_toy_set("table", "test", n_shapes=3)
    expected = spatial_baseline(train, test, n_centroids=5)
    assert sweep.baseline_of("table", extra) == expected
    # and not on the default-sized sets with the default N (a different score here)
    assert sweep.baseline_of("table", ["--n-train", "6", "--n-test", "3"]) != expected


def test_the_heading_counts_seeds_in_good_english():
    assert sweep.heading("held-out", 1) == "held-out test shapes; 1 seed per category"
    assert sweep.heading("transductive", 3) == "transductive test shapes; 3 seeds per category"


def test_the_run_kept_without_labels_is_the_one_that_reconstructs_best(tmp_path):
    # lamp seeds 0-2: reconstruction 0.93, 0.95, 0.95 (a tie: the lower seed), mIoU 0.79, 0.89, 0.91
    for seed, (miou, recon) in enumerate([(0.79, 0.93), (0.89, 0.95), (0.91, 0.95)]):
        fake_run(tmp_path, "lamp", seed, miou, miou)
        (tmp_path / f"lamp-{seed}" / "history.json").write_text(json.dumps(
            [{"step": 10, "elapsed_s": 60.0, "kept_iou": recon - 0.1},
             {"step": 20, "elapsed_s": 60.0, "kept_iou": recon}]))  # the last era's kept IoU
    fake_run(tmp_path, "chair", 0, 0.8, 0.8)  # one seed: nothing to choose between
    fake_run(tmp_path, "chair", 1, 0.9, 0.9)  # ... and two without a kept IoU: left out
    runs = sweep.run_all([("lamp", 0), ("lamp", 1), ("lamp", 2), ("chair", 0), ("chair", 1)],
                         str(tmp_path), [], parallel=1)
    picks = sweep.label_free_pick(runs)
    assert list(picks) == ["lamp"] and picks["lamp"]["seed"] == 1
    # mean of 0.79, 0.89, 0.91 = 0.863
    # ranks of the reconstruction (0, 1, 2: the tie in seed order) and of the mIoU (0, 1, 2): rho 1
    assert ("| lamp | seed 1 | 0.950 | 0.890 | 0.863 | seed 2, 0.910 | +1.00 over 3 seeds |"
            in sweep.pick_table(runs))
    assert sweep.label_free_pick(runs[:1]) == {}
    # two seeds: a pick, but no rank correlation (one pair)
    assert "| lamp | seed 1 | 0.950 | 0.890 | 0.840 | seed 1, 0.890 | - |" in sweep.pick_table(runs[:2])


def test_the_rank_correlation_is_spearmans():
    assert sweep.rank_correlation([0.1, 0.2, 0.3], [5.0, 7.0, 6.0]) == pytest.approx(0.5)
    assert sweep.rank_correlation([0.3, 0.2, 0.1, 0.0], [1.0, 2.0, 3.0, 4.0]) == pytest.approx(-1.0)
