"""The ablation study: Table 2's sixteen variants and the sweep of gamma (paper Section 4.2,
"Ablation studies"; the gamma figure is `fig:visual_ablation_sparsity`, "Ablation study on the
weight gamma of the sparsity loss", Figure 6 in the order of the .tex's captions).

    "We start from the base model (B) where we have N MLP branches G_i, each taking point
     coordinates p and shape latent code as input and outputting the occupancy of p in part
     i; the per-part occupancies are weighted by the predicted part existence scores P_i ...
     In the base model B, we use both L_recon^sum and L_recon^max ... We could use only
     L_recon^sum for training, denoted as B_S; or only L_recon^max, denoted as B_M. Next, we
     introduce transforming auto-encoder, denoted as T, where G_i is no longer conditioned on
     latent codes since it is now a part template shared by all shapes; and the templates
     will be affine-transformed by the predicted matrices. For both B and T, we further add
     the deformation networks D_i to deform each individual part, denoted as D. We include
     L_deform to constrain the deformation, denoted as F. Finally, we apply our training
     scheme to overcome the local minima, denoted as R."
    "Note that the sparsity loss L_sparse is applied to all the cases above."

Each letter of a variant's name is a TrainConfig switch (the full model TDFR is the default):

| letter | TrainConfig                                   | what changes                          |
|--------|-----------------------------------------------|---------------------------------------|
| B      | affine=False, template_latent=True            | no A_i; G_i(p_hat, Z_i) (branches.py) |
| T      | affine=True, template_latent=False            | shared templates G_i behind A_i       |
| D      | deform=True (without D: False)                | D_i, p_hat_i = p_i^local + D_i(...)   |
| F      | beta as given, 100 (without F: beta = 0)      | L_deform in Eq. 6                     |
| R      | revive=True (without R: False)                | revive, keep or revert (Sec. 3.3)     |
| _S, _M | alpha = 0, sum_weight = 0                     | only L_recon^sum, only L_recon^max    |

    python ablation.py --variants B_S B TDFR --categories chair table --seeds 0 1 --minutes 5
    python ablation.py gamma --gammas 0.02 0.01 0.002 0.001 --categories chair table

Every (variant, category, seed) is one `python trainer.py` child process, run by
`sweep.run_all` (finished run folders are reused). Options after `--` go to every run.

Fed by: `config.py` (TrainConfig), `trainer.py` (the runs), `sweep.py` (running them), their
run folders (metrics.json, history.json, checkpoint.pt). Feeds: the README's ablation section.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import sys

from config import TrainConfig, option
from losses import PAPER_GAMMAS
from sweep import Job, run_all, spread
from toy_data import CATEGORIES

# --- The variants of Table 2 ---------------------------------------------------------------

BASE = dict(affine=False, template_latent=True)  # B: G_i(p, Z_i), no A_i
TAE = dict(affine=True, template_latent=False)  # T: templates shared by all shapes, behind A_i
NO_D = dict(deform=False, beta=0.0)  # no D_i: the offsets are 0, L_deform has nothing to weigh
D_FREE = dict(deform=True, beta=0.0)  # D, no F: D_i unconstrained
D_F = dict(deform=True)  # DF: D_i constrained by L_deform at the given beta (default BETA)
WITHOUT_R = {  # Table 2's first eight columns, in its order
    "B_S": {**BASE, **NO_D, "alpha": 0.0},  # only L_recon^sum
    "B_M": {**BASE, **NO_D, "sum_weight": 0.0},  # only L_recon^max
    "B": {**BASE, **NO_D},
    "BD": {**BASE, **D_FREE},
    "BDF": {**BASE, **D_F},
    "T": {**TAE, **NO_D},
    "TD": {**TAE, **D_FREE},
    "TDF": {**TAE, **D_F},
}
# Table 2's columns: the eight above, then each with the training scheme R.
VARIANTS: dict[str, dict] = {
    **{name: {**o, "revive": False} for name, o in WITHOUT_R.items()},
    **{name + "R": {**o, "revive": True} for name, o in WITHOUT_R.items()},
}
FULL_MODEL = "TDFR"
# Which network and training scheme a run is: only its variant decides these.
SWITCHES = ("affine", "template_latent", "deform", "revive")


def variant_config(name: str, **base) -> TrainConfig:
    """The TrainConfig of variant `name`: `base` (any TrainConfig fields) with the variant's
    switches on top. A loss weight the variant switches off (alpha, beta, sum_weight) is 0
    whatever `base` says; giving one of SWITCHES that contradicts the variant is an error."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; choose from {list(VARIANTS)}")
    overrides = VARIANTS[name]
    clash = [k for k in SWITCHES if k in base and base[k] != overrides[k]]
    if clash:
        wanted = {k: overrides[k] for k in clash}
        raise ValueError(f"variant {name} sets {clash} itself: {wanted}")
    return TrainConfig(**{**base, **overrides})


