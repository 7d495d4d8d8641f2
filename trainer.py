"""Training DAE-Net: eras, revive, keep or revert (paper Sections 3.3 "Overcoming local
minima" and 3.4 "Training details"), and the project's main job.

    "we partition the training into K eras, each containing M iterations ... In the first era,
     we initialize E and revive all the branches. We explicitly track the age of each branch
     ... If the fraction for part i is lower than a threshold (10%), the branch is considered
     'dead' and will be revived. We also revive the oldest branch ... at the end of each era,
     we also compute the average reconstruction error evaluated by IoU ... If the current IoU
     is better than the previous one, we keep the current network weights; otherwise we load
     the network weights of the previous era."

Fed by: `config.py` (the run's TrainConfig, from the command line by `config.parse_args`:
each field is an option, `--paper` sets PAPER_SETTINGS) and `toy_data.py` (or
`paper_data.py`), checked by `shapes.check_shape_set` -> `branches.DAENet` ->
`losses.total_loss`.
Feeds: `evaluate.py` (the test mIoU printed at the end) and the run folder through
`checkpoints.py` (`checkpoint.pt`, `history.json`, `config.json`; also read back by `--resume`).

`python trainer.py` trains on the default toy category and prints the test mIoU. Bad input
(options, data, a checkpoint of another run) stops it before the first step with one line
on stderr and status 2. Ctrl-C stops it between two steps (status 130) and prints the
`--resume` command; a run killed at any moment loses at most the era in progress, and a
resumed run ends with the same weights, bit for bit on the CPU, as an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import copy
import math
import os
import shlex
import signal
import sys
import threading
import time
from dataclasses import asdict

import torch

from branches import DAENet
from checkpoints import (load_resumable, prepare_run_dir, remove_stale_temporaries, save_atomically,
                         write_json)
from config import TrainConfig, fast_cpu_settings, parse_args
from losses import era_warmup_weight, total_loss
from precision import step_arithmetic, step_products
from shapes import ShapeSet, check_shape_set
from toy_data import make_toy_set

OCCUPIED = 0.5  # a point is reconstructed as inside when O_max(p) > 0.5 (IoU, Section 3.3)


def build_model(cfg: TrainConfig) -> DAENet:
    return DAENet(cfg.branches, cfg.voxel_resolution, cfg.encoder_width, cfg.hidden, cfg.deform,
                  affine=cfg.affine, template_latent=cfg.template_latent,
                  affine_bound=cfg.affine_bound, translation_bound=cfg.translation_bound)


# ----------------------------------------------------------------------------- data
def load_data(cfg: TrainConfig, sample_resolution: int | None = None) -> tuple[ShapeSet, ShapeSet | None]:
    """(training shapes, labelled test shapes): the toy category's splits, or the paper's
    HDF5 files (`--data`, `--test-data`; no test set without `--test-data`), with query
    points from the `sample_resolution` grid (default: cfg.sample_resolution)."""
    R = sample_resolution or cfg.sample_resolution
    if cfg.data:
        from paper_data import load_hdf5_set  # needs h5py, which the toy path does not
        res = dict(sample_resolution=R, voxel_resolution=cfg.voxel_resolution)
        train = load_hdf5_set(cfg.data, with_labels=False, **res)
        return train, (load_hdf5_set(cfg.test_data, **res) if cfg.test_data else None)
    common = dict(category=cfg.category, seed=cfg.data_seed, voxel_resolution=cfg.voxel_resolution,
                  sample_resolution=R, cells=cfg.toy_cells, table_feet=cfg.toy_table_feet)
    train = make_toy_set(split="train", n_shapes=cfg.n_train, **common)
    test = make_toy_set(split="test", n_shapes=cfg.n_test, **common)
    return train, test


def training_tensors(cfg: TrainConfig, train: ShapeSet, test: ShapeSet):
    """Voxels (S, R, R, R), points (S, P, 3), values (S, P) on the device. In the transductive
    protocol the test shapes join training (their occupancies only: labels are never used)."""
    parts = [train, test] if cfg.transductive and test is not None else [train]
    cat = lambda name: torch.cat([getattr(s, name) for s in parts]).to(cfg.device)
    return cat("voxels"), cat("points"), cat("values")


def sample_batch(voxels, points, values, batch_size, n_points, gen, cell_size: float = 0.0):
    """B random shapes and n_points random query points of each: (B,R,R,R), (B,n,3), (B,n).

    With `cell_size` (the width 1/R of the grid the points are the cell centres of), every
    point moves to a uniform random place within its own cell; its target stays the cell's
    value V[p], which is the occupancy of every place in that cell (see `TrainConfig.query_jitter`).
    """
    S, P = values.shape
    shapes = torch.randint(S, (batch_size,), generator=gen).to(voxels.device)  # (B,)
    idx = torch.randint(P, (batch_size, n_points), generator=gen).to(voxels.device)  # (B, n)
    # index_select and one advanced index: both far cheaper than points[shapes] on the CPU
    rows = shapes.unsqueeze(1)  # (B, 1)
    p = points[rows, idx]  # (B, n, 3)
    if cell_size:
        p = p + (torch.rand(p.shape, generator=gen) - 0.5).to(p.device) * cell_size
    return voxels.index_select(0, shapes), p, values[rows, idx]


# ----------------------------------------------------------------------------- era-end measures
# Query points per forward pass of `measure`. Its activations are (N, points, H) floats: at the
# toy's N = 12 and H = 32, 16,384 points make 25 MB, under glibc's largest mmap threshold
# (config.MALLOC_MMAP_THRESHOLD, 32 MB), so the blocks freed by one batch serve the next
# instead of coming back from the kernel as fresh pages. Batches of 32 shapes x 2,048 points
# (100 MB) took 6.6 s for the era-end IoU of 1,024 shapes; 8 shapes, 3.0 s (EXPERIMENTS.md, "Speed
# and memory"). The IoU is the same to float rounding (tests/test_trainer.py).
MEASURE_POINTS = 16384


@torch.no_grad()
def measure(model: DAENet, voxels, points, values, n_points: int, batch_size: int | None = None):
    """Over all given shapes: the mean per-shape reconstruction IoU of O_max > 0.5 against V[p]
    (the era's score, Section 3.3) and E_V P_i^V, the fraction of shapes that have part i.
    `batch_size` shapes per forward pass; default: as many as fit MEASURE_POINTS points."""
    batch_size = batch_size or max(1, MEASURE_POINTS // n_points)
    model.eval()
    ious, existence = [], []
    for s in range(0, len(voxels), batch_size):
        p, v = points[s:s + batch_size, :n_points], values[s:s + batch_size, :n_points]
        out = model(voxels[s:s + batch_size], p)
        pred, target = out.o_max > OCCUPIED, v > OCCUPIED
        inter, union = (pred & target).sum(1).float(), (pred | target).sum(1).float()
        ious.append(torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union)))
        existence.append(out.existence)
    model.train()
    return torch.cat(ious).mean().item(), torch.cat(existence).mean(0).cpu()


def branches_to_revive(ages: list[int], existence_rate: torch.Tensor, first_era: bool,
                       dead_threshold: float) -> tuple[list[int], list[int]]:
    """Section 3.3: all branches in the first era; otherwise the dead ones (mean existence below
    the threshold) and the oldest branch (ties: lowest index). Returns (revive, dead)."""
    if first_era:
        return list(range(len(ages))), []
    dead = [i for i, rate in enumerate(existence_rate.tolist()) if rate < dead_threshold]
    alive = [i for i in range(len(ages)) if i not in dead]
    oldest = max(alive, key=lambda i: (ages[i], -i)) if alive else None
    return sorted(dead + ([oldest] if oldest is not None else [])), dead


def keep_era(iou: float, kept_iou: float | None, tolerance: float) -> bool:
    """Keep the era's weights if its reconstruction error is not worse than the kept one's
    (up to `tolerance`, see TrainConfig.keep_tolerance)."""
    return kept_iou is None or (1.0 - iou) < tolerance * (1.0 - kept_iou)


def judge_era(iou: float, kept_iou: float | None, tolerance: float, grace: bool) -> str:
    """"keep" if keep_era keeps the era; otherwise "grace" (train one more era from these
    weights, then judge again; TrainConfig.revive_grace) if `grace` allows it, else "revert"."""
    if keep_era(iou, kept_iou, tolerance):
        return "keep"
    return "grace" if grace else "revert"


# ----------------------------------------------------------------------------- training
def new_optimizer(model: DAENet, lr: float) -> torch.optim.Adam:
    """Adam (Section 3.4) over every weight of the model. `foreach=True` updates all of the
    model's weight tensors (25 in the default model) with one call per arithmetic step
    instead of one per tensor: the same arithmetic, so the same weights to the bit, in
    4.2-5.1 ms a step instead of 6.0-6.5 on sessions 11-12's CPU (EXPERIMENTS.md, "Speed and
    memory"); PyTorch picks it by itself only for GPU tensors."""
    return torch.optim.Adam(model.parameters(), lr=lr, foreach=True)


@torch.no_grad()
def restart_moments(optimizer: torch.optim.Adam, entries) -> None:
    """Restart Adam's moment estimates of the weight entries `entries` ((weight, index)
    pairs, DAENet.branch_entries) at their current gradient g: m = g, v = g^2, which the
    next step's update leaves as they are (beta m + (1 - beta) g = g). A fresh Adam's
    bias-corrected estimates after its first step are the same g and g^2, so a revived
    branch's first step under TrainConfig.keep_adam is a fresh Adam's (later ones weigh g
    more than a fresh Adam would) while the other weights keep their moments. Entries that Adam holds no moments for yet (its first step) are left
    alone: its own first step starts them."""
    for weight, index in entries:
        state = optimizer.state.get(weight)
        if not state:
            continue
        g = weight.grad[index]
        state["exp_avg"][index] = g
        state["exp_avg_sq"][index] = g * g


def era_learning_rate(step_in_era: int, era_length: int, lr: float, floor: float,
                      warmup: int = 0) -> float:
    """The learning rate of step k (0-based) of an era of M steps, on a half cosine from lr
    at k = 0 to floor * lr at k = M - 1 (TrainConfig.era_lr_floor; floor 1 = constant lr),
    times a linear ramp over the era's first W = `warmup` steps (TrainConfig.era_lr_warmup;
    W = 0: none).

        lr_k = lr * (floor + (1 - floor) * (1 + cos(pi * k / (M - 1))) / 2) * min(1, (k + 1) / W)
    """
    progress = step_in_era / max(era_length - 1, 1)
    ramp = min(1.0, (step_in_era + 1) / warmup) if warmup else 1.0
    return lr * (floor + (1.0 - floor) * (1.0 + math.cos(math.pi * progress)) / 2.0) * ramp


class WeightAverage:
    """The exponential moving average of a model's weights over one era (not in the paper;
    TrainConfig.weight_average), started from the era's first weights w_0:

        a_0 = w_0,   a_k = d a_{k-1} + (1 - d) w_k   after step k
    """

    def __init__(self, model: DAENet, decay: float):
        self.decay, self.weights = decay, list(model.parameters())
        self.average = [w.detach().clone() for w in self.weights]

    @torch.no_grad()
    def update(self) -> None:
        for a, w in zip(self.average, self.weights):
            a.lerp_(w, 1.0 - self.decay)  # a + (1 - d) (w - a) = d a + (1 - d) w

    @torch.no_grad()
    def load_into_model(self) -> None:
        for a, w in zip(self.average, self.weights):
            w.copy_(a)


def step_precision(cfg: TrainConfig):
    """The forward pass of a training step: bfloat16 autocast with `bf16`, else float32. On a
    CPU without native bfloat16, autocast's products run on float32 kernels (precision.py)."""
    if not cfg.bf16:
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    stack.enter_context(torch.autocast(cfg.device.split(":")[0], dtype=torch.bfloat16))
    stack.enter_context(step_products(cfg))
    return stack


def era_loss(cfg: TrainConfig, era: int, out, target: torch.Tensor, regulariser_scale: float = 1.0):
    """Eq. 6 on a forward pass `out` (branches.BranchOutput) as era `era` (0-based) of a run of
    `cfg` weighs it, regularisers times `regulariser_scale`: (loss, its terms)."""
    return total_loss(
        out.o_sum, out.o_max, target, out.offsets, out.existence,
        gamma=cfg.era_gamma(era),  # cfg.gamma, or cfg.late_gamma in the late eras
        alpha=cfg.alpha, beta=cfg.beta, outside_clamp=cfg.outside_clamp,
        inside_clamp=cfg.era_inside_clamp(era),  # None (the paper), or c in the late eras
        deform_weight=out.template_occupancy if cfg.mask_offsets else None,
        regulariser_scale=regulariser_scale, sum_weight=cfg.sum_weight,
        affine_offset=out.affine_offset, affine_weight=cfg.affine_weight, sparsity=cfg.sparsity)


class Interrupted(KeyboardInterrupt):
    """Training stopped at a safe point (between two steps) after a Ctrl-C."""


class Trainer:
    """Owns one run: the model, the eras and the run folder."""

    def __init__(self, cfg: TrainConfig, train: ShapeSet, test: ShapeSet | None = None):
        cfg.validate()
        self.cfg, self.train_set, self.test_set = cfg, train, test
        self.dir = cfg.run_dir()
        prepare_run_dir(self.dir)
        remove_stale_temporaries(self.dir)
        R = cfg.voxel_resolution
        check_shape_set(train, f"training data ({cfg.data_name()})", R)
        if test is not None:
            check_shape_set(test, f"test data ({cfg.test_data or cfg.data_name()})", R)
        torch.manual_seed(cfg.seed)
        self.model = build_model(cfg).to(cfg.device)
        self.gen = torch.Generator().manual_seed(cfg.seed)  # batch order
        self.tensors = training_tensors(cfg, train, test)
        self.fine_tensors = None  # the fine eras' (TrainConfig.fine_from_era), made at the first
        self.kept_iou_resolution = cfg.sample_resolution  # the grid whose points kept_iou is of
        self.rescored_kept_iou = None  # the kept IoU measured again on a new grid, for the era's record
        self.ages = [0] * cfg.branches
        self.kept_ages = [0] * cfg.branches  # the ages of the kept weights (TrainConfig.revert_ages)
        self.history: list[dict] = []
        self.era, self.step = 0, 0
        self.kept_iou: float | None = None
        self.existence_rate = torch.zeros(cfg.branches)
        self.kept_state = None
        # TrainConfig.keep_adam: the run's one Adam, and the moments of the last kept era
        self.optimizer: torch.optim.Adam | None = None
        self.kept_optimizer_state: dict | None = None
        self.stop_requested = False  # set by Ctrl-C (stop_on_ctrl_c): stop before the next step

    @property
    def on_grace(self) -> bool:
        """Whether the next era is the grace era of the last one (TrainConfig.revive_grace)."""
        return bool(self.history) and self.history[-1]["decision"] == "grace"

    # --- checkpoint of the last kept era, plus what is needed to continue exactly
    def state(self) -> dict:
        on_gpu = self.cfg.device.startswith("cuda")
        return {"model": self.kept_state, "config": asdict(self.cfg), "era": self.era,
                "step": self.step, "ages": self.ages, "kept_ages": self.kept_ages,
                "kept_iou": self.kept_iou,
                "kept_iou_resolution": self.kept_iou_resolution,
                "existence_rate": self.existence_rate, "history": self.history,
                # in a grace era's checkpoint: the judged era's own weights, which train on
                "grace_model": self.model.state_dict() if self.on_grace else None,
                # TrainConfig.keep_adam: the kept era's moments (and a grace era's own)
                "optimizer": self.kept_optimizer_state,
                "grace_optimizer": self.optimizer.state_dict()
                if self.on_grace and self.optimizer is not None else None,
                "rng_torch": torch.get_rng_state(), "rng_batches": self.gen.get_state(),
                # revive draws on the model's device: on a GPU from the CUDA generator
                "rng_cuda": torch.cuda.get_rng_state_all() if on_gpu else None}

    def resume(self, path: str) -> None:
        """Continue the run saved at `path` where its last finished era left it: the same
        weights, ages, history and random streams, so the run ends as an uninterrupted one would."""
        model, ckpt = load_resumable(path, self.cfg)
        self.model.load_state_dict(model.state_dict())
        self.kept_state = {k: v.clone() for k, v in self.model.state_dict().items()}
        self.era, self.step, self.ages = ckpt["era"], ckpt["step"], list(ckpt["ages"])
        self.kept_ages = list(ckpt.get("kept_ages", self.ages))  # older checkpoints: the ages
        self.kept_iou, self.existence_rate = ckpt["kept_iou"], ckpt["existence_rate"].cpu()
        self.kept_iou_resolution = ckpt.get("kept_iou_resolution", self.cfg.sample_resolution)
        self.history = ckpt["history"]
        if self.on_grace:  # continue the grace era from the judged era's own weights
            self.model.load_state_dict(ckpt["grace_model"])
        if self.cfg.keep_adam:  # None from a run without it: the next era starts a new Adam
            self.kept_optimizer_state = ckpt.get("optimizer")  # a grace era: its own moments
            self.optimizer = self.kept_adam(ckpt.get("grace_optimizer") if self.on_grace else None)
        # RNG states must be CPU byte tensors, whatever map_location did to them
        torch.set_rng_state(ckpt["rng_torch"].cpu())
        self.gen.set_state(ckpt["rng_batches"].cpu())
        if ckpt.get("rng_cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["rng_cuda"]])

    def era_tensors(self) -> tuple[tuple, int]:
        """This era's training tensors and the grid resolution of their query points: the
        coarse ones, or from `cfg.fine_from_era` on the fine ones (made when first needed, the
        same shapes with query points from the `cfg.fine_resolution` grid). When the grid
        changes, the kept era's IoU is measured again on the new points (the model holds the
        kept weights at an era's start), so that keep-or-revert compares like with like."""
        cfg = self.cfg
        if not cfg.is_fine_era(self.era):
            tensors, resolution = self.tensors, cfg.sample_resolution
        else:
            if self.fine_tensors is None:
                self.fine_tensors = training_tensors(cfg, *load_data(cfg, cfg.fine_resolution))
            tensors, resolution = self.fine_tensors, cfg.fine_resolution
        if self.kept_iou is not None and resolution != self.kept_iou_resolution:
            self.kept_iou, _ = measure(self.model, *tensors, cfg.iou_points_per_shape)
            self.kept_iou_resolution, self.rescored_kept_iou = resolution, self.kept_iou
        return tensors, resolution

    def run_era(self) -> dict:
        """One era of Section 3.3: its start (ages, revives), M steps of Eq. 6, its end (keep
        or revert). Returns the era's record, also appended to `history`."""
        cfg = self.cfg
        t0 = time.time()
        tensors, resolution = self.era_tensors()  # before any revive: it may score the kept weights
        revived, dead = self.start_era()
        losses = self.train_steps(tensors, resolution, revived)
        iou, rate, decision = self.end_era(tensors)
        record = {"era": self.era, "step": self.step, "losses": losses, "iou": iou,
                  "kept_iou": self.kept_iou, "decision": decision,
                  "sample_resolution": resolution, "rescored_kept_iou": self.rescored_kept_iou,
                  "gamma": cfg.era_gamma(self.era),
                  "existence_temperature": cfg.era_existence_temperature(self.era),
                  "template_temperature": cfg.era_template_temperature(self.era),
                  "inside_clamp": cfg.era_inside_clamp(self.era),
                  "deform": cfg.era_deform(self.era),
                  "revived": revived, "dead": dead, "ages": list(self.ages),
                  "existence_rate": [round(r, 4) for r in rate.tolist()],
                  "alive": int((self.existence_rate >= cfg.dead_threshold).sum()),
                  "seconds": time.time() - t0}
        self.history.append(record)
        self.era += 1
        self.rescored_kept_iou = None
        return record

    def start_era(self) -> tuple[list[int], list[int]]:
        """Era start: every branch ages by one; the dead ones and the oldest are revived (all of
        them in the first era; a grace era revives nothing: it goes on with the era it was
        granted to). Returns (revived, dead)."""
        cfg, model = self.cfg, self.model
        self.ages = [a + 1 for a in self.ages]
        self.kept_ages = [a + 1 for a in self.kept_ages]  # the kept weights age too
        revived, dead = [], []  # without R the first era simply starts from the initial weights
        if cfg.revive and not self.on_grace:
            revived, dead = branches_to_revive(self.ages, self.existence_rate, self.era == 0,
                                               cfg.dead_threshold)
        # Every T_i of P_i: 1, or lower in the late eras (revive(i) below sets its branch's back
        # to 1; a revert restores the kept era's). T_G of every G_i likewise.
        model.encoder.existence_temperature.fill_(cfg.era_existence_temperature(self.era))
        model.branches.template_temperature.fill_(cfg.era_template_temperature(self.era))
        model.use_deform = cfg.era_deform(self.era)  # without D_i in the first affine_only_eras
        for i in revived:
            model.revive(i)
            self.ages[i] = 0
        return revived, dead

    def era_optimizer(self) -> torch.optim.Adam:
        """A fresh Adam per era (the release), or with TrainConfig.keep_adam the run's one."""
        if not self.cfg.keep_adam:
            return new_optimizer(self.model, self.cfg.lr)
        if self.optimizer is None:
            self.optimizer = new_optimizer(self.model, self.cfg.lr)
        return self.optimizer

    def kept_adam(self, state: dict | None = None) -> torch.optim.Adam | None:
        """keep_adam's Adam with the kept era's moments (or `state`'s); None if there are none
        (the next era then starts a new one). Loads a copy: Adam updates its moments in place,
        and the kept ones must survive for the next revert."""
        state = self.kept_optimizer_state if state is None else state
        if state is None:
            return None
        optimizer = new_optimizer(self.model, self.cfg.lr)
        optimizer.load_state_dict(copy.deepcopy(state))
        for group in optimizer.param_groups:  # the saved lr is the old run's; a resumed
            group["lr"] = self.cfg.lr  # run with a new --lr trains at the new one
        return optimizer

    def train_steps(self, tensors: tuple, resolution: int, revived=()) -> dict[str, float]:
        """The era's M steps: Adam on Eq. 6 over random mini-batches. Returns the era's mean of
        the loss and of each of its terms. `revived`: the branches that start_era revived."""
        cfg, model = self.cfg, self.model
        optimizer = self.era_optimizer()
        restart = [e for i in revived for e in model.branch_entries(i)] if cfg.keep_adam else []
        sums: dict[str, float] = {}  # per term of Eq. 6 (and the affine term when A_i exists)
        average = WeightAverage(model, cfg.weight_average) if cfg.weight_average else None
        for k in range(cfg.iters_per_era):
            if self.stop_requested:  # Ctrl-C: abandon the era, its checkpoint is never written
                raise Interrupted(f"stopped by Ctrl-C before step {k + 1} of era {self.era + 1}")
            V, p, target = sample_batch(*tensors, cfg.batch_size, cfg.points_per_shape, self.gen,
                                        cfg.query_cell_size(resolution))
            with step_precision(cfg):
                out = model(V, p)
            scale = era_warmup_weight(k, cfg.iters_per_era) if cfg.warmup else 1.0
            loss, terms = era_loss(cfg, self.era, out, target, scale)
            loss_value = loss.item()  # one sync per step, needed for the era's mean anyway
            if not math.isfinite(loss_value):
                raise FloatingPointError(self._not_finite_message(k, loss_value, terms))
            optimizer.zero_grad(set_to_none=True)
            with step_products(cfg):  # the backward pass's products too (precision.py)
                loss.backward()
            if cfg.era_lr_floor != 1.0 or cfg.era_lr_warmup:
                for group in optimizer.param_groups:
                    group["lr"] = era_learning_rate(k, cfg.iters_per_era, cfg.lr, cfg.era_lr_floor,
                                                    cfg.era_lr_warmup)
            if k == 0 and restart:  # their old moments belong to the weights revive replaced
                restart_moments(optimizer, restart)
            optimizer.step()
            if average is not None:
                average.update()
            self.step += 1
            for name, value in [("loss", loss_value), *terms.items()]:
                sums[name] = sums.get(name, 0.0) + value
            if cfg.log_every and self.step % cfg.log_every == 0:
                print(f"  step {self.step}: loss {loss_value:.5f}", flush=True)
        if average is not None:  # the era ends on its average weights (weight_average)
            average.load_into_model()
        broken = [name for name, v in model.state_dict().items() if not torch.isfinite(v).all()]
        if broken:  # a step's update overflowed: never keep (or save) such weights
            which = ("its averaged weights (--weight-average)" if average is not None
                     else "after its last step the weights")
            raise FloatingPointError(f"era {self.era + 1}: {which} {broken[:3]} are not finite; "
                                     f"{self._kept_note()}")
        return {name: value / cfg.iters_per_era for name, value in sums.items()}

    def end_era(self, tensors: tuple) -> tuple[float, torch.Tensor, str]:
        """Era end: score the reconstruction, then keep the weights or restore the last kept
        era's (or grant a grace era). Returns (IoU, existence rate per branch, decision)."""
        cfg, model = self.cfg, self.model
        iou, rate = measure(model, *tensors, cfg.iou_points_per_shape)
        may_grant = (cfg.revive_grace and not self.on_grace and self.era + 1 < cfg.eras  # not the last,
                     and cfg.is_fine_era(self.era + 1) == cfg.is_fine_era(self.era))  # nor to a new grid
        decision = judge_era(iou, self.kept_iou, cfg.keep_tolerance, may_grant) if cfg.revive else "keep"
        if decision == "keep":
            self.kept_iou, self.existence_rate = iou, rate
            self.kept_state = {k: v.clone() for k, v in model.state_dict().items()}
            self.kept_ages = list(self.ages)
            if self.optimizer is not None:  # keep_adam: its moments are kept with the weights
                self.kept_optimizer_state = copy.deepcopy(self.optimizer.state_dict())
        elif decision == "revert":  # load the weights of the last kept era (ages are not rolled
            model.load_state_dict(self.kept_state)  # back, as the release), undoing a grace era too
            if self.optimizer is not None:  # keep_adam: and their moments
                self.optimizer = self.kept_adam()
            if cfg.revert_ages:  # ... unless they are: the revived branches' old weights are back
                self.ages = list(self.kept_ages)
        # "grace": these weights train on in the next era, which is judged instead
        return iou, rate, decision

    def _kept_note(self) -> str:
        saved = f"of era {self.era} is left as it was" if self.era else "was not written (no era finished)"
        return f"the checkpoint {saved}; try a smaller --lr"

    def _not_finite_message(self, k: int, loss_value: float, terms: dict) -> str:
        """Which era, step and term of Eq. 6 went NaN or inf."""
        bad = {name: v for name, v in terms.items() if not math.isfinite(v)}
        weights = f"gamma {self.cfg.era_gamma(self.era)}, beta {self.cfg.beta}"
        culprit = f"the term(s) {bad}" if bad else f"the weighted sum ({weights}) of {terms}"
        return (f"era {self.era + 1}, step {k + 1} of {self.cfg.iters_per_era}: the loss is "
                f"{loss_value}, from {culprit}; {self._kept_note()}")

    def fit(self, started: float | None = None) -> None:
        """Run eras until cfg.eras (or the time budget), saving the run after each one. Raises
        Interrupted if `stop_requested` is set, FloatingPointError on a NaN or inf; either way
        the checkpoint on disk is that of the last finished era. The budget `cfg.minutes`
        counts from `started` (a time.time(); default now): `run` passes its own start, so
        making the data counts too."""
        cfg, start = self.cfg, time.time()
        budget_start = start if started is None else started
        write_json(asdict(cfg), os.path.join(self.dir, "config.json"))
        if self.history:  # resumed: a kill between the two writes below may have left it behind
            write_json(self.history, os.path.join(self.dir, "history.json"))
        first_era = self.era
        resumed_seconds = self.history[-1].get("elapsed_s", 0.0) if self.history else 0.0
        protocol = cfg.protocol()
        while self.era < cfg.eras:
            elapsed = time.time() - start
            done = self.era - first_era
            per_era = elapsed / done if done else 0.0
            if cfg.minutes is not None and done and \
                    time.time() - budget_start + per_era > 60 * cfg.minutes:
                print(f"stopping after era {self.era}: another era would pass the "  # 1-based, as above
                      f"{cfg.minutes:g}-minute budget", flush=True)
                break
            r = self.run_era()
            r["elapsed_s"] = time.time() - start + resumed_seconds
            if cfg.track_test_miou and self.test_set is not None \
                    and self.test_set.surface_points is not None:
                from evaluate import evaluate_model  # late import: evaluate.py imports this file
                r["test_miou"] = evaluate_model(self.model, self.test_set)["miou"]
            save_atomically(self.state(), os.path.join(self.dir, "checkpoint.pt"))
            write_json(self.history, os.path.join(self.dir, "history.json"))
            elapsed = time.time() - start
            left = (cfg.eras - self.era) * elapsed / (self.era - first_era)
            print(era_line(r, cfg, protocol, elapsed, left), flush=True)
            if self.stop_requested:  # Ctrl-C during the era's measure or save: it is whole, stop
                raise Interrupted(f"stopped by Ctrl-C after era {self.era}")
        if self.on_grace:  # the budget ended the run before the grace era: score the kept era
            self.model.load_state_dict(self.kept_state)  # (the checkpoint can still go on with it)
            print(f"era {self.era}'s grace era did not run: the scores are of the last kept era",
                  flush=True)


def era_line(r: dict, cfg: TrainConfig, protocol: str, elapsed: float, left: float) -> str:
    """The progress line of era record `r`: losses, IoU and decision, the late eras' settings
    when the run has any, the test mIoU when tracked, alive and revived branches, and time."""
    L = r["losses"]
    return (f"era {r['era'] + 1}/{cfg.eras} step {r['step']} | loss {L['loss']:.4f} "
            f"sum {L['recon_sum']:.4f} max {L['recon_max']:.4f} deform {L['deform']:.5f} "
            f"sparse {L['sparse']:.3f} | IoU {r['iou']:.3f} {r['decision']}"
            + (f" ({r['sample_resolution']}^3 points)" if cfg.fine_from_era else "")
            + (f" (gamma {r['gamma']})" if cfg.late_gamma_from_era else "")
            + (f" (T {r['existence_temperature']:g})" if cfg.existence_temperature_from_era else "")
            + (f" (T_G {r['template_temperature']:g})" if cfg.template_temperature_from_era else "")
            + (f" (inside clamp {r['inside_clamp'] or 'off'})" if cfg.inside_clamp_from_era else "")
            + (f" | test mIoU {r['test_miou']:.3f} ({protocol})" if "test_miou" in r else "")
            + f" | alive {r['alive']}/{cfg.branches} revived {r['revived']} | "
            f"{elapsed / 60:.1f} min, ~{left / 60:.1f} min left")


@contextlib.contextmanager
def stop_on_ctrl_c(trainer: Trainer):
    """While active, Ctrl-C (SIGINT) asks `trainer` to stop before its next step, so no step is
    cut in half and no checkpoint of half an era is written; a second Ctrl-C stops at once (the
    checkpoint is still whole: it is only ever replaced atomically)."""
    if threading.current_thread() is not threading.main_thread():  # only it receives signals
        yield
        return

    def request_stop(signum, frame):
        trainer.stop_requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("\nCtrl-C: stopping before the next step (Ctrl-C again to stop at once)",
              file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, request_stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)


# ----------------------------------------------------------------------------- command line
EXIT_BAD_INPUT = 2  # as argparse exits on a bad option
EXIT_INTERRUPTED = 130  # 128 + SIGINT: the shell's status of a job stopped by Ctrl-C


def start_run(cfg: TrainConfig, resume: bool,
              overwrite: bool = False) -> tuple[Trainer, ShapeSet, ShapeSet | None]:
    """The run folder, the data and the trainer (resumed if asked): every mistake in the input
    surfaces here, as a ValueError, FileNotFoundError or ImportError, before any step.
    An earlier run's checkpoint is never replaced unless `overwrite` says so (no lost work)."""
    prepare_run_dir(cfg.run_dir())  # before the data: making it can take minutes
    ckpt_path = os.path.join(cfg.run_dir(), "checkpoint.pt")
    if not resume and not overwrite and os.path.isfile(ckpt_path):
        raise ValueError(f"{cfg.run_dir()} holds an earlier run ({ckpt_path}); continue it with "
                         "--resume, replace it with --overwrite, or choose another --out")
    if resume:  # likewise: a checkpoint of another run fails before the data is made
        try:
            load_resumable(ckpt_path, cfg)
        except (FileNotFoundError, ValueError) as e:
            raise ValueError(f"cannot resume: {e}") from e
    train, test = load_data(cfg)
    trainer = Trainer(cfg, train, test)
    if resume:
        trainer.resume(ckpt_path)
        print(f"resuming {ckpt_path} after era {trainer.era} (step {trainer.step})")
    return trainer, train, test


def fail(e: Exception) -> int:
    """One line on stderr, no traceback: the error is in the input, not in the code."""
    print(f"trainer.py: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
    return EXIT_BAD_INPUT


def interrupted_message(cfg: TrainConfig, argv: list[str]) -> str:
    """What Ctrl-C leaves behind and the command that continues from it."""
    path = os.path.join(cfg.run_dir(), "checkpoint.pt")
    if not os.path.isfile(path):
        return ("trainer.py: interrupted before the first era was saved; start again with:\n"
                f"  python trainer.py {shlex.join(argv)}")
    again = argv if "--resume" in argv else [*argv, "--resume"]
    return (f"trainer.py: interrupted; {path} keeps the last finished era. Continue with:\n"
            f"  python trainer.py {shlex.join(again)}")


def run(cfg: TrainConfig, resume: bool, overwrite: bool = False) -> int:
    t0 = time.time()
    try:
        trainer, train, test = start_run(cfg, resume, overwrite)
    except (FileNotFoundError, ValueError, ImportError) as e:
        return fail(e)
    protocol = cfg.protocol()
    n_test = f"{len(test)} test shapes ({protocol})" if test is not None else "no test file"
    n_seen = len(trainer.tensors[0])  # more than len(train) where training_tensors added the test shapes
    n_train = f"{n_seen} training shapes" + (
        f" ({len(train)} + the test shapes, unlabelled)" if n_seen != len(train) else "")
    print(f"DAE-Net on {cfg.data_name()}: {n_train}, {n_test}, "
          f"N={cfg.branches}, {cfg.voxel_resolution}^3 voxels, device {cfg.device} "
          f"({step_arithmetic(cfg)}), data ready in {time.time() - t0:.1f} s", flush=True)
    try:
        with stop_on_ctrl_c(trainer):
            trainer.fit(started=t0)
    except (FloatingPointError, OSError) as e:  # a NaN, a full disk: the last checkpoint stays
        return fail(e)
    from evaluate import report  # late import: evaluate.py imports this file
    report(trainer.model, test, protocol, os.path.join(trainer.dir, "metrics.json"))
    if cfg.figures and test is not None:
        from visualize import draw_all
        out = os.path.join(trainer.dir, "figures")
        paths = draw_all(trainer.model, train, test, trainer.history, out,
                         existence_rate=trainer.existence_rate)
        print(f"figures: {out} ({len(paths)} files)")
    print(f"run folder: {trainer.dir} ({time.time() - t0:.0f} s in all)")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg, args = parse_args(argv)
    fast_cpu_settings()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return run(cfg, args.resume, args.overwrite)
    except KeyboardInterrupt:  # Ctrl-C anywhere: at a safe point in training, or at once outside it
        print(interrupted_message(cfg, argv), file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED

if __name__ == "__main__":
    sys.exit(main())
