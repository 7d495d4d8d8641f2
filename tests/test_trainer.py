"""trainer.py: revive at era start, keep or revert at era end, the run folder and --resume."""
import json
import os
import time
from types import SimpleNamespace

import pytest
import torch

import config
import evaluate
import trainer
from config import TrainConfig
from toy_data import make_toy_set
from trainer import Trainer, branches_to_revive, judge_era, keep_era

TINY = dict(branches=4, hidden=8, encoder_width=2, iters_per_era=2, eras=2, batch_size=4,
            points_per_shape=64, iou_points_per_shape=128, n_train=8, n_test=4, minutes=None)


@pytest.fixture(scope="module")
def tiny_data():
    train = make_toy_set("chair", "train", n_shapes=8, n_surface=64, base_resolution=32)
    test = make_toy_set("chair", "test", n_shapes=4, n_surface=64, base_resolution=32)
    return train, test


def tiny_args(out, **kw) -> list[str]:
    """trainer.py's command line for the TINY config (fields in `kw` override it)."""
    cfg = {**TINY, "eras": 1, **kw}
    return [a for k, v in cfg.items() for a in (config.option(k), "none" if v is None else str(v))] + [
        "--no-figures", "--out", str(out), "--device", "cpu"]


def tiny_trainer(tmp_path, data, **kw):
    cfg = TrainConfig(**{**TINY, **kw}, out=str(tmp_path), device="cpu")
    return Trainer(cfg, *data)


def test_first_era_revives_everything():
    assert branches_to_revive([1, 1, 1], torch.tensor([0.0, 0.5, 0.9]), True, 0.1) == ([0, 1, 2], [])


def test_revive_picks_the_dead_and_the_oldest():
    ages, rate = [3, 5, 5, 1], torch.tensor([0.5, 0.05, 0.9, 0.3])
    # branch 1 is dead (5% < 10%); of the alive ones branches 2 is the oldest (age 5)
    assert branches_to_revive(ages, rate, False, 0.1) == ([1, 2], [1])
    # ties between the oldest go to the lowest index
    assert branches_to_revive([4, 4, 2], torch.tensor([0.5, 0.5, 0.5]), False, 0.1) == ([0], [])


def test_keep_rule_with_the_release_tolerance():
    assert keep_era(0.5, None, 1.05)  # the first era is always kept
    assert keep_era(0.805, 0.81, 1.05)  # 0.195 < 1.05 * 0.19 = 0.1995
    assert not keep_era(0.80, 0.81, 1.05)  # 0.200 > 0.1995
    assert not keep_era(0.805, 0.81, 1.0)  # without tolerance: only a better IoU is kept


def test_judge_era_grants_a_grace_era_only_where_keep_era_would_revert():
    assert judge_era(0.805, 0.81, 1.05, grace=True) == "keep"  # kept: no grace needed
    assert judge_era(0.80, 0.81, 1.05, grace=True) == "grace"  # 0.200 > 0.1995, but allowed
    assert judge_era(0.80, 0.81, 1.05, grace=False) == "revert"


def test_a_grace_era_revives_nothing_and_its_revert_undoes_both_eras(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, revive_grace=True, eras=4)
    t.run_era()
    kept = {k: v.clone() for k, v in t.model.state_dict().items()}
    t.kept_iou = 1.0  # no era can beat a perfect reconstruction
    t.run_era()  # would be reverted: it gets a grace era instead, and keeps its own weights
    assert t.history[1]["decision"] == "grace" and t.on_grace
    assert any(not torch.equal(v, kept[k]) for k, v in t.model.state_dict().items())
    t.run_era()  # the grace era: no revive (not even the oldest), then judged and reverted
    r = t.history[2]
    assert r["revived"] == [] and r["decision"] == "revert"  # era 2 was its grace era (above)
    for k, v in t.model.state_dict().items():
        assert torch.equal(v, kept[k]), k  # the weights of era 1, before the graced era
    t.run_era()  # the last era: reverted without a grace era, since none would follow
    assert t.history[3]["decision"] == "revert" and t.history[3]["revived"] != []


def test_a_grace_era_that_is_kept_keeps_its_own_weights(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, revive_grace=True, eras=3)
    t.run_era()
    t.kept_iou = 1.0
    t.run_era()
    t.kept_iou = 0.0  # now any era is kept
    t.run_era()
    assert [r["decision"] for r in t.history] == ["keep", "grace", "keep"]
    for k, v in t.model.state_dict().items():
        assert torch.equal(v, t.kept_state[k]), k


def test_without_revive_grace_an_era_is_reverted_at_once(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, eras=3)
    t.run_era()
    t.kept_iou = 1.0
    t.run_era()
    assert t.history[1]["decision"] == "revert" and not t.on_grace


@pytest.mark.parametrize("revert_ages, revived_in_era_2", [(False, [1]), (True, [0])])
def test_revert_ages_revives_a_reverted_revive_again(tmp_path, tiny_data, monkeypatch,
                                                      revert_ages, revived_in_era_2):
    # 4 branches, none dead (threshold 0); the keep rule answers keep, revert, keep, keep.
    # era 0: all revived, ages 0 0 0 0.  era 1: all age to 1, the oldest (lowest index) is
    # branch 0: ages 0 1 1 1; reverted.  The release leaves them: era 2 ages to 1 2 2 2 and
    # revives branch 1.  With revert_ages they go back to the kept weights' 1 1 1 1: era 2
    # ages to 2 2 2 2 and revives branch 0 again (0 2 2 2), so era 3 revives branch 1.
    answers = iter([True, False, True, True])
    monkeypatch.setattr(trainer, "keep_era", lambda iou, kept_iou, tolerance: next(answers))
    t = tiny_trainer(tmp_path, tiny_data, eras=4, dead_threshold=0.0, revert_ages=revert_ages)
    for _ in range(4):
        t.run_era()
    assert [r["decision"] for r in t.history] == ["keep", "revert", "keep", "keep"]
    assert t.history[1]["revived"] == [0]
    assert t.history[1]["ages"] == ([1, 1, 1, 1] if revert_ages else [0, 1, 1, 1])
    assert t.history[2]["revived"] == revived_in_era_2
    assert t.history[3]["ages"] == ([1, 0, 3, 3] if revert_ages else [2, 1, 0, 3])


