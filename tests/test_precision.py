"""precision.py: bfloat16 autocast's products on float32 kernels give bfloat16 autocast's
numbers, and nothing changes where they are not needed."""
import contextlib

import torch

import precision
import trainer
from config import TrainConfig
from precision import Float32Products, bf16_products_needed, step_products


def test_a_product_is_the_float32_product_of_the_bfloat16_values_rounded():
    gen = torch.Generator().manual_seed(0)
    a, b = (torch.randn(2, 5, 7, generator=gen).bfloat16() for _ in range(2))
    b = b.transpose(1, 2).contiguous()  # (2, 7, 5)
    with Float32Products():
        c = torch.bmm(a, b)
    assert c.dtype == torch.bfloat16
    assert torch.equal(c, torch.bmm(a.float(), b.float()).bfloat16())
    # by hand: bfloat16 keeps 8 significant bits, so 1 + 2^-8 rounds (to even) to 1
    x = torch.tensor([[1.0, 1.0]], dtype=torch.bfloat16)
    y = torch.tensor([[1.0], [2.0 ** -8]], dtype=torch.bfloat16)
    with Float32Products():
        assert torch.mm(x, y).item() == 1.0


def test_float32_calls_pass_through_unchanged():
    gen = torch.Generator().manual_seed(1)
    a, b = torch.randn(3, 4, 6, generator=gen), torch.randn(3, 6, 2, generator=gen)
    with Float32Products():
        c = torch.bmm(a, b)
    assert c.dtype == torch.float32 and torch.equal(c, torch.bmm(a, b))


def test_a_step_has_bfloat16_autocasts_gradient():
    """precision.py's own check on a tiny model: with Float32Products the gradient is PyTorch's
    bfloat16 step's (native or emulated kernels) up to the order of the sums, group by group,
    where float32's is not."""
    torch.manual_seed(0)
    cfg = TrainConfig(branches=3, encoder_width=4, hidden=8, device="cpu")
    model = trainer.build_model(cfg)
    gen = torch.Generator().manual_seed(2)
    batch = ((torch.rand(2, 16, 16, 16, generator=gen) > 0.7).float(),
             torch.rand(2, 64, 3, generator=gen) - 0.5, (torch.rand(2, 64, generator=gen) > 0.5).float())
    grads = {a: precision.step_gradients(model, batch, cfg, a) for a in ("float32", "autocast", "products")}
    off = precision.distances_to_autocast(grads)
    for group, products in off["products"].items():
        assert products < 5e-3  # 0 in the branches, 0.0022 in the encoder's convolutions here
        assert off["float32"][group] > 2 * products  # 0.005-0.017 here, 7x in the convolutions


def test_only_a_bfloat16_cpu_step_without_native_kernels_needs_it(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    assert bf16_products_needed(TrainConfig(bf16=True, device="cpu"))
    assert isinstance(step_products(TrainConfig(bf16=True, device="cpu")), Float32Products)
    assert not bf16_products_needed(TrainConfig(bf16=False, device="cpu"))
    assert not bf16_products_needed(TrainConfig(bf16=True, device="cuda"))
    assert isinstance(step_products(TrainConfig(bf16=False, device="cpu")), contextlib.nullcontext)
    assert precision.step_arithmetic(TrainConfig(bf16=True, device="cpu")) == \
        "bfloat16 steps, their products on float32 kernels"
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: True)
    assert not bf16_products_needed(TrainConfig(bf16=True, device="cpu"))
    assert precision.step_arithmetic(TrainConfig(bf16=True, device="cpu")) == "bfloat16 steps"
    assert precision.step_arithmetic(TrainConfig(bf16=False, device="cpu")) == "float32 steps"


def test_a_bfloat16_era_runs_its_steps_products_in_float32(tmp_path, monkeypatch):
    """trainer.py --bf16 on a CPU without native bfloat16 (as made to look here): the era's
    forward and backward products go through Float32Products, and the era trains."""
    from toy_data import make_toy_set

    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    made = []

    class Counted(Float32Products):
        def __init__(self):
            super().__init__()
            made.append(self)

    monkeypatch.setattr(precision, "Float32Products", Counted)
    train = make_toy_set("chair", "train", n_shapes=4, n_surface=64, base_resolution=32)
    cfg = TrainConfig(branches=3, hidden=8, encoder_width=2, iters_per_era=2, eras=1, batch_size=2,
                      points_per_shape=64, iou_points_per_shape=64, n_train=4, minutes=None,
                      bf16=True, device="cpu", out=str(tmp_path))
    run = trainer.Trainer(cfg, train)
    record = run.run_era()
    assert len(made) == 2 * cfg.iters_per_era  # one for each step's forward, one for its backward
    assert all(m.widened > 0 for m in made)
    assert torch.isfinite(torch.tensor(record["losses"]["loss"]))


def test_distances_to_autocast_by_hand():
    grads = {"autocast": {"encoder.conv.0.weight": torch.tensor([3.0, 4.0])},
             "float32": {"encoder.conv.0.weight": torch.tensor([3.0, 9.0])}}
    assert precision.distances_to_autocast(grads) == {"float32": {"encoder.conv": 1.0}}  # 5 / 5


def test_the_check_runs_on_a_checkpoint_and_fails_cleanly_without_one(tmp_path, capsys):
    out = tmp_path / "run"
    assert trainer.main(["--branches", "3", "--hidden", "8", "--encoder-width", "2",
                         "--iters-per-era", "2", "--eras", "1", "--batch-size", "2",
                         "--points-per-shape", "64", "--iou-points-per-shape", "64",
                         "--n-train", "4", "--n-test", "2", "--minutes", "none", "--no-figures",
                         "--device", "cpu", "--out", str(out)]) == 0
    capsys.readouterr()
    assert precision.main(["--checkpoint", str(out / "checkpoint.pt")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split()[0] == "float32" and lines[2].split()[0] == "products"
    assert precision.main(["--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
