"""ablation.py: Table 2's variants (paper Section 4.2) are what their names say, all of them
train and evaluate, and the tables come out in the paper's layout."""
import json
import os
from dataclasses import replace

import pytest
import torch

import ablation
import config
import trainer
from ablation import VARIANTS, variant_config, variant_options
from branches import Branches, DAENet
from checkpoints import load_checkpoint
from config import TrainConfig, option
from encoder import EncoderOutput
from losses import ALPHA, BETA, total_loss
from sweep import Job, run_all
from test_model import perturb_, random_code  # the same helpers as the full model's tests
from toy_data import make_toy_set
from trainer import Trainer

N, H = 3, 8
TINY = dict(branches=4, hidden=8, encoder_width=2, batch_size=4, points_per_shape=64,
            iou_points_per_shape=128, n_train=8, n_test=4, iters_per_era=2, eras=2)
TINY_ARGS = [a for k, v in TINY.items() for a in (option(k), str(v))] + ["--no-figures"]


def changed(code: EncoderOutput, what: str, seed=2) -> EncoderOutput:
    g = torch.Generator().manual_seed(seed)
    value = getattr(code, what)
    return replace(code, **{what: value + 0.3 * torch.randn(value.shape, generator=g)})


# --- The model side: B has no A_i and a G_i conditioned on Z_i; T shares its templates ------

def test_base_model_ignores_A_i_and_conditions_G_i_on_Z_i():
    # Seeded: the templates start almost empty (G_i ~ 1e-4 at these points), so with some
    # draws of the unseeded init and points another Z_i moved G_i by less than the 1e-4
    # below (7 of 300 seeds); under seed 0 it moves G_i by 6.9e-4.
    torch.manual_seed(0)
    base, tae = Branches(N, H, affine=False, template_latent=True), Branches(N, H)
    perturb_(base), perturb_(tae)
    points, code = torch.rand(2, 9, 3) - 0.5, random_code(2)
    out = base(points, code, deform=False)
    assert torch.equal(out.p_local, points.unsqueeze(1).expand(2, N, 9, 3))  # p_i^local = p
    # B: another A_i changes nothing, another Z_i changes G_i
    assert torch.equal(base(points, changed(code, "affine"), deform=False).part_occupancy,
                       out.part_occupancy)
    assert not torch.allclose(base(points, changed(code, "latent"), deform=False).template_occupancy,
                              out.template_occupancy, atol=1e-4)
    # T (the same test the other way round): A_i matters, Z_i does not reach a shared template
    out = tae(points, code, deform=False)
    assert not torch.allclose(tae(points, changed(code, "affine"), deform=False).part_occupancy,
                              out.part_occupancy, atol=1e-4)
    assert torch.equal(tae(points, changed(code, "latent"), deform=False).part_occupancy,
                       out.part_occupancy)


def test_base_model_with_D_deforms_p_itself():
    br = Branches(N, H, affine=False, template_latent=True)
    perturb_(br)
    points, code = torch.rand(2, 7, 3) - 0.5, random_code(2)
    out = br(points, code, deform=True)
    # BD: dp_i = D_i(p, Z_i), then O_i = P_i G_i(p + dp_i, Z_i), with no A_i anywhere
    p = points.unsqueeze(0).expand(N, 2, 7, 3)  # (N, B, P, 3)
    dp = br.deform(p, code.latent)  # (N, B, P, 3)
    G = br.templates((p + dp).reshape(N, 14, 3), code.latent).view(N, 2, 7)
    assert out.offsets.abs().max() > 0
    assert torch.allclose(out.offsets, dp.transpose(0, 1))
    assert torch.allclose(out.part_occupancy, code.existence.unsqueeze(-1) * G.transpose(0, 1))
    assert torch.equal(br(points, changed(code, "affine")).part_occupancy, out.part_occupancy)


def test_templates_of_the_base_model_need_Z_i():
    model = DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=H, affine=False,
                   template_latent=True)
    grid = torch.rand(5, 3) - 0.5
    with pytest.raises(ValueError, match="conditioned on Z_i"):
        model.query_templates(grid)
    assert model.query_templates(grid, torch.rand(N, 4)).shape == (N, 5)


def test_revive_resets_the_base_templates_Z_i_weight_of_branch_i_only():
    model = DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=H, affine=False,
                   template_latent=True)
    perturb_(model)
    before = model.branches.template_latent.detach().clone()  # (N, Z, H)
    model.revive(1)
    after = model.branches.template_latent.detach()
    assert (after[1] == 0).all()  # TEMPLATE_LATENT_INIT
    assert torch.equal(after[[0, 2]], before[[0, 2]]) and not torch.equal(after[1], before[1])


