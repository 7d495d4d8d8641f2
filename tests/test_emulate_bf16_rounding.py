"""docs/emulate_bf16_rounding.py, the recipe of session 36's closed trial: its hooks still exist
in trainer.py and branches.py (else the patch would silently do nothing), and it rounds what it
says it rounds."""
import importlib.util
from pathlib import Path

import torch
import torch.nn.functional as F

import branches
import trainer

RECIPE = Path(__file__).resolve().parent.parent / "docs" / "emulate_bf16_rounding.py"


def load_recipe():
    spec = importlib.util.spec_from_file_location("emulate_bf16_rounding", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # defines the hooks; patches only when run as a script
    return module


def is_bf16_exact(t):
    return torch.equal(t, t.to(torch.bfloat16).to(torch.float32))


def test_the_patched_hooks_exist_and_importing_patches_nothing():
    layer_before, precision_before = branches.layer, trainer.step_precision
    recipe = load_recipe()
    assert callable(layer_before) and callable(precision_before)
    assert branches.layer is layer_before and trainer.step_precision is precision_before
    assert recipe._plain_layer is layer_before


def test_bf16_precision_by_hand():
    recipe = load_recipe()
    # bfloat16 keeps 7 mantissa bits: 1 + 2^-7 survives, 1 + 2^-9 rounds to 1.
    x = torch.tensor([1 + 2**-7, 1 + 2**-9, 3.0])
    assert recipe.to_bf16_precision(x).tolist() == [1 + 2**-7, 1.0, 3.0]
    assert recipe.to_bf16_precision(x).dtype == torch.float32


def test_rounding_only_inside_a_step():
    recipe = load_recipe()
    g = torch.Generator().manual_seed(0)
    bias, x, w = torch.randn(2, 1, 3, generator=g), torch.randn(2, 5, 4, generator=g), torch.randn(2, 4, 3, generator=g)
    plain = recipe.rounded_layer(bias, x, w)
    assert torch.equal(plain, branches.layer(bias, x, w)) and not is_bf16_exact(plain)
    with recipe.emulated_bf16_step(cfg=None):
        rounded = recipe.rounded_layer(bias, x, w)
        linear = F.linear(x, torch.randn(3, 4, generator=g))
    assert is_bf16_exact(rounded) and is_bf16_exact(linear)
    assert torch.allclose(rounded, plain, rtol=0.05, atol=0.05)
    assert not recipe.ROUNDING_ON[0]


def test_gradients_are_rounded_too():
    recipe = load_recipe()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 5, 4, generator=g, requires_grad=True)
    bias, w = torch.randn(2, 1, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    with recipe.emulated_bf16_step(cfg=None):
        out = recipe.rounded_layer(bias, x, w)
    (out * torch.randn(out.shape, generator=g)).sum().backward()
    assert is_bf16_exact(x.grad)
