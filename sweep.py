"""Quality over seeds and categories: the numbers in the README's results table.

Runs `python trainer.py` (paper Section 3.3-3.4, scored as Section 4.1) once per category
and seed, one after another (each run has the whole machine, as a user's run would), then
prints a Markdown table of test mIoU, mean and spread over seeds, next to the spatial
baseline of `baseline.py` on the same test shapes, and writes it as JSON.

    python sweep.py --categories chair table lamp --seeds 0 1 2 --json sweep.json

Extra options after `--` go to every trainer run unchanged, e.g. `-- --minutes 5`.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from baseline import spatial_baseline
from toy_data import CATEGORIES
from trainer import TrainConfig, load_data


def run_one(category: str, seed: int, out_root: str, extra: list[str]) -> dict:
    out = os.path.join(out_root, f"{category}-{seed}")
    cmd = [sys.executable, "trainer.py", "--category", category, "--seed", str(seed), "--out", out,
           *extra]
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(out, "metrics.json")) as f:
        metrics = json.load(f)
    with open(os.path.join(out, "history.json")) as f:
        history = json.load(f)
    return {"category": category, "seed": seed, "miou": metrics["miou"],
            "protocol": metrics["protocol"], "minutes": (time.time() - t0) / 60,
            "steps": history[-1]["step"], "eras": len(history)}


def baseline_of(category: str, n_branches: int) -> float:
    train, test = load_data(TrainConfig(category=category))
    return spatial_baseline(train, test, n_centroids=n_branches)


def spread(values: list[float]) -> float:
    return statistics.stdev(values) if len(values) > 1 else 0.0


def table(runs: list[dict], baselines: dict[str, float]) -> str:
    lines = ["| category | test mIoU, mean ± sd | per seed | spatial baseline | minutes per run |",
             "|---|---|---|---|---|"]
    for cat, base in baselines.items():
        rows = [r for r in runs if r["category"] == cat]
        m = [r["miou"] for r in rows]
        minutes = statistics.mean(r["minutes"] for r in rows)
        lines.append(f"| {cat} | {statistics.mean(m):.3f} ± {spread(m):.3f} | "
                     f"{', '.join(f'{v:.3f}' for v in m)} | {base:.3f} | {minutes:.1f} |")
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
    args = ap.parse_args(argv)
    n_branches = TrainConfig.branches
    if "--branches" in extra:
        n_branches = int(extra[extra.index("--branches") + 1])
    runs = [run_one(c, s, args.out, extra) for c in args.categories for s in args.seeds]
    baselines = {c: baseline_of(c, n_branches) for c in args.categories}
    text = table(runs, baselines)
    print(f"\n{runs[0]['protocol']} test shapes; {len(args.seeds)} seeds per category\n{text}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"runs": runs, "baselines": baselines, "extra_args": extra}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
