"""Training DAE-Net: eras, revive, keep or revert (paper Sections 3.3 "Overcoming local
minima" and 3.4 "Training details"), and the project's main job.

    "we partition the training into K eras, each containing M iterations ... In the first era,
     we initialize E and revive all the branches. We explicitly track the age of each branch
     ... If the fraction for part i is lower than a threshold (10%), the branch is considered
     'dead' and will be revived. We also revive the oldest branch ... at the end of each era,
     we also compute the average reconstruction error evaluated by IoU ... If the current IoU
     is better than the previous one, we keep the current network weights; otherwise we load
     the network weights of the previous era."

Fed by: `toy_data.py` (or `paper_data.py`) -> `branches.DAENet` -> `losses.total_loss`.
Feeds: `evaluate.py` (the test mIoU printed at the end) and the run folder
(`checkpoint.pt`, `history.json`, `config.json`).

`python trainer.py` trains on the default toy category and prints the test mIoU.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields

import torch

from branches import DAENet
from losses import ALPHA, BETA, era_warmup_weight, total_loss
from toy_data import CATEGORIES, DEFAULT_CATEGORY, ShapeSet, make_toy_set

OCCUPIED = 0.5  # a point is reconstructed as inside when O_max(p) > 0.5 (IoU, Section 3.3)


@dataclass
class TrainConfig:
    """Defaults are the toy CPU run's; the paper's settings are given beside each field."""

    # --- data ---
    category: str = DEFAULT_CATEGORY  # toy category (toy_data.CATEGORIES); paper: one model per category
    data: str = ""  # a BAE-Net HDF5 training file (paper_data.py); "" = the toy category
    test_data: str = ""  # with `data`: the HDF5 test file, labelled points in points/ beside it
    data_seed: int = 0  # seed of the toy shapes (fixed, so runs with other `seed`s see the same data)
    n_train: int = 256  # training shapes; paper: the whole category (55 to 5,263 shapes)
    n_test: int = 100  # held-out shapes that carry part labels, for the test mIoU
    voxel_resolution: int = 16  # encoder input R; paper: 64. 16 trains best per CPU minute (FINDINGS.md)
    sample_resolution: int = 16  # grid the query points come from; paper release: 32 or 64
    points_per_shape: int = 512  # query points per shape per step; paper release: 2,048 at 32^3
    transductive: bool = False  # True: also train on the test shapes (unlabelled), the paper's protocol
    # --- network ---
    branches: int = 8  # N; paper: 16 (8 for categories with few parts)
    hidden: int = 32  # hidden width of D_i and G_i; paper release: 64
    encoder_width: int = 8  # ef, the encoder's first channel count; paper release: 16
    deform: bool = True  # use the deformers D_i (False = the ablation's affine-only T)
    # --- loss (Eq. 6) ---
    gamma: float = 0.002  # weight of L_sparse; paper: chosen per category from 0.02/0.01/0.002/0.001
    alpha: float = ALPHA  # weight of L_recon^max; paper: 0.1
    beta: float = BETA  # weight of L_deform; paper: 100
    outside_clamp: float | None = None  # release: 0.1 (losses.py); None = the paper's plain squared error
    mask_offsets: bool = False  # release: True, offsets weighted by the detached G_i in L_deform
    warmup: bool = True  # release: regularisers ramp 0.001x -> 1x within each era (losses.era_warmup_weight)
    # --- optimisation and the training scheme (Section 3.3-3.4) ---
    iters_per_era: int = 1000  # M; paper: 125,000
    eras: int = 8  # K; paper: 2N = 32
    minutes: float | None = 9.5  # wall-clock cap, checked at era boundaries; None = no cap
    batch_size: int = 16  # shapes per step; paper: 16
    lr: float = 1e-3  # Adam learning rate; paper: 2e-4 (a fresh Adam each era, as the release)
    revive: bool = True  # the scheme R: revive dead + oldest, keep or revert (False: one plain run)
    dead_threshold: float = 0.1  # a branch is dead below this mean existence; paper: 10%
    # NOTE(official code): keep an era if (1 - IoU) < 1.05 (1 - IoU_kept), i.e. allow 5% more
    # reconstruction error than the last kept era. The paper says "better"; the tolerance lets
    # a revive that splits or merges a part survive a tiny loss of IoU.
    keep_tolerance: float = 1.05
    iou_points_per_shape: int = 2048  # points per shape for the era-end IoU and existence rates
    # --- run ---
    seed: int = 0  # seed of the weights and of the batch order
    device: str = field(default_factory=lambda: "cuda" if torch.cuda.is_available() else "cpu")
    out: str = ""  # run folder; "" = runs/<category>-<seed>
    log_every: int = 0  # also print a progress line every this many steps (0 = once per era)
    threads: int = 0  # CPU threads for torch; 0 = torch's default (all cores)
    figures: bool = True  # draw the figures (visualize.py) into the run folder at the end

    def validate(self) -> None:
        positive = ["n_train", "n_test", "points_per_shape", "branches", "hidden", "encoder_width",
                    "iters_per_era", "eras", "batch_size", "iou_points_per_shape"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        for name in ["gamma", "alpha", "beta"]:
            if getattr(self, name) < 0:
                raise ValueError(f"--{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or (self.minutes is not None and self.minutes <= 0):
            raise ValueError(f"--lr and --minutes must be > 0, got {self.lr}, {self.minutes}")
        for name in ("voxel_resolution", "sample_resolution"):
            if getattr(self, name) not in (16, 32, 64):
                raise ValueError(f"--{name.replace('_', '-')} must be 16, 32 or 64, got {getattr(self, name)}")
        if self.sample_resolution > 16 and self.points_per_shape > self.sample_resolution ** 3:
            raise ValueError(f"--points-per-shape {self.points_per_shape} is more than the grid holds")
        for name in ("data", "test_data"):
            if getattr(self, name) and not os.path.isfile(getattr(self, name)):
                raise ValueError(f"--{name.replace('_', '-')}: no such file {getattr(self, name)}")
        if self.test_data and not self.data:
            raise ValueError("--test-data goes with --data (the toy data brings its own test split)")
        if not self.data and self.category not in CATEGORIES:
            raise ValueError(f"unknown toy category {self.category!r}; choose from {sorted(CATEGORIES)}")

    def run_dir(self) -> str:
        name = os.path.splitext(os.path.basename(self.data))[0] if self.data else self.category
        return self.out or os.path.join("runs", f"{name}-{self.seed}")

    def data_name(self) -> str:
        return self.data if self.data else f"toy '{self.category}'"


# ----------------------------------------------------------------------------- data
def load_data(cfg: TrainConfig) -> tuple[ShapeSet, ShapeSet | None]:
    """(training shapes, labelled test shapes): the toy category's splits, or the paper's
    HDF5 files (`--data`, `--test-data`; no test set without `--test-data`)."""
    if cfg.data:
        from paper_data import load_hdf5_set  # needs h5py, which the toy path does not
        res = dict(sample_resolution=cfg.sample_resolution, voxel_resolution=cfg.voxel_resolution)
        train = load_hdf5_set(cfg.data, with_labels=False, **res)
        return train, (load_hdf5_set(cfg.test_data, **res) if cfg.test_data else None)
    common = dict(category=cfg.category, seed=cfg.data_seed, voxel_resolution=cfg.voxel_resolution,
                  sample_resolution=cfg.sample_resolution)
    train = make_toy_set(split="train", n_shapes=cfg.n_train, **common)
    test = make_toy_set(split="test", n_shapes=cfg.n_test, **common)
    return train, test


def training_tensors(cfg: TrainConfig, train: ShapeSet, test: ShapeSet):
    """Voxels (S, R, R, R), points (S, P, 3), values (S, P) on the device. In the transductive
    protocol the test shapes join training (their occupancies only: labels are never used)."""
    parts = [train, test] if cfg.transductive and test is not None else [train]
    cat = lambda name: torch.cat([getattr(s, name) for s in parts]).to(cfg.device)
    return cat("voxels"), cat("points"), cat("values")


def sample_batch(voxels, points, values, batch_size, n_points, gen):
    """B random shapes and n_points random query points of each: (B,R,R,R), (B,n,3), (B,n)."""
    S, P = values.shape
    shapes = torch.randint(S, (batch_size,), generator=gen).to(voxels.device)  # (B,)
    idx = torch.randint(P, (batch_size, n_points), generator=gen).to(voxels.device)  # (B, n)
    # index_select and one advanced index: both far cheaper than points[shapes] on the CPU
    rows = shapes.unsqueeze(1)  # (B, 1)
    return voxels.index_select(0, shapes), points[rows, idx], values[rows, idx]


# ----------------------------------------------------------------------------- era-end measures
@torch.no_grad()
def measure(model: DAENet, voxels, points, values, n_points: int, batch_size: int = 32):
    """Over all given shapes: the mean per-shape reconstruction IoU of O_max > 0.5 against V[p]
    (the era's score, Section 3.3) and E_V P_i^V, the fraction of shapes that have part i."""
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


# ----------------------------------------------------------------------------- checkpoints
def save_atomically(obj, path: str) -> None:
    """Write to a temporary file in the same folder, then rename: a reader never sees half a file."""
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def write_json(obj, path: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def build_model(cfg: TrainConfig) -> DAENet:
    return DAENet(cfg.branches, cfg.voxel_resolution, cfg.encoder_width, cfg.hidden, cfg.deform)


def load_checkpoint(path: str, device: str = "cpu") -> tuple[DAENet, TrainConfig, dict]:
    """(model with the last kept era's weights, its config, the whole checkpoint dict)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
        cfg = TrainConfig(**{**ckpt["config"], "device": device})
        model = build_model(cfg).to(device)
        model.load_state_dict(ckpt["model"])
    except Exception as e:  # a truncated file, another project's file, another configuration
        raise ValueError(f"{path} is not a readable DAE-Net checkpoint of this project: {e}") from e
    return model, cfg, ckpt


# ----------------------------------------------------------------------------- training
class Trainer:
    """Owns one run: the model, the eras and the run folder."""

    def __init__(self, cfg: TrainConfig, train: ShapeSet, test: ShapeSet | None = None):
        cfg.validate()
        self.cfg, self.train_set, self.test_set = cfg, train, test
        self.dir = cfg.run_dir()
        os.makedirs(self.dir, exist_ok=True)
        torch.manual_seed(cfg.seed)
        self.model = build_model(cfg).to(cfg.device)
        self.gen = torch.Generator().manual_seed(cfg.seed)  # batch order
        self.tensors = training_tensors(cfg, train, test)
        self.ages = [0] * cfg.branches
        self.history: list[dict] = []
        self.era, self.step = 0, 0
        self.kept_iou: float | None = None
        self.existence_rate = torch.zeros(cfg.branches)
        self.kept_state = None

    # --- checkpoint of the last kept era, plus what is needed to continue exactly
    def state(self) -> dict:
        return {"model": self.kept_state, "config": asdict(self.cfg), "era": self.era,
                "step": self.step, "ages": self.ages, "kept_iou": self.kept_iou,
                "existence_rate": self.existence_rate, "history": self.history,
                "rng_torch": torch.get_rng_state(), "rng_batches": self.gen.get_state()}

    def resume(self, path: str) -> None:
        model, _, ckpt = load_checkpoint(path, self.cfg.device)
        self.model.load_state_dict(model.state_dict())
        self.kept_state = {k: v.clone() for k, v in self.model.state_dict().items()}
        self.era, self.step, self.ages = ckpt["era"], ckpt["step"], list(ckpt["ages"])
        self.kept_iou, self.existence_rate = ckpt["kept_iou"], ckpt["existence_rate"]
        self.history = ckpt["history"]
        torch.set_rng_state(ckpt["rng_torch"])
        self.gen.set_state(ckpt["rng_batches"])

    def run_era(self) -> dict:
        cfg, model = self.cfg, self.model
        t0 = time.time()
        # Era start: every branch ages by one; revive the dead ones and the oldest.
        self.ages = [a + 1 for a in self.ages]
        revived, dead = [], []  # without R the first era simply starts from the initial weights
        if cfg.revive:
            revived, dead = branches_to_revive(self.ages, self.existence_rate, self.era == 0,
                                               cfg.dead_threshold)
        for i in revived:
            model.revive(i)
            self.ages[i] = 0
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)  # a fresh Adam per era (release)
        sums = {"loss": 0.0, "recon_sum": 0.0, "recon_max": 0.0, "deform": 0.0, "sparse": 0.0}
        for k in range(cfg.iters_per_era):
            V, p, target = sample_batch(*self.tensors, cfg.batch_size, cfg.points_per_shape, self.gen)
            out = model(V, p)
            scale = era_warmup_weight(k, cfg.iters_per_era) if cfg.warmup else 1.0
            loss, terms = total_loss(
                out.o_sum, out.o_max, target, out.offsets, out.existence, gamma=cfg.gamma,
                alpha=cfg.alpha, beta=cfg.beta, outside_clamp=cfg.outside_clamp,
                deform_weight=out.template_occupancy if cfg.mask_offsets else None,
                regulariser_scale=scale)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            self.step += 1
            for name, value in [("loss", loss.item()), *terms.items()]:
                sums[name] += value
            if cfg.log_every and self.step % cfg.log_every == 0:
                print(f"  step {self.step}: loss {loss.item():.5f}", flush=True)
        losses = {name: value / cfg.iters_per_era for name, value in sums.items()}
        if not all(map(_finite, losses.values())):
            raise FloatingPointError(f"era {self.era}: a loss is not finite: {losses}")
        # Era end: score the reconstruction, keep or revert.
        iou, rate = measure(model, *self.tensors, cfg.iou_points_per_shape)
        kept = keep_era(iou, self.kept_iou, cfg.keep_tolerance) or not cfg.revive
        if kept:
            self.kept_iou, self.existence_rate = iou, rate
            self.kept_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:  # load the weights of the last kept era (ages are not rolled back, as the release)
            model.load_state_dict(self.kept_state)
        record = {"era": self.era, "step": self.step, "losses": losses, "iou": iou,
                  "kept_iou": self.kept_iou, "decision": "keep" if kept else "revert",
                  "revived": revived, "dead": dead, "ages": list(self.ages),
                  "existence_rate": [round(r, 4) for r in rate.tolist()],
                  "alive": int((self.existence_rate >= cfg.dead_threshold).sum()),
                  "seconds": time.time() - t0}
        self.history.append(record)
        self.era += 1
        return record

    def fit(self) -> None:
        cfg, start = self.cfg, time.time()
        write_json(asdict(cfg), os.path.join(self.dir, "config.json"))
        first_era = self.era
        while self.era < cfg.eras:
            elapsed = time.time() - start
            done = self.era - first_era
            per_era = elapsed / done if done else 0.0
            if cfg.minutes is not None and done and elapsed + per_era > 60 * cfg.minutes:
                print(f"stopping after era {self.era - 1}: another era would pass the "
                      f"{cfg.minutes:g}-minute budget", flush=True)
                break
            r = self.run_era()
            save_atomically(self.state(), os.path.join(self.dir, "checkpoint.pt"))
            write_json(self.history, os.path.join(self.dir, "history.json"))
            elapsed = time.time() - start
            left = (cfg.eras - self.era) * elapsed / (self.era - first_era)
            L = r["losses"]
            print(f"era {r['era'] + 1}/{cfg.eras} step {r['step']} | loss {L['loss']:.4f} "
                  f"sum {L['recon_sum']:.4f} max {L['recon_max']:.4f} deform {L['deform']:.5f} "
                  f"sparse {L['sparse']:.3f} | IoU {r['iou']:.3f} {r['decision']} | alive "
                  f"{r['alive']}/{cfg.branches} revived {r['revived']} | {elapsed / 60:.1f} min, "
                  f"~{left / 60:.1f} min left", flush=True)


def _finite(x: float) -> bool:
    return x == x and abs(x) != float("inf")


# ----------------------------------------------------------------------------- command line
# Options with a help text of their own; every other TrainConfig field is an option too,
# named after the field (see the comments in TrainConfig).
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


# `--paper`: the paper's settings (Section 3.4) and the release's loss details, for a GPU.
# gamma still has to be chosen per category (OFFICIAL_NOTES.md lists the release's values).
PAPER_SETTINGS = dict(
    branches=16, eras=32, iters_per_era=125_000, batch_size=16, lr=2e-4,  # paper, Section 3.4
    voxel_resolution=64, sample_resolution=32, points_per_shape=8192,  # release: 64^3 input
    hidden=64, encoder_width=16, outside_clamp=0.1, mask_offsets=True, warmup=True,  # release
    minutes=None)


def _optional_float(text: str) -> float | None:
    return None if text.lower() in ("none", "off") else float(text)


def parse_args(argv=None) -> tuple[TrainConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description="Train DAE-Net on toy shapes and print the test mIoU.")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        default, flag = getattr(defaults, f.name), "--" + f.name.replace("_", "-")
        help_text = HELP.get(f.name, "see TrainConfig in trainer.py") + f" (default: {default})"
        if f.name == "device":
            ap.add_argument(flag, default=None, choices=["cpu", "cuda"], help="cuda when available")
        elif isinstance(default, bool):
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        elif f.name in ("minutes", "outside_clamp"):
            ap.add_argument(flag, type=_optional_float, default=default, help=help_text + "; 'none' = off")
        else:
            ap.add_argument(flag, type=type(default), default=default, help=help_text)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out from its last era")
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


def main(argv=None) -> int:
    cfg, args = parse_args(argv)
    torch.set_flush_denormal(True)  # saturated sigmoids make denormal floats, slow on x86 CPUs
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    train, test = load_data(cfg)
    trainer = Trainer(cfg, train, test)
    ckpt_path = os.path.join(trainer.dir, "checkpoint.pt")
    if args.resume:
        try:
            trainer.resume(ckpt_path)
        except (FileNotFoundError, ValueError) as e:
            print(f"trainer.py: cannot resume: {e}", file=sys.stderr)
            return 2
        print(f"resuming {ckpt_path} after era {trainer.era} (step {trainer.step})")
    protocol = "transductive" if cfg.transductive else "held-out"
    n_test = f"{len(test)} test shapes ({protocol})" if test is not None else "no test file"
    print(f"DAE-Net on {cfg.data_name()}: {len(train)} training shapes, {n_test}, "
          f"N={cfg.branches}, {cfg.voxel_resolution}^3 voxels, device {cfg.device}, "
          f"data ready in {time.time() - t0:.1f} s", flush=True)
    trainer.fit()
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


if __name__ == "__main__":
    sys.exit(main())
