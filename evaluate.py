"""Evaluation: co-segmentation mIoU (paper Sec. 4.1) and shape clustering (Sec. 4.3).

Sec. 4.1 scores a segmentation by "per-part IOU averaged on all parts and all shapes in
the category", after "an algorithm to automatically label each output branch of the
networks with a semantic part label so that the average IOU is maximized. The automatic
labeling algorithm is implemented by exhaustive search."

A network labels each surface point with a *branch* i = argmax_i O_i(p) (one of N); the
ground truth labels it with a *part* j (one of K). This file turns branches into parts
(`assign_labels`) and scores the result (`mean_iou`, `per_part_iou`). It also implements
the clustering of Sec. 4.3 (`cluster_shapes`: threshold the existence scores P_i, group
equal binary vectors). The spatial baseline that every mIoU is read next to is in
`baseline.py`.

Fed by: the labelled surface points of a `ShapeSet` (`shapes.py`: attributes
`surface_points`, `surface_labels`, `part_names`) and, for a trained model, the branch of
each point and the existence P_i (the lower half of this file, written with the model).
Consumed by: the training script and the CLI that report mIoU and clusters.

Shape legend (numpy arrays):
    S  shapes              Q  labelled surface points of one shape (varies per shape)
    N  branches            K  ground-truth parts of the category
    n  branches actually predicted somewhere (n <= N)      M  candidate mappings

Why the exhaustive search is cheap here. The IoU of part j on shape s depends only on the
*set* of branches labelled j: with c[s, i, j] = #points of shape s in branch i carrying
part j, the intersection is sum_{i -> j} c[s, i, j], the predicted size is
sum_{i -> j} sum_j' c[s, i, j'] and the ground-truth size is sum_i c[s, i, j]. Because
mIoU = mean_j (mean_s IoU_{s,j}), one table T[j, subset] = mean_s IoU_{s,j}(subset) over
the 2^n subsets scores any of the K^n mappings with K look-ups, without re-labelling a
single point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# --- Constants --------------------------------------------------------------------------

# A part absent from both the prediction and the ground truth of a shape counts as IoU 1
# (the ShapeNet Part convention used by BAE-Net and DAE-Net; OFFICIAL_NOTES "Evaluation").
ABSENT_PART_IOU = 1.0

# Largest number of candidate mappings K^n searched exhaustively. Scoring one candidate
# costs K table look-ups, ~40 ns: 4 parts ** 12 branches = 2^24 candidates took 0.7 s on
# this 2-core CPU. Beyond it we fall back to vote + greedy (what the official code always
# does): 5 parts ** 16 branches would be 1.5e11 candidates, about 2 hours.
EXHAUSTIVE_MAX_CANDIDATES = 2**24
# Building the subset table costs ~10 ns per (subset, shape, part) cell, 2^n * S * K of
# them (2 parts, 18 branches, 100 shapes = 2^25.6 cells took 0.6 s); this cap only bites
# for 2 or 3 parts with many used branches and many shapes.
EXHAUSTIVE_MAX_TABLE_CELLS = 2**26

# Array cells per numpy chunk: small enough to stay in cache (measured ~1.5x faster than
# 2^22) and to keep peak memory at a few MB whatever the number of candidates or shapes.
CHUNK_CELLS = 2**18

# A greedy relabelling must raise the mIoU by more than float round-off to count as an
# improvement; otherwise two equal-scoring mappings could swap forever.
GREEDY_MIN_GAIN = 1e-12

# Sec. 4.3: "thresholding the predicted part existence scores P_i with a pre-defined
# threshold (0.5)".
PAPER_EXISTENCE_THRESHOLD = 0.5
# NOTE(official code): the released code binarises P_i > 0.4 instead (OFFICIAL_NOTES
# "Evaluation"); pass it as `threshold` to reproduce that.
OFFICIAL_EXISTENCE_THRESHOLD = 0.4

# --- Metric: per-part IoU (Sec. 4.1) --------------------------------------------------


def _iou(intersection: np.ndarray, union: np.ndarray) -> np.ndarray:
    """IoU = |pred ∩ gt| / |pred ∪ gt|, and ABSENT_PART_IOU where the union is empty."""
    iou = np.asarray(intersection / np.maximum(union, 1), dtype=np.float64)
    iou[union == 0] = ABSENT_PART_IOU
    return iou


def _check_pairs(predicted: list, truth: list) -> None:
    """One prediction per labelled point, for at least one shape."""
    if len(truth) == 0:
        raise ValueError("no shapes to evaluate")
    if len(predicted) != len(truth):
        raise ValueError(f"{len(predicted)} predicted shapes but {len(truth)} labelled")
    for s, (a, b) in enumerate(zip(predicted, truth)):
        if np.shape(a) != np.shape(b):
            raise ValueError(f"shape {s}: {np.shape(a)} predictions, {np.shape(b)} labels")


def per_shape_part_iou(pred_part_of_point: list, part_of_point: list,
                       n_parts: int) -> np.ndarray:
    """IoU of every part on every shape, (S, K); absent from both -> ABSENT_PART_IOU."""
    _check_pairs(pred_part_of_point, part_of_point)
    iou = np.empty((len(part_of_point), n_parts))  # (S, K)
    for s, (pred, gt) in enumerate(zip(pred_part_of_point, part_of_point)):
        pred, gt = np.asarray(pred), np.asarray(gt)  # (Q,), (Q,)
        for j in range(n_parts):
            intersection = np.count_nonzero((pred == j) & (gt == j))
            union = np.count_nonzero((pred == j) | (gt == j))
            iou[s, j] = _iou(intersection, union)
    return iou


def per_part_iou(pred_part_of_point: list, part_of_point: list, n_parts: int) -> np.ndarray:
    """Per part, the mean over shapes of its IoU, (K,) (for reporting)."""
    return per_shape_part_iou(pred_part_of_point, part_of_point, n_parts).mean(axis=0)


def mean_iou(pred_part_of_point: list, part_of_point: list, n_parts: int) -> float:
    """Category mIoU: per shape the mean IoU over the K parts, then the mean over shapes."""
    return float(per_shape_part_iou(pred_part_of_point, part_of_point, n_parts).mean())


# --- Branch -> part labelling (Sec. 4.1) -----------------------------------------------


def branch_part_counts(branch_of_point: list, part_of_point: list, n_branches: int,
                       n_parts: int) -> np.ndarray:
    """c[s, i, j] = number of points of shape s in branch i that carry part j, (S, N, K)."""
    _check_pairs(branch_of_point, part_of_point)
    counts = np.zeros((len(part_of_point), n_branches, n_parts), dtype=np.int64)
    for s, (branch, part) in enumerate(zip(branch_of_point, part_of_point)):
        branch, part = np.asarray(branch, np.int64), np.asarray(part, np.int64)  # (Q,)
        if branch.size and not (0 <= branch.min() and branch.max() < n_branches):
            raise ValueError(f"shape {s}: branch ids outside 0..{n_branches - 1}")
        if part.size and not (0 <= part.min() and part.max() < n_parts):
            raise ValueError(f"shape {s}: part labels outside 0..{n_parts - 1}")
        flat = np.bincount(branch * n_parts + part, minlength=n_branches * n_parts)
        counts[s] = flat.reshape(n_branches, n_parts)
    return counts


def _iou_terms(intersection: np.ndarray, predicted: np.ndarray,
               truth: np.ndarray) -> np.ndarray:
    """IoU from counts: union = |pred| + |gt| - |pred ∩ gt| (any matching shapes)."""
    return _iou(intersection, predicted + truth - intersection)


def mean_iou_of_mappings(mappings: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Category mIoU of each mapping branch -> part, (M,), from counts (S, N, K).

    Equals `mean_iou` of the relabelled points, computed from count sums.
    """
    n_parts = counts.shape[2]
    one_hot = (mappings[:, :, None] == np.arange(n_parts)).astype(np.float64)  # (M, N, K)
    branch_size = counts.sum(axis=2).astype(np.float64)  # (S, N)
    part_size = counts.sum(axis=1)  # (S, K)
    intersection = np.einsum("mik,sik->msk", one_hot, counts)  # (M, S, K)
    predicted = np.einsum("mik,si->msk", one_hot, branch_size)  # (M, S, K)
    return _iou_terms(intersection, predicted, part_size).mean(axis=(1, 2))  # (M,)


