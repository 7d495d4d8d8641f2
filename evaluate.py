"""Scoring a trained model: segmentation (paper Sec. 4.1) and shape clustering (Sec. 4.3).

Sec. 4.1: "for each query point p, its label will be assigned as the label of the network
branch that produces the maximum occupancy". `segment` labels every labelled surface point
with its branch i = argmax_i O_i(p) and reads the existence scores P_i; `evaluate_model`
turns branches into parts and scores them with the metric of `metrics.py`
(`assign_labels_with_method`, `mean_iou`, `per_part_iou`). This file also implements the
clustering of Sec. 4.3 (`cluster_shapes`: threshold the existence scores P_i, group equal
binary vectors). `report` and `main` (the CLI `python evaluate.py --checkpoint ...`) print
and save the result.

Fed by: a trained `DAENet` (`branches.py`, read back by `checkpoints.py`), the labelled
surface points of a `ShapeSet` (`shapes.py`: attributes `surface_points`,
`surface_labels`, `part_names`, `structures`), and the metric of `metrics.py`.
Consumed by: the training script (`trainer.py`, the test mIoU), `visualize.py` (`segment`,
`cluster_shapes`) and the CLI that reports mIoU and clusters.

Shape legend (numpy arrays):
    S  shapes              Q  labelled surface points of one shape (varies per shape)
    N  branches            K  ground-truth parts of the category
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from metrics import apply_mapping, assign_labels_with_method, mean_iou, per_part_iou

# --- Constants --------------------------------------------------------------------------

# Sec. 4.3: "thresholding the predicted part existence scores P_i with a pre-defined
# threshold (0.5)".
PAPER_EXISTENCE_THRESHOLD = 0.5
# NOTE(official code): the released code binarises P_i > 0.4 instead (OFFICIAL_NOTES
# "Evaluation"); pass it as `threshold` to reproduce that.
OFFICIAL_EXISTENCE_THRESHOLD = 0.4


# --- Shape clustering (Sec. 4.3) -------------------------------------------------------


@dataclass
class ShapeGroup:
    """Shapes whose binarised existence vectors are equal."""

    code: tuple  # (N,) of 0/1: part i exists (P_i > threshold)
    members: list = field(default_factory=list)  # shape indices


def cluster_shapes(existence: np.ndarray,
                   threshold: float = PAPER_EXISTENCE_THRESHOLD) -> list[ShapeGroup]:
    """Group shapes by the binary vector [P_i > threshold], largest group first.

    existence: (S, N) existence scores P_i. Equal sizes keep first-appearance order.
    """
    codes = np.asarray(existence) > threshold  # (S, N) bool
    groups: dict[tuple, ShapeGroup] = {}
    for s, code in enumerate(codes):
        key = tuple(int(b) for b in code)
        groups.setdefault(key, ShapeGroup(code=key)).members.append(s)
    return sorted(groups.values(), key=lambda g: -len(g.members))  # stable sort


def _pairs(n: np.ndarray) -> np.ndarray:
    """n choose 2, elementwise."""
    return n * (n - 1) / 2


def adjusted_rand_index(contingency: np.ndarray) -> float:
    """ARI of two partitions from their contingency table (groups x structures).

    ARI = (sum_ij C(n_ij,2) - E) / (max - E) with E = sum_i C(a_i,2) sum_j C(b_j,2) / C(n,2)
    and max = (sum_i C(a_i,2) + sum_j C(b_j,2)) / 2; 1 when both partitions are trivial
    in the same way (max == E).
    """
    n = contingency.sum()
    index = _pairs(contingency).sum()
    rows = _pairs(contingency.sum(axis=1)).sum()  # sum_i C(a_i, 2), a_i: group sizes
    cols = _pairs(contingency.sum(axis=0)).sum()  # sum_j C(b_j, 2), b_j: structure sizes
    expected = rows * cols / _pairs(n) if n > 1 else 0.0
    maximum = (rows + cols) / 2
    return 1.0 if maximum == expected else float((index - expected) / (maximum - expected))


def cluster_purity(groups: list[ShapeGroup], structures) -> dict:
    """How well groups match known structure ids (structures[s] for shape s).

    purity: fraction of shapes whose group's majority structure is their own;
    n_groups, n_structures; ari: adjusted Rand index of groups vs. structures.
    """
    structures = np.asarray(structures)
    kinds, structure_id = np.unique(structures, return_inverse=True)
    contingency = np.zeros((len(groups), len(kinds)), dtype=np.int64)  # (groups, structs)
    for g, group in enumerate(groups):
        contingency[g] = np.bincount(structure_id[group.members], minlength=len(kinds))
    n_shapes = contingency.sum()
    return {
        "purity": float(contingency.max(axis=1).sum() / n_shapes) if n_shapes else 1.0,
        "n_groups": len(groups),
        "n_structures": len(np.unique(structures[[s for g in groups for s in g.members]])),
        "ari": adjusted_rand_index(contingency),
    }


# --- Labelling with a trained model (below) --------------------------------------------

# Sec. 4.1: "for each query point p, its label will be assigned as the label of the network
# branch that produces the maximum occupancy". Shapes are labelled this many at a time.
LABEL_BATCH = 16


# NOTE(official code): the release has an optional post-processing step: a point whose best
# O_i(p) is at most 0.4 (the network is unsure there, typically a poorly reconstructed thin
# spot) takes the branch of the nearest point above 0.4. Off unless asked for
# (`unsure_below`); `report` prints the score with and without it.
RELEASE_UNSURE_BELOW = 0.4


def reassign_unsure_points(branch: np.ndarray, best: np.ndarray, points: np.ndarray,
                           unsure_below: float) -> np.ndarray:
    """The release's post-processing for one shape: (Q,) branches, (Q,) best O_i, (Q, 3)."""
    unsure = best <= unsure_below
    if not unsure.any() or unsure.all():
        return branch
    sure_points, sure_branch = points[~unsure], branch[~unsure]
    branch = branch.copy()
    # brute-force nearest neighbours (the release uses a KD-tree; a few thousand points fit)
    distance = (points[unsure, None, :] - sure_points[None, :, :]) ** 2  # (U, Q_sure, 3)
    branch[unsure] = sure_branch[distance.sum(-1).argmin(1)]
    return branch