def test_era_learning_rate_falls_on_a_half_cosine_to_the_floor():
    lr = trainer.era_learning_rate
    assert lr(0, 5, 1e-3, 0.1) == pytest.approx(1e-3)  # the era's first step: lr
    assert lr(2, 5, 1e-3, 0.1) == pytest.approx(0.55e-3)  # midway: (1 + 0.1) / 2 * lr
    assert lr(4, 5, 1e-3, 0.1) == pytest.approx(0.1e-3)  # the last step: floor * lr
    assert lr(1, 5, 1e-3, 0.1) == pytest.approx(1e-3 * (0.1 + 0.9 * (1 + 0.5 ** 0.5) / 2))
    assert all(lr(k, 5, 1e-3, 1.0) == pytest.approx(1e-3) for k in range(5))  # floor 1: constant


def test_restart_moments_sets_m_to_g_and_v_to_g_squared_which_the_next_step_keeps():
    w = torch.nn.Parameter(torch.zeros(2, 3))
    optimizer = trainer.new_optimizer(torch.nn.ParameterList([w]), 1e-3)
    trainer.restart_moments(optimizer, [(w, 1)])  # no moments yet: nothing to restart
    assert optimizer.state.get(w) is None or not optimizer.state[w]
    w.grad = torch.tensor([[1.0, 2.0, 3.0], [4.0, -2.0, 0.5]])
    optimizer.step()  # m = 0.1 g, v = 0.001 g^2
    w.grad = torch.tensor([[1.0, 1.0, 1.0], [2.0, -1.0, 4.0]])
    trainer.restart_moments(optimizer, [(w, 1)])
    m, v = optimizer.state[w]["exp_avg"], optimizer.state[w]["exp_avg_sq"]
    assert torch.equal(m[1], torch.tensor([2.0, -1.0, 4.0]))
    assert torch.equal(v[1], torch.tensor([4.0, 1.0, 16.0]))
    assert torch.allclose(m[0], torch.tensor([0.1, 0.2, 0.3]))  # row 0 keeps its moments
    optimizer.step()  # beta m + (1 - beta) g = g when m = g
    assert torch.allclose(m[1], torch.tensor([2.0, -1.0, 4.0]))
    assert torch.allclose(v[1], torch.tensor([4.0, 1.0, 16.0]))
    assert torch.allclose(m[0], torch.tensor([0.19, 0.28, 0.37]))  # 0.9 * 0.1 g_1 + 0.1 g_2


def test_keep_adam_keeps_one_adam_and_restarts_only_the_revived_branches_moments(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, keep_adam=True, iters_per_era=1, eras=2, dead_threshold=0.0)
    t.run_era()  # era 1: a new Adam, one step
    optimizer = t.optimizer
    t.run_era()  # era 2: revives the oldest only (none is dead below 0), one step, the same Adam
    assert t.optimizer is optimizer
    revived = t.history[1]["revived"]
    assert revived and len(revived) < t.cfg.branches
    assert all(int(s["step"]) == 2 for s in optimizer.state.values())
    restarted = {i: t.model.branch_entries(i) for i in range(t.cfg.branches)}
    for i, entries in restarted.items():
        for w, index in entries:
            m, v = optimizer.state[w]["exp_avg"][index], optimizer.state[w]["exp_avg_sq"][index]
            if i in revived:  # m = g, v = g^2 after the restart and the step
                assert torch.allclose(m * m, v, rtol=1e-5, atol=1e-20)
            elif m.abs().max() > 0:  # two gradients in the moments: m^2 != v
                assert not torch.allclose(m * m, v, rtol=1e-3, atol=1e-20)


def test_keep_adam_restores_the_kept_eras_moments_on_every_revert(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, keep_adam=True, eras=4)
    t.run_era()
    kept = t.optimizer.state_dict()
    kept = {k: {n: x.clone() for n, x in s.items()} for k, s in kept["state"].items()}
    t.kept_iou = 1.0  # no era can beat a perfect reconstruction
    for era in (1, 2):  # reverted twice: the second revert must find the moments untouched
        t.run_era()
        assert t.history[era]["decision"] == "revert"
        state = t.optimizer.state_dict()["state"]
        for k, s in kept.items():
            for n, x in s.items():
                assert torch.equal(state[k][n], x), (era, k, n)
    fresh = tiny_trainer(tmp_path / "fresh", tiny_data, eras=4)
    fresh.run_era()
    assert fresh.optimizer is None  # without keep_adam: a fresh Adam per era, none kept


def test_era_learning_rate_ramps_up_over_the_warmup_steps():
    lr = trainer.era_learning_rate
    # W = 4, constant lr 1: (k + 1) / 4 for k = 0..3, then 1
    assert [lr(k, 10, 1.0, 1.0, 4) for k in range(6)] == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0])
    # with the half cosine of M = 3 steps to the floor 0.5: (1, 0.75, 0.5) times (1/2, 1, 1)
    assert [lr(k, 3, 1.0, 0.5, 2) for k in range(3)] == pytest.approx([0.5, 0.75, 0.5])
    assert lr(0, 3, 1.0, 1.0, 0) == 1.0  # W = 0: no ramp


def test_the_era_schedule_sets_the_optimizer_lr_and_a_floor_of_1_keeps_it_constant(
        tmp_path, tiny_data, monkeypatch):
    seen, original = [], torch.optim.Adam.step
    def spy(self, *a, **kw):
        seen.append(self.param_groups[0]["lr"])
        return original(self, *a, **kw)
    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    tiny_trainer(tmp_path / "a", tiny_data, iters_per_era=3, era_lr_floor=0.5).run_era()
    tiny_trainer(tmp_path / "b", tiny_data, iters_per_era=3).run_era()
    tiny_trainer(tmp_path / "c", tiny_data, iters_per_era=3, era_lr_warmup=2).run_era()
    assert seen[:3] == pytest.approx([1e-3, 0.75e-3, 0.5e-3]) and seen[3:6] == pytest.approx([1e-3] * 3)
    assert seen[6:] == pytest.approx([0.5e-3, 1e-3, 1e-3])  # the ramp over the era's first W = 2 steps
    with pytest.raises(ValueError, match="--era-lr-floor"):
        TrainConfig(era_lr_floor=0.0).validate()
    with pytest.raises(ValueError, match="--era-lr-warmup"):
        TrainConfig(era_lr_warmup=-1).validate()


