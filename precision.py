"""The arithmetic of a training step on a CPU without native bfloat16: bfloat16 autocast's
numbers at float32's kernels (not in the paper, which trains in float32).

`TrainConfig.bf16` runs a step's forward pass under bfloat16 autocast (`trainer.step_precision`).
Autocast sends every product (batched matmul, convolution, linear layer) to a bfloat16 kernel,
which multiplies bfloat16 values, sums in float32 and rounds the sum to bfloat16; everything
else (activations, sigmoids, the losses) runs on the bfloat16 tensors those products return,
and the backward pass does the same. A CPU with native bfloat16 (AVX512-BF16 or AMX,
`config.cpu_has_native_bf16`) has such kernels. Elsewhere PyTorch emulates them, about 16
times slower than a float32 step (`python bench.py`: 691 ms against 42.8 ms on an AMD EPYC,
session 39).

`Float32Products` computes the same products with float32 kernels, on the same bfloat16
values widened to float32 (exact), and rounds the result to bfloat16. A float32 kernel sums
in float32 too, so the numbers are bfloat16 autocast's up to the order of the sums: a toy
step's gradient agrees with PyTorch's own bfloat16 step to 0.3-0.4% of its size in the
encoder's convolutions and to under 0.01% in every other group of weights, where a float32
step's is 5-27% away (`python precision.py --checkpoint RUN/checkpoint.pt` measures it on a
run's weights and one batch of its shapes; session 40, on three runs' weights;
`tests/test_precision.py` pins a tiny case). The rest of the step is the real autocast, so
nothing else is re-implemented.
A toy step costs about twice a float32 step (83.3 against 40.0 ms, `python bench.py --quick`,
session 40's AMD EPYC), against 16 times with PyTorch's emulated kernels; what such steps
train to is in EXPERIMENTS.md, "Native bfloat16's numbers on a CPU without it".

Fed by: `trainer.py` and `bench.py`, around a step's forward pass (`trainer.step_precision`)
and its backward pass, where `bf16_products_needed(cfg)`.

    python precision.py --checkpoint RUN/checkpoint.pt [--seed S]
"""
from __future__ import annotations

import contextlib
import math

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map

from config import cpu_has_native_bf16

aten = torch.ops.aten
# The products bfloat16 autocast runs on bfloat16 kernels, as the dispatcher sees them after
# autocast has cast their inputs (forward) and as autograd calls them (backward).
PRODUCTS = frozenset({
    aten.mm.default, aten.addmm.default, aten.bmm.default, aten.baddbmm.default,
    aten.addbmm.default, aten.matmul.default, aten.linear.default,
    aten.convolution.default, aten.convolution_backward.default,
})


def _widen(x):
    return x.float() if isinstance(x, torch.Tensor) and x.dtype == torch.bfloat16 else x


def _round(x):
    return x.to(torch.bfloat16) if isinstance(x, torch.Tensor) and x.dtype == torch.float32 else x


def _has_bf16(args, kwargs) -> bool:
    return any(isinstance(x, torch.Tensor) and x.dtype == torch.bfloat16
               for x in tree_flatten((args, kwargs))[0])


class Float32Products(TorchDispatchMode):
    """Inside it, every PRODUCTS call on bfloat16 tensors is computed in float32 on the widened
    values and its result rounded to bfloat16; every other call runs as it would. `widened`
    counts the calls it computed in float32."""

    def __init__(self):
        super().__init__()
        self.widened = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in PRODUCTS and _has_bf16(args, kwargs):
            self.widened += 1
            return tree_map(_round, func(*tree_map(_widen, args), **tree_map(_widen, kwargs)))
        return func(*args, **kwargs)


def bf16_products_needed(cfg) -> bool:
    """A bfloat16 CPU step on a CPU without native bfloat16 (a TrainConfig `cfg`)."""
    return cfg.bf16 and cfg.device.split(":")[0] == "cpu" and not cpu_has_native_bf16()