def segment(model, shapes, batch_size: int = LABEL_BATCH, unsure_below: float | None = None,
            existence_gate: float | None = None) -> tuple[list, np.ndarray]:
    """Branch of every labelled surface point and the existence P_i of every shape.

    label(p) = argmax_i O_i(p) (Sec. 4.1), then, with `unsure_below`, the release's
    post-processing (`reassign_unsure_points`). With `existence_gate`, a diagnostic that is
    NOT the paper's rule (`diagnose.py`): the argmax skips the branches of a shape whose P_i
    is below the gate (all of them stay if none passes). Returns (list of (Q_s,) int arrays,
    (S, N)); `segment_with_best` also returns max_i O_i of every point.
    """
    branches, existence, _ = segment_with_best(model, shapes, batch_size, unsure_below, existence_gate)
    return branches, existence


def segment_with_best(model, shapes, batch_size: int = LABEL_BATCH, unsure_below: float | None = None,
                      existence_gate: float | None = None) -> tuple[list, np.ndarray, list]:
    """`segment`, and the (Q_s,) float arrays of every point's max_i O_i(p) (the value the
    argmax took; with `existence_gate`, over the branches that stay). Shapes with different
    point counts are padded within a batch; padding is dropped after."""
    import torch  # the clustering above and metrics.py are numpy only

    if shapes.surface_points is None:
        raise ValueError("this data set has no labelled surface points to segment")
    device = next(model.parameters()).device
    branches, existence, bests = [], [], []
    model.eval()
    with torch.no_grad():
        for start in range(0, len(shapes), batch_size):
            pts = shapes.surface_points[start:start + batch_size]
            Q = max(len(p) for p in pts)
            padded = np.zeros((len(pts), Q, 3), np.float32)  # (b, Q, 3)
            for k, p in enumerate(pts):
                padded[k, :len(p)] = p
            voxels = shapes.voxels[start:start + batch_size].to(device)
            out = model(voxels, torch.from_numpy(padded).to(device))
            occupancy = out.part_occupancy  # O_i(p), (b, N, Q)
            if existence_gate is not None:
                absent = out.existence < existence_gate  # (b, N)
                absent &= ~absent.all(dim=1, keepdim=True)  # no branch passes: keep them all
                occupancy = occupancy.masked_fill(absent.unsqueeze(-1), -1.0)
            best, branch = occupancy.max(dim=1)  # max_i and argmax_i O_i(p), (b, Q)
            best, branch = best.cpu().numpy(), branch.cpu().numpy()
            for k, p in enumerate(pts):
                b = branch[k, :len(p)]
                if unsure_below is not None:
                    b = reassign_unsure_points(b, best[k, :len(p)], np.asarray(p), unsure_below)
                branches.append(b)
                bests.append(best[k, :len(p)])
            existence.append(out.existence.cpu().numpy())
    model.train()
    return branches, np.concatenate(existence), bests


