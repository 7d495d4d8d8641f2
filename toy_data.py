"""Procedural toy shapes with KNOWN parts: the stand-in for ShapeNet Part (paper Section 4).

The paper trains on BAE-Net's pre-processed ShapeNet Part data: a 64^3 occupancy grid V per
shape, query points p with occupancies V[p] taken from that grid, and labelled surface points
that are used only to score the co-segmentation (mIoU). This file makes data of exactly that
layout from assemblies of boxes, cylinders, frusta and ellipsoids, so every surface point's
part label is known by construction and a CPU run can be scored in minutes.

- Occupancy is the union of analytic inside-tests at voxel centres (k + 0.5) / R - 0.5 of a
  `base_resolution` grid; coarser grids are MAX-POOLED from it, as BAE-Net's data is, so thin
  parts survive. Axes: x = voxel axis 0, y = up = axis 1, z = axis 2.
- Query points are voxel centres of the `sample_resolution` grid, densely near the surface
  plus uniform cells to fill up (IM-NET / BAE-Net sampling); values are that grid's cells.
- Surface points are drawn uniformly by area on the primitives and kept only if no other
  primitive contains them, so they lie on the outer surface; each carries its part label.

Parts move and change proportion across shapes (seat height, table height, arc lamps
hang their shade at mid-height beside the pole), so a baseline that knows only *where*
points are, not *what part* they belong to, scores well below DAE-Net
(`baseline.spatial_baseline`; measured by `python toy_data.py --baseline`).

The shapes come in a `shapes.ShapeSet`, the container (and its grid conventions) that
`paper_data.py` fills from BAE-Net's files too.

Feeds: `encoder.py` (voxels V, (S, R, R, R)), the training loop (points p, values V[p]) and
`evaluate.py` (surface points and labels; structure ids for shape clustering).
Shape legend: S shapes, R resolution, P query points, Q surface points, M primitives.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from primitives import INSIDE_MARGIN, Primitive, box, cylinder, ellipsoid, frustum, rotated
from shapes import RESOLUTIONS, ShapeSet, cell_centres, max_pool_grid, mean_pool_grid

CATEGORIES: dict[str, list[str]] = {
    "chair": ["seat", "back", "legs", "arms"],
    "table": ["top", "legs", "shelf"],
    "lamp": ["base", "pole", "shade"],
}
DEFAULT_CATEGORY = "chair"  # four parts, one optional: the richest showcase
SPLITS = ("train", "test")
BASE_RESOLUTIONS = (32, 64)  # grids the primitives are evaluated on (paper: 64^3)
DEFAULT_BASE_RESOLUTION = 64
CELL_RULES = ("max", "centre", "fraction", "grown")  # how a coarse cell is filled (make_toy_set's `cells`)

# Thinnest allowed primitive: 1.5 cells at 16^3 (1.5 / 16 ~ 0.094), so every part shows
# up in the coarse grid a CPU run trains on. Shapes with a thinner primitive are redrawn.
MIN_THICKNESS = 0.09
EXTENT_RANGE = (0.82, 0.95)  # largest bounding-box side, like ShapeNet fitted to the cube
# Attached primitives interpenetrate by this much, so contact faces are strictly inside the
# neighbour and drop out of the surface samples (a flush contact would leave inner faces).
OVERLAP = 0.02
# Width of the thinnest designed members (foot bars, back posts, armrests): stays above
# MIN_THICKNESS unless `_normalise` shrinks the shape by more than 10%.
BAR = 0.1
# Side faces of attached parts are set back by this much from the board they hang on, so
# no two faces are coplanar (a coplanar strip would be sampled twice and labelled twice).
FLUSH_GAP = 0.005
NEAR_SURFACE_CELLS = 1  # query band: cells within 1 cell (3x3x3) of an occupied/empty change
SURFACE_OVERSAMPLE = 3  # candidates drawn per kept surface point; hidden ones are discarded
MAX_REDRAWS = 100  # redraws of a shape's parameters before giving up (~2% of shapes need one)


# ----------------------------------------------------------------------------- categories
# Each builder draws one shape (floor at y = 0, centred in x and z) from its own rng and
# returns (primitives, structure id). The uniform ranges below ARE the shape grammar:
# lengths in final units (`_normalise` rescales by a factor near 1), chosen wide enough that
# parts move and change proportion across shapes, and tuned so that the spatial baseline
# stays near 0.55-0.60 mIoU (`python toy_data.py --baseline`). Thicknesses start at BAR.
def _legs(rng, form, W, D, height, label):
    """The support under a seat or table top: 4 legs, a pedestal, or 2 side panels."""
    top = height + OVERLAP  # reach into the board above
    if form == "4legs":
        t, inset = rng.uniform(0.1, 0.14), rng.uniform(0.0, 0.06)
        x, z = W / 2 - t / 2 - inset, D / 2 - t / 2 - inset
        round_legs = rng.random() < 0.5
        return [cylinder((sx * x, top / 2, sz * z), t / 2, top, label) if round_legs
                else box((sx * x, top / 2, sz * z), (t, top, t), label)
                for sx in (-1, 1) for sz in (-1, 1)]
    if form == "pedestal":
        r, foot_h = rng.uniform(0.05, 0.08), rng.uniform(0.1, 0.13)
        column = cylinder((0, top / 2, 0), r, top, label)
        reach = rng.uniform(0.5, 0.9) * min(W, D) / 2
        if rng.random() < 0.5:  # a round foot or a cross of two bars
            return [column, cylinder((0, foot_h / 2, 0), reach, foot_h, label)]
        return [column, box((0, foot_h / 2, 0), (2 * reach, foot_h, BAR), label),
                box((0, foot_h / 2, 0), (BAR, foot_h, 2 * reach), label)]
    t, depth = rng.uniform(0.1, 0.13), rng.uniform(0.6, 1.0) * D  # "panels"
    x = W / 2 - t / 2 - FLUSH_GAP
    return [box((sx * x, top / 2, 0), (t, top, depth), label) for sx in (-1, 1)]


def _chair(rng):
    SEAT, BACK, LEGS, ARMS = range(4)
    H, W, D = rng.uniform(0.55, 0.95), rng.uniform(0.45, 0.85), rng.uniform(0.4, 0.75)
    seat_t = rng.uniform(0.1, 0.2)
    seat_top = max(rng.uniform(0.2, 0.65) * H, seat_t + 0.1)  # legs at least 0.1 long
    H = max(H, seat_top + 0.15)  # back at least 0.15 tall
    legs = rng.choice(["4legs", "pedestal", "panels"], p=[0.5, 0.25, 0.25])
    prims = [box((0, seat_top - seat_t / 2, 0), (W, seat_t, D), SEAT)]
    prims += _legs(rng, legs, W, D, seat_top - seat_t, LEGS)
    # back: a slab, or a slab raised on two posts, tilted backwards about its bottom edge
    bt, bw, tilt = rng.uniform(0.1, 0.16), rng.uniform(0.75, 1.0) * W, rng.uniform(0.0, 0.3)
    bottom = seat_top - OVERLAP - bt / 2 * np.sin(tilt)  # keeps the tilted edge in the seat
    back_h, z = H - bottom, -D / 2 + bt / 2 + FLUSH_GAP
    if back_h < 0.3 or rng.random() < 0.6:  # posts need room under the slab
        back = [box((0, bottom + back_h / 2, z), (bw, back_h, bt), BACK)]
    else:
        slab_h = rng.uniform(0.4, 0.7) * back_h
        post_h = back_h - slab_h + OVERLAP
        back = [box((0, H - slab_h / 2, z), (bw, slab_h, bt), BACK)]
        back += [box((sx * (bw - BAR) / 2, bottom + post_h / 2, z), (BAR, post_h, bt), BACK)
                 for sx in (-1, 1)]
    prims += rotated(back, (0, bottom, z), -tilt, axis=0)
    arms = rng.random() < 0.4
    if arms:  # solid side blocks, or armrests on a front post
        aw, ah = rng.uniform(0.1, 0.13), min(rng.uniform(0.12, 0.3), H - seat_top)
        x, z_front = W / 2 - aw / 2 - FLUSH_GAP, rng.uniform(0.3, 0.5) * D
        z_back = -D / 2 + bt / 2 - ah * np.tan(tilt)  # reaches into the tilted back
        for sx in (-1, 1):
            if ah < 0.2 or rng.random() < 0.5:  # a block on the seat, against the back's foot
                h, zb = ah + OVERLAP, -D / 2 + bt / 2
                centre = (sx * x, seat_top - OVERLAP + h / 2, (z_front + zb) / 2)
                prims.append(box(centre, (aw, h, z_front - zb), ARMS))
            else:
                rest_h, post_h = BAR, ah - BAR + 2 * OVERLAP
                centre = (sx * x, seat_top + ah - rest_h / 2, (z_front + z_back) / 2)
                prims.append(box(centre, (aw, rest_h, z_front - z_back), ARMS))
                centre = (sx * x, seat_top - OVERLAP + post_h / 2, z_front - aw / 2)
                prims.append(box(centre, (aw, post_h, aw), ARMS))
    return prims, f"chair/{'arms' if arms else 'noarms'}/{legs}"


def _table(rng, feet=True):
    """A table; `feet`=False stands a pedestal on its column alone (`make_toy_set`'s
    `table_feet`), with every random draw as with its foot, so the other shapes and parts
    are the same."""
    TOP, LEGS, SHELF = range(3)
    H, W, D = rng.uniform(0.25, 0.95), rng.uniform(0.55, 0.95), rng.uniform(0.35, 0.95)
    top_t = rng.uniform(0.1, 0.26)
    round_top = rng.random() < 0.3
    legs = rng.choice(["4legs", "pedestal", "panels"], p=[0.45, 0.25, 0.3])
    if round_top:
        D = W
        prims = [cylinder((0, H - top_t / 2, 0), W / 2, top_t, TOP)]
    else:
        prims = [box((0, H - top_t / 2, 0), (W, top_t, D), TOP)]
    span = 0.7 if round_top else 1.0  # legs of a round top stand inside the disc
    leg_prims = _legs(rng, legs, span * W, span * D, H - top_t, LEGS)
    prims += leg_prims if feet or legs != "pedestal" else leg_prims[:1]  # [column, foot...]
    shelf_t = rng.uniform(0.1, 0.14)
    room = H - top_t - shelf_t - 0.08  # highest shelf bottom leaving a gap under the top
    lowest = 0.03  # the shelf's lowest bottom: just off the floor, or clear above a pedestal's foot
    if legs == "pedestal":
        lowest = max(p.centre[1] + p.half_box()[1] for p in leg_prims[1:]) + SHELF_CLEARANCE
    shelf = rng.random() < 0.75 and room > lowest + 0.03
    if shelf:
        y = rng.uniform(lowest, max(lowest + 0.03, min(0.6 * (H - top_t), room))) + shelf_t / 2
        if legs == "pedestal":
            radius = rng.uniform(0.45, 0.8) * min(W, D) / 2
            prims.append(cylinder((0, y, 0), radius, shelf_t, SHELF))
        else:  # a board reaching to the leg / panel centres
            x = np.abs(leg_prims[0].centre[0])
            if legs == "4legs":
                z = np.abs(leg_prims[0].centre[2])
            else:
                z = rng.uniform(0.3, 0.45) * span * D
            prims.append(box((0, y, 0), (2 * x, shelf_t, 2 * z), SHELF))
    return prims, f"table/{'shelf' if shelf else 'noshelf'}/{legs}"


def _shade(rng, kind, centre, radius, height, label):
    if kind == "cone":
        return frustum(centre, radius, rng.uniform(0.35, 0.7) * radius, height, label)
    if kind == "drum":
        return cylinder(centre, radius, height, label)
    return ellipsoid(centre, (radius, height / 2, radius), label)  # "globe"


# A pedestal table's shelf sits at least this far above the pedestal's foot, so a disc on
# the floor is always the foot (legs), never a shelf.
SHELF_CLEARANCE = 0.1
# An arc lamp's shade hangs at least this far above the base's top, so it never stands on the
# floor beside the base like a second base.
ARC_CLEARANCE = 0.1


def mirrored_x(p: Primitive) -> Primitive:
    """The primitive reflected through the plane x = 0. Every primitive here is symmetric in
    its own local x, so the reflection is the rotation M R M (M = diag(-1, 1, 1)) about the
    mirrored centre: a proper rotation again."""
    M = np.array([-1.0, 1.0, 1.0])
    return Primitive(p.kind, p.centre * M, p.size, p.label, M[:, None] * p.rotation * M)


def _lamp(rng):
    BASE, POLE, SHADE = range(3)
    form = rng.choice(["table", "floor", "arc", "desk"], p=[0.25, 0.15, 0.4, 0.2])
    kind = rng.choice(["cone", "drum", "globe"])
    H, pole_r = rng.uniform(0.6, 0.95), rng.uniform(0.05, 0.07)
    base_r, base_h = rng.uniform(0.12, 0.3), rng.uniform(0.1, 0.25)
    big = form == "table"  # the others have small shades
    shade_r = rng.uniform(0.18, 0.42) if big else rng.uniform(0.12, 0.25)
    shade_h = rng.uniform(0.15, 0.5) if big else rng.uniform(0.12, 0.3)
    if form == "floor":
        H = rng.uniform(0.85, 0.95)
    base_y, shade_y = base_h / 2, H - shade_h / 2
    base = cylinder((0, base_y, 0), base_r, base_h, BASE) if rng.random() < 0.7 else \
        box((0, base_y, 0), (2 * base_r, base_h, 2 * base_r), BASE)
    length = shade_y - base_y  # the pole joins the base centre to the shade centre
    pole = [cylinder((0, (shade_y + base_y) / 2, 0), pole_r, length, POLE)]
    shade_x = 0.0
    if form == "desk":  # the pole leans over to one side, the shade stays upright
        lean = rng.uniform(0.3, 0.8)
        pole = rotated(pole, (0, base_y, 0), -lean, axis=2)
        shade_x, shade_y = length * np.sin(lean), base_y + length * np.cos(lean)
    if form == "arc":  # the pole rises, an arm reaches over, the shade hangs from its end
        reach = rng.uniform(0.45, 0.75)  # the shade's centre, sideways from the base's
        top = H - pole_r  # the arm's axis
        # hanging at mid-height beside the pole, its bottom clear of the floor by ARC_CLEARANCE
        shade_y = max(rng.uniform(0.25, 0.5) * top, base_h + ARC_CLEARANCE + shade_h / 2)
        arm = top - pole_r  # under the arm: where the vertical parts end
        pole = [cylinder((0, top / 2, 0), pole_r, top + pole_r, POLE),  # the upright
                box((reach / 2, top, 0), (reach + 2 * pole_r, 2 * pole_r, 2 * pole_r), POLE),
                cylinder((reach, (arm + OVERLAP + shade_y) / 2, 0), pole_r, arm + OVERLAP - shade_y, POLE)]
        shade_x = reach
    shade = _shade(rng, kind, (shade_x, shade_y, 0), shade_r, shade_h, SHADE)
    prims = [base, *pole, shade]
    if rng.random() < 0.5:  # desk and arc lamps reach to the left as often as to the right
        prims = [mirrored_x(p) for p in prims]
    return prims, f"lamp/{form}/{kind}"


BUILDERS = {"chair": _chair, "table": _table, "lamp": _lamp}


def _normalise(prims, rng):
    """Centre the bounding box at the origin and scale its largest side into EXTENT_RANGE."""
    bounds = np.stack([p.world_bounds() for p in prims])  # (M, 2, 3)
    lo, hi = bounds[:, 0].min(0), bounds[:, 1].max(0)
    scale = rng.uniform(*EXTENT_RANGE) / (hi - lo).max()
    middle = (lo + hi) / 2
    return [Primitive(p.kind, (p.centre - middle) * scale, p.size * scale, p.label, p.rotation)
            for p in prims]


def draw_shape(category, rng, table_feet=True):
    """One shape's primitives and structure id; redrawn until no primitive is too thin.
    `table_feet`: see make_toy_set."""
    for _ in range(MAX_REDRAWS):
        prims, structure = _table(rng, table_feet) if category == "table" else BUILDERS[category](rng)
        prims = _normalise(prims, rng)
        if min(p.thickness() for p in prims) >= MIN_THICKNESS:
            return prims, structure
    raise RuntimeError(f"no {category} without parts thinner than {MIN_THICKNESS} "
                       f"in {MAX_REDRAWS} draws")


# ----------------------------------------------------------------------------- grids
def occupancy(prims, R):
    """(R, R, R) bool: union of the primitives' inside-tests at the voxel centres."""
    grid = np.zeros((R, R, R), dtype=bool)
    for p in prims:  # evaluate only the cells inside the primitive's bounding box
        lo, hi = p.world_bounds()
        first = np.clip(np.floor((lo + 0.5) * R - 0.5).astype(int), 0, R - 1)
        last = np.clip(np.ceil((hi + 0.5) * R - 0.5).astype(int), 0, R - 1)
        axes = [cell_centres(np.arange(first[a], last[a] + 1), R) for a in range(3)]
        grid[first[0]:last[0] + 1, first[1]:last[1] + 1, first[2]:last[2] + 1] |= p.inside_on_grid(axes)
    return grid


