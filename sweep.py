"""Quality over seeds and categories: the numbers in the README's results table.

Runs `python trainer.py` (paper Section 3.3-3.4, scored as Section 4.1) once per category
and seed, one after another (each run has the whole machine, as a user's run would), then
prints a Markdown table of test mIoU, mean and spread over seeds, next to the spatial
baseline of `baseline.py` on the same test shapes, and writes it as JSON.

    python sweep.py --categories chair table lamp --seeds 0 1 2 --json sweep.json

Extra options after `--` go to every trainer run unchanged, e.g. `-- --minutes 5`. A run
folder that already holds `metrics.json` is read, not trained again, so an interrupted
sweep continues where it stopped. `ablation.py` runs its variants through `run_all` too,
each job tagged with its variant and carrying the options that make it that variant.

With several seeds it also says which run a user without part labels would keep (the one
that reconstructs its training shapes best, `label_free_pick`) and what that run scores.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import asdict
from typing import NamedTuple

from baseline import spatial_baseline
from config import BEFORE_FIELD_EXISTED, TrainConfig, option, parse_args
from toy_data import CATEGORIES
from trainer import load_data


class Job(NamedTuple):
    """One trainer run. `tag` (e.g. an ablation variant) prefixes its folder's name and
    `extra` holds the options that only this run gets, after the sweep-wide ones."""

    category: str
    seed: int
    tag: str = ""
    extra: tuple = ()

    def folder(self) -> str:
        """The run folder's name: <category>-<seed>, or <tag>-<category>-<seed>."""
        return f"{self.tag}-{self.category}-{self.seed}" if self.tag else f"{self.category}-{self.seed}"


# TrainConfig fields that do not change what a run computes: a finished run folder is reused
# whatever they were.
NOT_RESULT_FIELDS = ("device", "out", "threads", "log_every", "figures")


def settings_changed(folder: str, args: list[str]) -> list[str]:
    """The result-changing settings of the finished run in `folder` (its config.json) that the
    trainer options `args` would now set otherwise ([] if none, or if it has no config.json)."""
    path = os.path.join(folder, "config.json")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        saved = json.load(f)
    wanted, defaults = asdict(parse_args(args)[0]), asdict(TrainConfig())
    # a field an older config.json lacks was run at its default then (new fields keep the old
    # path), which is today's default unless BEFORE_FIELD_EXISTED says otherwise
    before = {**defaults, **BEFORE_FIELD_EXISTED, **saved}  # layered as load_checkpoint does
    return [f"{option(k)} {before[k]!r} there, {v!r} now" for k, v in wanted.items()
            if k not in NOT_RESULT_FIELDS and before[k] != v]


def trainer_args(job: Job, out_root: str, extra: list[str]) -> list[str] | None:
    """trainer.py's options for one job; None if its run folder is already finished with the
    same settings (reused; with other settings: a ValueError, nothing is overwritten). A folder
    that an interrupted sweep left with a checkpoint but no metrics is continued (--resume)."""
    out = os.path.join(out_root, job.folder())
    args = ["--category", job.category, "--seed", str(job.seed), "--out", out, *extra, *job.extra]
    if os.path.isfile(os.path.join(out, "metrics.json")):  # finished earlier: reuse it
        changed = settings_changed(out, args)
        if changed:
            raise ValueError(f"{out} is a finished run with other settings ({'; '.join(changed)}); "
                             "delete it or choose another --out")
        return None
    if os.path.isfile(os.path.join(out, "checkpoint.pt")):  # interrupted earlier: continue it
        args.append("--resume")  # (trainer.py refuses a checkpoint made with other settings)
    return args


def start_one(job: Job, out_root: str, extra: list[str]):
    """Start one trainer run (a child process); None if its run folder is already finished."""
    args = trainer_args(job, out_root, extra)
    if args is None:
        return None
    cmd = [sys.executable, "trainer.py", *args]
    log = open(os.path.join(out_root, f"{job.folder()}.log"), "w")
    return subprocess.Popen(cmd, cwd=os.path.dirname(os.path.abspath(__file__)), stdout=log,
                            stderr=subprocess.STDOUT)


