"""The loss functions of DAE-Net, Eq. 2-6 (paper Section 3.2, "Loss functions").

Fed by: `branches.py` (O_sum, O_max, offsets dp_i^local, existence P_i) and the data's
occupancies V[p]. Consumed by: `trainer.py`.

Equations are numbered as the paper's `align` blocks appear (Eq. 1 is the transforming
auto-encoder of the related work). Called with their default arguments these functions
compute the paper's equations exactly. The authors' released code differs in three places
(../shared/OFFICIAL_NOTES.md), and has one more term that it leaves at weight 0; each is a
named option, off by default here (the trainer turns two of them on: `config.py`'s
`mask_offsets` and `warmup`):

- `outside_clamp`: outside points are penalised only above a floor (release: 0.1);
- `deform_weight`: offsets are weighted by the detached template occupancy G_i, so the
  deformation of empty space is not penalised;
- `era_warmup_weight`: a per-era ramp of the regularisers from 0.001x to 1x;
- `affine_loss`: the mean square of A_i - [I | 0], which keeps every part near its
  template's own place (weight `affine_weight`, 0 in the paper and by default in the release).

And one that is in neither the paper nor the release, also off by default (the chair's
category settings turn it on for its last eras, `config.py`'s `inside_clamp_from_era`):

- `inside_clamp`: inside points are penalised only below 1 - c (and O_sum still above 1),
  the mirror of the release's outside clamp. Where two parts fill the same cell, the part
  whose template tops out higher no longer explains it at less loss (EXPERIMENTS.md, "Which side
  of a boundary the shared cells go to").

And one more of neither, off by default and in no category's settings (a trial):

- `sparsity_loss(..., "linear")`: E_i E_V P_i instead of Eq. 5's concave form, so that a
  branch that exists on more shapes no longer pays less for each of them (not adopted:
  EXPERIMENTS.md, "A linear `L_sparse`").

Shape legend: B shapes, N branches, P points.
"""
from __future__ import annotations

import torch

ALPHA = 0.1  # weight of L_recon^max (paper: "We set alpha = 0.1")
BETA = 100.0  # weight of L_deform (paper: "and beta = 100")
# gamma, the weight of L_sparse, "needs to be set according to the desired granularity";
# the paper tries 0.02, 0.01, 0.002, 0.001. It has no default here: the caller chooses.
PAPER_GAMMAS = (0.02, 0.01, 0.002, 0.001)
# Eq. 6 has no weight on L_recon^sum, i.e. 1. The ablation's B_M (Section 4.2, "only
# L_recon^max") sets it to 0, as B_S ("only L_recon^sum") sets alpha to 0.
SUM_WEIGHT = 1.0
# L_sparse's forms (sparsity_loss): Eq. 5 as the paper has it, or a linear one (an option).
SPARSITY_FORMS = ("paper", "linear")
RELEASE_OUTSIDE_CLAMP = 0.1  # NOTE(official code): the release's floor for outside points
RELEASE_WARMUP_START = 0.001  # NOTE(official code): regularisers start each era at 0.001x
RELEASE_WARMUP_STAGES = 10  # NOTE(official code): ...and step up over the era's 10 epochs


def _squared_error(o: torch.Tensor, target: torch.Tensor, outside_clamp: float | None,
                   inside_clamp: float | None = None) -> torch.Tensor:
    """(O(p) - V[p])^2, or with the release's clamp: (1 - O)^2 inside, max(O, c)^2 outside;
    with an inside clamp c': inside, only the shortfall below 1 - c' and the excess above 1."""
    if outside_clamp is None and inside_clamp is None:
        return (o - target) ** 2
    inside = target > 0.5
    # NOTE(official code): an outside point predicted below `outside_clamp` gets no gradient.
    outside_error = (o - target) ** 2 if outside_clamp is None else o.clamp(min=outside_clamp) ** 2
    if inside_clamp is None:
        inside_error = (1.0 - o) ** 2
    else:  # not in the paper or the release: an inside point at 1 - c' or more gets no gradient
        # (an O_sum above 1, two parts in one place, is penalised as in Eq. 2)
        inside_error = torch.relu((1.0 - inside_clamp) - o) ** 2 + torch.relu(o - 1.0) ** 2
    return torch.where(inside, inside_error, outside_error)


def recon_sum_loss(o_sum: torch.Tensor, target: torch.Tensor,
                   outside_clamp: float | None = None, inside_clamp: float | None = None) -> torch.Tensor:
    """o_sum, target: (B, P)."""
    # Eq. (2): L_recon^sum = E_p (O_sum(p) - V[p])^2
    return _squared_error(o_sum, target, outside_clamp, inside_clamp).mean()


def recon_max_loss(o_max: torch.Tensor, target: torch.Tensor,
                   outside_clamp: float | None = None, inside_clamp: float | None = None) -> torch.Tensor:
    """o_max, target: (B, P)."""
    # Eq. (3): L_recon^max = E_p (O_max(p) - V[p])^2
    return _squared_error(o_max, target, outside_clamp, inside_clamp).mean()