def variant_options(name: str) -> list[str]:
    """The trainer.py options that make variant `name`, e.g. B -> --no-affine --template-latent
    --no-deform --beta 0.0 --no-revive."""
    args = []
    for field, value in VARIANTS[name].items():
        if isinstance(value, bool):
            args.append(option(field) if value else "--no-" + option(field)[2:])
        else:
            args += [option(field), repr(value)]
    return args


# --- Tables ---------------------------------------------------------------------------------

def percent_cell(values: list[float]) -> str:
    """mean ± sample sd over seeds, in percent as Table 2 prints IoU."""
    return f"{100 * statistics.mean(values):.1f} ± {100 * spread(values):.1f}"


def column_label(variant: str) -> str:
    return f"{variant} (full model)" if variant == FULL_MODEL else variant


def in_order(values, order) -> list:
    """The distinct `values` in the order of `order` (unknown ones last, as first seen)."""
    seen = list(dict.fromkeys(values))
    return [v for v in order if v in seen] + [v for v in seen if v not in order]


def mean_over_categories(runs: list[dict], variant: str) -> list[float]:
    """Table 2's "Mean" for one variant, once per seed: the mIoU averaged over the categories
    (so its ± is the spread over seeds of that average, not an average of spreads)."""
    seeds = sorted({r["seed"] for r in runs if r["tag"] == variant})
    return [statistics.mean(r["miou"] for r in runs if r["tag"] == variant and r["seed"] == s)
            for s in seeds]


def ablation_table(runs: list[dict]) -> str:
    """Table 2's layout: rows Mean, then each category; columns the variants in the paper's
    order; cells test mIoU in %, mean ± sd over seeds. `runs`: sweep.read_one's records,
    `tag` = the variant."""
    variants = in_order([r["tag"] for r in runs], list(VARIANTS))
    categories = in_order([r["category"] for r in runs], list(CATEGORIES))
    lines = ["| | " + " | ".join(column_label(v) for v in variants) + " |",
             "|---" * (len(variants) + 1) + "|",
             "| **Mean** | " + " | ".join(percent_cell(mean_over_categories(runs, v))
                                         for v in variants) + " |"]
    for c in categories:
        cells = [percent_cell([r["miou"] for r in runs if r["tag"] == v and r["category"] == c])
                 for v in variants]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


RUN_COLUMNS = ("tag", "category", "seed", "miou", "miou_post", "alive", "minutes", "steps",
               "eras", "protocol")


