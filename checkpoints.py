"""The run folder: atomic writes, checkpoints of the last kept era, and resume (paper
Section 3.3, "Overcoming local minima").

    "If the current IoU is better than the previous one, we keep the current network weights;
     otherwise we load the network weights of the previous era."

Keep or revert needs the weights of the last kept era. This file puts them on disk after
every era, so a run killed at any moment loses at most the era in progress, and reads them
back: for `--resume`, which continues a run exactly where it stopped, and for `evaluate.py`.
A run folder (`--out`, default `runs/<category>-<seed>`) holds:

- `checkpoint.pt`: the last kept era's weights and the run's TrainConfig (MODEL_KEYS: all
  that `load_checkpoint` needs to rebuild the model), plus the era, step, branch ages, kept
  IoU, existence rates, history and random-generator states that `Trainer.resume` needs to
  go on bit for bit (RESUME_KEYS; written by `Trainer.state`);
- `history.json`: one record per finished era (losses, IoU, keep or revert, revived branches);
- `config.json`: the TrainConfig, readable without torch;
- `metrics.json`: the test scores (`evaluate.report`), and `figures/` (`visualize.py`).

Every file is replaced atomically (`save_atomically`, `write_json`): a reader sees the old
file or the new one, never half of one.

Fed by: `trainer.py` (`Trainer.fit` saves the run after each era; `config.TrainConfig` and
`trainer.build_model` turn a saved config back into a network). Consumed by: `trainer.py`
(the run folder, `--resume`) and `evaluate.py` (`--checkpoint`, `metrics.json`).
"""
from __future__ import annotations

import json
import os
from dataclasses import fields
from typing import TYPE_CHECKING

import torch

from config import BEFORE_FIELD_EXISTED, TrainConfig, option
from branches import RELEASE_TEMPLATE_TEMPERATURE
from encoder import RELEASE_EXISTENCE_TEMPERATURE

if TYPE_CHECKING:
    from branches import DAENet


# ----------------------------------------------------------------------------- atomic writes
def _write_atomically(path: str, write, mode: str) -> None:
    """Write to a temporary file in the same folder, flush it to the disk, then rename it over
    `path`: a reader, or a run killed at any moment, sees the old file or the new one, never
    half of one. A killed run's stale `*.tmp<pid>` file is never read, only overwritten."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, Ctrl-C: leave no temporary file behind
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def save_atomically(obj, path: str) -> None:
    _write_atomically(path, lambda f: torch.save(obj, f), "wb")


def write_json(obj, path: str) -> None:
    _write_atomically(path, lambda f: json.dump(obj, f, indent=1), "w")


# ----------------------------------------------------------------------------- the run folder
def prepare_run_dir(path: str) -> None:
    """Create the run folder and write a probe file in it: an unwritable --out fails now, with
    its name, not after the first era's work."""
    probe = os.path.join(path, f".write-probe{os.getpid()}")
    try:
        os.makedirs(path, exist_ok=True)
        with open(probe, "w") as f:
            f.write("probe")
        os.remove(probe)
    except OSError as e:
        raise ValueError(f"cannot write to the run folder {path!r} ({e.strerror or e}); "
                         "choose another --out") from e


RUN_FILES = ("checkpoint.pt", "history.json", "config.json", "metrics.json")


def remove_stale_temporaries(folder: str) -> list[str]:
    """Delete the `<run file>.tmp<pid>` files that killed runs left in `folder` (a paper-size one
    is as big as a checkpoint); those of a live process stay. POSIX only. Returns the names."""
    if os.name != "posix":  # os.kill(pid, 0) only asks "is it alive?" on POSIX
        return []
    stale = []
    for name in os.listdir(folder):
        stem, _, pid = name.rpartition(".tmp")
        if stem in RUN_FILES and pid.isdigit() and not _alive(int(pid)):
            os.remove(os.path.join(folder, name))
            stale.append(name)
    return stale


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


# ----------------------------------------------------------------------------- reading a checkpoint
def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"


def state_mismatch(expected: dict, got) -> str:
    """Why the weights `got` do not fit a model with the state dict `expected` ('' if they do)."""
    if not isinstance(got, dict):
        return f"the weights are a {type(got).__name__}, not a state dict"
    missing = [k for k in expected if k not in got]
    unexpected = [k for k in got if k not in expected]
    shape = lambda x: tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
    resized = [f"{k} is {shape(got[k])}, not {shape(v)}" for k, v in expected.items()
               if k in got and shape(got[k]) != shape(v)]
    problems = ([f"missing {missing[:3]}"] if missing else []) + \
               ([f"unexpected {unexpected[:3]}"] if unexpected else []) + resized[:3]
    return "; ".join(problems)


# What a checkpoint must hold to give a model, and what `Trainer.resume` needs besides.
MODEL_KEYS = ("model", "config")
RESUME_KEYS = ("era", "step", "ages", "kept_iou", "existence_rate", "history", "rng_torch",
               "rng_batches")


