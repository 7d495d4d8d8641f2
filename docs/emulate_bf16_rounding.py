"""A closed trial's recipe, kept so its numbers can be reproduced (session 36; EXPERIMENTS.md,
"Results in detail", "Seeds 3 and 4, and bfloat16's rounding emulated"). Not part of the method.

It runs `trainer.py` with bfloat16 autocast's rounding emulated in float32: the inputs and the
output of every matmul of the training step (the branch layers, the encoder's conv3d and
linear) are rounded to bfloat16 precision and stored in float32. The cast pair
x.to(bfloat16).to(float32) also rounds the gradient flowing back through it, so the backward
products see bfloat16 values too. Elementwise operations (sigmoid, leaky ReLU, the losses), the
era-end IoU and every score stay in float32, as in a `--bf16` run.

Why: on a CPU without native bfloat16 (no AVX512-BF16 or AMX) PyTorch's own autocast is
emulated and about 17 times slower than float32 steps; this costs about a third more.

How far it stands in for native bfloat16: not all the way. On table seeds 0-3 its runs of the
defaults score as float32 runs do (0.795 against 0.785), not as a Xeon's native bfloat16 runs
(0.834; EXPERIMENTS.md, "Results in detail", "Half the batch under bfloat16's rounding
emulated", session 37). Its gradient is as far from a real bfloat16 step's as float32's is:
the activations, sigmoids and sums stay in float32 here. `precision.py` (session 40, what
`trainer.py --bf16` now does on such a CPU) gives the whole of autocast's numbers instead.

Usage, from the repository's root, with any of trainer.py's options:
    python docs/emulate_bf16_rounding.py --category lamp --seed 0 --threads 1 --minutes none --no-figures --out runs/i/lamp-0
"""
import contextlib
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.overrides import TorchFunctionMode  # noqa: E402

import branches  # noqa: E402
import trainer  # noqa: E402

ROUNDING_ON = [False]  # True only inside a training step's forward pass


def to_bf16_precision(t):
    """Round a float32 tensor to bfloat16 precision, keeping float32 storage."""
    return t.to(torch.bfloat16).to(torch.float32)


_plain_layer = branches.layer


def rounded_layer(bias, x, w):
    """branches.layer with its inputs and output rounded while a step runs."""
    if not ROUNDING_ON[0]:
        return _plain_layer(bias, x, w)
    r = to_bf16_precision
    return r(_plain_layer(r(bias), r(x), r(w)))


class RoundEncoderMatmuls(TorchFunctionMode):
    """Round the tensor arguments and the result of F.conv3d and F.linear."""
    FUNCS = {F.conv3d, F.linear}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func not in self.FUNCS:
            return func(*args, **kwargs)
        r = to_bf16_precision
        args = tuple(r(a) if isinstance(a, torch.Tensor) else a for a in args)
        kwargs = {k: (r(v) if isinstance(v, torch.Tensor) else v) for k, v in kwargs.items()}
        return r(func(*args, **kwargs))


@contextlib.contextmanager
def emulated_bf16_step(cfg):
    """Stands in for trainer.step_precision: the step's forward pass, rounded."""
    ROUNDING_ON[0] = True
    try:
        with RoundEncoderMatmuls():
            yield
    finally:
        ROUNDING_ON[0] = False


if __name__ == "__main__":
    branches.layer = rounded_layer
    trainer.step_precision = emulated_bf16_step
    print("bfloat16 rounding emulated in float32 (docs/emulate_bf16_rounding.py)", flush=True)
    sys.exit(trainer.main())
