"""The paper's metric: per-part IoU and the branch -> part labelling (paper Sec. 4.1).

Sec. 4.1 scores a segmentation by "per-part IOU averaged on all parts and all shapes in
the category", after "an algorithm to automatically label each output branch of the
networks with a semantic part label so that the average IOU is maximized. The automatic
labeling algorithm is implemented by exhaustive search."

A network labels each surface point with a *branch* i = argmax_i O_i(p) (one of N); the
ground truth labels it with a *part* j (one of K). This file turns branches into parts
(`assign_labels`) and scores the result (`mean_iou`, `per_part_iou`). It is numpy only and
knows nothing of the network.

Fed by: the labelled surface points of a `ShapeSet` (`shapes.py`: attributes
`surface_points`, `surface_labels`, `part_names`) and the branch of each point, found by
`evaluate.segment` for a trained model or by k-means in `baseline.py`.
Consumed by: `evaluate.py` (`evaluate_model`, the score of a trained model) and
`baseline.py` (the spatial baseline that every mIoU is read next to).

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

    Meet in the middle: the branches are split into halves A (bits 0 .. h-1 of a subset
    bitmask) and B (bits h .. n-1), each enumerated once; a candidate (a, b) labels with
    part j the union of A's and B's branches labelled j. The two halves' bits never
    overlap, so part j's subset table read as a 2-D array [B's bits, A's bits] gives the
    IoU of every candidate of a chunk of a's with two gathers, a column and a row one
    (about 1.5x faster than indexing the table with every candidate's union bitmask).
    Ties keep the first candidate in enumeration order.
    """
    n_used, n_parts = used_counts.shape[1:]
    table = _subset_iou_table(used_counts)  # (K, 2^n)
    half = n_used // 2
    mappings_a = _all_mappings(half, n_parts)  # (M_a, h)
    mappings_b = _all_mappings(n_used - half, n_parts)  # (M_b, n - h)
    masks_a = _part_bitmasks(mappings_a, n_parts, first_bit=0)  # (M_a, K): bits of A's branches
    masks_b = _part_bitmasks(mappings_b, n_parts, first_bit=0)  # (M_b, K): B's, shifted down by h
    by_halves = table.reshape(n_parts, 2 ** (n_used - half), 2 ** half)  # [j, B's bits, A's bits]
    n_b = len(mappings_b)
    best_score, best = -np.inf, (0, 0)
    chunk = max(1, CHUNK_CELLS // (n_b * n_parts))
    iou = np.empty((chunk, n_b, n_parts))  # the IoU of each part of each candidate in the chunk
    for start in range(0, len(mappings_a), chunk):
        rows = masks_a[start:start + chunk]  # (C, K)
        C = len(rows)
        for j in range(n_parts):
            iou[:C, :, j] = by_halves[j][:, rows[:, j]][masks_b[:, j]].T  # (C, M_b)
        score = iou[:C].mean(axis=2)  # (C, M_b): the mIoU of each candidate
        flat_best = int(np.argmax(score))
        if score.flat[flat_best] > best_score:
            best_score = score.flat[flat_best]
            best = (start + flat_best // n_b, flat_best % n_b)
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