def test_the_weight_average_follows_its_recursion_worked_out_by_hand():
    w = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        w.weight.fill_(0.0)
    average = trainer.WeightAverage(w, decay=0.75)  # a_0 = w_0 = 0
    for value in (1.0, 2.0):  # a_1 = 0.75 * 0 + 0.25 * 1 = 0.25; a_2 = 0.75 * 0.25 + 0.25 * 2 = 0.6875
        with torch.no_grad():
            w.weight.fill_(value)
        average.update()
    assert w.weight.item() == 2.0  # updating the average leaves the weights alone
    average.load_into_model()
    assert w.weight.item() == 0.6875


def test_an_era_with_weight_average_ends_on_the_average_of_its_steps(tmp_path, tiny_data, monkeypatch):
    seen, original = [], torch.optim.Adam.step
    def spy(self, *a, **kw):  # the weights before the era's first step, then after every step
        params = [p for group in self.param_groups for p in group["params"]]
        if not seen:
            seen.append([p.detach().clone() for p in params])
        result = original(self, *a, **kw)
        seen.append([p.detach().clone() for p in params])
        return result
    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    t = tiny_trainer(tmp_path, tiny_data, iters_per_era=3, weight_average=0.6)
    t.run_era()
    average = seen[0]
    for after_step in seen[1:]:  # a_k = 0.6 a_{k-1} + 0.4 w_k
        average = [0.6 * a + 0.4 * w for a, w in zip(average, after_step)]
    ended = list(t.model.parameters())
    assert len(seen) == 4 and t.history[-1]["decision"] == "keep"
    assert all(torch.allclose(e, a, atol=1e-6) for e, a in zip(ended, average))
    assert not all(torch.equal(e, w) for e, w in zip(ended, seen[-1]))  # not the last step's weights
    kept = [t.kept_state[name] for name, _ in t.model.named_parameters()]
    assert all(torch.equal(k, e) for k, e in zip(kept, ended))  # the average is what the era kept


class FixedOccupancy(torch.nn.Module):
    """Stands in for DAENet in `measure`: O_max(p) is the point's x + 0.5 and P_i is the shape's
    first voxel, so the IoU and the existence rates can be worked out by hand."""

    def forward(self, voxels, points):
        o_max = points[..., 0] + 0.5  # (B, P)
        existence = voxels[:, :1, 0, 0].expand(-1, 2)  # (B, 2)
        return SimpleNamespace(o_max=o_max, existence=existence)


def test_measure_scores_the_reconstruction_iou_and_the_existence_rates():
    # shape 0: O_max = 0.2, 0.6, 0.9 (pred out, in, in) against V[p] = 1, 1, 0 -> IoU 1/3;
    # shape 1: O_max = 0.6, 0.6, 0.2 against 1, 1, 0 -> IoU 1; P_i: 1 for shape 0, 0 for 1.
    points = torch.zeros(2, 3, 3)
    points[0, :, 0] = torch.tensor([0.2, 0.6, 0.9]) - 0.5
    points[1, :, 0] = torch.tensor([0.6, 0.6, 0.2]) - 0.5
    values = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    voxels = torch.zeros(2, 2, 2, 2)
    voxels[0] = 1.0
    iou, rate = trainer.measure(FixedOccupancy(), voxels, points, values, n_points=3)
    assert iou == pytest.approx((1 / 3 + 1) / 2)
    assert rate.tolist() == [0.5, 0.5]
    iou2, _ = trainer.measure(FixedOccupancy(), voxels, points, values, n_points=2)  # first 2 points
    assert iou2 == pytest.approx((1 / 2 + 1) / 2)


def test_measure_does_not_depend_on_how_many_shapes_a_batch_holds(tiny_data):
    train, _ = tiny_data
    torch.manual_seed(0)
    model = trainer.build_model(TrainConfig(**TINY, voxel_resolution=train.voxels.shape[-1]))
    with torch.no_grad():  # parts present and templates wide, so that some O_max pass 0.5
        model.encoder.existence_head.bias += 8.0
        model.branches.template.biases[-1] += 3.0
    args = (model, train.voxels, train.points, train.values, 128)
    reference = trainer.measure(*args, batch_size=len(train.voxels))
    assert 0.05 < reference[0] < 0.95  # a score the batching could change
    for batch_size in (1, 3, None):
        iou, rate = trainer.measure(*args, batch_size=batch_size)
        assert iou == pytest.approx(reference[0], abs=1e-6)
        assert torch.allclose(rate, reference[1], atol=1e-6)


def test_the_progress_line_says_what_the_era_did_and_how_long_is_left():
    """One line per era: era, step, the losses, the IoU and decision, alive and revived
    branches, the time so far and the estimate left; a late-era setting only when it is on."""
    r = {"era": 2, "step": 3000, "iou": 0.8304, "decision": "revert", "alive": 11,
         "revived": [1, 8], "gamma": 0.02, "existence_temperature": 0.25,
         "template_temperature": 1.0, "inside_clamp": None, "sample_resolution": 16,
         "losses": {"loss": 0.04201, "recon_sum": 0.03471, "recon_max": 0.06312,
                    "deform": 0.000091, "sparse": -0.1784}}
    plain = TrainConfig(eras=11, branches=12, late_gamma_from_era=0,
                        existence_temperature_from_era=0, inside_clamp_from_era=0)
    line = trainer.era_line(r, plain, "held-out", elapsed=120.0, left=318.0)
    assert line == ("era 3/11 step 3000 | loss 0.0420 sum 0.0347 max 0.0631 deform 0.00009 "
                    "sparse -0.178 | IoU 0.830 revert | alive 11/12 revived [1, 8] | "
                    "2.0 min, ~5.3 min left")
    late = TrainConfig(eras=11, branches=12)  # the chair's own late eras, as the main job prints
    line = trainer.era_line({**r, "test_miou": 0.63}, late, "held-out", 120.0, 318.0)
    assert "revert (gamma 0.02) (T 0.25) (inside clamp off) | test mIoU 0.630 (held-out) |" in line
    assert "T_G" not in line and "^3 points" not in line


def test_era_start_ages_and_revives(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data)
    t.run_era()
    assert t.history[0]["revived"] == [0, 1, 2, 3] and t.ages == [0, 0, 0, 0]
    # pretend branch 3 died and branch 1 is the oldest
    t.ages, t.existence_rate = [2, 6, 1, 3], torch.tensor([0.9, 0.8, 0.7, 0.01])
    t.kept_iou = 0.0  # so the era is kept whatever it scores
    t.run_era()
    r = t.history[1]
    assert r["revived"] == [1, 3] and r["dead"] == [3]
    assert t.ages == [3, 0, 2, 0]  # revived branches reset, the others aged by one


