"""What every data source hands the network, and the checks a user's data must pass (the
inputs of paper Section 3.1, "Network architecture").

    "The shape encoder E is a 3D CNN that takes an occupancy voxel grid V in {0,1}^{64x64x64}
     as input ... We also require densely sampled points from the shape V to train the neural
     implicit, and we denote the occupancy of a sampled point p in R^3 as V[p] in {0,1}."

A `ShapeSet` holds, per shape, the voxels V (the encoder's input), query points p with their
occupancies V[p] (the reconstruction targets of Eq. 2-3), and, for scoring only, labelled
surface points (the co-segmentation mIoU of Section 4.1). It follows BAE-Net's layout: points
live in the cube [-0.5, 0.5]^3 that the voxel grid fills, grid index k at resolution R is the
cell centre (k + 0.5) / R - 0.5 (`cell_centres`), and coarser grids are max-pooled from finer
ones (`max_pool_grid`), so thin parts survive. `check_shape_set` refuses, with one line that
names the problem, any set the network could not train on or be scored on.

Fed by: `toy_data.make_toy_set` (toy shapes) and `paper_data.load_hdf5_set` (BAE-Net's files
or a user's own). Consumed by: `trainer.py` (training and test data, checked once before any
step), `evaluate.py` (labelled points), `visualize.py`, `meshes.py` and `baseline.py`.
Shape legend: S shapes, R resolution, P query points, Q surface points.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

RESOLUTIONS = (16, 32, 64)  # the grids BAE-Net's data provides (points_16/32/64)


# ----------------------------------------------------------------------------- grids
def cell_centres(indices, R):
    """Grid index k -> coordinate (k + 0.5) / R - 0.5 in [-0.5, 0.5] (BAE-Net's convention)."""
    return (np.asarray(indices, dtype=np.float64) + 0.5) / R - 0.5


def max_pool_grid(grid, factor):
    """(R, R, R) -> (R/f, R/f, R/f): a coarse cell is occupied if any fine cell in it is."""
    R = grid.shape[0]
    if R % factor:
        raise ValueError(f"a {R}^3 grid cannot be pooled by {factor}")
    if factor == 1:
        return grid.copy()
    # One axis at a time, as the elementwise maximum of its `factor` strided slices: the
    # same cells as a max over a (n, f, n, f, n, f) view, 12-30 times faster in numpy.
    for axis in range(3):
        take = [slice(None)] * 3
        slices = []
        for k in range(factor):
            take[axis] = slice(k, R, factor)
            slices.append(grid[tuple(take)])
        grid = np.maximum.reduce(slices)
    return grid  # (R/f, R/f, R/f)


def mean_pool_grid(grid, factor):
    """(R, R, R) -> (R/f, R/f, R/f) float32: the fraction of each coarse cell's fine cells that
    are occupied."""
    R = grid.shape[0]
    n = R // factor
    return grid.reshape(n, factor, n, factor, n, factor).mean(axis=(1, 3, 5), dtype=np.float32)


# ----------------------------------------------------------------------------- data set
@dataclass
class ShapeSet(torch.utils.data.Dataset):
    """A collection of shapes in BAE-Net's layout; also what the paper-data reader returns."""
    voxels: torch.Tensor  # (S, R, R, R) float32 in {0, 1}, axes x, y, z: the encoder's input V
    points: torch.Tensor  # (S, P, 3) float32 query points p in [-0.5, 0.5]^3, columns x, y, z
    # (S, P) float32 occupancies V[p] in {0, 1}; the toy data's `cells="fraction"` gives the
    # fraction of the cell inside instead, in [0, 1] (toy_data.make_toy_set)
    values: torch.Tensor
    surface_points: list | None  # per shape (Q_s, 3) float32 labelled surface points, or None
    surface_labels: list | None  # per shape (Q_s,) int64 part labels in 0..K-1, or None
    part_names: list | None  # the K part names, or None
    names: list  # one name per shape
    structures: list | None  # structure id per shape (toy data only), or None

    def __len__(self):
        return self.voxels.shape[0]

    def __getitem__(self, s):
        return self.voxels[s], self.points[s], self.values[s]


def subset(shapes: ShapeSet, indices) -> ShapeSet:
    """The ShapeSet of the chosen shapes only, in the order of `indices` (a list of ints)."""
    indices = list(indices)
    pick = lambda xs: None if xs is None else [xs[i] for i in indices]
    return replace(shapes, voxels=shapes.voxels[indices], points=shapes.points[indices],
                   values=shapes.values[indices], surface_points=pick(shapes.surface_points),
                   surface_labels=pick(shapes.surface_labels), names=pick(shapes.names),
                   structures=pick(shapes.structures))


# ----------------------------------------------------------------------------- checking a set
# Query points may sit this far outside [-0.5, 0.5]^3: float round-off of a cell centre or a
# user's normalisation, not a point from another frame (those are off by far more).
CUBE_TOLERANCE = 1e-4
CUBE_HALF = 0.5  # points live in [-0.5, 0.5]^3, the cube the voxel grid fills
CHECK_CHUNK = 64  # shapes checked at a time: a (64, 64^3) bool mask is 16 MB, never S of them


def check_shape_set(shapes: ShapeSet, where: str, voxel_resolution: int | None = None) -> None:
    """Raise a ValueError naming `where` and the problem unless `shapes` is data the network can
    train on and be scored on: voxels (S, R, R, R) in {0, 1} with R in RESOLUTIONS (and equal to
    `voxel_resolution` if given), no empty shape, query points (S, P, 3) inside [-0.5, 0.5]^3,
    values (S, P) in {0, 1}, and labelled surface points that match their labels. Called once
    per data set (trainer.py, evaluate.py), before any step: the model only checks shapes."""
    _check_voxels(shapes.voxels, where, voxel_resolution)
    _check_queries(shapes.points, shapes.values, len(shapes.voxels), where)
    _check_surface(shapes, where)
    if len(shapes.names) != len(shapes.voxels):
        raise ValueError(f"{where}: {len(shapes.names)} shape names for "
                         f"{len(shapes.voxels)} shapes")


def _check_tensor(x, name: str, where: str, ndim: int) -> None:
    if not torch.is_tensor(x) or not x.is_floating_point() or x.dim() != ndim:
        what = type(x).__name__
        if torch.is_tensor(x):
            what = f"a {x.dtype} tensor of shape {tuple(x.shape)}"
        raise ValueError(f"{where}: {name} must be a float tensor with {ndim} dimensions, "
                         f"got {what}")


def _chunks(x: torch.Tensor):
    for start in range(0, len(x), CHECK_CHUNK):
        yield start, x[start:start + CHECK_CHUNK]


def _first_non_binary(x: torch.Tensor) -> tuple[int, float] | None:
    """(shape index, value) of the first entry that is not exactly 0 or 1 (NaN included)."""
    for start, chunk in _chunks(x):
        bad = ((chunk != 0) & (chunk != 1)).flatten(1).any(1)  # (s,); NaN != 0 and != 1
        if bad.any():
            s = int(bad.nonzero()[0])
            values = chunk[s].flatten()
            return start + s, float(values[(values != 0) & (values != 1)][0])
    return None


def _check_voxels(voxels, where: str, resolution: int | None) -> None:
    """(S, R, R, R) with R in RESOLUTIONS, binary, no shape without an occupied voxel."""
    _check_tensor(voxels, "voxels", where, 4)
    S, R = voxels.shape[0], voxels.shape[1]
    if S == 0 or voxels.shape[1:] != (R, R, R) or R not in RESOLUTIONS:
        raise ValueError(f"{where}: voxels must have shape (S, R, R, R) with S >= 1 and R in "
                         f"{list(RESOLUTIONS)}, got {tuple(voxels.shape)}")
    if resolution is not None and R != resolution:
        raise ValueError(f"{where}: voxels are {R}^3 but the model expects {resolution}^3 "
                         f"(--voxel-resolution)")
    bad = _first_non_binary(voxels)
    if bad is not None:
        raise ValueError(f"{where}: voxels must be 0 or 1, shape {bad[0]} holds {bad[1]}")
    for start, chunk in _chunks(voxels):
        empty = chunk.flatten(1).amax(1) == 0  # (s,): no occupied voxel
        if empty.any():
            raise ValueError(f"{where}: shape {start + int(empty.nonzero()[0])} is empty "
                             "(no occupied voxel)")


def _check_queries(points, values, n_shapes: int, where: str) -> None:
    """Points (S, P, 3) finite and inside the cube, values (S, P) in [0, 1] (0 or 1 for the
    paper's data; fractions of a cell for the toy data's `cells="fraction"`)."""
    _check_tensor(points, "query points", where, 3)
    _check_tensor(values, "values", where, 2)
    if points.shape[0] != n_shapes or points.shape[2] != 3 or points.shape[1] == 0:
        raise ValueError(f"{where}: query points must have shape ({n_shapes}, P, 3) with P >= 1, "
                         f"got {tuple(points.shape)}")
    if values.shape != points.shape[:2]:
        raise ValueError(f"{where}: values must have shape {tuple(points.shape[:2])} to match the "
                         f"query points {tuple(points.shape)}, got {tuple(values.shape)}")
    for start, chunk in _chunks(points):
        outside = ~(chunk.abs() <= CUBE_HALF + CUBE_TOLERANCE)  # (s, P, 3); NaN counts as outside
        if outside.any():
            s, p, _ = outside.nonzero()[0].tolist()
            raise ValueError(f"{where}: query point {p} of shape {start + s} is "
                             f"{chunk[s, p].tolist()}, outside [-0.5, 0.5]^3 (or not finite)")
    for start, chunk in _chunks(values):
        outside = ~((chunk >= 0) & (chunk <= 1))  # (s, P); NaN counts as outside
        if outside.any():
            s, p = outside.nonzero()[0].tolist()
            raise ValueError(f"{where}: values must lie in [0, 1] (occupancies), shape {start + s} "
                             f"holds {float(chunk[s, p])}")


def _check_surface(shapes: ShapeSet, where: str) -> None:
    """Either no labelled points at all, or per shape (Q, 3) finite points, (Q,) labels 0..K-1."""
    points, labels, names = shapes.surface_points, shapes.surface_labels, shapes.part_names
    if points is None and labels is None:
        return
    S = len(shapes.voxels)
    if points is None or labels is None or names is None or len(points) != S or len(labels) != S:
        count = lambda x: "None" if x is None else len(x)
        raise ValueError(f"{where}: labelled points need surface_points, surface_labels and "
                         f"part_names, one entry per shape ({S}); got {count(points)} point "
                         f"sets, {count(labels)} label sets, part names {names}")
    K = len(names)
    for s, (q, label) in enumerate(zip(points, labels)):
        q, label = np.asarray(q), np.asarray(label)
        if q.ndim != 2 or q.shape[1] != 3 or not np.isfinite(q).all():
            raise ValueError(f"{where}: surface points of shape {s} must be finite (Q, 3), "
                             f"got shape {q.shape}")
        if label.shape != (len(q),):
            raise ValueError(f"{where}: shape {s} has {len(q)} surface points but labels of "
                             f"shape {label.shape}")
        if label.size and (label.dtype.kind not in "iu" or label.min() < 0 or label.max() >= K):
            raise ValueError(f"{where}: labels of shape {s} must be integers in 0..{K - 1} "
                             f"({K} parts {names}), got {label.dtype} in "
                             f"{label.min()}..{label.max()}")