def test_gradients_reach_every_parameter_of_the_base_model_but_A_i():
    torch.manual_seed(0)
    model = DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=H, affine=False,
                   template_latent=True)  # template_latent starts at 0: it must still learn
    out = model((torch.rand(2, 16, 16, 16) > 0.7).float(), torch.rand(2, 32, 3) - 0.5)
    loss, _ = total_loss(out.o_sum, out.o_max, (torch.rand(2, 32) > 0.5).float(), out.offsets,
                         out.existence, gamma=0.01)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"
    # the pose head's rows of A_i (entries 4..15 of each branch's 16) get none: A_i is unused
    rows = model.encoder.pose_head.weight.grad.view(N, 16, -1)
    assert rows[:, 4:].abs().max() == 0 and rows[:, :4].abs().sum() > 0


# --- The loss side: B_S has alpha = 0, B_M no L_recon^sum, F alone sets beta ----------------

def loss_inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g)
    return dict(o_sum=r(2, 5), o_max=r(2, 5), target=(r(2, 5) > 0.5).float(),
                offsets=r(2, N, 5, 3), existence=r(2, N))


def loss_of(cfg: TrainConfig, **inputs) -> torch.Tensor:
    return total_loss(**inputs, gamma=cfg.gamma, alpha=cfg.alpha, beta=cfg.beta,
                      sum_weight=cfg.sum_weight)[0]


def test_B_M_has_no_weight_on_L_recon_sum():
    x = loss_inputs()
    o_sum = x.pop("o_sum").requires_grad_()
    other = o_sum.detach() + 0.5
    for name in VARIANTS:
        cfg = variant_config(name)
        assert (cfg.sum_weight == 0) == name.startswith("B_M")
        loss = loss_of(cfg, o_sum=o_sum, **x)
        (grad,) = torch.autograd.grad(loss, o_sum)
        if name.startswith("B_M"):  # the loss, and its gradient, do not depend on O_sum
            assert torch.equal(loss, loss_of(cfg, o_sum=other, **x)) and (grad == 0).all()
        else:
            assert loss_of(cfg, o_sum=other, **x) != loss and grad.abs().sum() > 0


def test_B_S_has_alpha_0():
    x = loss_inputs()
    o_max = x.pop("o_max")
    for name in VARIANTS:
        cfg = variant_config(name)
        assert cfg.alpha == (0.0 if name.startswith("B_S") else ALPHA)
        same = torch.equal(loss_of(cfg, o_max=o_max, **x), loss_of(cfg, o_max=o_max + 0.5, **x))
        assert same == name.startswith("B_S")


def test_F_alone_sets_beta_and_the_sparsity_loss_is_on_everywhere():
    for name in VARIANTS:
        cfg, given = variant_config(name), variant_config(name, beta=50.0, gamma=0.01)
        has_f = "F" in name
        assert cfg.beta == (BETA if has_f else 0.0) and given.beta == (50.0 if has_f else 0.0)
        assert cfg.gamma > 0 and given.gamma == 0.01


def test_names_are_their_switches_and_TDFR_is_the_default():
    assert list(VARIANTS) == ["B_S", "B_M", "B", "BD", "BDF", "T", "TD", "TDF",
                              "B_SR", "B_MR", "BR", "BDR", "BDFR", "TR", "TDR", "TDFR"]
    for name in VARIANTS:
        cfg = variant_config(name)
        assert cfg.affine == name.startswith("T") and cfg.template_latent == name.startswith("B")
        assert cfg.deform == ("D" in name) and cfg.revive == name.endswith("R")
    assert variant_config("TDFR") == TrainConfig()
    with pytest.raises(ValueError, match="sets"):
        variant_config("T", deform=True)
    with pytest.raises(ValueError, match="unknown variant"):
        variant_config("TX")


@pytest.mark.parametrize("name", list(VARIANTS))
def test_the_command_line_of_a_variant_is_its_config(name):
    assert config.parse_args(variant_options(name))[0] == variant_config(name)


# --- R: the training scheme, or one plain run ------------------------------------------------

@pytest.fixture(scope="module")
def tiny_data():
    train = make_toy_set("chair", "train", n_shapes=8, n_surface=64, base_resolution=32)
    test = make_toy_set("chair", "test", n_shapes=4, n_surface=64, base_resolution=32)
    return train, test