def step_products(cfg):
    """The context a training step's forward and backward passes run in: Float32Products where
    `bf16_products_needed`, else nothing (float32 steps, native bfloat16 and GPUs run as they
    always have)."""
    return Float32Products() if bf16_products_needed(cfg) else contextlib.nullcontext()


def step_arithmetic(cfg) -> str:
    """How a step of `cfg` computes, for the run's first line."""
    if not cfg.bf16:
        return "float32 steps"
    return ("bfloat16 steps, their products on float32 kernels" if bf16_products_needed(cfg)
            else "bfloat16 steps")


# ----------------------------------------------------------------------------- the check
def step_gradients(model, batch, cfg, arithmetic: str) -> dict[str, torch.Tensor]:
    """Each weight's gradient of Eq. 6 (the run's settings of its last era, regularisers at full
    weight) on `batch`, in `arithmetic`: "float32", "autocast" (PyTorch's own bfloat16 kernels,
    native or emulated) or "products" (autocast with Float32Products)."""
    from trainer import era_loss  # late: trainer.py imports this file

    voxels, points, target = batch
    autocast = (torch.autocast("cpu", dtype=torch.bfloat16) if arithmetic != "float32"
                else contextlib.nullcontext())
    products = Float32Products if arithmetic == "products" else contextlib.nullcontext
    model.zero_grad(set_to_none=True)
    with autocast, products():
        out = model(voxels, points)
    loss, _ = era_loss(cfg, cfg.eras - 1, out, target)
    with products():
        loss.backward()
    return {name: w.grad.clone() for name, w in model.named_parameters() if w.grad is not None}


def distances_to_autocast(grads: dict[str, dict[str, torch.Tensor]]) -> dict[str, dict[str, float]]:
    """|g - g_autocast| / |g_autocast| per group of weights (the first two fields of a name:
    encoder.conv, branches.template, ...), for every arithmetic but "autocast"."""
    reference = grads["autocast"]
    groups = sorted({".".join(name.split(".")[:2]) for name in reference})
    result = {}
    for arithmetic, g in grads.items():
        if arithmetic == "autocast":
            continue
        result[arithmetic] = {}
        for group in groups:
            names = [n for n in reference if ".".join(n.split(".")[:2]) == group]
            off = sum(float((g[n] - reference[n]).norm()) ** 2 for n in names)
            size = sum(float(reference[n].norm()) ** 2 for n in names)
            result[arithmetic][group] = math.sqrt(off / size) if size else 0.0
    return result


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="How close a bfloat16 step with float32 products "
                                 "comes to PyTorch's own bfloat16 step, on a run's weights.")
    ap.add_argument("--checkpoint", required=True, help="RUN/checkpoint.pt written by trainer.py")
    ap.add_argument("--seed", type=int, default=0, help="seed of the batch drawn")
    args = ap.parse_args(argv)
    from checkpoints import load_checkpoint
    from trainer import load_data, sample_batch, training_tensors
    try:  # bad input: one line on stderr, status 2 (as trainer.py and evaluate.py)
        model, cfg, _ = load_checkpoint(args.checkpoint)  # on the CPU
        tensors = training_tensors(cfg, *load_data(cfg))
    except (FileNotFoundError, ValueError, ImportError) as e:
        print(f"precision.py: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    batch = sample_batch(*tensors, cfg.batch_size, cfg.points_per_shape,
                         torch.Generator().manual_seed(args.seed))
    grads = {a: step_gradients(model, batch, cfg, a) for a in ("float32", "autocast", "products")}
    print(f"|g - g_autocast| / |g_autocast| per group of weights, one batch of {cfg.batch_size} "
          f"shapes x {cfg.points_per_shape} points (PyTorch's bfloat16 kernels are "
          f"{'native' if cpu_has_native_bf16() else 'emulated'} here):")
    for arithmetic, groups in distances_to_autocast(grads).items():
        print(f"  {arithmetic:9s}" + "  ".join(f"{g} {d:.4f}" for g, d in groups.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