def test_revert_restores_exactly_the_kept_weights(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data)
    t.run_era()
    kept = {k: v.clone() for k, v in t.model.state_dict().items()}
    t.kept_iou = 1.0  # no era can beat a perfect reconstruction: the next one is reverted
    t.run_era()
    assert t.history[1]["decision"] == "revert"
    for k, v in t.model.state_dict().items():
        assert torch.equal(v, kept[k]), k


def test_without_revive_nothing_is_revived_or_reverted(tmp_path, tiny_data):
    t = tiny_trainer(tmp_path, tiny_data, revive=False, eras=3)
    t.kept_iou = 1.0
    for _ in range(3):
        t.run_era()
    assert all(r["revived"] == [] and r["decision"] == "keep" for r in t.history)


def test_main_writes_the_run_folder_and_resumes(tmp_path, capsys):
    args = ["--eras", "2", "--iters-per-era", "2", "--n-train", "8", "--n-test", "4",
            "--branches", "4", "--hidden", "8", "--encoder-width", "2", "--batch-size", "4",
            "--points-per-shape", "64", "--iou-points-per-shape", "128",
            "--out", str(tmp_path), "--device", "cpu"]
    assert trainer.main(args) == 0
    out = capsys.readouterr().out
    assert "era 2/2" in out and "test mIoU" in out and "held-out" in out
    for name in ("checkpoint.pt", "history.json", "config.json", "metrics.json",
                 "figures/segmentation.png", "figures/templates.png", "figures/curves.png"):
        assert os.path.isfile(tmp_path / name), name
    with open(tmp_path / "history.json") as f:
        assert len(json.load(f)) == 2
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert 0.0 <= metrics["miou"] <= 1.0 and metrics["protocol"] == "held-out"
    assert trainer.main(args[:1] + ["3"] + args[2:] + ["--resume"]) == 0
    assert "resuming" in capsys.readouterr().out
    with open(tmp_path / "history.json") as f:
        history = json.load(f)
    assert [r["era"] for r in history] == [0, 1, 2]
    # evaluate.py scores the run's test split from its checkpoint
    assert evaluate.main(["--checkpoint", str(tmp_path / "checkpoint.pt"),
                          "--json", str(tmp_path / "eval.json"),
                          "--figures", str(tmp_path / "redrawn")]) == 0
    assert os.path.isfile(tmp_path / "redrawn" / "clusters.png")
    result = json.loads((tmp_path / "eval.json").read_text())
    assert {"miou", "per_part_iou", "mapping", "n_shapes"} <= set(result)
    assert result["n_shapes"] == 4 and len(result["mapping"]) == 4
    assert 0.0 <= result["miou"] <= 1.0


def test_transductive_trains_on_the_test_shapes_too_and_says_so(tmp_path, tiny_data, capsys):
    """The paper's protocol: the test shapes join training (occupancies only), and every
    printed and written score names the protocol."""
    train, test = tiny_data
    held_out = trainer.training_tensors(TrainConfig(**TINY, device="cpu"), train, test)
    both = trainer.training_tensors(TrainConfig(**TINY, device="cpu", transductive=True), train, test)
    assert len(held_out[0]) == len(train) and len(both[0]) == len(train) + len(test)
    assert torch.equal(both[0][len(train):], test.voxels) and torch.equal(both[2][:len(train)], train.values)
    assert trainer.main(tiny_args(tmp_path, n_train=8, n_test=4) + ["--transductive"]) == 0
    out = capsys.readouterr().out
    assert "12 training shapes (8 + the test shapes, unlabelled), 4 test shapes (transductive)" in out
    assert "held-out" not in out and "test mIoU (transductive, 4 shapes)" in out
    assert json.loads((tmp_path / "metrics.json").read_text())["protocol"] == "transductive"