@pytest.mark.parametrize("revive", [False, True])
def test_without_R_nothing_is_revived_or_reverted(tmp_path, tiny_data, revive):
    cfg = TrainConfig(**{**TINY, "revive": revive}, out=str(tmp_path), device="cpu")
    t = Trainer(cfg, *tiny_data)
    t.run_era()
    # every branch dead and a kept IoU no era can beat: R would revive all and revert
    t.existence_rate, t.kept_iou = torch.zeros(4), 1.0
    record = t.run_era()
    if revive:
        assert record["revived"] == [0, 1, 2, 3] and record["decision"] == "revert"
    else:
        assert record["revived"] == [] and record["decision"] == "keep"
        assert all(r["revived"] == [] for r in t.history)


# --- All sixteen, end to end, through trainer.py's command line ------------------------------

@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_trains_evaluates_and_is_what_its_name_says(tmp_path, monkeypatch, name):
    weights = []  # the weights of Eq. 6 that every training step really used

    def spy(*args, **kw):
        weights.append((kw["alpha"], kw["beta"], kw["sum_weight"]))
        return total_loss(*args, **kw)

    monkeypatch.setattr(trainer, "total_loss", spy)
    out = str(tmp_path / name)
    assert trainer.main([*TINY_ARGS, "--category", "chair", *variant_options(name), "--out", out]) == 0
    wanted = variant_config(name)
    assert set(weights) == {(wanted.alpha, wanted.beta, wanted.sum_weight)}
    assert len(weights) == TINY["eras"] * TINY["iters_per_era"]
    with open(os.path.join(out, "metrics.json")) as f:
        assert 0 <= json.load(f)["miou"] <= 1
    with open(os.path.join(out, "history.json")) as f:
        history = json.load(f)
    assert len(history) == TINY["eras"]
    if name.endswith("R"):  # R: era 1 revives every branch
        assert history[0]["revived"] == [0, 1, 2, 3]
    else:  # no revive and no revert, ever
        assert all(r["revived"] == [] and r["decision"] == "keep" for r in history)
    model, cfg, _ = load_checkpoint(os.path.join(out, "checkpoint.pt"))
    assert cfg == replace(variant_config(name, **TINY, category="chair"), out=out, device="cpu",
                          figures=False)
    torch.manual_seed(0)
    voxels, points = (torch.rand(2, 16, 16, 16) > 0.6).float(), torch.rand(2, 32, 3) - 0.5
    with torch.no_grad():
        code = model.encoder(voxels)
        run = lambda c: model.branches(points, c, deform=model.use_deform)
        result = run(code)
        other_affine, other_latent = run(changed(code, "affine")), run(changed(code, "latent"))
    # B: p_local = p and A_i changes nothing; T: A_i places every part
    assert torch.equal(result.p_local, points.unsqueeze(1).expand(2, 4, 32, 3)) == (not cfg.affine)
    assert torch.equal(other_affine.part_occupancy, result.part_occupancy) == (not cfg.affine)
    # without D the offsets are exactly 0; with D they are not
    assert (result.offsets.abs().max() == 0) == (not cfg.deform)
    # Z_i reaches G_i in B (template_latent) or through D_i; in T without D it reaches nothing
    reaches = cfg.template_latent or cfg.deform
    assert torch.equal(other_latent.template_occupancy, result.template_occupancy) == (not reaches)


# --- The script: jobs, reuse, and the tables ---------------------------------------------------

def test_ablation_command_runs_a_variant_and_reuses_its_folder(tmp_path, capsys):
    argv = ["--variants", "B_M", "--categories", "chair", "--seeds", "0", "--minutes", "1",
            "--out", str(tmp_path), "--", *TINY_ARGS, "--threads", "1"]
    assert ablation.main(argv) == 0
    table = (tmp_path / "ablation.md").read_text()
    assert "| | B_M |" in table and "| **Mean** |" in table and "| chair |" in table
    with open(tmp_path / "B_M-chair-0" / "config.json") as f:
        saved = json.load(f)
    assert saved["sum_weight"] == 0 and not saved["affine"] and saved["minutes"] == 1.0
    assert (tmp_path / "ablation.csv").read_text().startswith("tag,category,seed,miou")
    capsys.readouterr()
    assert ablation.main(argv) == 0  # finished: read again, not trained again
    assert "started" not in capsys.readouterr().out
    # the same folder with another budget is refused, not silently reused
    assert ablation.main([*argv[:6], "--minutes", "2", *argv[8:]]) == 1
    assert "--minutes 1.0 there, 2.0 now" in capsys.readouterr().err