@dataclass
class Labelling:
    """Every labelled point's branch and part, and how branches were turned into parts."""

    branch_of_point: list  # (Q_s,) int arrays: argmax_i O_i(p)
    existence: np.ndarray  # P_i of every shape, (S, N)
    mapping: np.ndarray  # branch -> part, (N,)
    method: str  # which search `assign_labels_with_method` ran
    predicted: list  # (Q_s,) int arrays: the part of every point, mapping[branch]


def label_parts(model, shapes, unsure_below: float | None = None,
                existence_gate: float | None = None) -> Labelling:
    """`segment`, then Sec. 4.1's branch -> part assignment that maximises the mIoU."""
    branch_of_point, existence = segment(model, shapes, unsure_below=unsure_below,
                                         existence_gate=existence_gate)
    mapping, method = assign_labels_with_method(branch_of_point, shapes.surface_labels,
                                                model.n_branches, len(shapes.part_names))
    return Labelling(branch_of_point, existence, mapping, method,
                     apply_mapping(branch_of_point, mapping))


def evaluate_model(model, shapes, protocol: str = "held-out", unsure_below: float | None = None,
                   existence_gate: float | None = None) -> dict:
    """Sec. 4.1's score of a trained model on labelled shapes, and Sec. 4.3's clusters.

    `protocol` says which shapes these are to the model: "held-out" (never seen in
    training) or "transductive" (trained on without labels, the paper's protocol).
    `unsure_below` and `existence_gate` are passed to `segment` (both off: the paper's rule).
    """
    labels = label_parts(model, shapes, unsure_below, existence_gate)
    mapping, method, predicted, existence = (labels.mapping, labels.method, labels.predicted,
                                             labels.existence)
    n_parts = len(shapes.part_names)
    per_part = per_part_iou(predicted, shapes.surface_labels, n_parts)
    groups = cluster_shapes(existence)
    result = {
        "miou": mean_iou(predicted, shapes.surface_labels, n_parts),
        "per_part_iou": {name: float(v) for name, v in zip(shapes.part_names, per_part)},
        "mapping": [int(m) for m in mapping],
        "mapping_method": method,
        "n_shapes": len(shapes),
        "protocol": protocol,
        "existence_rate": [round(float(r), 4) for r in existence.mean(axis=0)],
        "clusters": [{"code": list(g.code), "size": len(g.members), "members": g.members[:8]}
                     for g in groups],
    }
    if shapes.structures is not None:
        result["cluster_match"] = cluster_purity(groups, shapes.structures)
    return result


def print_report(result: dict, baseline: float | None = None) -> None:
    parts = ", ".join(f"{name} {iou:.3f}" for name, iou in result["per_part_iou"].items())
    print(f"test mIoU ({result['protocol']}, {result['n_shapes']} shapes): {result['miou']:.4f}"
          + (f"   [spatial baseline {baseline:.4f}]" if baseline is not None else ""))
    print(f"  per part: {parts}")
    print(f"  branch -> part ({result['mapping_method']}): {result['mapping']}")
    match = result.get("cluster_match")
    print(f"  clusters (P_i > {PAPER_EXISTENCE_THRESHOLD}): {len(result['clusters'])} groups"
          + (f", purity {match['purity']:.3f} against {match['n_structures']} known structures"
             if match else ""))