def read_one(job: Job, out_root: str) -> dict:
    out = os.path.join(out_root, job.folder())
    with open(os.path.join(out, "metrics.json")) as f:
        metrics = json.load(f)
    with open(os.path.join(out, "history.json")) as f:
        history = json.load(f)
    post = metrics.get("postprocessed", {}).get("miou")
    return {"category": job.category, "seed": job.seed, "tag": job.tag, "miou": metrics["miou"],
            "miou_post": post, "protocol": metrics["protocol"],
            "minutes": history[-1].get("elapsed_s", 0.0) / 60, "steps": history[-1]["step"],
            "eras": len(history), "alive": history[-1].get("alive"), "folder": out,
            # the training reconstruction IoU of the kept weights, the score keep-or-revert
            # judges (trainer.judge_era); needs no part label (label_free_pick)
            "recon_iou": history[-1].get("kept_iou"),
            # the kept weights' test mIoU after every era (trainer.py's track_test_miou): the
            # score a run with fewer eras would have ended with
            "miou_by_era": [r.get("test_miou") for r in history]}


def run_all(jobs: list, out_root: str, extra: list[str], parallel: int) -> list:
    """Run the jobs (Job, or (category, seed) tuples), `parallel` at a time, and read their
    results."""
    jobs = [Job(*job) for job in jobs]
    os.makedirs(out_root, exist_ok=True)
    pending, running = list(jobs), []
    while pending or running:
        while pending and len(running) < parallel:
            job = pending.pop(0)
            proc = start_one(job, out_root, extra)
            if proc is not None:
                running.append((job, proc))
                print(f"started {job.folder()}", flush=True)
        for job, proc in list(running):
            if proc.poll() is not None:
                running.remove((job, proc))
                if proc.returncode != 0:
                    raise RuntimeError(f"{job.folder()} failed; see {out_root}/{job.folder()}.log")
                print(f"finished {job.folder()}", flush=True)
        if running:  # nothing to wait for once every job is started and finished (or reused)
            time.sleep(1)
    return [read_one(job, out_root) for job in jobs]


def heading(protocol: str, n_seeds: int) -> str:
    """The line above the results table: which test shapes, and how many seeds."""
    return f"{protocol} test shapes; {n_seeds} seed{'' if n_seeds == 1 else 's'} per category"


def baseline_of(category: str, extra: list[str]) -> float:
    """The spatial baseline on the runs' own shapes (their `--n-train`, `--n-test`, data seed),
    with as many centroids as they have branches."""
    cfg = parse_args([*extra, "--category", category])[0]
    train, test = load_data(cfg)
    return spatial_baseline(train, test, n_centroids=cfg.branches)


def spread(values: list[float]) -> float:
    return statistics.stdev(values) if len(values) > 1 else 0.0


def mean_and_spread(values: list[float]) -> str:
    """"0.850 ± 0.071" (mean ± sample sd over seeds); one value alone, which has no spread."""
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {spread(values):.3f}"