def _subset_iou_table(used_counts: np.ndarray) -> np.ndarray:
    """T[j, b] = mean_s IoU of part j when exactly the branches in bitmask b are labelled j.

    used_counts: (S, n, K) counts of the used branches; returns (K, 2^n).
    """
    n_shapes, n_used, n_parts = used_counts.shape
    n_subsets = 2**n_used
    # Parts before shapes, so that the mean over shapes runs along the contiguous axis.
    part_size = used_counts.sum(axis=1).T  # (K, S)
    branch_size = used_counts.sum(axis=2).T.astype(np.float64)  # (n, S)
    # (n, K*S): row i holds branch i's counts of every (part, shape)
    counts_by_branch = used_counts.transpose(1, 2, 0).reshape(n_used, n_parts * n_shapes)
    counts_by_branch = counts_by_branch.astype(np.float64)
    table = np.empty((n_parts, n_subsets))
    chunk = max(1, CHUNK_CELLS // (n_shapes * n_parts))
    for start in range(0, n_subsets, chunk):
        bitmask = np.arange(start, min(start + chunk, n_subsets))  # (C,)
        member = ((bitmask[:, None] >> np.arange(n_used)) & 1).astype(np.float64)  # (C, n)
        intersection = member @ counts_by_branch  # (C, K*S)
        intersection = intersection.reshape(-1, n_parts, n_shapes)  # (C, K, S)
        predicted = (member @ branch_size)[:, None, :]  # (C, 1, S)
        iou = _iou_terms(intersection, predicted, part_size)  # (C, K, S)
        table[:, bitmask] = iou.mean(axis=2).T  # (K, C)
    return table


def _all_mappings(n_branches: int, n_parts: int) -> np.ndarray:
    """Every mapping of n_branches branches to n_parts parts, (n_parts^n_branches, n)."""
    index = np.arange(n_parts**n_branches)  # (M,)
    return (index[:, None] // n_parts ** np.arange(n_branches)) % n_parts  # (M, n)


def _part_bitmasks(mappings: np.ndarray, n_parts: int, first_bit: int) -> np.ndarray:
    """For each mapping (M, h), the bitmask of the branches labelled j, (M, K)."""
    bit_of_branch = 1 << (first_bit + np.arange(mappings.shape[1]))  # (h,)
    one_hot = mappings[:, :, None] == np.arange(n_parts)  # (M, h, K)
    return (one_hot * bit_of_branch[None, :, None]).sum(axis=1)  # (M, K)


def _exhaustive_search(used_counts: np.ndarray) -> np.ndarray:
    """The mapping of the n used branches with the highest mIoU among all K^n, (n,).

    Meet in the middle: the branches are split into halves A and B, each enumerated once;
    a candidate (a, b) labels with part j the union bitmask_A[a, j] | bitmask_B[b, j].
    Ties keep the first candidate in enumeration order.
    """
    n_used, n_parts = used_counts.shape[1:]
    table = _subset_iou_table(used_counts)  # (K, 2^n)
    half = n_used // 2
    mappings_a = _all_mappings(half, n_parts)  # (M_a, half)
    mappings_b = _all_mappings(n_used - half, n_parts)  # (M_b, n - half)
    masks_a = _part_bitmasks(mappings_a, n_parts, first_bit=0)  # (M_a, K)
    masks_b = _part_bitmasks(mappings_b, n_parts, first_bit=half)  # (M_b, K)
    parts = np.arange(n_parts)
    best_score, best = -np.inf, (0, 0)
    chunk = max(1, CHUNK_CELLS // (len(mappings_b) * n_parts))
    for start in range(0, len(mappings_a), chunk):
        masks = masks_a[start:start + chunk, None, :] | masks_b[None, :, :]  # (C, M_b, K)
        score = table[parts, masks].mean(axis=2)  # (C, M_b)
        flat_best = int(np.argmax(score))
        if score.flat[flat_best] > best_score:
            best_score = score.flat[flat_best]
            best = (start + flat_best // len(mappings_b), flat_best % len(mappings_b))
    return np.concatenate([mappings_a[best[0]], mappings_b[best[1]]])


def vote_mapping(counts: np.ndarray) -> np.ndarray:
    """Each branch takes the part most of its points carry (all shapes pooled), (N,)."""
    votes = counts.sum(axis=0)  # (N, K): points of branch i carrying part j
    return votes.argmax(axis=1)


def _greedy_improvement(mapping: np.ndarray, counts: np.ndarray,
                        used: np.ndarray) -> np.ndarray:
    """Repeat: try every single-branch relabelling, keep the best strict improvement.

    NOTE(official code): the released code makes a single pass over the branches, keeping
    each improving relabelling as it meets it; we repeat best-improvement steps until no
    single change helps, so the result is a local optimum for single changes.
    """
    n_parts = counts.shape[2]
    mapping = mapping.copy()
    score = mean_iou_of_mappings(mapping[None], counts)[0]
    while True:
        branch, part = [a.ravel() for a in np.meshgrid(used, np.arange(n_parts))]
        changed = part != mapping[branch]
        branch, part = branch[changed], part[changed]  # (M,): one relabelling each
        if branch.size == 0:
            return mapping
        candidates = np.repeat(mapping[None], branch.size, axis=0)  # (M, N)
        candidates[np.arange(branch.size), branch] = part
        scores = mean_iou_of_mappings(candidates, counts)  # (M,)
        best = int(np.argmax(scores))
        if scores[best] <= score + GREEDY_MIN_GAIN:
            return mapping
        mapping, score = candidates[best], scores[best]


def exhaustive_is_affordable(n_parts: int, n_used: int, n_shapes: int,
                             max_candidates: int = EXHAUSTIVE_MAX_CANDIDATES) -> bool:
    """True when the K^n candidates and the 2^n * S * K subset-table cells fit the caps."""
    n_table_cells = 2**n_used * n_shapes * n_parts
    return (n_parts**n_used <= max_candidates
            and n_table_cells <= EXHAUSTIVE_MAX_TABLE_CELLS)


def assign_labels_with_method(branch_of_point: list, part_of_point: list, n_branches: int,
                              n_parts: int,
                              max_candidates: int = EXHAUSTIVE_MAX_CANDIDATES,
                              ) -> tuple[np.ndarray, str]:
    """Label each branch with a part so that the category mIoU is maximal.

    Returns (mapping, method): mapping (N,) int, mapping[i] = part of branch i; method is

    - "exhaustive" when the K^n candidates over the n branches that predict at least one
      point number at most `max_candidates` (and the subset table fits
      EXHAUSTIVE_MAX_TABLE_CELLS): the exact optimum, as the paper's exhaustive search;
    - "vote+greedy" otherwise: the vote of `vote_mapping`, then repeated single-branch
      relabellings while one strictly raises the mIoU (a local optimum, never below the
      vote).

    Branches that predict no point cannot change the score and keep their vote (part 0).
    """
    counts = branch_part_counts(branch_of_point, part_of_point, n_branches, n_parts)
    mapping = vote_mapping(counts)  # (N,)
    used = np.flatnonzero(counts.sum(axis=(0, 2)) > 0)  # (n,) branches with points
    if n_parts == 1:  # a single part: every mapping is the same
        return mapping, "exhaustive"
    if exhaustive_is_affordable(n_parts, used.size, len(counts), max_candidates):
        if used.size:
            mapping[used] = _exhaustive_search(counts[:, used, :])
        return mapping, "exhaustive"
    return _greedy_improvement(mapping, counts, used), "vote+greedy"


def assign_labels(branch_of_point: list, part_of_point: list, n_branches: int,
                  n_parts: int,
                  max_candidates: int = EXHAUSTIVE_MAX_CANDIDATES) -> np.ndarray:
    """Mapping branch -> part (N,) maximising mIoU; see `assign_labels_with_method`.

    Exhaustive (exact) when n_parts ** n_used <= max_candidates (EXHAUSTIVE_MAX_CANDIDATES
    = 2^24 by default), else vote + greedy.
    """
    return assign_labels_with_method(branch_of_point, part_of_point, n_branches, n_parts,
                                     max_candidates)[0]


def apply_mapping(branch_of_point: list, mapping: np.ndarray) -> list:
    """Part label of every point from its branch: label(p) = mapping[branch(p)]."""
    return [np.asarray(mapping)[np.asarray(branch, np.int64)] for branch in branch_of_point]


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


def segment(model, shapes, batch_size: int = LABEL_BATCH,
            unsure_below: float | None = None) -> tuple[list, np.ndarray]:
    """Branch of every labelled surface point and the existence P_i of every shape.

    label(p) = argmax_i O_i(p) (Sec. 4.1), then, with `unsure_below`, the release's
    post-processing (`reassign_unsure_points`). Returns (list of (Q_s,) int arrays, (S, N)).
    Shapes with different point counts are padded within a batch; padding is dropped after.
    """
    import torch  # the metric half above is numpy only

    if shapes.surface_points is None:
        raise ValueError("this data set has no labelled surface points to segment")
    device = next(model.parameters()).device
    branches, existence = [], []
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
            best, branch = out.part_occupancy.max(dim=1)  # max_i and argmax_i O_i(p), (b, Q)
            best, branch = best.cpu().numpy(), branch.cpu().numpy()
            for k, p in enumerate(pts):
                b = branch[k, :len(p)]
                if unsure_below is not None:
                    b = reassign_unsure_points(b, best[k, :len(p)], np.asarray(p), unsure_below)
                branches.append(b)
            existence.append(out.existence.cpu().numpy())
    model.train()
    return branches, np.concatenate(existence)


def evaluate_model(model, shapes, protocol: str = "held-out",
                   unsure_below: float | None = None) -> dict:
    """Sec. 4.1's score of a trained model on labelled shapes, and Sec. 4.3's clusters.

    `protocol` says which shapes these are to the model: "held-out" (never seen in
    training) or "transductive" (trained on without labels, the paper's protocol).
    """
    branch_of_point, existence = segment(model, shapes, unsure_below=unsure_below)
    n_parts = len(shapes.part_names)
    mapping, method = assign_labels_with_method(branch_of_point, shapes.surface_labels,
                                                model.n_branches, n_parts)
    predicted = apply_mapping(branch_of_point, mapping)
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
    from checkpoints import write_json  # late imports: the metric half above is numpy only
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
    from checkpoints import load_checkpoint
    from shapes import check_shape_set
    from trainer import load_data  # late import: trainer.py imports this file

    try:
        model, cfg, ckpt = load_checkpoint(args.checkpoint, args.device)
        train, test = load_data(cfg)
        if args.data:
            from paper_data import load_hdf5_set
            test = load_hdf5_set(args.data, sample_resolution=cfg.sample_resolution,
                                 voxel_resolution=cfg.voxel_resolution)
        if test is not None:
            check_shape_set(test, f"test data ({args.data or cfg.test_data or cfg.data_name()})",
                            cfg.voxel_resolution)
    except (FileNotFoundError, ValueError, ImportError) as e:
        print(f"evaluate.py: {' '.join(str(e).split())}", file=sys.stderr)  # one line, no traceback
        return 2
    protocol = "transductive" if cfg.transductive else "held-out"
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