def test_a_second_run_never_replaces_the_first_unless_asked(tmp_path, capsys):
    args = tiny_args(tmp_path)
    assert trainer.main(args) == 0
    first = (tmp_path / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert trainer.main(args + ["--seed", "1"]) == 2  # same folder, no --resume: refused
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resume" in err and "--overwrite" in err, err
    assert (tmp_path / "checkpoint.pt").read_bytes() == first  # nothing was touched
    assert trainer.main(args + ["--seed", "1", "--overwrite"]) == 0
    assert (tmp_path / "checkpoint.pt").read_bytes() != first
    assert json.loads((tmp_path / "config.json").read_text())["seed"] == 1


def test_the_time_budget_stops_at_an_era_boundary_and_says_which(tmp_path, tiny_data, capsys):
    t = tiny_trainer(tmp_path, tiny_data, eras=3, minutes=1e-6)  # any era passes this budget
    t.fit()
    out = capsys.readouterr().out
    assert t.era == 1 and len(t.history) == 1  # the first era always runs
    assert "era 1/3" in out and "stopping after era 1: another era would pass" in out


def test_the_time_budget_counts_from_the_given_start(tmp_path, tiny_data, capsys):
    started = time.time() - 60  # a minute went into, say, making the data
    t = tiny_trainer(tmp_path / "late", tiny_data, eras=3, minutes=1)
    t.fit(started=started)
    assert t.era == 1 and "stopping after era 1" in capsys.readouterr().out
    t = tiny_trainer(tmp_path / "now", tiny_data, eras=3, minutes=1)
    t.fit()  # counted from now, three tiny eras fit in a minute
    assert t.era == 3


def test_evaluate_cli_rejects_missing_and_broken_checkpoints(tmp_path, capsys):
    assert evaluate.main(["--checkpoint", str(tmp_path / "none.pt")]) == 2
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert evaluate.main(["--checkpoint", str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint at" in err and "not a readable DAE-Net checkpoint" in err


@pytest.mark.parametrize("args, message", [
    (["--branches", "0"], "branches"),
    (["--category", "spaceship"], "unknown toy category"),
    (["--toy-cells", "mean"], "--toy-cells must be one of ['max', 'centre', 'fraction', 'grown']"),
    (["--sparsity", "square"], "--sparsity must be one of ['paper', 'linear']"),
    (["--era-lr-floor", "1.5"], "--era-lr-floor must be in (0, 1]"),
    (["--weight-average", "1"], "--weight-average must be in [0, 1)"),
    (["--weight-average", "-0.5"], "--weight-average must be in [0, 1)"),
    (["--fine-from-era", "2", "--fine-resolution", "16"], "--fine-resolution must be finer than --sample-resolution 16"),
    (["--fine-resolution", "48"], "--fine-resolution must be 16, 32 or 64"),
    (["--fine-from-era", "-1"], "--fine-from-era must be >= 0"),
    (["--late-gamma-from-era", "-1"], "--late-gamma-from-era must be >= 0"),
    (["--late-gamma", "-0.01"], "--late-gamma must be a finite number >= 0"),
    (["--late-gamma", "nan"], "--late-gamma must be a finite number >= 0"),
])
def test_bad_options_exit_with_status_2(capsys, args, message):
    with pytest.raises(SystemExit) as e:
        trainer.main(args)
    assert e.value.code == 2 and message in capsys.readouterr().err


SAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared",
                      "data", "samplechair", "samplechair_vox.hdf5")


@pytest.mark.skipif(not os.path.isfile(SAMPLE), reason="../shared/data/samplechair is absent")
def test_main_trains_on_the_paper_sample_chairs(tmp_path, capsys):
    pytest.importorskip("h5py")
    args = ["--data", SAMPLE, "--test-data", SAMPLE, "--eras", "2", "--iters-per-era", "2",
            "--branches", "4", "--hidden", "8", "--encoder-width", "2", "--batch-size", "2",
            "--points-per-shape", "64", "--out", str(tmp_path), "--device", "cpu"]
    assert trainer.main(args) == 0
    out = capsys.readouterr().out
    assert "3 training shapes" in out and "reconstruction only" in out
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["n_shapes"] == 3 and 0.0 <= metrics["recon_iou"] <= 1.0
    assert evaluate.main(["--checkpoint", str(tmp_path / "checkpoint.pt"), "--data", SAMPLE]) == 0


@pytest.mark.skipif(not os.path.isfile(SAMPLE), reason="../shared/data/samplechair is absent")
def test_the_paper_files_train_coarse_to_fine_on_their_points_32(tmp_path):
    pytest.importorskip("h5py")
    cfg = TrainConfig(**{**TINY, "batch_size": 2}, data=SAMPLE, fine_from_era=2, out=str(tmp_path),
                      device="cpu")
    t = Trainer(cfg, *trainer.load_data(cfg))
    t.fit()
    assert [r["sample_resolution"] for r in t.history] == [16, 32]
    assert on_grid(t.fine_tensors[1], 32) and not on_grid(t.fine_tensors[1], 16)  # points_32
    assert torch.equal(t.fine_tensors[0], t.tensors[0])


def test_paper_flag_sets_the_papers_settings():
    cfg, _ = config.parse_args(["--paper", "--gamma", "0.01", "--device", "cpu"])
    assert (cfg.branches, cfg.eras, cfg.iters_per_era, cfg.lr, cfg.voxel_resolution) == \
        (16, 32, 125_000, 2e-4, 64)
    assert cfg.gamma == 0.01 and cfg.outside_clamp == 0.1
    cfg, _ = config.parse_args(["--paper", "--branches", "8", "--device", "cpu"])
    assert cfg.branches == 8 and cfg.eras == 32  # explicit options still win


@pytest.mark.parametrize("bf16", [False, True])
def test_bf16_runs_the_forward_pass_in_bfloat16_and_keeps_float32_weights(tmp_path, tiny_data, bf16):
    t = tiny_trainer(tmp_path, tiny_data, bf16=bf16)
    V, p, _ = trainer.sample_batch(*t.tensors, 2, 16, torch.Generator().manual_seed(0))
    with trainer.step_precision(t.cfg):
        out = t.model(V, p)
    assert out.o_sum.dtype == (torch.bfloat16 if bf16 else torch.float32)
    record = t.run_era()
    assert all(v.dtype == torch.float32 for v in t.model.state_dict().values() if v.is_floating_point())
    assert all(torch.isfinite(torch.tensor(v)) for v in record["losses"].values())


def test_native_bf16_is_read_from_the_cpu_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f\n")
    assert not config.cpu_has_native_bf16(str(cpuinfo))
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\n")
    assert config.cpu_has_native_bf16(str(cpuinfo))
    assert not config.cpu_has_native_bf16(str(tmp_path / "absent"))


def test_query_jitter_moves_each_point_within_its_own_cell_and_keeps_its_target():
    # four shapes of 3 query points at the centres of 1/4-wide cells (R = 4)
    R = 4
    centres = (torch.randint(R, (4, 3, 3), generator=torch.Generator().manual_seed(1)) + 0.5) / R - 0.5
    values = torch.tensor([[1.0, 0.0, 1.0]] * 4)
    voxels = torch.zeros(4, R, R, R)
    at_centres = trainer.sample_batch(voxels, centres, values, 8, 5, torch.Generator().manual_seed(0))
    jittered = trainer.sample_batch(voxels, centres, values, 8, 5, torch.Generator().manual_seed(0),
                                    cell_size=1.0 / R)
    moved = jittered[1] - at_centres[1]  # the same shapes and points were drawn: only the jitter differs
    assert torch.equal(jittered[2], at_centres[2]) and torch.equal(jittered[0], at_centres[0])
    assert moved.abs().max() <= 0.5 / R and moved.abs().min() > 0  # inside the cell, and moved
    assert moved.abs().mean() > 0.2 / R  # spread over the cell (uniform: mean 1/4 of the cell)
    cfg = TrainConfig(sample_resolution=16)
    assert cfg.query_cell_size() == 0.0  # off: every point at its cell centre, as before
    cfg.query_jitter = True
    assert cfg.query_cell_size() == 1 / 16


def on_grid(points: torch.Tensor, R: int) -> bool:
    """Whether every point is the centre of a cell of the R^3 grid over [-0.5, 0.5]^3."""
    index = (points + 0.5) * R - 0.5
    return bool(torch.allclose(index, index.round(), atol=1e-4))


def test_fine_eras_train_on_the_fine_grid_and_rescore_the_kept_era_there(tmp_path):
    cfg = TrainConfig(**{**TINY, "eras": 3}, fine_from_era=2, out=str(tmp_path), device="cpu")
    t = Trainer(cfg, *trainer.load_data(cfg))
    assert [cfg.is_fine_era(e) for e in range(3)] == [False, True, True]
    t.run_era()
    assert t.fine_tensors is None and t.history[0]["sample_resolution"] == 16
    t.kept_iou = 0.123  # stands for the kept era's IoU on the coarse points (a tiny run's is 0)
    tensors, R = t.era_tensors()  # era 2's: made now, and the kept era scored on them
    assert R == 32 and t.kept_iou_resolution == 32
    V, p, values = tensors
    assert torch.equal(V, t.tensors[0])  # the same shapes and voxels V ...
    assert on_grid(p, 32) and not on_grid(p, 16)  # ... queried at the 32^3 cell centres
    rescored, _ = trainer.measure(t.model, *tensors, cfg.iou_points_per_shape)
    assert t.kept_iou == rescored != 0.123
    assert t.era_tensors()[0] is tensors and t.kept_iou == rescored  # once only
    t.run_era()
    t.run_era()
    assert [r["sample_resolution"] for r in t.history] == [16, 32, 32]
    assert [r["rescored_kept_iou"] for r in t.history] == [None, rescored, None]
    assert t.state()["kept_iou_resolution"] == 32


def test_a_fine_run_resumes_on_the_fine_grid(tmp_path, capsys):
    args = tiny_args(tmp_path, eras=2, fine_from_era=2)
    assert trainer.main(args) == 0
    assert "(32^3 points)" in capsys.readouterr().out
    again = Trainer(TrainConfig(**{**TINY, "eras": 3}, fine_from_era=2, out=str(tmp_path), device="cpu"),
                    *trainer.load_data(TrainConfig(**TINY)))
    again.resume(str(tmp_path / "checkpoint.pt"))
    assert again.kept_iou_resolution == 32 and again.fine_tensors is None
    iou = again.kept_iou
    again.era_tensors()  # the kept IoU is of the fine grid's points already: not measured again
    assert again.kept_iou == iou


def test_late_gamma_takes_over_from_its_era_on():
    cfg = TrainConfig(gamma=0.002, late_gamma=0.01, late_gamma_from_era=3)
    assert [cfg.era_gamma(e) for e in range(4)] == [0.002, 0.002, 0.01, 0.01]  # eras 1-2, then 3-4
    never = TrainConfig(gamma=0.002, late_gamma_from_era=0)
    assert [never.era_gamma(e) for e in range(12)] == [0.002] * 12  # 0 = never


def test_each_toy_category_chooses_its_own_late_gamma():
    """Section 3.2: gamma is chosen per category. The chair's own choice: 0.02 from era 9 on;
    the table, the lamp and the paper's data keep one gamma; a value given always wins."""
    def gammas(cfg):
        return [cfg.era_gamma(e) for e in (0, 7, 8, 10)]  # eras 1, 8, 9 and 11
    assert gammas(TrainConfig()) == gammas(TrainConfig(category="chair")) == [0.002, 0.002, 0.02, 0.02]
    for other in [TrainConfig(category="table"), TrainConfig(category="lamp"),
                  TrainConfig(data=__file__)]:  # data: the paper's files, whatever the category
        assert (other.late_gamma_from_era, other.late_gamma) == (0, config.LATE_GAMMA)
        assert gammas(other) == [0.002] * 4
    assert gammas(TrainConfig(late_gamma_from_era=0)) == [0.002] * 4
    assert gammas(TrainConfig(category="table", late_gamma_from_era=9)) == [0.002, 0.002, 0.01, 0.01]
    # the command line: the same choices, and an option given wins over the category's
    assert gammas(config.parse_args([])[0]) == [0.002, 0.002, 0.02, 0.02]
    assert gammas(config.parse_args(["--category", "table"])[0]) == [0.002] * 4
    assert gammas(config.parse_args(["--late-gamma-from-era", "0"])[0]) == [0.002] * 4
    assert gammas(config.parse_args(["--late-gamma", "0.05"])[0]) == [0.002, 0.002, 0.05, 0.05]
    assert gammas(config.parse_args(["--category", "lamp", "--late-gamma-from-era", "8"])[0]) == \
        [0.002, 0.01, 0.01, 0.01]


def test_only_the_table_trains_on_half_the_batch_with_twice_the_steps():
    """The table's own choice (config.CATEGORY_SETTINGS): 8 shapes a step and 2,000 steps an
    era; the chair, the lamp and the paper's data keep 16 and 1,000; a value given always wins."""
    def batch(cfg):
        return cfg.batch_size, cfg.iters_per_era
    assert batch(TrainConfig(category="table")) == batch(config.parse_args(["--category", "table"])[0]) == (8, 2000)
    for other in [TrainConfig(), TrainConfig(category="lamp"), TrainConfig(category="table", data=__file__),
                  config.parse_args([])[0], config.parse_args(["--category", "lamp"])[0]]:
        assert batch(other) == (16, 1000)
    assert batch(config.parse_args(["--category", "table", "--batch-size", "16"])[0]) == (16, 2000)
    assert batch(config.parse_args(["--category", "table", "--iters-per-era", "1000"])[0]) == (8, 1000)
    assert batch(config.parse_args(["--batch-size", "8", "--iters-per-era", "2000"])[0]) == (8, 2000)
    assert batch(config.parse_args(["--category", "table", "--paper"])[0]) == (16, 125_000)


def two_eras_each(tmp_path, tiny_data, settings: dict[str, dict]) -> list[tuple]:
    """(trainer, its weights after era 1) for two eras of a tiny run with each named setting."""
    runs = []
    for name, overrides in settings.items():
        t = tiny_trainer(tmp_path / name, tiny_data, seed=0, **overrides)
        t.run_era()
        first = {k: v.clone() for k, v in t.model.state_dict().items()}
        t.run_era()
        runs.append((t, first))
    return runs


def assert_era_1_same_then_apart(plain: tuple, changed: tuple) -> None:
    """Two `two_eras_each` runs whose settings differ from era 2 on: bit-identical weights and
    losses after era 1, other losses in era 2."""
    (a, a_first), (b, b_first) = plain, changed
    assert all(torch.equal(a_first[k], b_first[k]) for k in a_first)
    assert a.history[0]["losses"] == b.history[0]["losses"]
    assert a.history[1]["losses"]["loss"] != b.history[1]["losses"]["loss"]


def test_affine_only_eras_train_without_the_deformers_then_with_them(tmp_path, tiny_data):
    """--affine-only-eras 1: era 1 trains without D_i (dp = 0, so L_deform is 0 and D_i's
    weights stay as revive drew them), era 2 with them; the history says which."""
    t = tiny_trainer(tmp_path, tiny_data, seed=0, affine_only_eras=1, dead_threshold=0.0)
    deformer = lambda: {k: v.clone() for k, v in t.model.state_dict().items() if k.startswith("branches.deformer")}
    for era in range(2):
        t.start_era()
        drawn = deformer()
        losses = t.train_steps(t.era_tensors()[0], t.cfg.sample_resolution)
        moved = [k for k, v in deformer().items() if not torch.equal(v, drawn[k])]
        if era == 0:
            assert t.model.use_deform is False and losses["deform"] == 0.0 and moved == []
        else:
            assert t.model.use_deform is True and losses["deform"] > 0.0 and moved
        t.era += 1
    assert TrainConfig().era_deform(0) is True  # 0 = D_i from the start, the paper
    # the lamp's own choice (config.CATEGORY_SETTINGS): eras 1-3 without D_i; a value given wins
    assert [TrainConfig(category="lamp").era_deform(e) for e in range(4)] == [False, False, False, True]
    for other in [TrainConfig(), TrainConfig(category="table"), TrainConfig(category="lamp", data=__file__),
                  config.parse_args(["--category", "lamp", "--affine-only-eras", "0"])[0]]:
        assert other.affine_only_eras == 0
    assert config.parse_args(["--category", "lamp"])[0].affine_only_eras == 3
    assert config.parse_args(["--affine-only-eras", "2"])[0].affine_only_eras == 2
    assert [TrainConfig(affine_only_eras=2).era_deform(e) for e in range(4)] == [False, False, True, True]
    assert TrainConfig(deform=False).era_deform(5) is False
    with pytest.raises(ValueError, match="--affine-only-eras"):
        TrainConfig(affine_only_eras=-1).validate()


def test_each_era_record_says_whether_it_trained_with_the_deformers(tmp_path, tiny_data):
    (plain, _), (late, _) = two_eras_each(tmp_path, tiny_data, {
        "plain": dict(), "late": dict(affine_only_eras=1)})
    assert [r["deform"] for r in plain.history] == [True, True]
    assert [r["deform"] for r in late.history] == [False, True]
    assert late.history[0]["losses"]["deform"] == 0.0 < late.history[1]["losses"]["deform"]


def test_a_checkpoint_inside_the_affine_only_eras_loads_without_the_deformers(tmp_path, tiny_data):
    """load_checkpoint (so evaluate.py) switches D_i as the run's last era had it: off after
    era 1 of --affine-only-eras 2, on after era 3; the loaded model scores as the trainer's."""
    from checkpoints import load_checkpoint
    from evaluate import evaluate_model
    t = tiny_trainer(tmp_path, tiny_data, seed=0, affine_only_eras=2, eras=1)
    t.fit()
    model, _, _ = load_checkpoint(os.path.join(t.dir, "checkpoint.pt"))
    assert t.model.use_deform is False and model.use_deform is False
    assert evaluate_model(model, tiny_data[1]) == evaluate_model(t.model, tiny_data[1])
    t.cfg.eras = 3
    t.fit()
    assert load_checkpoint(os.path.join(t.dir, "checkpoint.pt"))[0].use_deform is True


def test_late_gamma_changes_training_from_its_era_on_only(tmp_path, tiny_data):
    """The same run with and without a late gamma: era 1 bit-identical, era 2 not (its
    L_sparse weighs 1000x more), and each era's history says which gamma it trained with."""
    (plain, plain_first), (late, late_first) = two_eras_each(tmp_path, tiny_data, {
        "plain": dict(late_gamma=2.0, late_gamma_from_era=0),
        "late": dict(late_gamma=2.0, late_gamma_from_era=2)})
    assert_era_1_same_then_apart((plain, plain_first), (late, late_first))
    assert not all(torch.equal(v, late.model.state_dict()[k]) for k, v in plain.model.state_dict().items())
    assert [r["gamma"] for r in plain.history] == [0.002, 0.002]
    assert [r["gamma"] for r in late.history] == [0.002, 2.0]


@pytest.mark.parametrize("name", ["existence_temperature", "template_temperature"])
def test_a_late_temperature_takes_over_from_its_era_on(name):
    """T of P_i (existence) and T_G of G_i (template): 1 before their era, theirs from it on."""
    era_value = lambda cfg, era: getattr(cfg, f"era_{name}")(era)
    cfg = TrainConfig(**{name: 0.5, f"{name}_from_era": 3})
    assert [era_value(cfg, e) for e in range(4)] == [1.0, 1.0, 0.5, 0.5]
    never = TrainConfig(**{f"{name}_from_era": 0})
    assert [era_value(never, e) for e in range(12)] == [1.0] * 12  # 0 = never
    for bad in ({name: 0.0}, {name: float("nan")}, {name: float("inf")}, {f"{name}_from_era": -1}):
        with pytest.raises(ValueError, match="--" + name.replace("_", "-")):
            TrainConfig(**bad).validate()


def test_each_toy_category_chooses_its_own_existence_temperature():
    """The chair's and the table's own choice (config.CATEGORY_SETTINGS): T = 0.25 from era 9
    on; the lamp and the paper's data keep the release's T = 1; a value given always wins."""
    def temperatures(cfg):
        return [cfg.era_existence_temperature(e) for e in (0, 7, 8, 10)]  # eras 1, 8, 9 and 11
    from_era_9 = [1.0, 1.0, 0.25, 0.25]
    assert temperatures(TrainConfig()) == temperatures(TrainConfig(category="chair")) == from_era_9
    assert temperatures(TrainConfig(category="table")) == from_era_9
    for other in [TrainConfig(category="lamp"),
                  TrainConfig(data=__file__)]:  # data: the paper's files, whatever the category
        assert other.existence_temperature_from_era == 0
        assert temperatures(other) == [1.0] * 4
    assert temperatures(TrainConfig(existence_temperature_from_era=0)) == [1.0] * 4
    assert temperatures(TrainConfig(category="table", existence_temperature_from_era=0)) == [1.0] * 4
    assert temperatures(TrainConfig(category="lamp", existence_temperature_from_era=9)) == from_era_9
    # the command line: the same choices, and an option given wins over the category's
    assert temperatures(config.parse_args([])[0]) == from_era_9
    assert temperatures(config.parse_args(["--category", "table"])[0]) == from_era_9
    assert temperatures(config.parse_args(["--category", "lamp"])[0]) == [1.0] * 4
    assert temperatures(config.parse_args(["--existence-temperature-from-era", "0"])[0]) == [1.0] * 4
    assert temperatures(config.parse_args(["--existence-temperature", "0.5"])[0]) == [1.0, 1.0, 0.5, 0.5]
    assert temperatures(config.parse_args(["--category", "table", "--existence-temperature-from-era",
                                           "8"])[0]) == [1.0, 0.25, 0.25, 0.25]


def test_existence_temperature_changes_training_from_its_era_on_only(tmp_path, tiny_data):
    """The same run with and without the late existence temperature: era 1 bit-identical, era
    2 not; each era's history says its T, and the kept weights carry the T they trained with."""
    sharp_from = lambda era: dict(existence_temperature=0.25, existence_temperature_from_era=era,
                                  dead_threshold=0.0)  # only the oldest revives
    (plain, plain_first), (sharp, sharp_first) = two_eras_each(tmp_path, tiny_data, {
        "plain": sharp_from(0), "sharp": sharp_from(2)})
    assert_era_1_same_then_apart((plain, plain_first), (sharp, sharp_first))
    assert [r["existence_temperature"] for r in plain.history] == [1.0, 1.0]
    assert [r["existence_temperature"] for r in sharp.history] == [1.0, 0.25]
    kept_t = torch.ones(sharp.cfg.branches)  # a revert restores era 1's
    if sharp.history[1]["decision"] == "keep":  # else 0.25, but 1 for the branches era 2 revived
        kept_t = torch.full((sharp.cfg.branches,), 0.25)
        kept_t[sharp.history[1]["revived"]] = 1.0
    assert sharp.history[1]["revived"]  # the oldest branch at least
    assert torch.equal(sharp.kept_state["encoder.existence_temperature"], kept_t)
    assert torch.equal(sharp.model.encoder.existence_temperature, kept_t)


def test_template_temperature_changes_training_from_its_era_on_only(tmp_path, tiny_data):
    """The same run with and without the late template temperature: era 1 bit-identical, era
    2 not; each era's history says its T_G, and the kept weights carry the T_G they trained with."""
    sharp_from = lambda era: dict(template_temperature=0.5, template_temperature_from_era=era)
    (plain, plain_first), (sharp, sharp_first) = two_eras_each(tmp_path, tiny_data, {
        "plain": sharp_from(0), "sharp": sharp_from(2)})
    assert_era_1_same_then_apart((plain, plain_first), (sharp, sharp_first))
    assert [r["template_temperature"] for r in plain.history] == [1.0, 1.0]
    assert [r["template_temperature"] for r in sharp.history] == [1.0, 0.5]
    kept = torch.tensor(0.5 if sharp.history[1]["decision"] == "keep" else 1.0)  # a revert: era 1's
    assert torch.equal(sharp.kept_state["branches.template_temperature"], kept)
    assert torch.equal(sharp.model.branches.template_temperature, kept)


def test_the_inside_clamp_takes_over_from_its_era_on_and_refuses_bad_values():
    """c of Eq. 2-3's inside points: None (the paper) before its era, c from it on, never at 0."""
    cfg = TrainConfig(inside_clamp=0.2, inside_clamp_from_era=3)
    assert [cfg.era_inside_clamp(e) for e in range(4)] == [None, None, 0.2, 0.2]
    never = TrainConfig(inside_clamp_from_era=0)
    assert [never.era_inside_clamp(e) for e in range(12)] == [None] * 12
    for bad in ({"inside_clamp": 0.0}, {"inside_clamp": 1.0}, {"inside_clamp": float("nan")},
                {"inside_clamp_from_era": -1}):
        with pytest.raises(ValueError, match="--inside-clamp"):
            TrainConfig(**bad).validate()


def test_only_the_chair_chooses_an_inside_clamp():
    """The chair's own choice (config.CATEGORY_SETTINGS): c = 0.1 from era 9 on; the table,
    the lamp and the paper's data keep the paper's squared error; a value given always wins."""
    def clamps(cfg):
        return [cfg.era_inside_clamp(e) for e in (0, 7, 8, 10)]  # eras 1, 8, 9 and 11
    chair = [None, None, 0.1, 0.1]
    assert clamps(TrainConfig()) == clamps(config.parse_args([])[0]) == chair
    for other in [TrainConfig(category="table"), TrainConfig(category="lamp"), TrainConfig(data=__file__),
                  config.parse_args(["--category", "lamp"])[0],
                  config.parse_args(["--inside-clamp-from-era", "0"])[0]]:
        assert clamps(other) == [None] * 4
    assert clamps(config.parse_args(["--category", "table", "--inside-clamp-from-era", "8",
                                     "--inside-clamp", "0.2"])[0]) == [None, 0.2, 0.2, 0.2]


def test_inside_clamp_changes_training_from_its_era_on_only(tmp_path, tiny_data):
    """The same run with and without the late inside clamp: era 1 bit-identical, era 2 not,
    and each era's history says which clamp it trained with."""
    clamp_from = lambda era: dict(inside_clamp=0.1, inside_clamp_from_era=era)
    plain, clamped = two_eras_each(tmp_path, tiny_data, {"plain": clamp_from(0), "clamped": clamp_from(2)})
    assert_era_1_same_then_apart(plain, clamped)
    assert [r["inside_clamp"] for r in plain[0].history] == [None, None]
    assert [r["inside_clamp"] for r in clamped[0].history] == [None, 0.1]
    # the clamp forgives inside points at 0.9 or more, so era 2's reconstruction terms fall
    assert clamped[0].history[1]["losses"]["recon_sum"] < plain[0].history[1]["losses"]["recon_sum"]


def test_the_eras_adam_updates_the_weights_as_a_plain_adam_does():
    """trainer.new_optimizer (Adam with foreach=True, faster on the CPU) against
    torch.optim.Adam's default per-tensor loop: the same weights to the bit after 5 steps."""
    from branches import DAENet
    weights = []
    for make in (lambda m: trainer.new_optimizer(m, 1e-3), lambda m: torch.optim.Adam(m.parameters(), lr=1e-3)):
        torch.manual_seed(0)
        model = DAENet(n_branches=3, resolution=16, encoder_width=2, hidden=8)
        optimizer = make(model)
        gen = torch.Generator().manual_seed(1)
        for _ in range(5):
            voxels = (torch.rand(2, 16, 16, 16, generator=gen) > 0.7).float()
            out = model(voxels, torch.rand(2, 32, 3, generator=gen) - 0.5)
            optimizer.zero_grad(set_to_none=True)
            out.o_sum.square().mean().backward()
            optimizer.step()
        weights.append([p.detach().clone() for p in model.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*weights))
    assert trainer.new_optimizer(model, 1e-3).defaults["foreach"] is True