def deform_loss(offsets: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """offsets dp_i^local: (B, N, P, 3); optional weight (B, N, P), e.g. detached G_i."""
    if weight is not None:
        # NOTE(official code): offsets are multiplied by the detached template occupancy,
        # so deforming empty space costs nothing.
        offsets = offsets * weight.detach().unsqueeze(-1)
    # Eq. (4): L_deform = E_p E_i ||dp_i^local||_2^2   (also averaged over the B shapes)
    return (offsets ** 2).sum(dim=-1).mean()


def affine_loss(affine_offset: torch.Tensor) -> torch.Tensor:
    """affine_offset A_i - [I | 0]: (B, N, 3, 4), each entry in [-0.5, 0.5] (encoder.py).

    NOTE(official code): the release has this term with weight 0; it is not in the paper.
    Weighted, it makes moving or stretching a template cost something, so a branch tends to
    stay the part that sits where its template does instead of, say, being an armrest in one
    chair and the legs below it in the next.
    """
    # L_affine = E_V E_i mean_jk (A_i - [I | 0])_jk^2
    return (affine_offset ** 2).mean()


def sparsity_loss(existence: torch.Tensor, form: str = "paper") -> torch.Tensor:
    """existence P_i: (B, N) for the B shapes of the mini-batch S. `form`: "paper" (Eq. 5)
    or "linear" (not in the paper or the release: `config.py`'s `sparsity`)."""
    fraction = existence.mean(dim=0)  # E_{V in S} P_i^V, what fraction of S has part i, (N,)
    if form == "linear":
        # E_i E_{V in S} P_i^V: every existence costs the same, however common its part.
        # Its gradient, 1 per unit of fraction, is Eq. 5's where a part is on half the shapes.
        return fraction.mean()
    if form != "paper":
        raise ValueError(f"sparsity form must be one of {list(SPARSITY_FORMS)}, got {form!r}")
    # Eq. (5): L_sparse = - E_i (1 - E_{V in S} P_i^V)^2
    # Concave in the fraction: its gradient 2 (1 - fraction) is 2 for a rare part and 0 for
    # a part of every shape, "effectively making uncommon parts disappear" (Section 3.2).
    return -((1.0 - fraction) ** 2).mean()


def era_warmup_weight(step_in_era: int, era_length: int) -> float:
    """NOTE(official code): w = 0.001 ** (1 - e / 9), e = the tenth of the era we are in (0..9).

    The release scales L_sparse (and L_deform) by w, so the regularisers ramp from 0.001x to
    1x over every era and restart after each revive. Not in the paper's text.
    """
    stage = min(RELEASE_WARMUP_STAGES - 1, step_in_era * RELEASE_WARMUP_STAGES // max(era_length, 1))
    return RELEASE_WARMUP_START ** (1.0 - stage / (RELEASE_WARMUP_STAGES - 1))


def total_loss(o_sum: torch.Tensor, o_max: torch.Tensor, target: torch.Tensor,
               offsets: torch.Tensor, existence: torch.Tensor, *, gamma: float,
               alpha: float = ALPHA, beta: float = BETA, outside_clamp: float | None = None,
               inside_clamp: float | None = None, deform_weight: torch.Tensor | None = None,
               regulariser_scale: float = 1.0, sum_weight: float = SUM_WEIGHT,
               affine_offset: torch.Tensor | None = None, affine_weight: float = 0.0,
               sparsity: str = "paper") -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. 6 and its terms (as floats, for logging).

    `regulariser_scale` multiplies beta and gamma (1 = the paper; `era_warmup_weight` gives
    the release's ramp). `sum_weight` multiplies L_recon^sum (1 = Eq. 6; 0 = the ablation's
    B_M). All terms are still computed and logged whatever their weight; `affine_offset`
    (A_i - [I | 0], none in a model without A_i) adds the release's `affine_loss` term,
    weighted by `affine_weight` (0 = the paper) and scaled like beta and gamma.
    `outside_clamp` and `inside_clamp` (None = the paper) change both reconstruction terms;
    `sparsity` is L_sparse's form (`sparsity_loss`; "paper" = Eq. 5).
    """
    terms = {
        "recon_sum": recon_sum_loss(o_sum, target, outside_clamp, inside_clamp),
        "recon_max": recon_max_loss(o_max, target, outside_clamp, inside_clamp),
        "deform": deform_loss(offsets, deform_weight),
        "sparse": sparsity_loss(existence, sparsity),
    }
    # Eq. (6): L = L_recon^sum + alpha L_recon^max + beta L_deform + gamma L_sparse
    # (L_recon^sum weighted by sum_weight, 1 in Eq. 6, so B_M can switch it off)
    regularisers = beta * terms["deform"] + gamma * terms["sparse"]
    if affine_offset is not None:  # NOTE(official code): the release's weight-0 affine term
        terms["affine"] = affine_loss(affine_offset)
        regularisers = regularisers + affine_weight * terms["affine"]
    loss = sum_weight * terms["recon_sum"] + alpha * terms["recon_max"] + regulariser_scale * regularisers
    return loss, {name: float(value.detach()) for name, value in terms.items()}