def report(model, test, protocol: str, json_path: str | None = None) -> dict:
    """Score `model` on `test`, print it and write it as JSON. Without labelled points (e.g. a
    user's own shapes) only the reconstruction IoU of O_max > 0.5 is reported."""
    from checkpoints import write_json  # late imports: the clustering above is numpy only
    from trainer import measure  # and trainer.py imports this file

    if test is None:
        print("no test shapes given: nothing to score (see --test-data)")
        return {}
    recon_iou, _ = measure(model, test.voxels, test.points, test.values, test.points.shape[1])
    if test.surface_points is not None:
        result = evaluate_model(model, test, protocol)
        print_report(result)
        post = evaluate_model(model, test, protocol, unsure_below=RELEASE_UNSURE_BELOW)
        result["postprocessed"] = {"miou": post["miou"], "per_part_iou": post["per_part_iou"],
                                   "mapping": post["mapping"], "unsure_below": RELEASE_UNSURE_BELOW}
        print(f"  with the release's post-processing (points with max_i O_i <= "
              f"{RELEASE_UNSURE_BELOW} take their nearest sure neighbour's branch): "
              f"mIoU {post['miou']:.4f}")
    else:
        result = {"n_shapes": len(test), "protocol": protocol}
        print(f"no labelled points in the test data: reconstruction only ({len(test)} shapes)")
    result["recon_iou"] = recon_iou
    print(f"  reconstruction IoU (O_max > 0.5 at the query points): {recon_iou:.4f}")
    if json_path:
        write_json(result, json_path)  # atomically: a killed run leaves no half a file
    return result


def load_run(checkpoint: str, device: str = "cpu", data: str | None = None):
    """A run's model, config, checkpoint dict, and its (training, test) shapes: the run's own
    toy splits or files, or the HDF5 test file `data`. Bad input raises FileNotFoundError,
    ValueError or ImportError with a message for the user."""
    from checkpoints import load_checkpoint
    from shapes import check_shape_set
    from trainer import load_data  # late import: trainer.py imports this file

    model, cfg, ckpt = load_checkpoint(checkpoint, device)
    train, test = load_data(cfg)
    if data:
        from paper_data import load_hdf5_set
        test = load_hdf5_set(data, sample_resolution=cfg.sample_resolution,
                             voxel_resolution=cfg.voxel_resolution)
    if test is not None:
        check_shape_set(test, f"test data ({data or cfg.test_data or cfg.data_name()})",
                        cfg.voxel_resolution)
    return model, cfg, ckpt, train, test


def main(argv=None) -> int:
    """python evaluate.py --checkpoint RUN/checkpoint.pt [--data FILE] [--json FILE]"""
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="Score a trained DAE-Net on its test shapes.")
    ap.add_argument("--checkpoint", required=True, help="RUN/checkpoint.pt written by trainer.py")
    ap.add_argument("--data", default=None,
                    help="a BAE-Net HDF5 test file (points/ beside it); default: the run's test split")
    ap.add_argument("--json", default=None, help="also write the result to this file")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--figures", nargs="?", const="", default=None, metavar="DIR",
                    help="also (re)draw the run's figures into DIR (default: RUN/figures)")
    args = ap.parse_args(argv)
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device is available here")
    try:
        model, cfg, ckpt, train, test = load_run(args.checkpoint, args.device, args.data)
    except (FileNotFoundError, ValueError, ImportError) as e:
        print(f"evaluate.py: {' '.join(str(e).split())}", file=sys.stderr)  # one line, no traceback
        return 2
    protocol = cfg.protocol()
    report(model, test, protocol, args.json)
    if args.figures is not None and test is not None:
        import os

        from visualize import draw_all
        out = args.figures or os.path.join(os.path.dirname(os.path.abspath(args.checkpoint)), "figures")
        paths = draw_all(model, train, test, ckpt.get("history", []), out,
                         existence_rate=ckpt.get("existence_rate"))
        print(f"figures: {out} ({len(paths)} files)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