def by_category(runs: list[dict]) -> dict[str, list[dict]]:
    """The runs of each category, categories in the order they first appear."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(r["category"], []).append(r)
    return groups


def table(runs: list[dict], baselines: dict[str, float]) -> str:
    lines = ["| category | test mIoU, mean ± sd | per seed | with the release's post-processing "
             "| spatial baseline | minutes per run |", "|---|---|---|---|---|---|"]
    groups = by_category(runs)
    for cat, base in baselines.items():
        rows = groups.get(cat, [])
        m = [r["miou"] for r in rows]
        post = [r["miou_post"] for r in rows if r["miou_post"] is not None]
        minutes = statistics.mean(r["minutes"] for r in rows)
        post_text = mean_and_spread(post) if post else "-"
        lines.append(f"| {cat} | {mean_and_spread(m)} | "
                     f"{', '.join(f'{v:.3f}' for v in m)} | {post_text} | {base:.3f} | {minutes:.1f} |")
    return "\n".join(lines)


def table_at_eras(runs: list[dict], eras: list[int]) -> str:
    """Mean ± sd over seeds of the test mIoU after each of `eras`, per category (read from
    the runs' history, so one long sweep also answers "and with K eras?")."""
    lines = ["| category | " + " | ".join(f"after era {k}" for k in eras) + " |",
             "|---|" + "---|" * len(eras)]
    for cat, rows in by_category(runs).items():
        cells = []
        for k in eras:
            m = [r["miou_by_era"][k - 1] for r in rows
                 if len(r["miou_by_era"]) >= k and r["miou_by_era"][k - 1] is not None]
            cells.append(f"{mean_and_spread(m)} ({', '.join(f'{v:.3f}' for v in m)})"
                         if m else "-")
        lines.append(f"| {cat} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# Not in the paper: keep-or-revert (Section 3.3) chooses between eras of one run by how well
# they reconstruct the training shapes, without part labels. Applied across the seeds of a
# category, the same score chooses the run a user without labels would keep; this table says
# how that choice scores next to the mean and the best seed (EXPERIMENTS.md, "Choosing a
# run without labels").
def label_free_pick(runs: list[dict]) -> dict[str, dict]:
    """Per category with more than one run: the run whose kept era reconstructs its training
    shapes best (`recon_iou`; the lowest seed on a tie). Categories with a run that does not
    record it are left out."""
    picks = {}
    for cat, rows in by_category(runs).items():
        if len(rows) > 1 and all(r.get("recon_iou") is not None for r in rows):
            picks[cat] = max(sorted(rows, key=lambda r: r["seed"]), key=lambda r: r["recon_iou"])
    return picks


def ranks(values: list[float]) -> list[int]:
    """Each value's place in ascending order, 0 for the smallest (ties in list order)."""
    order = sorted(range(len(values)), key=values.__getitem__)
    places = [0] * len(values)
    for place, k in enumerate(order):
        places[k] = place
    return places


def rank_correlation(x: list[float], y: list[float]) -> float:
    """Spearman's rho: the correlation of the ranks of x and of y, 1 when y rises with x in
    every pair (scores have many digits, so ties are not expected)."""
    return statistics.correlation(ranks(x), ranks(y))


def pick_table(runs: list[dict]) -> str:
    """The label-free pick of each category (label_free_pick) against its seeds' mean and
    best, and how well the reconstruction ranks the seeds' test mIoU."""
    lines = ["| category | kept without labels (best training reconstruction) | its reconstruction "
             "IoU | its test mIoU | mean over seeds | best seed | rank correlation of "
             "reconstruction and test mIoU |", "|---|---|---|---|---|---|---|"]
    groups = by_category(runs)
    for cat, pick in label_free_pick(runs).items():
        rows = groups[cat]
        m = [r["miou"] for r in rows]
        best = max(rows, key=lambda r: r["miou"])
        rho = (f"{rank_correlation([r['recon_iou'] for r in rows], m):+.2f} over {len(rows)} seeds"
               if len(rows) > 2 else "-")  # two seeds rank only one pair
        lines.append(f"| {cat} | seed {pick['seed']} | {pick['recon_iou']:.3f} | {pick['miou']:.3f} "
                     f"| {statistics.mean(m):.3f} | seed {best['seed']}, {best['miou']:.3f} | {rho} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--categories", nargs="+", default=sorted(CATEGORIES), choices=sorted(CATEGORIES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--out", default=os.path.join("runs", "sweep"))
    ap.add_argument("--json", default=None)
    ap.add_argument("--parallel", type=int, default=1,
                    help="runs at a time (give each `-- --threads 1` when this is 2 on 2 cores)")
    ap.add_argument("--at-eras", nargs="+", type=int, default=[], metavar="K",
                    help="also print the test mIoU after each of these eras (from history.json)")
    args = ap.parse_args(argv)
    if any(k < 1 for k in args.at_eras):
        ap.error("--at-eras: eras count from 1")
    jobs = [(c, s) for c in args.categories for s in args.seeds]
    try:
        runs = run_all(jobs, args.out, extra, args.parallel)
    except (ValueError, RuntimeError) as e:  # a run failed, or a reused folder does not fit
        print(f"sweep.py: {e}", file=sys.stderr, flush=True)
        return 1
    baselines = {c: baseline_of(c, extra) for c in args.categories}
    text = table(runs, baselines)
    print(f"\n{heading(runs[0]['protocol'], len(args.seeds))}\n{text}")
    if args.at_eras:
        print(f"\ntest mIoU after era K (the kept weights then; per seed in brackets)\n"
              f"{table_at_eras(runs, args.at_eras)}")
    if label_free_pick(runs):
        print(f"\none run per category chosen without labels (label_free_pick)\n{pick_table(runs)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"runs": runs, "baselines": baselines, "extra_args": extra}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
