"""The N part branches of DAE-Net and the whole network (paper Section 3.1).

For each part i, with the encoder's outputs A_i, Z_i, P_i (see `encoder.py`):

    "the query point p in world coordinates is first projected to homogeneous coordinates
     p' ... and then transformed into the local frame of the part via an affine
     transformation: p_i^local = A_i p'."
    "D_i predicts the offsets of the deformation: dp_i^local = D_i(p_i^local, Z_i),
     therefore the deformed coordinates are p_hat_i = p_i^local + dp_i^local."
    "The final occupancy for point p on part i is O_i(p) = P_i * G_i(p_hat_i)."
    "O_sum(p) = sum_i O_i(p)" and "O_max(p) = max_i O_i(p)".

G_i is the part *template* (an implicit occupancy MLP shared by all shapes), D_i the part's
*deformer*. All N branches run together: each layer is one batched matmul over a weight
tensor of shape (N, in, out), so there is no Python loop over branches in the forward pass.
`revive(i)` (Section 3.3) re-initialises exactly branch i; `trainer.py` calls it.

The ablation's base model B (Section 4.2, "N MLP branches G_i, each taking point
coordinates p and shape latent code as input") is the same network with two switches:
`affine=False` drops A_i (p_i^local = p) and `template_latent=True` conditions G_i on Z_i,
G_i(p_hat_i, Z_i), through a per-shape bias in its first layer exactly as D_i takes Z_i.
`ablation.py` names every variant of Table 2; the defaults are the full model.

Fed by: `encoder.py` (A_i, Z_i, P_i) and the query points p. Feeds: `losses.py`
(O_sum, O_max, offsets, P_i) and `evaluate.py` (O_i for labels).

Shape legend: B shapes, N branches, P points per shape, M = B * P, H hidden width, Z = 4.
Inside this file tensors are kept branch-major, (N, B, P, ...), which is the layout a
batched matmul wants; what leaves it is (B, N, P, ...) as the losses expect (a view).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from encoder import RELEASE_AFFINE_BOUND, Z_DIM, Encoder, EncoderOutput, identity_affine

DEFORMER_SLOPE = 0.02  # NOTE(official code): D_i uses leaky ReLU with slope 0.02
TEMPLATE_SLOPE = 0.0  # NOTE(official code): G_i uses plain ReLU
# D_i's last layer is drawn 100x smaller than nn.Linear would, so |dp| starts around 1e-3.
DEFORMER_LAST_SCALE = 0.01
# NOTE(official code): the release starts G_i's last layer at the constant -sqrt(3.14*4/64)
# (hidden width 64) with hidden layers from N(0, 2/64): with ReLU this makes the logit about
# -9|p|, i.e. every template starts as the same soft blob at the origin. Rescaling the
# constant by 64/H keeps that blob the same at any hidden width H.
RELEASE_HIDDEN = 64
TEMPLATE_LAST_INIT = -math.sqrt(3.14 * 4 / RELEASE_HIDDEN)
# The base model's G_i(p, Z_i) starts with its Z_i weight at zero: it then starts as the same
# soft blob as the full model's templates (the blob above needs a zero first-layer bias), and
# learns how much Z_i shifts it (its gradient is Z_i times that of the first layer's bias).
TEMPLATE_LATENT_INIT = 0.0
# Not in the paper or the release: G_i(p) = sigmoid(g_i(p) / T_G) with one template
# temperature T_G for all N templates, a buffer of the model (saved with its weights, so a
# model is scored with the T_G it was trained with). T_G = 1 is the paper's and the release's
# sigmoid, exactly; the trainer lowers T_G in the late eras when
# TrainConfig.template_temperature_from_era asks it to. Dividing the logit g_i by T_G < 1
# leaves every level set G_i = 0.5 where it is and lifts each template's flat top towards 1:
# trained plainly, the tops settle at 0.75-0.97, different per branch, and where two parts
# meet the loss prefers the template with the higher top (the seat's, 0.97 against the
# legs' 0.90 in a chair run), which then takes the junction's cells. Off by default: lifting
# the tops in eras 9-11 did not raise the chair's mean (EXPERIMENTS.md, "What was tried",
# session 28).
RELEASE_TEMPLATE_TEMPERATURE = 1.0


# ----------------------------------------------------------------------------- batched products
# Every layer of every branch is one batched product `bias + x @ W` (N, M, in) @ (N, in, out),
# and its backward two more. The math is the same in whatever order a product is computed, but
# the CPU's batched matmul is not equally fast at every shape: on session 25's AMD EPYC (AVX2,
# float32 steps) a product whose result has very few columns (the last layers' 1 and 3 outputs,
# the gradient of the 3 input coordinates, the weight gradients of those layers) or whose inner
# dimension is 1 (the gradient flowing back from the 1-wide template output) was several times
# slower than the same numbers computed transposed, C^T = B^T A^T, or as a broadcast multiply
# (README, "Speed and memory", for what it does to a whole step). So a float32 step on the CPU
# takes `_Layer`; bfloat16 steps (autocast) and GPUs keep plain torch.baddbmm, so bfloat16 runs
# train bit-identically to those of sessions 1-24.
NARROW = 4  # a product whose result has fewer columns than this (and more rows) is computed transposed


def batched_product(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """[bias +] a @ b for (N, m, k) @ (N, k, n), bias (N, 1, n), in the orientation the CPU's
    batched matmul is fast at."""
    if a.shape[2] == 1:  # an outer product: a broadcast multiply, no matmul at all
        return a * b if bias is None else torch.addcmul(bias, a, b)
    if b.shape[2] < NARROW and a.shape[1] > b.shape[2]:  # few columns: C = (B^T A^T)^T
        a, b = b.transpose(1, 2), a.transpose(1, 2)
        c = torch.bmm(a, b) if bias is None else torch.baddbmm(bias.transpose(1, 2), a, b)
        return c.transpose(1, 2)
    return torch.bmm(a, b) if bias is None else torch.baddbmm(bias, a, b)


class _Layer(torch.autograd.Function):
    """bias + x @ w with its forward and backward products from `batched_product`."""

    @staticmethod
    def forward(ctx, bias, x, w):
        ctx.save_for_backward(x, w)
        return batched_product(x, w, bias).contiguous()  # fresh: the caller may act in place

    @staticmethod
    def backward(ctx, grad):
        x, w = ctx.saved_tensors
        grad_bias = grad.sum(dim=1, keepdim=True) if ctx.needs_input_grad[0] else None
        grad_x = batched_product(grad, w.transpose(1, 2)) if ctx.needs_input_grad[1] else None
        grad_w = batched_product(x.transpose(1, 2), grad) if ctx.needs_input_grad[2] else None
        return grad_bias, grad_x, grad_w


def layer(bias: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """bias (N, 1, out) + x (N, M, in) @ w (N, in, out) -> (N, M, out), one layer of N MLPs."""
    if x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu"):
        return _Layer.apply(bias, x, w)
    return torch.baddbmm(bias, x, w)  # bfloat16 steps and GPUs: as in sessions 1-24


@dataclass
class BranchOutput:
    """Everything the losses and the evaluation need from one forward pass."""

    part_occupancy: torch.Tensor  # O_i = P_i * G_i(p_hat_i), (B, N, P)
    template_occupancy: torch.Tensor  # G_i(p_hat_i), (B, N, P)
    o_sum: torch.Tensor  # O_sum = sum_i O_i, (B, P)
    o_max: torch.Tensor  # O_max = max_i O_i, (B, P)
    offsets: torch.Tensor  # dp_i^local = D_i(p_i^local, Z_i), (B, N, P, 3); zeros without D
    p_local: torch.Tensor  # p_i^local = A_i p' (= p without A_i, the base model), (B, N, P, 3)
    existence: torch.Tensor  # P_i, (B, N)
    affine_offset: torch.Tensor | None = None  # A_i - [I | 0], (B, N, 3, 4); None without A_i


class BranchMLP(nn.Module):
    """N independent MLPs evaluated together, one batched product (`layer`) per layer.

    Layer k of branch i computes h <- act(h W_k[i] + b_k[i]); W_k has shape (N, in, out).
    """

    def __init__(self, n_branches: int, sizes: list[int], slope: float):
        super().__init__()
        self.sizes, self.slope = sizes, slope
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(n_branches, a, b)) for a, b in zip(sizes[:-1], sizes[1:])])
        self.biases = nn.ParameterList(
            [nn.Parameter(torch.zeros(n_branches, b)) for b in sizes[1:]])

    def forward(self, x: torch.Tensor, shape_bias: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, M, in) -> (N, M, out); shape_bias (N, B, H) is added after the first layer to
        every point of its shape (M = B * P), which is how a per-shape code conditions D_i."""
        last = len(self.weights) - 1
        N, M, _ = x.shape
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if k == 0 and shape_bias is not None:
                x = self.first_layer_with_shape_bias(x, w, b, shape_bias)  # (N*B, P, out_0)
            else:
                x = layer(b.unsqueeze(1), x, w)  # (N, M, out_k)
            # In place: x is a fresh tensor (not a view: an in-place op on a view makes
            # autograd copy the whole gradient) that the layer's backward does not need, so the
            # activation reuses its memory instead of allocating another (N, M, H) tensor per
            # layer (a step is memory-bound there).
            if k < last:
                x = F.leaky_relu(x, self.slope, inplace=True) if self.slope else F.relu(x, inplace=True)
            x = x.view(N, M, -1)
        return x

    @staticmethod
    def first_layer_with_shape_bias(x, w, b, shape_bias):
        """x W_0[i] + b_0[i] + shape_bias[i, shape], as one `layer` over the N * B (branch,
        shape) pairs: the per-shape bias rides in the layer's bias argument, so no (N, M, H)
        tensor is added to afterwards. Returns (N * B, P, H), not yet viewed as (N, M, H)."""
        N, M, _ = x.shape
        B, H = shape_bias.shape[1], w.shape[2]
        bias = (b.unsqueeze(1) + shape_bias).reshape(N * B, 1, H)  # (N*B, 1, H)
        weight = w.unsqueeze(1).expand(N, B, *w.shape[1:]).reshape(N * B, *w.shape[1:])  # small
        return layer(bias, x.reshape(N * B, M // B, -1), weight)  # (N*B, P, H)


class Branches(nn.Module):
    """The N branches: deformers D_i: (p_local, Z_i) -> dp and templates G_i: p_hat -> [0, 1]
    (with `template_latent`, the base model's G_i: (p_hat, Z_i) -> [0, 1])."""

    def __init__(self, n_branches: int, hidden: int = 32, z_dim: int = Z_DIM,
                 affine: bool = True, template_latent: bool = False):
        super().__init__()
        if n_branches < 1 or hidden < 1:
            raise ValueError(f"need n_branches >= 1 and hidden >= 1, got {n_branches}, {hidden}")
        self.n_branches, self.hidden, self.z_dim = n_branches, hidden, z_dim
        # Fixed at construction (unlike `deform`, which the figures switch per call), so no
        # caller can put A_i back into a base model by forgetting an argument.
        self.use_affine, self.use_template_latent = affine, template_latent
        # D_i: (3 + Z) -> H -> H -> 3. The Z part of the first layer is kept as its own
        # weight, applied once per shape instead of once per point.
        self.deformer = BranchMLP(n_branches, [3, hidden, hidden, 3], DEFORMER_SLOPE)
        self.deformer_latent = nn.Parameter(torch.empty(n_branches, z_dim, hidden))  # (N, Z, H)
        # G_i: 3 -> H -> H -> 1, then a sigmoid (of the logit over T_G, RELEASE_TEMPLATE_TEMPERATURE).
        self.template = BranchMLP(n_branches, [3, hidden, hidden, 1], TEMPLATE_SLOPE)
        self.register_buffer("template_temperature", torch.tensor(RELEASE_TEMPLATE_TEMPERATURE))  # T_G, ()
        # The base model's G_i(p, Z_i): the Z part of its first layer, as D_i's above. The
        # paper's B takes "shape latent code"; we give it the same Z_i (Z_DIM = 4) as D_i.
        self.template_latent = (nn.Parameter(torch.empty(n_branches, z_dim, hidden))  # (N, Z, H)
                                if template_latent else None)
        for i in range(n_branches):
            self.reset_branch(i)

    @torch.no_grad()
    def reset_branch(self, i: int) -> None:
        """Re-initialise D_i and G_i (and nothing else): the branch half of revive(i)."""
        H = self.hidden
        # D_i: nn.Linear's uniform draw, the last layer shrunk by DEFORMER_LAST_SCALE so that a
        # revived part starts almost undeformed while every layer of D_i still gets gradient.
        fan_ins = [3 + self.z_dim, H, H]
        for k, (w, b) in enumerate(zip(self.deformer.weights, self.deformer.biases)):
            bound = 1.0 / math.sqrt(fan_ins[k]) * (DEFORMER_LAST_SCALE if k == 2 else 1.0)
            w[i].uniform_(-bound, bound)
            b[i].zero_()
        bound = 1.0 / math.sqrt(fan_ins[0])
        self.deformer_latent[i].uniform_(-bound, bound)
        # G_i: see TEMPLATE_LAST_INIT.
        for k, (w, b) in enumerate(zip(self.template.weights, self.template.biases)):
            if k < 2:
                w[i].normal_(0.0, math.sqrt(2.0 / w.shape[1]))
            else:
                w[i].fill_(TEMPLATE_LAST_INIT * RELEASE_HIDDEN / H)
            b[i].zero_()
        if self.template_latent is not None:  # see TEMPLATE_LATENT_INIT
            self.template_latent[i].fill_(TEMPLATE_LATENT_INIT)

    def branch_entries(self, i: int) -> list[tuple[nn.Parameter, int]]:
        """(weight, index) for every weight that reset_branch(i) re-draws: slice [i] of each
        per-branch tensor (for TrainConfig.keep_adam, which restarts their moments)."""
        tensors = [*self.deformer.weights, *self.deformer.biases, self.deformer_latent,
                   *self.template.weights, *self.template.biases]
        if self.template_latent is not None:
            tensors.append(self.template_latent)
        return [(w, i) for w in tensors]

    def deform(self, p_local: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """dp_i^local = D_i(p_i^local, Z_i): p_local (N, B, P, 3), latent (B, N, Z) -> (N, B, P, 3)."""
        N, B, P, _ = p_local.shape
        shape_bias = torch.einsum("bnz,nzh->nbh", latent, self.deformer_latent)  # (N, B, H)
        return self.deformer(p_local.reshape(N, B * P, 3), shape_bias).view(N, B, P, 3)

    def templates(self, p_hat: torch.Tensor, latent: torch.Tensor | None = None) -> torch.Tensor:
        """G_i(p_hat_i): p_hat (N, M, 3) in each template's canonical frame -> (N, M) in [0, 1].
        The base model's G_i(p_hat_i, Z_i) also needs latent Z_i (B, N, Z), M = B * P."""
        if self.template_latent is None:
            logit = self.template(p_hat)  # g_i(p_hat_i), (N, M, 1)
        elif latent is None:
            raise ValueError("this model's templates are conditioned on Z_i (template_latent): "
                             "give the latent codes")
        else:
            shape_bias = torch.einsum("bnz,nzh->nbh", latent, self.template_latent)  # (N, B, H)
            logit = self.template(p_hat, shape_bias)
        # G_i = sigmoid(g_i / T_G); T_G = 1 (the paper) divides by exactly 1
        return torch.sigmoid(logit / self.template_temperature.to(logit.dtype)).squeeze(-1)

    def forward(self, points: torch.Tensor, code: EncoderOutput, deform: bool = True) -> BranchOutput:
        B, P, _ = points.shape
        N = self.n_branches
        if self.use_affine:
            A = code.affine  # (B, N, 3, 4)
            # p_i^local = A_i p' with p' = [p; 1]  -> branch-major (N, B, P, 3)
            p_local = torch.einsum("bnij,bpj->nbpi", A[..., :3], points) + A[..., 3].transpose(0, 1).unsqueeze(2)
        else:  # the ablation's base model B: no A_i, every branch sees p itself
            p_local = points.unsqueeze(0).expand(N, B, P, 3)  # (N, B, P, 3)
        if deform:
            offsets = self.deform(p_local, code.latent)  # dp_i^local, (N, B, P, 3)
            p_hat = p_local + offsets  # p_hat_i = p_i^local + dp_i^local
        else:  # the affine-only model (the ablation's T): no D_i, dp = 0
            offsets = torch.zeros_like(p_local)
            p_hat = p_local
        # G_i(p_hat_i); in the base model G_i(p_hat_i, Z_i)
        G = self.templates(p_hat.reshape(N, B * P, 3), code.latent).view(N, B, P)  # (N, B, P)
        # O_i(p) = P_i * G_i(p_hat_i)
        O = code.existence.transpose(0, 1).unsqueeze(2) * G  # (N, B, P)
        return BranchOutput(
            part_occupancy=O.transpose(0, 1),  # (B, N, P)
            template_occupancy=G.transpose(0, 1),  # (B, N, P)
            o_sum=O.sum(dim=0),  # O_sum(p) = sum_i O_i(p), (B, P)
            o_max=O.max(dim=0).values,  # O_max(p) = max_i O_i(p), (B, P)
            offsets=offsets.transpose(0, 1),  # (B, N, P, 3)
            p_local=p_local.transpose(0, 1),  # (B, N, P, 3)
            existence=code.existence,
            affine_offset=code.affine - identity_affine(points.device, points.dtype)
            if self.use_affine else None,
        )


class DAENet(nn.Module):
    """The whole deforming auto-encoder: E, then the N branches (Figure 2 of the paper)."""

    def __init__(self, n_branches: int = 8, resolution: int = 16, encoder_width: int = 8,
                 hidden: int = 32, deform: bool = True, affine: bool = True,
                 template_latent: bool = False, affine_bound: float = RELEASE_AFFINE_BOUND,
                 translation_bound: float = RELEASE_AFFINE_BOUND):
        """deform=False drops D_i (the ablation's T); affine=False drops A_i and
        template_latent=True conditions G_i on Z_i (both together: the ablation's B);
        affine_bound and translation_bound bound A_i - [I | 0] (encoder.RELEASE_AFFINE_BOUND)."""
        super().__init__()
        self.n_branches, self.resolution, self.use_deform = n_branches, resolution, deform
        self.use_affine = affine
        self.encoder = Encoder(n_branches, resolution, encoder_width, affine_bound, translation_bound)
        self.branches = Branches(n_branches, hidden, affine=affine, template_latent=template_latent)

    def forward(self, voxels: torch.Tensor, points: torch.Tensor) -> BranchOutput:
        """voxels V (B, R, R, R), query points p (B, P, 3) in [-0.5, 0.5]^3."""
        if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] != voxels.shape[0]:
            raise ValueError(f"points must be (B, P, 3) with B = {voxels.shape[0]}, "
                             f"got {tuple(points.shape)}")
        return self.branches(points, self.encoder(voxels), deform=self.use_deform)

    def revive(self, i: int) -> None:
        """revive(i), Section 3.3: "re-initialize the weights of D_i, G_i, and the portion of the
        last layer of E that affects A_i, Z_i, and P_i"."""
        if not 0 <= i < self.n_branches:
            raise IndexError(f"branch {i} does not exist (N = {self.n_branches})")
        self.branches.reset_branch(i)
        self.encoder.reset_branch_rows(i)

    def branch_entries(self, i: int) -> list[tuple[nn.Parameter, object]]:
        """(weight, index) for every weight entry that revive(i) re-draws."""
        return self.branches.branch_entries(i) + self.encoder.branch_rows(i)

    @torch.no_grad()
    def query_templates(self, points: torch.Tensor, latent: torch.Tensor | None = None) -> torch.Tensor:
        """G_i(p) for every template in its own canonical frame: points (M, 3) -> (N, M).
        The base model's G_i(p, Z_i) needs one latent code per branch, latent (N, Z)."""
        N = self.n_branches
        z = None if latent is None else latent.unsqueeze(0)  # (1, N, Z): one "shape"
        return self.branches.templates(points.unsqueeze(0).expand(N, -1, -1).contiguous(), z)