# Buffers the model gained after checkpoints were first written, each with the value a model
# from before it computed with: the existence temperatures T_i at the release's 1 (session
# 26) and the template temperature T_G at the paper's 1 (session 28).
LATER_BUFFERS = {
    "encoder.existence_temperature": lambda cfg: torch.full((cfg.branches,), RELEASE_EXISTENCE_TEMPERATURE),
    "branches.template_temperature": lambda cfg: torch.tensor(RELEASE_TEMPLATE_TEMPERATURE),
}


def with_later_buffers(state, cfg: TrainConfig):
    """Weights saved before a buffer of LATER_BUFFERS existed, with that buffer as such a
    model computed."""
    if not isinstance(state, dict):
        return state
    return {**state, **{name: make(cfg) for name, make in LATER_BUFFERS.items() if name not in state}}


def load_checkpoint(path: str, device: str = "cpu") -> tuple[DAENet, TrainConfig, dict]:
    """(model with the last kept era's weights, its config, the whole checkpoint dict).
    A missing file raises FileNotFoundError; anything else wrong with it a one-line ValueError."""
    from trainer import build_model  # late: trainer.py imports this file

    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # truncated, empty, or not written by torch.save at all
        raise ValueError(f"{path} is not a readable DAE-Net checkpoint (truncated, or not written "
                         f"by trainer.py): {_first_line(e)}") from e
    missing = [k for k in MODEL_KEYS if not isinstance(ckpt, dict) or not isinstance(ckpt.get(k), dict)]
    if missing:
        raise ValueError(f"{path} is not a readable DAE-Net checkpoint: it holds no {missing}")
    unknown = sorted(set(ckpt["config"]) - {f.name for f in fields(TrainConfig)})
    if unknown:
        raise ValueError(f"{path}: its config has fields this trainer.py does not know: {unknown}")
    cfg = TrainConfig(**{**BEFORE_FIELD_EXISTED, **ckpt["config"], "device": device})
    model = build_model(cfg).to(device)
    for key in ("model", "grace_model"):  # grace_model: None but in a grace era's checkpoint
        if key in ckpt:
            ckpt[key] = with_later_buffers(ckpt[key], cfg)
    problem = state_mismatch(model.state_dict(), ckpt["model"])
    if problem:
        raise ValueError(f"{path}: its weights do not fit its own config (--branches {cfg.branches}, "
                         f"--hidden {cfg.hidden}, --encoder-width {cfg.encoder_width}, "
                         f"--voxel-resolution {cfg.voxel_resolution}): {problem}")
    model.load_state_dict(ckpt["model"])
    if not all(torch.isfinite(v).all() for v in model.state_dict().values()):
        raise ValueError(f"{path}: its weights are not all finite (NaN or inf)")
    # D_i on or off as in the run's last era, as the trainer scored it: a run stopped inside
    # its affine_only_eras is scored (and drawn) without D_i. "era" counts the finished eras.
    if "era" in ckpt:
        model.use_deform = cfg.era_deform(max(ckpt["era"] - 1, 0))
    return model, cfg, ckpt


# The fields that make a run: its network and its data. A resumed run must agree on them;
# the others (lr, gamma, eras, minutes, ...) may change from one session to the next.
MODEL_FIELDS = ("branches", "hidden", "encoder_width", "deform", "affine", "template_latent",
                "voxel_resolution")
DATA_FIELDS = ("sample_resolution", "transductive")
TOY_FIELDS = ("category", "data_seed", "n_train", "n_test")  # only when training on toy shapes
FILE_FIELDS = ("data", "test_data")  # compared by file name, so a moved folder still resumes


def config_differences(saved: TrainConfig, cfg: TrainConfig) -> list[str]:
    """'--branches 8 in the checkpoint, 4 now' for every run-making field that differs."""
    names = MODEL_FIELDS + DATA_FIELDS + (FILE_FIELDS if cfg.data or saved.data else TOY_FIELDS)
    value = lambda c, n: os.path.basename(getattr(c, n)) if n in FILE_FIELDS else getattr(c, n)
    return [f"{option(n)} {value(saved, n)!r} in the checkpoint, {value(cfg, n)!r} now"
            for n in names if value(saved, n) != value(cfg, n)]


def load_resumable(path: str, cfg: TrainConfig) -> tuple[DAENet, dict]:
    """(model, checkpoint) of the run at `path` if `cfg` may continue it; else a ValueError
    that names every run-making setting that differs."""
    model, saved, ckpt = load_checkpoint(path, cfg.device)
    differences = config_differences(saved, cfg)
    if differences:
        raise ValueError(f"{path} is a run with other settings: {'; '.join(differences)}. Resume "
                         "with the checkpoint's options, or give another --out to start afresh")
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"{path} cannot be resumed: it holds no {missing}")
    return model, ckpt
