"""The shape encoder E of DAE-Net (paper Section 3.1, "Network architecture").

    "The shape encoder E is a 3D CNN that takes an occupancy voxel grid V in {0,1}^{64x64x64}
     as input and produces per-part affine transformation matrices A_i in R^{3x4}, latent
     codes Z_i in R^4, and part existence scores P_i in [0,1], for part i."

Fed by: `toy_data.py` / `paper_data.py` (voxels V, shape (B, R, R, R)).
Feeds:  `branches.py`, which turns (A_i, Z_i, P_i) into occupancies O_i, O_sum, O_max.

Shape legend (used in every file): B shapes in a batch, N branches (parts), P query points,
R voxel resolution, C channels, F encoder feature width, Z latent size (4).

The layout follows the authors' release (see ../shared/OFFICIAL_NOTES.md): stride-2 3D
convolutions with kernel 4, instance norm and leaky ReLU until the grid is 4^3, one 4^3
convolution to a feature vector, then two linear heads. The release fixes R = 64 (four
stride-2 layers); here the number of stride-2 layers is log2(R) - 2, so R in {16, 32, 64}
all end at 4^3 and a CPU run can feed a coarse grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

SUPPORTED_RESOLUTIONS = (16, 32, 64)
Z_DIM = 4  # size of the latent code Z_i (paper: Z_i in R^4)
AFFINE_ENTRIES = 12  # A_i is 3 x 4
LEAKY_SLOPE = 0.02  # NOTE(official code): leaky ReLU slope of the release's encoder
# NOTE(official code): P_i = sigmoid(logit - 8). The shift makes every part start almost
# absent (P_i ~ 3e-4), so a part has to earn its existence through the reconstruction loss.
EXISTENCE_LOGIT_SHIFT = -8.0
# Not in the paper or the release: P_i = sigmoid((logit_i - 8) / T_i) with an existence
# temperature T_i per branch, a buffer of the model (saved with its weights, so a model is
# scored with the T_i it was trained with). T_i = 1 is the release's P_i, exactly; the trainer
# lowers every T_i in the late eras when TrainConfig.existence_temperature_from_era asks it to.
# A T_i below 1 pushes P_i towards 0 or 1 and leaves the 0.5 line where it is. revive(i) sets
# T_i back to 1: at T_i = 0.25 a revived branch would start at sigmoid(-32) ~ 1e-14, with no
# gradient to grow by, instead of the release's 3e-4.
RELEASE_EXISTENCE_TEMPERATURE = 1.0
# The encoder's last grid before the 4^3 -> 1 convolution.
FINAL_GRID = 4
# NOTE(official code): every entry of A_i - [I | 0] lies within +-0.5 (see Encoder.forward):
# a scale of 0.5-1.5, a shear of at most 0.5 and a move of at most half the unit cube. The
# paper gives no bound. `affine_bound` (the 3 x 3 part) and `translation_bound` (the last
# column) widen or narrow it; 0.5 each is the release.
RELEASE_AFFINE_BOUND = 0.5


@dataclass
class EncoderOutput:
    """What E predicts for each shape and branch."""

    affine: torch.Tensor  # A_i, (B, N, 3, 4)
    latent: torch.Tensor  # Z_i, (B, N, Z)
    existence: torch.Tensor  # P_i, (B, N), in [0, 1]


def check_resolution(resolution: int) -> None:
    if resolution not in SUPPORTED_RESOLUTIONS:
        raise ValueError(
            f"voxel resolution must be one of {SUPPORTED_RESOLUTIONS}, got {resolution}")


class Encoder(nn.Module):
    """E: V (B, R, R, R) -> A_i (B, N, 3, 4), Z_i (B, N, 4), P_i (B, N)."""

    def __init__(self, n_branches: int, resolution: int = 64, width: int = 16,
                 affine_bound: float = RELEASE_AFFINE_BOUND,
                 translation_bound: float = RELEASE_AFFINE_BOUND):
        super().__init__()
        check_resolution(resolution)
        if n_branches < 1 or width < 1:
            raise ValueError(f"need n_branches >= 1 and width >= 1, got {n_branches}, {width}")
        if not (affine_bound > 0 and translation_bound > 0):
            raise ValueError(f"need affine_bound > 0 and translation_bound > 0, "
                             f"got {affine_bound}, {translation_bound}")
        self.n_branches, self.resolution = n_branches, resolution
        # sigmoid(.) - 0.5 lies in (-0.5, 0.5); times this (3, 4) factor, each entry of
        # A_i - [I | 0] lies within its bound. All ones (the release) leaves it as it is.
        bounds = torch.full((3, 4), affine_bound)
        bounds[:, 3] = translation_bound
        self.register_buffer("offset_scale", bounds / RELEASE_AFFINE_BOUND, persistent=False)
        self.register_buffer("existence_temperature",
                             torch.full((n_branches,), RELEASE_EXISTENCE_TEMPERATURE))  # T_i, (N,)
        n_down = int(math.log2(resolution // FINAL_GRID))  # 2, 3 or 4 stride-2 layers
        layers, c_in = [], 1
        for k in range(n_down):
            c_out = width * 2 ** k  # ef, 2ef, 4ef, 8ef as in the release
            layers += [nn.Conv3d(c_in, c_out, kernel_size=4, stride=2, padding=1, bias=False),
                       nn.InstanceNorm3d(c_out, affine=True),
                       nn.LeakyReLU(LEAKY_SLOPE)]
            c_in = c_out
        feature_width = width * 16  # the release's 16 ef features
        layers += [nn.Conv3d(c_in, feature_width, kernel_size=FINAL_GRID, stride=1, bias=True),
                   nn.LeakyReLU(LEAKY_SLOPE)]
        self.conv = nn.Sequential(*layers)
        # Two heads, one row block per branch, so revive(i) can reset exactly branch i's rows.
        self.existence_head = nn.Linear(feature_width, n_branches)
        self.pose_head = nn.Linear(feature_width, n_branches * (Z_DIM + AFFINE_ENTRIES))
        for i in range(n_branches):  # start every branch exactly as revive(i) leaves it
            self.reset_branch_rows(i)

    def forward(self, voxels: torch.Tensor) -> EncoderOutput:
        B, R = voxels.shape[0], self.resolution
        if voxels.shape[1:] != (R, R, R):
            raise ValueError(f"encoder expects voxels of shape (B, {R}, {R}, {R}), "
                             f"got {tuple(voxels.shape)}")
        feature = self.conv(voxels.unsqueeze(1)).flatten(1)  # (B, 1, R, R, R) -> (B, F)
        # P_i in [0, 1] (see EXISTENCE_LOGIT_SHIFT and RELEASE_EXISTENCE_TEMPERATURE).
        logit = self.existence_head(feature) + EXISTENCE_LOGIT_SHIFT  # (B, N); bfloat16 under autocast
        existence = torch.sigmoid(logit / self.existence_temperature.to(logit.dtype))  # (B, N)
        pose = torch.sigmoid(self.pose_head(feature)).view(B, self.n_branches, -1)  # (B, N, 16)
        latent = pose[..., :Z_DIM]  # Z_i = sigmoid(.), (B, N, Z)   NOTE(official code)
        # NOTE(official code): A_i = [I | 0] + (sigmoid(.) - 0.5): the affine is learned as a
        # bounded offset from the identity, so p_local = A_i p' starts near p and every
        # entry of A_i - [I | 0] stays in [-0.5, 0.5] (RELEASE_AFFINE_BOUND; offset_scale
        # widens it).
        offset = (pose[..., Z_DIM:] - 0.5).view(B, self.n_branches, 3, 4) * self.offset_scale  # (B, N, 3, 4)
        affine = offset + identity_affine(voxels.device, voxels.dtype)
        return EncoderOutput(affine=affine, latent=latent, existence=existence)

    @torch.no_grad()
    def reset_branch_rows(self, i: int) -> None:
        """The part of revive(i) that lives in E: re-draw the last layer's rows for P_i, Z_i, A_i
        (and set P_i's temperature T_i back to the release's 1).

        Paper Section 3.3: revive(i) re-initialises "the portion of the last layer of E that
        affects A_i, Z_i, and P_i". Weights are drawn as nn.Linear draws them, biases are zero,
        so the revived branch starts near A_i = [I | 0] (see forward) and near-absent.
        NOTE(official code): the release zeroes only some bias entries and draws the rest
        from N(0, 0.1); we zero all of them so every revived part starts at the identity.
        """
        for head, rows in self._row_blocks(i):
            bound = 1.0 / math.sqrt(head.in_features)  # nn.Linear's default uniform bound
            head.weight[rows].uniform_(-bound, bound)
            head.bias[rows].zero_()
        self.existence_temperature[i] = RELEASE_EXISTENCE_TEMPERATURE  # see RELEASE_EXISTENCE_TEMPERATURE

    def _row_blocks(self, i: int) -> list[tuple[nn.Linear, slice]]:
        """Branch i's rows of each head: P_i's one row, then Z_i's and A_i's 16."""
        return [(head, slice(i * width, (i + 1) * width))
                for head, width in ((self.existence_head, 1), (self.pose_head, Z_DIM + AFFINE_ENTRIES))]

    def branch_rows(self, i: int) -> list[tuple[nn.Parameter, slice]]:
        """(weight, rows) for the last layer's rows that reset_branch_rows(i) re-draws."""
        return [(w, rows) for head, rows in self._row_blocks(i) for w in (head.weight, head.bias)]


def identity_affine(device=None, dtype=None) -> torch.Tensor:
    """[I | 0], the 3 x 4 affine that leaves a point where it is."""
    return torch.eye(3, 4, device=device, dtype=dtype)
