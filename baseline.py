"""The two reference scores every mIoU is read between: the spatial baseline (a segmentation
that learns nothing about parts) and the resolution ceiling (what the training grid allows).

Every mIoU in this project is read next to the baseline. k-means over the training shapes'
labelled surface points gives N fixed centroids in space; each test point is labelled with
its nearest centroid, as if the centroids were DAE-Net's N branches; then the same
branch -> part labelling and mIoU as the paper's Section 4.1 (`metrics.assign_labels`,
`metrics.mean_iou`). If a data set lets this score high, its parts sit at fixed places
and a high mIoU of DAE-Net there says little.

The ceiling (toy data only, where each part's primitives are known): a network trained on
R^3 cells sees each part only through the cells, so even a perfect learner of every part's
own cells (its occupancy interpolated between cell centres, the part with the highest value
taking a surface point, ties at random) mislabels points near where parts meet. With
max-pooled cells every part grows by up to a cell, so such points are a coin flip. No
DAE-Net run at that resolution can be expected above this number.

The one-owner ceiling (`owners`): the same learner, but every cell that two parts fill is
kept by one of them only. That is what Eq. 2 asks of DAE-Net, whose O_sum = sum_i O_i is
penalised above 1 where two branches are both on; the other part's occupancy then falls
off from the cell before, and the owner also takes the points on the far side of the
shared cell's centre. Which part owns the shared cells moves the score: on the toy chairs
the seat's owning them costs least (it is the largest part, so a few points more move its
IoU least), and the legs' most.

Fed by: a `ShapeSet` (`toy_data.py`, `paper_data.py`) with labelled surface points.
Consumed by: `toy_data.py`'s summary, the README's tables, `evaluate.py`'s report.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from metrics import CHUNK_CELLS, apply_mapping, assign_labels, mean_iou
from toy_data import CATEGORIES, cell_grid, draw_shape, make_toy_set, shape_stream

# k-means of the spatial baseline: Lloyd iterations stop when no point changes centroid,
# or after this many (k-means on a few 3D blobs converges in tens of iterations).
KMEANS_MAX_ITERATIONS = 100
# At most this many pooled training points enter k-means (a seeded random subset): 8
# centroids in 3D are fixed far below a voxel by 10^5 samples, and it bounds the cost on a
# full ShapeNet category (~10^7 labelled points).
KMEANS_MAX_POINTS = 100_000





def nearest_centroid(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Index of the nearest centroid of each point, (P,) from (P, 3) and (C, 3)."""
    nearest = np.empty(len(points), dtype=np.int64)
    chunk = max(1, CHUNK_CELLS // len(centroids))
    for start in range(0, len(points), chunk):
        block = points[start:start + chunk]  # (B, 3)
        # |x - c|^2 = |x|^2 - 2 x.c + |c|^2; |x|^2 does not change the argmin.
        distance = (centroids**2).sum(axis=1)[None, :] - 2 * block @ centroids.T  # (B, C)
        nearest[start:start + chunk] = distance.argmin(axis=1)
    return nearest


def _kmeans_plus_plus(points: np.ndarray, n_centroids: int,
                      rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each new centroid drawn with probability ~ squared distance."""
    centroids = [points[rng.integers(len(points))]]
    squared = ((points - centroids[0]) ** 2).sum(axis=1)  # (P,)
    for _ in range(1, n_centroids):
        total = squared.sum()
        if total > 0:
            pick = rng.choice(len(points), p=squared / total)
        else:  # every point already sits on a centroid
            pick = rng.integers(len(points))
        centroids.append(points[pick])
        squared = np.minimum(squared, ((points - points[pick]) ** 2).sum(axis=1))
    return np.stack(centroids)  # (C, 3)


def kmeans(points: np.ndarray, n_centroids: int, seed: int = 0) -> np.ndarray:
    """Lloyd's k-means from k-means++ seeds, (C, 3); an empty cluster keeps its centroid."""
    rng = np.random.default_rng(seed)
    points = np.asarray(points, dtype=np.float64)  # (P, 3)
    centroids = _kmeans_plus_plus(points, n_centroids, rng)  # (C, 3)
    assignment = nearest_centroid(points, centroids)  # (P,)
    for _ in range(KMEANS_MAX_ITERATIONS):
        for c in range(n_centroids):
            if np.any(assignment == c):
                centroids[c] = points[assignment == c].mean(axis=0)
        new_assignment = nearest_centroid(points, centroids)
        if np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
    return centroids


def spatial_baseline(train, test, n_centroids: int = 8, seed: int = 0) -> float:
    """mIoU of a segmentation that knows only *where* points are, not what parts are.

    k-means over the training set's labelled surface points (all shapes pooled) gives
    n_centroids "branches"; each test point takes its nearest centroid; the branches are
    labelled with `assign_labels` on the test set (as the model's are) and scored by
    `mean_iou`.
    """
    if train.surface_points is None or test.surface_labels is None:
        raise ValueError("the spatial baseline needs labelled surface points")
    pooled = np.concatenate([np.asarray(p, np.float64) for p in train.surface_points])
    rng = np.random.default_rng(seed)
    if len(pooled) > KMEANS_MAX_POINTS:
        pooled = pooled[rng.choice(len(pooled), KMEANS_MAX_POINTS, replace=False)]
    centroids = kmeans(pooled, n_centroids, seed)  # (C, 3)
    branch_of_point = [nearest_centroid(np.asarray(p, np.float64).reshape(-1, 3), centroids)
                       for p in test.surface_points]
    n_parts = len(test.part_names)
    mapping = assign_labels(branch_of_point, test.surface_labels, n_centroids, n_parts)
    predicted = apply_mapping(branch_of_point, mapping)
    return mean_iou(predicted, test.surface_labels, n_parts)


# ----------------------------------------------------------------------------- the ceiling
# Exact ties between parts (both cells full) are broken by noise this small, i.e. at random:
# a learner that sees two parts fill the same cells has nothing to prefer one by.
TIE_NOISE = 1e-6


def part_grids(prims, n_parts: int, resolution: int, cells: str = "max") -> np.ndarray:
    """(K, R, R, R) float32: each part's own R^3 cells, filled by toy_data's `cells` rule
    ("max": any 64^3 sub-cell inside; "fraction": the share inside; "centre": the centre;
    "grown": "max" with the sub-cells beside the part inside too)."""
    grids = np.zeros((n_parts,) + (resolution,) * 3, dtype=np.float32)
    for k in range(n_parts):
        part = [p for p in prims if p.label == k]
        if part:
            grids[k] = cell_grid(part, resolution, cells)
    return grids


def one_owner_per_cell(grids: np.ndarray, order) -> np.ndarray:
    """A copy of `grids` (K, R, R, R) in which every cell that several parts fill (> 0.5) is
    kept by the first of them in `order` (part indices) and emptied in the others."""
    grids = grids.copy()
    owned = np.zeros(grids.shape[1:], dtype=bool)
    for k in order:
        grids[k][owned] = 0.0
        owned |= grids[k] > 0.5
    return grids


def ideal_labels(grids: np.ndarray, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(Q,) for each point (Q, 3) in [-0.5, 0.5]^3 the part whose grid (K, R, R, R), trilinearly
    interpolated between cell centres (empty beyond the outer ones), is highest."""
    # grid_sample reads its grid's last axis as (W, H, D), i.e. our (z, y, x); with
    # align_corners=False, -1 and 1 are the outer faces of the cube, world -0.5 and 0.5.
    where = torch.from_numpy(2.0 * np.asarray(points, np.float32)[:, ::-1].copy()).view(1, -1, 1, 1, 3)
    values = F.grid_sample(torch.from_numpy(grids)[None], where, mode="bilinear",
                           padding_mode="zeros", align_corners=False)  # (1, K, Q, 1, 1)
    values = values.view(len(grids), -1).numpy()  # (K, Q)
    return (values + TIE_NOISE * rng.random(values.shape)).argmax(axis=0)


def resolution_ceiling(category: str, n_shapes: int = 100, resolution: int = 16,
                       cells: str = "max", split: str = "test", seed: int = 0,
                       owners=None, table_feet: bool = True) -> float:
    """The mIoU of `ideal_labels` on a toy split's labelled surface points, each part's cells
    filled by `cells` at `resolution`: the points a run with `--sample-resolution resolution`
    is scored on (make_toy_set's defaults otherwise, as `trainer.load_data` calls it).
    `owners`: None = every part keeps all its cells; "random" = each cell two parts fill is
    kept by one (`one_owner_per_cell`, the parts in a random order per shape); a sequence of
    part indices = kept by the first of them in that order, in every shape. `table_feet`: as
    make_toy_set's."""
    shapes = make_toy_set(category, split, n_shapes, seed, sample_resolution=resolution, cells=cells,
                          table_feet=table_feet)
    stream, n_parts = shape_stream(category, split, seed), len(CATEGORIES[category])
    rng = np.random.default_rng(seed)
    predicted = []
    for i, points in enumerate(shapes.surface_points):
        prims, _ = draw_shape(category, np.random.default_rng([*stream, i]), table_feet)
        grids = part_grids(prims, n_parts, resolution, cells)
        if owners is not None:
            grids = one_owner_per_cell(grids, rng.permutation(n_parts) if owners == "random" else owners)
        predicted.append(ideal_labels(grids, points, rng))
    return mean_iou(predicted, shapes.surface_labels, n_parts)
