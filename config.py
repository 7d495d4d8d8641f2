"""The settings of a DAE-Net run: one dataclass, `TrainConfig`, with a comment on every field
(paper Sections 3.3 "Overcoming local minima" and 3.4 "Training details" for the training
scheme, Section 3.2's Eq. 6 for the loss weights, Section 4 for the data and the ablation's
switches).

    "We set branch number N=16 ... We train each model 2N eras with each era consisting of
     125,000 iterations of training. In each iteration, we set the mini-batch size to 16. The
     model is trained with Adam optimizer with a learning rate of 0.0002."

The defaults are the toy CPU run's (`python trainer.py`); beside each field that has one
is the paper's value, or the release's where the paper gives none. `PAPER_SETTINGS` is
`--paper`: the paper's training settings and the release's network and loss details at once
(gamma is still chosen per category). `CATEGORY_SETTINGS` holds what a toy category chooses
itself, as the paper chooses gamma per category: the fields left None take it. The `bf16`
default reads the CPU's flags (`cpu_has_native_bf16`). `TrainConfig.validate` refuses,
before any step, settings that cannot train; `BEFORE_FIELD_EXISTED` says what a run saved
before a field existed did.
`parse_args` makes every field a command-line option of `python trainer.py`.
`fast_cpu_settings` (flushed denormal floats and `keep_freed_memory`, a glibc malloc setting)
is what `trainer.py` and `bench.py` set for the process before a step: faster, the same numbers.

Fed by: `toy_data.py` (the categories) and `losses.py` (ALPHA, BETA, SUM_WEIGHT).
Consumed by: `trainer.py` (one option per field, the run), `checkpoints.py` (a saved
`config.json` back into a TrainConfig), `sweep.py`, `ablation.py` (Table 2's variants as
TrainConfigs), `bench.py` and `toy_data.py`.
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import math
import os
import sys
from dataclasses import dataclass, field, fields

import torch

from branches import RELEASE_TEMPLATE_TEMPERATURE
from encoder import RELEASE_EXISTENCE_TEMPERATURE
from losses import ALPHA, BETA, SPARSITY_FORMS, SUM_WEIGHT
from toy_data import CATEGORIES, CELL_RULES, DEFAULT_CATEGORY

# CPU flags (Linux's /proc/cpuinfo names) of native bfloat16 arithmetic: with either, oneDNN
# runs bfloat16 matmuls in hardware and `--bf16` makes the toy step faster (README, "Speed
# and memory"). Without them PyTorch emulates bfloat16 matmuls, 16 times slower than float32;
# `--bf16` then computes the step's products on float32 kernels instead (precision.py), the
# same numbers at about twice a float32 step, still too slow for the main job's budget, so
# the default stays float32 there.
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_has_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True if the CPU lists a NATIVE_BF16_FLAGS flag (False where there is no /proc/cpuinfo)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return any(flag in line.split() for flag in NATIVE_BF16_FLAGS)
    except OSError:
        pass
    return False


# glibc's malloc gives every block above its mmap threshold (128 KB at first, raised as such
# blocks are freed, to at most 32 MB) back to the kernel when it is freed, and trims the top of
# its heap above 128 KB. A training step allocates and frees its (N, B * P, H) activations,
# 1 to 13 MB each, so each step got them as fresh pages, and touching a fresh 4 KB page
# faults: about 12,000 minor page faults per bfloat16 toy step (`python bench.py` counts
# them). With the threshold fixed at its maximum and the trim far above a step's needs, freed
# blocks stay in the process and the next step reuses them (EXPERIMENTS.md, "Speed and memory":
# a step 11% faster here). The peak memory grows little (the quick start's 1,084 MB against
# 1,008 before); blocks above 32 MB (the paper-sized step's) still come from the kernel.
MALLOC_MMAP_THRESHOLD = 32 * 2**20  # bytes; glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)
MALLOC_TRIM_THRESHOLD = 2**30  # bytes of free heap top kept before any is returned
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed blocks for reuse (see MALLOC_MMAP_THRESHOLD); True if
    it did, False where the C library is not glibc (mallopt missing) or refused."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD)) and \
        bool(mallopt(M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD))


def fast_cpu_settings() -> None:
    """Process-wide settings that make a CPU step faster without changing what it computes."""
    torch.set_flush_denormal(True)  # saturated sigmoids make denormal floats, slow on x86 CPUs
    keep_freed_memory()


def option(name: str) -> str:
    """The command-line option of a TrainConfig field: iters_per_era -> --iters-per-era."""
    return "--" + name.replace("_", "-")


def from_era_on(start: int, era: int) -> bool:
    """Whether era `era` (0-based) is era `start` (1-based, as the options count; 0 = never) or later."""
    return start > 0 and era + 1 >= start


# "Typically, different shape categories require different gamma values to achieve
#  desirable segmentation quality, therefore tuning gamma is often necessary." (Section 3.2)
# The toy categories' own choices, for the TrainConfig fields left None. Chairs: ten times
# the default gamma from era 9 on (the paper's largest gamma, 0.02), which pushes down the
# existence of the arms on armless chairs once the parts have formed. Continued from the
# same era-8 runs, 3 seeds in bfloat16 and 3 in float32, it lifted the chair's mean by
# 0.016 and 0.028 (5 of the 6 seeds; EXPERIMENTS.md, "What was tried", sessions 14 and 15;
# the main job's own draw, seed 0 on 2 threads, fell by 0.012: Quick start). On
# tables and lamps a late gamma of 0.01 lowered the means (-0.007, -0.016; session 13), so
# they keep one gamma throughout. Chairs also label and train their last three eras with
# sharper existence scores (existence temperature 0.25 from era 9 on, not in the paper):
# continued from the same era-8 runs, 6 seeds in bfloat16, it lifted the chair's mean by
# 0.005 and cut its spread from 0.011 to 0.004 (3 seeds up by 0.007-0.025, 3 down by
# 0.004-0.008), and the main job's own draw by 0.025 (EXPERIMENTS.md, "What was tried",
# session 27).
# On tables and lamps (3 seeds each, the same way) it lowered the means (-0.021, -0.003;
# table seed 0 fell into the pedestal-shelf minimum), so lamps keep the release's P_i. Tables
# take it since session 58: as the bfloat16 main job on today's half-batch tables (session
# 27's pilot was continued runs with the old full batch) it lifted table seeds 0-2 by 0.014
# (session 56) and six fresh seeds 12-17 from 0.847 to 0.863 (sessions 57-58, a
# pre-registered rule of +0.015 on those and over all nine seeds, none down by more than
# 0.05: nine seeds 0.852 against 0.837; with seeds 9-11, twelve seeds +0.021; EXPERIMENTS.md,
# "The table's existence temperature from era 9 on fresh seeds").
# And chairs train their last three eras with an inside clamp of 0.1 (not in the paper or
# the release): continued from the same era-8 runs, 9 seeds in bfloat16, it lifted the
# chair's mean by 0.006 (8 of the 9 seeds; over 3 more seeds trained to test it, 12 seeds
# +0.004, 10 up) and the main job's own draw by 0.016, as the
# seat took fewer of the cells it shares with the legs, back and arms (EXPERIMENTS.md, "What was
# tried", session 29). On tables (3 seeds) it lowered the mean by 0.022, on lamps it moved
# it by +0.001, so they keep the paper's squared error.
LATE_GAMMA = 0.01  # what --late-gamma-from-era alone turns on: 5x the default gamma
# Tables train on half the batch with twice the steps (8 shapes a step, 2,000 steps an era;
# since session 43): as the main job on an AMD EPYC (float32 steps, 8-10 of the 11 eras in
# the cap) it lifted the table's mean over seeds 0-5 from 0.791 to 0.822 (+0.031, no seed
# down by more than 0.018), and on one thread over the same seeds by 0.016 (EXPERIMENTS.md,
# "Half the batch as the table's main job"). It was not measured with native bfloat16. On
# chairs the main job scored lower with it (0.883 against 0.894, seed 0, session 35), on
# lamps level (0.826 against 0.817 over three seeds, one down by 0.056; session 42), so
# they keep 16 shapes and 1,000 steps.
HALF_BATCH, TWICE_THE_STEPS = 8, 2000
# Lamps train their first three eras without the deformers D_i (not in the paper or the
# release; since session 43): placed by A_i alone, a lamp's parts no longer fall into the
# arc-lamp minimum as often, where the branch of the shades bends its template into the arc
# lamps' arm. On an AMD EPYC in float32 it lifted the lamp's mean over seeds 0-5 on one
# thread from 0.816 to 0.908, and the main job's over seeds 0-2 from 0.817 to 0.901, every
# seed up (EXPERIMENTS.md, "The lamps' first eras without the deformers"). On chairs and
# tables it lowered every seed tried (session 44: one thread, seeds 0-2, chair 0.827 against
# 0.887, table 0.813 against 0.847), so they keep D_i from the start. Two or four eras
# scored like three on lamps (0.895, 0.908 against 0.902). With native bfloat16, as the main
# job (session 55): four eras 0.890 against 0.884 on seeds 0-2 (under the +0.02 asked), five
# 0.900 against 0.885 over seeds 0-10 but seed 4 down by 0.063; on six fresh seeds
# (session 56) five lost by 0.034 (seed 15 by 0.121; seventeen seeds 0.889 against 0.891),
# falling into a minimum of its own (a shade branch on the arc lamps' pole), so three stays.
LAMP_AFFINE_ONLY_ERAS = 3
CATEGORY_SETTINGS: dict[str, dict] = {
    "chair": dict(late_gamma_from_era=9, late_gamma=0.02, existence_temperature_from_era=9,
                  inside_clamp_from_era=9),
    "table": dict(batch_size=HALF_BATCH, iters_per_era=TWICE_THE_STEPS,
                  existence_temperature_from_era=9),
    "lamp": dict(affine_only_eras=LAMP_AFFINE_ONLY_ERAS),
}
NO_CATEGORY_SETTINGS = dict(late_gamma_from_era=0, late_gamma=LATE_GAMMA,  # the paper's data
                            existence_temperature_from_era=0, inside_clamp_from_era=0,
                            batch_size=16, iters_per_era=1000, affine_only_eras=0)


def category_settings(category: str | None) -> dict:
    """The fields a toy category chooses itself (None: the paper's data, which chooses none)."""
    return {**NO_CATEGORY_SETTINGS, **CATEGORY_SETTINGS.get(category, {})}


@dataclass
class TrainConfig:
    """Defaults are the toy CPU run's; the paper's settings are given beside each field."""

    # --- data ---
    category: str = DEFAULT_CATEGORY  # toy category (toy_data.CATEGORIES); paper: one model per category
    data: str = ""  # a BAE-Net HDF5 training file (paper_data.py); "" = the toy category
    test_data: str = ""  # with `data`: the HDF5 test file, labelled points in points/ beside it
    data_seed: int = 0  # seed of the toy shapes (fixed, so runs with other `seed`s see the same data)
    # training shapes; paper: the whole category (55 to 5,263 shapes). 1,024 rather than 256:
    # with --mask-offsets it lifted the 9-run mean of every category but lamp (EXPERIMENTS.md,
    # "Results in detail"); a larger set only costs data time (about 12 s) and the era-end measure.
    n_train: int = 1024
    n_test: int = 100  # held-out shapes that carry part labels, for the test mIoU
    # encoder input R; paper: 64. 16 trains best per CPU minute (FINDINGS.md); 32, with the
    # query points still on the 16^3 grid, trained chairs worse (EXPERIMENTS.md, "What was
    # tried")
    voxel_resolution: int = 16
    sample_resolution: int = 16  # grid the query points come from; paper release: 32 or 64
    points_per_shape: int = 512  # query points per shape per step; paper release: 2,048 at 32^3
    # Coarse to fine (not in the paper): from this era on (1-based; 0 = never) the training
    # query points, their targets V[p] and the era-end IoU come from the finer
    # `fine_resolution` grid, as many points per step. The parts are found on the coarse
    # grid, which trains them best per CPU minute (FINDINGS.md), and only their boundaries
    # are drawn on the fine one, whose resolution ceiling is higher (chair 0.961 at 32^3
    # against 0.928 at 16^3, baseline.resolution_ceiling). The kept era's IoU is measured
    # again on the fine points before the first fine era, so keep-or-revert compares like
    # with like (Trainer.era_tensors). From era 9 on, it trained chairs worse (EXPERIMENTS.md,
    # "What was tried": the parts thinned and the arms went to the seat), so it is off.
    fine_from_era: int = 0
    fine_resolution: int = 32  # the grid of the fine eras; BAE-Net's files hold 16, 32 and 64
    # How a toy cell of V and of the query grid is filled (toy_data.CELL_RULES): "max" = any
    # of its 64^3 sub-cells is inside (max-pooled, like the paper's data; parts grow by up
    # to a cell), "centre" = its centre is inside (no growth; it trained chairs worse,
    # EXPERIMENTS.md, "What was tried"), "fraction" = V and the query cells as "max", each V[p] the
    # share of its cell inside (a soft target; not the paper's binary data), "grown" = "max"
    # with every 64^3 sub-cell beside an inside one inside too, so every labelled surface
    # point lies in an inside cell (toy_data.make_toy_set).
    toy_cells: str = "max"
    # False: every pedestal table stands on its column alone, without the foot (a disc or a
    # cross of bars on the floor, labelled legs) that the runs take for a low shelf
    # (toy_data.make_toy_set's `table_feet`; EXPERIMENTS.md, "Tables without the pedestal's
    # foot"). It changes the data, not the method; the default keeps the foot (decided in
    # session 42: README.md, "Where the bar stands").
    toy_table_feet: bool = True
    # Move each training query point to a uniform random place inside its cell of the
    # sample grid, with the cell's own target V[p] (a voxel's occupancy holds at every place
    # in it), instead of always the cell centre. The labelled surface points that are scored
    # lie between cell centres, where a network fitted only at the centres is unconstrained
    # (diagnose.py's unclaimed points). On, it cut those points on the test chairs (3.0%
    # against 4.0%) and trained chairs worse (EXPERIMENTS.md, "What was tried"), so it is off.
    # The era-end IoU is measured at the centres either way.
    query_jitter: bool = False
    transductive: bool = False  # True: also train on the test shapes (unlabelled), the paper's protocol
    # --- network ---
    # N; paper: 16 (8 for categories with few parts). 12 segments the toy chairs and tables
    # clearly better than 8 within the time budget (EXPERIMENTS.md, "What was tried"); 16
    # is slower per step and was not better after as many steps. Nor are fewer better on
    # the categories with fewer parts (session 55, bfloat16 main job): lamp N = 8 seed 0
    # 0.733 against 0.849, table N = 10 seeds 0-2 0.821 against 0.817 with two seeds down.
    branches: int = 12
    hidden: int = 32  # hidden width of D_i and G_i; paper release: 64
    # ef, the encoder's first channel count; paper release: 16. 16 since session 7 (8 before):
    # it lifted every chair seed by 0.02-0.05 and made a run about 15% longer (EXPERIMENTS.md,
    # "Results in detail"); the encoder is a small part of a step, the N branch MLPs the rest.
    # 32 as the bfloat16 main job (session 57): chairs 0.865 against 0.889 on seeds 0-2
    # (seed 1 down by 0.054); lamps 0.898 against 0.884 on seeds 0-2, but a fresh seed down
    # by 0.074 and runs up to 9.5 minutes. So 16 stays (EXPERIMENTS.md, "The encoder twice as
    # wide, for chairs and lamps").
    encoder_width: int = 16
    deform: bool = True  # use the deformers D_i (False = the ablation's affine-only T)
    # Not in the paper or the release: the first `affine_only_eras` eras train without D_i
    # (dp = 0, the ablation's T), so that each part is placed by A_i alone before its
    # template can be bent into another part's shape; D_i joins from the next era on
    # (TrainConfig.era_deform). A step without D_i costs about two thirds. 0 = D_i from the start.
    # None (the default) = the toy category's choice, CATEGORY_SETTINGS: 3 for lamps, 0 for
    # the rest and for the paper's data.
    affine_only_eras: int | None = None
    # The ablation's base model B (Section 4.2; ablation.py): affine=False drops A_i
    # (p_i^local = p), template_latent=True conditions G_i on the shape's Z_i, G_i(p, Z_i).
    affine: bool = True  # use the affine transforms A_i (False = the ablation's B)
    # The largest |entry| of A_i - [I | 0]: of its 3 x 3 part (scale and shear) and of its
    # translation column. Release: 0.5 each (encoder.RELEASE_AFFINE_BOUND); the paper gives none.
    affine_bound: float = 0.5
    translation_bound: float = 0.5
    template_latent: bool = False  # G_i(p_hat, Z_i) instead of a shared template G_i(p_hat)
    # --- loss (Eq. 6) ---
    gamma: float = 0.002  # weight of L_sparse; paper: chosen per category from 0.02/0.01/0.002/0.001
    # Not in the paper (one gamma throughout): from era `late_gamma_from_era` on (1-based;
    # 0 = never) L_sparse is weighted by `late_gamma` instead, so that the last eras push
    # the existence P_i of parts a shape lacks further down once the parts have formed
    # (era_gamma). None (the default) = the toy category's choice, CATEGORY_SETTINGS: on
    # for chairs, off for the rest and for the paper's data.
    late_gamma_from_era: int | None = None
    late_gamma: float | None = None  # the late eras' gamma; None = the category's (else LATE_GAMMA)
    # L_sparse's form (losses.sparsity_loss): "paper" = Eq. 5, -E_i (1 - E_V P_i)^2, concave,
    # so a branch on more shapes pays less for each; "linear" (not in the paper or the
    # release) = E_i E_V P_i, the same cost for every existence, so one branch drawing a
    # rare part of one structure and a common part of another (the shelf branch on the
    # pedestal's foot) gains nothing from L_sparse. Screened on every category in session 54
    # and not adopted: it left those minima in place (EXPERIMENTS.md, "A linear `L_sparse`").
    sparsity: str = "paper"
    # Not in the paper or the release: from era `existence_temperature_from_era` on (1-based;
    # 0 = never) P_i = sigmoid((logit - 8) / T) with T = `existence_temperature` instead of 1
    # (encoder.RELEASE_EXISTENCE_TEMPERATURE), so the last eras train, and the scores label,
    # with existence scores pushed towards 0 or 1. The aim: a branch that the encoder half
    # believes in on a shape that lacks its part (P_i of a few hundredths to 0.7 on armless
    # chairs) wins label(p) = argmax_i P_i G_i(p) wherever the right part's occupancy is low;
    # a sharper P_i leaves it nothing to win with (EXPERIMENTS.md, "Reading it honestly",
    # the gate).
    # None (the default) = the toy category's choice, CATEGORY_SETTINGS: from era 9 on for
    # chairs and tables (tables since session 58: +0.016 over nine seeds of the bfloat16 main
    # job), never for lamps (session 58's main job on seeds 0-2: -0.001) and the paper's data.
    existence_temperature_from_era: int | None = None
    existence_temperature: float = 0.25  # T of those eras; 0.25 maps P_i = 0.1 to 1.5e-4, 0.9 to 0.9998
    # Not in the paper or the release: from era `template_temperature_from_era` on (1-based;
    # 0 = never, the default) G_i = sigmoid(g_i / T_G) with T_G = `template_temperature`
    # instead of 1 (branches.RELEASE_TEMPLATE_TEMPERATURE), so the last eras train, and the
    # scores label, with every template's flat top lifted towards 1 and its 0.5 level set
    # where it was. The aim: where two parts meet, the part whose template tops out higher
    # takes the shared cells (the seat takes the tops of the legs). Off by default: from era 9
    # on at T_G = 0.5, nine chair seeds moved by -0.001 on average (six seeds had shown
    # +0.003), at 0.25 six seeds by -0.012, and three table seeds by -0.046 (EXPERIMENTS.md,
    # "What was tried", session 28).
    template_temperature_from_era: int = 0
    template_temperature: float = 0.5  # T_G of those eras; 0.5 maps a top of 0.90 to 0.988, 0.75 to 0.90
    # Not in the paper or the release: from era `inside_clamp_from_era` on (1-based; 0 =
    # never) Eq. 2-3 penalise an inside point only below 1 - `inside_clamp` (O_sum still above
    # 1 too), the mirror of the release's outside clamp (losses.py). Each template levels off
    # at a top of its own below 1, and where two parts fill the same cells Eq. 2's squared
    # error let the part with the higher top (the chair's seat) explain them at less loss,
    # so it took the tops of the legs; at or above 1 - c no part gains by taking a cell
    # (EXPERIMENTS.md, "Which side of a boundary the shared cells go to"). None (the default) = the
    # toy category's choice, CATEGORY_SETTINGS: from era 9 on for chairs, never for the rest
    # and for the paper's data.
    inside_clamp_from_era: int | None = None
    inside_clamp: float = 0.1  # c of those eras: an inside O at 0.9 or more is explained
    alpha: float = ALPHA  # weight of L_recon^max; paper: 0.1 (0 = the ablation's B_S)
    sum_weight: float = SUM_WEIGHT  # weight of L_recon^sum; Eq. 6: 1 (0 = the ablation's B_M)
    beta: float = BETA  # weight of L_deform; paper: 100
    outside_clamp: float | None = None  # release: 0.1 (losses.py); None = the paper's plain squared error
    # NOTE(official code): offsets weighted by the detached G_i in L_deform, as the release
    # does, so deforming empty space costs nothing; the paper's Eq. 4 weighs every offset.
    # On (since session 5): see n_train above; --no-mask-offsets for the paper's Eq. 4.
    mask_offsets: bool = True
    warmup: bool = True  # release: regularisers ramp 0.001x -> 1x within each era (losses.era_warmup_weight)
    affine_weight: float = 0.0  # weight of the release's affine term (losses.affine_loss); paper and release: 0
    # --- optimisation and the training scheme (Section 3.3-3.4) ---
    # M; paper: 125,000. None (the default) = the toy category's choice, CATEGORY_SETTINGS:
    # 2,000 for tables, 1,000 for the rest and for the paper's data
    iters_per_era: int | None = None
    # K; paper: 2N = 32. 11 since session 9 (8 before): with the era-end IoU twice as fast,
    # 11 eras end 7.9 minutes into the main job on 2 threads (9.3 at session 8's slower
    # speed), inside its 9.5-minute cap, and eras 9-11 lifted every category's mean over 3
    # seeds (EXPERIMENTS.md, "Results in detail"). A 12th would not start at session 8's speed.
    eras: int = 11
    # Wall-clock cap from the program's start (making the data included), checked at era
    # boundaries: no era starts that would end past it. 9.5 leaves half a minute of the main
    # job's 10 for the final scores and figures (under 10 s in the quick start). None = no cap.
    minutes: float | None = 9.5
    # shapes per step; paper: 16. None (the default) = the toy category's choice,
    # CATEGORY_SETTINGS: 8 for tables, 16 for the rest and for the paper's data (8, with
    # 2,000 steps an era, as the chair's and the lamp's bfloat16 main job in session 59: the
    # chair's late eras no longer fit the cap, and a lamp seed fell by 0.035; EXPERIMENTS.md,
    # "Half the batch for chairs and lamps, in bfloat16")
    batch_size: int | None = None
    # bfloat16 autocast for the training step's forward pass: matmuls and activations in
    # bfloat16; weights, Adam, the era-end IoU and every score in float32. Default: on for a
    # CPU run on a CPU with native bfloat16 (cpu_has_native_bf16), where it made the toy step
    # 1.5x faster and trained chairs and tables as well (EXPERIMENTS.md, "Speed and memory"
    # and "Results in detail"); off elsewhere: without native kernels a bfloat16 step costs
    # about twice a float32 one even with precision.py's float32 products, too slow for the
    # main job (GPUs were not measured here). The paper trains in float32.
    bf16: bool = field(default_factory=lambda: not torch.cuda.is_available() and cpu_has_native_bf16())
    lr: float = 1e-3  # Adam learning rate; paper: 2e-4 (a fresh Adam each era, as the release)
    # The learning rate at an era's last step as a fraction of `lr`, reached on a half cosine
    # from `lr` at the era's first step (trainer.era_learning_rate); 1 = constant, as the
    # paper and the release. Not in the paper: an era that ends on small steps ends on
    # settled weights, which is what its keep/revert IoU judges. 0.1 trained chairs worse
    # and tables no better (EXPERIMENTS.md, "What was tried").
    era_lr_floor: float = 1.0
    # Not in the paper or the release: the first `era_lr_warmup` steps of every era ramp the
    # learning rate linearly from lr / W to lr (W = this; 0 = off, the release's constant lr;
    # trainer.era_learning_rate). Each era starts a fresh Adam (OFFICIAL_NOTES.md), whose
    # first steps move every weight by about lr in the sign of its gradient, since its moment
    # estimates hold one gradient: some four times the steady step of a weight whose gradient
    # is mostly noise (an average over 1 / (1 - beta1) = 10 steps). The ramp takes that kick
    # off the parts the era did not revive (and slows the revived ones' first steps too).
    # Off: W = 100 as the bfloat16 main job (session 59) put lamp seed 0 in the arc-lamp
    # minimum (0.758 against 0.849) and lifted table seeds 0-2 by 0.028, then lost 0.025 on
    # six fresh table seeds (EXPERIMENTS.md, "A learning-rate warm-up at every era's start").
    era_lr_warmup: int = 0
    # Not in the paper or the release: one Adam for the whole run instead of a fresh one per
    # era (OFFICIAL_NOTES.md). The weights an era does not revive keep their moment
    # estimates, so the era starts without the fresh Adam's kick (see era_lr_warmup) and
    # with steps scaled by what their gradients were; the revived weights' moments restart
    # at the era's first gradient g (m = g, v = g^2: a fresh Adam's bias-corrected
    # estimates after one step; trainer.restart_moments). A kept era's moments are kept with
    # its weights, a revert restores both, and the checkpoint holds them for --resume.
    # Screened in float32 on one thread (session 61): lamp seeds 0-2 +0.021 (seed 0 out of
    # the arc-lamp minimum), but fresh lamp seeds 3-5 -0.015 and chair seeds 0-2 -0.002, so
    # off (EXPERIMENTS.md, "One Adam for the whole run").
    keep_adam: bool = False
    # Not in the paper or the release: with a decay d > 0, an era ends on the exponential
    # moving average of its weights (trainer.WeightAverage: a <- d a + (1 - d) w after every
    # step) instead of on its last step's weights; keep-or-revert judges that average and the
    # next era starts from it. The idea: constant-lr Adam ends an era on noisy weights, and
    # the average settles them without the smaller steps of era_lr_floor. 0 = off (d = 0
    # would end on the last weights anyway). 0.995 (about an era's last 200 steps) settled the
    # chairs' reconstruction but lowered the table and lamp means (EXPERIMENTS.md, "What was
    # tried").
    weight_average: float = 0.0
    revive: bool = True  # the scheme R: revive dead + oldest, keep or revert (False: one plain run)
    dead_threshold: float = 0.1  # a branch is dead below this mean existence; paper: 10%
    # NOTE(official code): keep an era if (1 - IoU) < 1.05 (1 - IoU_kept), i.e. allow 5% more
    # reconstruction error than the last kept era. The paper says "better"; the tolerance lets
    # a revive that splits or merges a part survive a tiny loss of IoU.
    keep_tolerance: float = 1.05
    # Not in the paper or the release (session 20's trial, EXPERIMENTS.md, "What was tried"): an era
    # that the keep rule would revert trains on for one more era from its own weights, with no
    # revives, and is judged again at that era's end against the same kept IoU; reverting then
    # undoes both eras. So a revived branch gets two eras to be rebuilt before its revive is
    # judged. The last era gets no grace era (nothing follows it to judge), nor one whose
    # next era trains on another grid (fine_from_era: its IoU would not compare).
    revive_grace: bool = False
    # Not in the paper or the release: a revert restores the branches' ages with their
    # weights (Trainer.kept_ages, which age by one each era like the ages do). The release
    # leaves a reverted revive's age at 0, so the rotation moves on to the next oldest branch
    # and the branch whose revive failed keeps its old weights for another N eras; with this
    # the same branch is revived again next era, from a fresh draw. The paper's age is how
    # long a branch's weights have lived, and after a revert its old weights are back. Off:
    # on six table seeds +0.017, short of the +0.02 asked, and a revive that keeps failing
    # locks the rotation on its branch (EXPERIMENTS.md, "Ages restored on a revert").
    revert_ages: bool = False
    iou_points_per_shape: int = 2048  # points per shape for the era-end IoU and existence rates
    # --- run ---
    seed: int = 0  # seed of the weights and of the batch order
    device: str = field(default_factory=lambda: "cuda" if torch.cuda.is_available() else "cpu")
    out: str = ""  # run folder; "" = runs/<category>-<seed>
    log_every: int = 0  # also print a progress line every this many steps (0 = once per era)
    threads: int = 0  # CPU threads for torch; 0 = torch's default (all cores)
    figures: bool = True  # draw the figures (visualize.py) into the run folder at the end
    # After each era, also score the kept weights on the labelled test shapes (history's
    # `test_miou`, for the curves and bench.py's quality clock). It never steers training:
    # keep/revert uses the training reconstruction only. About a second per era.
    track_test_miou: bool = True

    def __post_init__(self):
        """Fill the fields left None with the toy category's choice (CATEGORY_SETTINGS)."""
        for name, value in category_settings(self.category if not self.data else None).items():
            if getattr(self, name) is None:
                setattr(self, name, value)

    def protocol(self) -> str:
        """Which shapes the test scores are of, as every printed and written score names it:
        "transductive" (the paper's protocol, trained on too) or "held-out" (never seen)."""
        return "transductive" if self.transductive else "held-out"

    def query_cell_size(self, resolution: int | None = None) -> float:
        """The width of a query cell of the `resolution` grid (default: sample_resolution)
        when `query_jitter` is on (trainer.sample_batch), else 0."""
        return 1.0 / (resolution or self.sample_resolution) if self.query_jitter else 0.0

    def is_fine_era(self, era: int) -> bool:
        """Whether era `era` (0-based) trains on the `fine_resolution` grid (`fine_from_era`)."""
        return from_era_on(self.fine_from_era, era)

    def era_deform(self, era: int) -> bool:
        """Whether era `era` (0-based) trains with the deformers D_i: `deform`, after the
        first `affine_only_eras` eras."""
        return self.deform and era >= self.affine_only_eras

    def era_gamma(self, era: int) -> float:
        """The weight of L_sparse in era `era` (0-based): `late_gamma` from `late_gamma_from_era` on."""
        return self.late_gamma if from_era_on(self.late_gamma_from_era, era) else self.gamma

    def era_existence_temperature(self, era: int) -> float:
        """The existence temperature T of era `era` (0-based): `existence_temperature` from
        `existence_temperature_from_era` on, else the release's 1."""
        if from_era_on(self.existence_temperature_from_era, era):
            return self.existence_temperature
        return RELEASE_EXISTENCE_TEMPERATURE

    def era_template_temperature(self, era: int) -> float:
        """The template temperature T_G of era `era` (0-based): `template_temperature` from
        `template_temperature_from_era` on, else the paper's 1."""
        if from_era_on(self.template_temperature_from_era, era):
            return self.template_temperature
        return RELEASE_TEMPLATE_TEMPERATURE

    def era_inside_clamp(self, era: int) -> float | None:
        """The inside clamp of era `era` (0-based): `inside_clamp` from `inside_clamp_from_era`
        on, else None (the paper's plain squared error inside)."""
        return self.inside_clamp if from_era_on(self.inside_clamp_from_era, era) else None

    def validate(self) -> None:
        positive = ["n_train", "n_test", "points_per_shape", "branches", "hidden", "encoder_width",
                    "iters_per_era", "eras", "batch_size", "iou_points_per_shape"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{option(name)} must be at least 1, got {getattr(self, name)}")
        for name in ["seed", "data_seed", "log_every", "threads", "fine_from_era",
                     "affine_only_eras", "late_gamma_from_era",
                     "existence_temperature_from_era", "template_temperature_from_era",
                     "inside_clamp_from_era", "era_lr_warmup"]:
            if getattr(self, name) < 0:
                raise ValueError(f"{option(name)} must be >= 0, got {getattr(self, name)}")
        for name in ["gamma", "late_gamma", "alpha", "beta", "sum_weight", "affine_weight"]:
            value = getattr(self, name)
            if not 0 <= value < math.inf:  # `not` so that nan is refused too
                raise ValueError(f"{option(name)} must be a finite number >= 0, got {value}")
        if self.alpha == 0 and self.sum_weight == 0:
            raise ValueError("--alpha 0 with --sum-weight 0 leaves no reconstruction loss to train on")
        for name in ["lr", "keep_tolerance", "affine_bound", "translation_bound", "existence_temperature",
                     "template_temperature"]:
            value = getattr(self, name)
            if not 0 < value < math.inf:
                raise ValueError(f"{option(name)} must be a finite number > 0, got {value}")
        if not 0 < self.era_lr_floor <= 1:  # a fraction of lr
            raise ValueError(f"{option('era_lr_floor')} must be in (0, 1], got {self.era_lr_floor}")
        if not 0 <= self.weight_average < 1:  # a decay: 1 would never move from the era's start
            raise ValueError(f"{option('weight_average')} must be in [0, 1), got {self.weight_average}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"--minutes must be > 0 (or 'none'), got {self.minutes}")
        if not 0 <= self.dead_threshold <= 1:  # a fraction of shapes
            raise ValueError(f"--dead-threshold must be in [0, 1], got {self.dead_threshold}")
        if self.outside_clamp is not None and not 0 <= self.outside_clamp < 1:  # an occupancy
            raise ValueError(f"--outside-clamp must be in [0, 1) or 'none', got {self.outside_clamp}")
        if not 0 < self.inside_clamp < 1:  # a shortfall of an occupancy below 1
            raise ValueError(f"--inside-clamp must be in (0, 1), got {self.inside_clamp}")
        for name in ("voxel_resolution", "sample_resolution", "fine_resolution"):
            if getattr(self, name) not in (16, 32, 64):
                raise ValueError(f"{option(name)} must be 16, 32 or 64, got {getattr(self, name)}")
        if self.sample_resolution > 16 and self.points_per_shape > self.sample_resolution ** 3:
            raise ValueError(f"--points-per-shape {self.points_per_shape} is more than the grid holds")
        if self.fine_from_era and self.fine_resolution <= self.sample_resolution:
            raise ValueError(f"{option('fine_resolution')} must be finer than --sample-resolution "
                             f"{self.sample_resolution}, got {self.fine_resolution}")
        for name in ("data", "test_data"):
            if getattr(self, name) and not os.path.isfile(getattr(self, name)):
                raise ValueError(f"{option(name)}: no such file {getattr(self, name)}")
        if self.test_data and not self.data:
            raise ValueError("--test-data goes with --data (the toy data brings its own test split)")
        if self.sparsity not in SPARSITY_FORMS:
            raise ValueError(f"{option('sparsity')} must be one of {list(SPARSITY_FORMS)}, got {self.sparsity!r}")
        if self.toy_cells not in CELL_RULES:
            raise ValueError(f"{option('toy_cells')} must be one of {list(CELL_RULES)}, got {self.toy_cells!r}")
        if not self.data and self.category not in CATEGORIES:
            raise ValueError(f"unknown toy category {self.category!r}; choose from {sorted(CATEGORIES)}")
        if not self.toy_table_feet and (self.data or self.category != "table"):
            other = self.data or f"toy {self.category!r}"
            raise ValueError(f"--no-toy-table-feet changes the toy tables only, not {other}")

    def run_dir(self) -> str:
        name = os.path.splitext(os.path.basename(self.data))[0] if self.data else self.category
        return self.out or os.path.join("runs", f"{name}-{self.seed}")

    def data_name(self) -> str:
        if self.data:
            return self.data
        return f"toy '{self.category}'" + ("" if self.toy_table_feet else " (pedestals without a foot)")


# What a run whose config.json (or checkpoint) predates a field did, where that differs from
# the field's default now: such runs trained in float32, with one gamma throughout, the
# release's existence P_i (temperature 1) and the paper's squared error inside (no inside
# clamp). (The template temperature's default, 0 = never, is already what older runs did.)
# Runs from before affine_only_eras trained with D_i from the first era (its 0); batch_size and
# iters_per_era are in NO_CATEGORY_SETTINGS too, but every run saved them.
BEFORE_FIELD_EXISTED = {"bf16": False, **NO_CATEGORY_SETTINGS}

# `--paper`: the paper's settings (Section 3.4) and the release's loss details, for a GPU.
# gamma still has to be chosen per category (OFFICIAL_NOTES.md lists the release's values).
PAPER_SETTINGS = dict(
    branches=16, eras=32, iters_per_era=125_000, batch_size=16, lr=2e-4, bf16=False,  # paper, Section 3.4
    voxel_resolution=64, sample_resolution=32, points_per_shape=8192,  # release: 64^3 input
    hidden=64, encoder_width=16, outside_clamp=0.1, mask_offsets=True, warmup=True,  # release
    minutes=None)


# ----------------------------------------------------------------------------- command line
# Options with a help text of their own; every other TrainConfig field is an option too,
# named after the field (see the comments in TrainConfig above).
HELP = {
    "category": f"toy category, one of {sorted(CATEGORIES)}",
    "branches": "N, the number of branches (parts)",
    "gamma": "weight of L_sparse in Eq. 6",
    "iters_per_era": "M, iterations per era",
    "eras": "K, the number of eras",
    "minutes": "wall-clock budget in minutes, checked at era boundaries",
    "out": "run folder (default runs/<category>-<seed>)",
    "transductive": "the paper's protocol: train on the test shapes too (without their labels)",
}


def _optional_float(text: str) -> float | None:
    return None if text.lower() in ("none", "off") else float(text)


def parse_args(argv=None) -> tuple[TrainConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description="Train DAE-Net on toy shapes and print the test mIoU.")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        default, flag = getattr(defaults, f.name), option(f.name)
        help_text = HELP.get(f.name, "see TrainConfig in config.py") + f" (default: {default})"
        if f.name in NO_CATEGORY_SETTINGS:  # default None: the toy category's choice
            chosen = "".join(f"{c}: {s[f.name]}, " for c, s in CATEGORY_SETTINGS.items() if f.name in s)
            ap.add_argument(flag, type=type(NO_CATEGORY_SETTINGS[f.name]), default=None,
                            help=HELP.get(f.name, "see TrainConfig in config.py") + " (default: the toy category's, "
                            f"config.CATEGORY_SETTINGS; {chosen}else {NO_CATEGORY_SETTINGS[f.name]})")
        elif f.name == "device":
            ap.add_argument(flag, default=None, choices=["cpu", "cuda"], help="cuda when available")
        elif isinstance(default, bool):
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        elif f.name in ("minutes", "outside_clamp"):
            ap.add_argument(flag, type=_optional_float, default=default, help=help_text + "; 'none' = off")
        else:
            ap.add_argument(flag, type=type(default), default=default, help=help_text)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out from its last era")
    ap.add_argument("--overwrite", action="store_true",
                    help="start afresh in a run folder that holds an earlier run (its files are replaced)")
    ap.add_argument("--paper", action="store_true",
                    help="start from the paper's settings (N=16, 64^3, 2N eras of 125,000 steps: a GPU job)")
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--paper" in argv:
        ap.set_defaults(**PAPER_SETTINGS)
    a = ap.parse_args(argv)
    if a.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device is available here")
    cfg = TrainConfig(**{f.name: getattr(a, f.name) for f in fields(TrainConfig) if f.name != "device"})
    if a.device:
        cfg.device = a.device
    try:
        cfg.validate()
    except ValueError as e:
        ap.error(str(e))
    return cfg, a