def cell_grid(prims, R, cells, fine=None, base_resolution=DEFAULT_BASE_RESOLUTION):
    """(R, R, R) cells of the primitives filled by a CELL_RULES rule (see make_toy_set):
    "max" and "fraction" pool `fine`, their base_resolution^3 occupancy (computed if not
    given), "centre" tests the cell centres themselves."""
    if cells == "centre":
        return occupancy(prims, R)
    fine = occupancy(prims, base_resolution) if fine is None else fine
    if cells == "grown":  # every sub-cell beside an inside one counts as inside, then "max"
        fine = _dilate(fine)
    pool = mean_pool_grid if cells == "fraction" else max_pool_grid
    return pool(fine, fine.shape[0] // R)


def _dilate(grid):
    """3x3x3 binary dilation (cells outside the grid count as empty)."""
    for axis in range(3):  # a cell is set if it or a neighbour along `axis` is
        grown = grid.copy()
        before, after = [slice(None)] * 3, [slice(None)] * 3
        before[axis], after[axis] = slice(None, -1), slice(1, None)
        grown[tuple(after)] |= grid[tuple(before)]
        grown[tuple(before)] |= grid[tuple(after)]
        grid = grown
    return grid


def sample_query_cells(grid, n_points, rng):
    """Flat indices (P,) of query cells: near-surface cells (an occupied and an empty cell
    within NEAR_SURFACE_CELLS), subsampled if too many, else topped up with uniform cells."""
    full, empty = grid, ~grid
    for _ in range(NEAR_SURFACE_CELLS):
        full, empty = _dilate(full), _dilate(empty)
    near = np.flatnonzero(full & empty)
    if len(near) >= n_points:
        cells = rng.choice(near, n_points, replace=False)
    else:
        rest = np.flatnonzero(~(full & empty))
        cells = np.concatenate([near, rng.choice(rest, n_points - len(near), replace=False)])
    return rng.permutation(cells)  # any prefix is a fair subsample


def sample_surface(prims, n_surface, rng):
    """(Q, 3) float32 points uniform by area on the outer surface, and (Q,) int64 labels."""
    areas = np.array([p.area() for p in prims])
    points, labels, kept = [], [], 0
    while kept < n_surface:
        counts = rng.multinomial(SURFACE_OVERSAMPLE * n_surface, areas / areas.sum())  # (M,)
        candidates = np.concatenate(
            [p.sample_surface(k, rng) for p, k in zip(prims, counts)])  # (C, 3)
        hidden = np.any([p.depth(candidates) > INSIDE_MARGIN for p in prims], axis=0)  # (C,)
        points.append(candidates[~hidden])
        labels.append(np.repeat([p.label for p in prims], counts)[~hidden])
        kept += int((~hidden).sum())
    points, labels = np.concatenate(points), np.concatenate(labels)
    pick = rng.choice(len(points), n_surface, replace=False)
    return points[pick].astype(np.float32), labels[pick].astype(np.int64)


# ----------------------------------------------------------------------------- data set
def _check_choice(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def shape_stream(category: str, split: str, seed: int) -> tuple[int, int, int]:
    """The random stream of a split: shape i is drawn by default_rng([*stream, i])."""
    return seed, SPLITS.index(split), list(CATEGORIES).index(category)


def make_toy_set(category: str = DEFAULT_CATEGORY, split: str = "train", n_shapes: int = 256,
                 seed: int = 0, voxel_resolution: int = 16, sample_resolution: int = 16,
                 n_points: int = 2048, n_surface: int = 1024,
                 base_resolution: int = DEFAULT_BASE_RESOLUTION, cells: str = "max",
                 table_feet: bool = True) -> ShapeSet:
    """`n_shapes` toy shapes of one category. Shape i of a split depends only on
    (seed, split, category, i), so the same call is bit-identical and a smaller set is a
    prefix of a larger one; train and test never share a random stream.

    `cells` says how a coarse cell (of the voxels V and of the query grid) is filled:
    "max", occupied if any of its base_resolution^3 sub-cells is (max-pooled, so thin parts
    survive; every part grows by up to one coarse cell), "centre", occupied if its centre
    is inside (no growth; MIN_THICKNESS keeps every part at least one cell centre thick at
    16^3), "fraction": V and the query cells as "max", but each query value V[p] is the
    fraction of the cell's sub-cells that are inside, in [0, 1] (a soft target whose 0.5
    level lies on the true surface, not up to a cell outside it), or "grown": as "max" after
    every sub-cell beside an inside one is counted inside, so that every labelled surface
    point lies in an inside cell of V, as a voxelisation that fills every voxel the surface
    passes through would have it; "max" leaves about 12% of them in empty cells (where a
    face ends within the first eighth of a cell, short of its first sub-cell centre). Part
    labels and surface points do not depend on it.

    `table_feet`=False leaves out the foot of every pedestal table (a disc or cross on the
    floor, labelled legs, that looks like a low shelf: EXPERIMENTS.md, "Tables without the
    pedestal's foot"); the tables' draws are unchanged, so every other shape and part is
    as with the foot (unless the foot alone was too thin and its shape was redrawn)."""
    _check_choice("category", category, CATEGORIES)
    _check_choice("split", split, SPLITS)
    _check_choice("base_resolution", base_resolution, BASE_RESOLUTIONS)
    below_base = [r for r in RESOLUTIONS if r <= base_resolution]
    _check_choice("voxel_resolution", voxel_resolution, below_base)
    _check_choice("sample_resolution", sample_resolution, below_base)
    _check_choice("cells", cells, CELL_RULES)
    if not table_feet and category != "table":
        raise ValueError(f"table_feet=False changes the tables only, not {category!r}")
    if not 1 <= n_points <= sample_resolution ** 3:
        raise ValueError(f"n_points must be in 1..{sample_resolution ** 3} "
                         f"(sample_resolution^3), got {n_points}")
    if n_shapes < 1 or n_surface < 1 or seed < 0:
        raise ValueError("n_shapes and n_surface must be >= 1 and seed >= 0, "
                         f"got {n_shapes}, {n_surface}, {seed}")
    voxels, points, values, surface_points, surface_labels, structures = [], [], [], [], [], []
    stream = shape_stream(category, split, seed)
    for i in range(n_shapes):
        rng = np.random.default_rng([*stream, i])
        prims, structure = draw_shape(category, rng, table_feet)  # the first draws of shape i's stream
        fine = occupancy(prims, base_resolution)  # (Rb, Rb, Rb)
        # V is binary: "fraction" keeps max-pooled voxels and changes only the values V[p]
        binary = cells if cells in ("centre", "grown") else "max"  # the rule of V and the query cells
        voxels.append(cell_grid(prims, voxel_resolution, binary, fine))
        sampled = cell_grid(prims, sample_resolution, "max", fine)  # (Rs, Rs, Rs)
        queried = sample_query_cells(sampled, n_points, rng)  # (P,)
        if binary != "max":  # the same shapes and surface points: `rng` moved on as above
            sampled = cell_grid(prims, sample_resolution, cells, fine)  # (Rs, Rs, Rs)
            queried = sample_query_cells(sampled, n_points, np.random.default_rng([*stream, i, 1]))
        if cells == "fraction":  # the same V and query cells as "max"; only V[p] changes
            sampled = cell_grid(prims, sample_resolution, "fraction", fine)  # (Rs, Rs, Rs)
        index = np.stack(np.unravel_index(queried, sampled.shape), axis=1)  # (P, 3)
        points.append(cell_centres(index, sample_resolution))  # (P, 3)
        values.append(sampled.reshape(-1)[queried])  # (P,)
        q, labels = sample_surface(prims, n_surface, rng)  # (Q, 3), (Q,)
        surface_points.append(q)
        surface_labels.append(labels)
        structures.append(structure)
    return ShapeSet(
        voxels=torch.from_numpy(np.stack(voxels).astype(np.float32)),  # (S, R, R, R)
        points=torch.from_numpy(np.stack(points).astype(np.float32)),  # (S, P, 3)
        values=torch.from_numpy(np.stack(values).astype(np.float32)),  # (S, P)
        surface_points=surface_points, surface_labels=surface_labels,
        part_names=list(CATEGORIES[category]),
        names=[f"{category}_{split}_{i:04d}" for i in range(n_shapes)], structures=structures)


def _summary(with_baseline):
    """Counts, occupancy and generation time per category; optionally the spatial baseline."""
    from config import TrainConfig  # late: config.py imports this file
    for category in CATEGORIES:
        start = time.perf_counter()
        data = make_toy_set(category, "train", n_shapes=TrainConfig.n_train)  # the runs' set
        seconds = time.perf_counter() - start
        counts = np.bincount(np.concatenate(data.surface_labels), minlength=len(data.part_names))
        print(f"{category}: {len(data)} shapes in {seconds:.1f} s; "
              f"occupied voxels {data.voxels.mean():.3f}, "
              f"occupied points {data.values.mean():.3f}; "
              f"{len(set(data.structures))} structures")
        shares = zip(data.part_names, counts / counts.sum())
        print("  surface points per part: " + ", ".join(f"{n} {c:.2f}" for n, c in shares))
        if with_baseline:  # k-means on the training shapes, scored on the test shapes
            from baseline import spatial_baseline
            n = TrainConfig.branches  # as many centroids as the model has branches
            test = make_toy_set(category, "test", n_shapes=TrainConfig.n_test)
            print(f"  spatial baseline mIoU ({n} centroids, the default N): "
                  f"{spatial_baseline(data, test, n_centroids=n):.3f}")
            from baseline import resolution_ceiling
            R = TrainConfig.sample_resolution  # the grid the runs train on
            ceilings = {rule: resolution_ceiling(category, TrainConfig.n_test, R, rule) for rule in CELL_RULES}
            print(f"  resolution ceiling at {R}^3 (an ideal learner of each part's cells, "
                  f"baseline.resolution_ceiling): " + ", ".join(
                      f"{ceilings[rule]:.3f} with {rule} cells" for rule in CELL_RULES))
            one_owner = resolution_ceiling(category, TrainConfig.n_test, R, owners="random")
            print(f"  one-owner ceiling at {R}^3 (the same with each cell two parts fill kept by "
                  f"one of them, as Eq. 2 asks; baseline.one_owner_per_cell): {one_owner:.3f}")


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", action="store_true",
                        help="also score the spatial baseline and the resolution ceiling (~1 min a category)")
    torch.set_num_threads(1)
    _summary(parser.parse_args().baseline)