def test_options_the_variants_set_are_refused_after_the_separator(tmp_path):
    with pytest.raises(SystemExit, match="--no-deform"):
        ablation.main(["--variants", "T", "--out", str(tmp_path), "--", "--no-deform"])
    with pytest.raises(SystemExit, match="--minutes"):
        ablation.main(["--variants", "T", "--out", str(tmp_path), "--", "--minutes", "3"])
    with pytest.raises(SystemExit, match="one gamma throughout"):  # the gamma sweep's own rule
        ablation.main(["gamma", "--out", str(tmp_path), "--", "--late-gamma", "0.05"])


def fake_runs(root, rows):
    """Finished run folders holding only what sweep.read_one reads: (tag, category, seed, miou, alive)."""
    for tag, category, seed, miou, alive in rows:
        folder = root / Job(category, seed, tag).folder()
        folder.mkdir(parents=True)
        (folder / "metrics.json").write_text(json.dumps({"miou": miou, "protocol": "held-out"}))
        (folder / "history.json").write_text(json.dumps([{"step": 4, "alive": alive}]))


def test_table_in_the_papers_layout_by_hand(tmp_path):
    rows = [("TDFR", "chair", 0, 0.8, 4), ("TDFR", "chair", 1, 0.9, 4),
            ("TDFR", "table", 0, 0.6, 3), ("TDFR", "table", 1, 0.5, 3),
            ("B_S", "chair", 0, 0.4, 2), ("B_S", "chair", 1, 0.4, 2),
            ("B_S", "table", 0, 0.2, 2), ("B_S", "table", 1, 0.3, 2)]
    fake_runs(tmp_path, rows)
    jobs = [Job(c, s, v) for v, c, s, _, _ in rows]
    runs = run_all(jobs, str(tmp_path), [], parallel=1)
    lines = ablation.ablation_table(runs).splitlines()
    # columns in Table 2's order whatever the order of the runs; rows Mean, then categories
    assert lines[0] == "| | B_S | TDFR (full model) |"
    # TDFR: chair (80, 90) -> 85.0 ± 7.1; table (60, 50) -> 55.0 ± 7.1; the mean over the
    # categories per seed is (70, 70) -> 70.0 ± 0.0 (not the mean of the two spreads, 7.1).
    # B_S: chair 40.0 ± 0.0; table (20, 30) -> 25.0 ± 7.1; per seed (30, 35) -> 32.5 ± 3.5
    assert lines[2] == "| **Mean** | 32.5 ± 3.5 | 70.0 ± 0.0 |"
    assert lines[3] == "| chair | 40.0 ± 0.0 | 85.0 ± 7.1 |"
    assert lines[4] == "| table | 25.0 ± 7.1 | 55.0 ± 7.1 |"


def test_gamma_table_counts_the_parts_used_by_hand(tmp_path):
    tag = ablation.gamma_tag
    rows = [(tag("TDFR", 0.02), "mug", 0, 0.7, 2), (tag("TDFR", 0.02), "mug", 1, 0.8, 3),
            (tag("TDFR", 0.001), "mug", 0, 0.6, 6), (tag("TDFR", 0.001), "mug", 1, 0.6, 6)]
    fake_runs(tmp_path, rows)
    runs = run_all([Job(c, s, t) for t, c, s, _, _ in rows], str(tmp_path), [], parallel=1)
    lines = ablation.gamma_table(runs, [0.02, 0.001], "TDFR").splitlines()
    assert lines[0] == "| gamma | mug mIoU | mug parts |"
    assert lines[2] == "| 0.02 | 75.0 ± 7.1 | 2.5 ± 0.7 |"
    assert lines[3] == "| 0.001 | 60.0 ± 0.0 | 6.0 ± 0.0 |"
    extra = ablation.gamma_jobs("TDFR", [0.02], ["chair"], [0])[0].extra
    assert extra[-4:] == ("--late-gamma-from-era", "0", "--gamma", "0.02")  # one gamma throughout
    cfg, _ = config.parse_args(["--category", "chair", *extra])
    assert [cfg.era_gamma(e) for e in (0, 8, 10)] == [0.02] * 3  # not the chair's own late gamma
    path = ablation.gamma_plot(runs, [0.02, 0.001], "TDFR", str(tmp_path / "gamma.png"))
    assert os.path.getsize(path) > 0