def write_runs_csv(runs: list[dict], path: str) -> str:
    """One row per run: the numbers every table here is computed from."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, RUN_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(runs)
    return path


# --- Running ----------------------------------------------------------------------------------

def refuse_options(extra: list[str], names: list[str], why: str) -> None:
    """Stop if the options after `--` name a field this script sets itself."""
    given = [a for a in extra for n in names
             if a.split("=")[0] in (option(n), "--no-" + option(n)[2:])]
    if given:
        raise SystemExit(f"ablation.py: do not give {given} after `--`: {why}")


def ablation_jobs(variants: list[str], categories: list[str], seeds: list[int]) -> list[Job]:
    """Seed by seed: a sweep stopped early has whole tables for its first seeds."""
    return [Job(c, s, v, tuple(variant_options(v))) for s in seeds for c in categories
            for v in variants]


def common_parser(description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--categories", nargs="+", default=sorted(CATEGORIES),
                    choices=sorted(CATEGORIES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--minutes", type=float, default=5.0, help="time budget of every run")
    ap.add_argument("--parallel", type=int, default=1,
                    help="runs at a time (give each `-- --threads 1` when this is 2 on 2 cores)")
    ap.add_argument("--json", default=None, help="also write every run's record here")
    return ap


def split_extra(argv: list[str]) -> tuple[list[str], list[str]]:
    """(this script's options, the trainer options after `--`)."""
    if "--" not in argv:
        return argv, []
    return argv[:argv.index("--")], argv[argv.index("--") + 1:]


def trainer_options(minutes: float, extra: list[str]) -> list[str]:
    """Options every run gets: the budget, no figures (they cost time outside the budget; give
    `-- --figures` for them), then the user's options after `--`."""
    refuse_options(extra, ["minutes"], "give --minutes before `--`")
    return ["--minutes", repr(minutes), "--no-figures", *extra]


def write_outputs(runs: list[dict], text: str, out: str, stem: str, json_path: str | None) -> None:
    """`text` as <out>/<stem>.md, the runs as <out>/<stem>.csv (and as JSON if asked)."""
    with open(os.path.join(out, f"{stem}.md"), "w") as f:
        f.write(text + "\n")
    write_runs_csv(runs, os.path.join(out, f"{stem}.csv"))
    if json_path:
        with open(json_path, "w") as f:
            json.dump(runs, f, indent=1)
    also = f", {json_path}" if json_path else ""
    print(f"\n{text}\n\nwritten: {out}/{stem}.md, {out}/{stem}.csv{also}")


def ablation_main(argv: list[str]) -> int:
    argv, extra = split_extra(argv)
    ap = common_parser("Table 2: train every variant on every category and seed, print the table.")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", default=os.path.join("runs", "ablation"))
    args = ap.parse_args(argv)
    refuse_options(extra, list(SWITCHES), "the variants set them")
    jobs = ablation_jobs(args.variants, args.categories, args.seeds)
    runs = run_all(jobs, args.out, trainer_options(args.minutes, extra), args.parallel)
    text = (f"test mIoU in % ({runs[0]['protocol']} shapes), mean ± sd over seeds "
            f"{args.seeds}, a budget of {args.minutes:g} min per run\n\n" + ablation_table(runs))
    write_outputs(runs, text, args.out, "ablation", args.json)
    return 0


# --- The gamma figure: the weight of L_sparse --------------------------------------------

def gamma_tag(variant: str, gamma: float) -> str:
    return f"{variant}-gamma{gamma:g}"


# The paper's sweep trains each category with one gamma throughout, so a category's own late
# gamma (config.CATEGORY_SETTINGS: the chair's from era 9 on) is switched off here.
ONE_GAMMA_THROUGHOUT = ("--late-gamma-from-era", "0")


def gamma_jobs(variant: str, gammas: list[float], categories: list[str],
               seeds: list[int]) -> list[Job]:
    return [Job(c, s, gamma_tag(variant, g),
                (*variant_options(variant), *ONE_GAMMA_THROUGHOUT, "--gamma", repr(g)))
            for g in gammas for c in categories for s in seeds]


def gamma_table(runs: list[dict], gammas: list[float], variant: str) -> str:
    """Rows gamma; per category the test mIoU (%) and the number of parts used (branches with
    existence rate >= 0.1 at the end, history's `alive`), mean ± sd over seeds."""
    categories = in_order([r["category"] for r in runs], list(CATEGORIES))
    head = " | ".join(f"{c} mIoU | {c} parts" for c in categories)
    lines = [f"| gamma | {head} |", "|---" * (2 * len(categories) + 1) + "|"]
    for g in gammas:
        cells = []
        for c in categories:
            rows = [r for r in runs if r["tag"] == gamma_tag(variant, g) and r["category"] == c]
            alive = [r["alive"] for r in rows]
            cells += [percent_cell([r["miou"] for r in rows]),
                      f"{statistics.mean(alive):.1f} ± {spread(alive):.1f}"]
        lines.append(f"| {g:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gamma_plot(runs: list[dict], gammas: list[float], variant: str, path: str) -> str:
    """mIoU and parts used against gamma (log scale), one line per category, bars = sd."""
    from matplotlib.ticker import MaxNLocator

    from visualize import new_figure, save

    fig = new_figure(figsize=(8, 3.2))
    axes = fig.subplots(1, 2)
    for c in in_order([r["category"] for r in runs], list(CATEGORIES)):
        for ax, key, scale in ((axes[0], "miou", 100), (axes[1], "alive", 1)):
            values = [[scale * r[key] for r in runs
                       if r["tag"] == gamma_tag(variant, g) and r["category"] == c] for g in gammas]
            ax.errorbar(gammas, [statistics.mean(v) for v in values],
                        yerr=[spread(v) for v in values], marker="o", capsize=3, label=c)
    for ax, label in zip(axes, ["test mIoU (%)", "parts used (existence rate >= 0.1)"]):
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(gammas, [f"{g:g}" for g in gammas])
        ax.set_xlabel(r"$\gamma$, weight of $\mathcal{L}_{sparse}$")
        ax.set_ylabel(label)
    axes[1].yaxis.set_major_locator(MaxNLocator(integer=True))  # a count of branches
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{variant}: the weight gamma of the sparsity loss (paper Section 4.2)",
                 fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def segmentation_figures(runs: list[dict], out: str) -> list[str]:
    """The gamma figure's shapes: visualize.segmentation_grid of each (gamma, category)'s
    first-seed run, from its checkpoint, on that run's own test shapes."""
    from checkpoints import load_checkpoint
    from trainer import load_data
    from visualize import segmentation_grid, with_surface_points

    paths, first_seed = [], min(r["seed"] for r in runs)
    for r in (r for r in runs if r["seed"] == first_seed):
        model, cfg, _ = load_checkpoint(os.path.join(r["folder"], "checkpoint.pt"))
        _, test = load_data(cfg)
        if test is None:  # a paper-data run without --test-data: nothing to draw on
            continue
        path = os.path.join(out, f"segmentation-{r['tag']}-{r['category']}.png")
        paths.append(path)
        segmentation_grid(model, with_surface_points(test), path)
    return paths


def gamma_main(argv: list[str]) -> int:
    argv, extra = split_extra(argv)
    ap = common_parser("The gamma sweep: train with each gamma, print mIoU and the parts used.")
    ap.add_argument("--gammas", nargs="+", type=float, default=list(PAPER_GAMMAS))
    ap.add_argument("--variant", default=FULL_MODEL, choices=list(VARIANTS))
    ap.add_argument("--out", default=os.path.join("runs", "ablation-gamma"))
    args = ap.parse_args(argv)
    if not all(0 <= g < math.inf for g in args.gammas):
        ap.error(f"--gammas must be finite numbers >= 0, got {args.gammas}")
    refuse_options(extra, [*SWITCHES, "gamma"], "give --gammas and --variant before `--`")
    refuse_options(extra, ["late_gamma_from_era", "late_gamma"], "the sweep trains one gamma throughout")
    jobs = gamma_jobs(args.variant, args.gammas, args.categories, args.seeds)
    runs = run_all(jobs, args.out, trainer_options(args.minutes, extra), args.parallel)
    text = (f"{args.variant}, test mIoU in % ({runs[0]['protocol']} shapes) and parts used, "
            f"mean ± sd over seeds {args.seeds}, a budget of {args.minutes:g} min per run\n\n"
            + gamma_table(runs, args.gammas, args.variant))
    write_outputs(runs, text, args.out, "gamma", args.json)
    print("plot:", gamma_plot(runs, args.gammas, args.variant, os.path.join(args.out, "gamma.png")))
    print("segmentations:", ", ".join(segmentation_figures(runs, args.out)))
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return gamma_main(argv[1:]) if argv[:1] == ["gamma"] else ablation_main(argv)
    except (ValueError, RuntimeError) as e:  # a run failed, or a reused folder does not fit
        print(f"ablation.py: {e}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
