"""Tests of toy_data.py: determinism, grid/point agreement, surface labels, variation, errors."""
import numpy as np
import pytest
import torch

import toy_data
from shapes import cell_centres, max_pool_grid, mean_pool_grid
from toy_data import CATEGORIES, box, cylinder, ellipsoid, frustum, make_toy_set

SMALL = dict(n_shapes=4, n_points=512, n_surface=256)  # a few shapes: each call ~50 ms


def _cells(points, R):
    """Grid index of the cell containing each point, (n, 3)."""
    return np.clip(np.floor((np.asarray(points) + 0.5) * R).astype(int), 0, R - 1)


def _assert_same(a, b):
    for name in ("voxels", "points", "values"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert all(np.array_equal(p, q) for p, q in zip(a.surface_points, b.surface_points))
    assert all(np.array_equal(p, q) for p, q in zip(a.surface_labels, b.surface_labels))
    assert a.structures == b.structures and a.names == b.names


def test_cell_centres_and_max_pool_by_hand():
    assert np.allclose(cell_centres([0, 15], 16), [-0.5 + 1 / 32, 0.5 - 1 / 32])
    fine = np.zeros((4, 4, 4), dtype=bool)
    fine[3, 0, 2] = True  # lies in coarse cell (1, 0, 1)
    coarse = max_pool_grid(fine, 2)
    assert coarse.shape == (2, 2, 2) and coarse.sum() == 1 and coarse[1, 0, 1]


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_deterministic_per_seed_and_split(category):
    a = make_toy_set(category, "train", seed=3, **SMALL)
    _assert_same(a, make_toy_set(category, "train", seed=3, **SMALL))
    for other in (make_toy_set(category, "train", seed=4, **SMALL),
                  make_toy_set(category, "test", seed=3, **SMALL)):
        assert not torch.equal(a.voxels, other.voxels)
        assert not np.array_equal(a.surface_points[0], other.surface_points[0])
    # shape i depends only on (seed, split, category, i): a smaller set is a prefix
    prefix = make_toy_set(category, "train", seed=3, **{**SMALL, "n_shapes": 2})
    assert torch.equal(prefix.voxels, a.voxels[:2]) and torch.equal(prefix.points, a.points[:2])


def test_layout_dtypes_and_dataset_interface():
    data = make_toy_set("chair", **SMALL)
    assert data.voxels.shape == (4, 16, 16, 16)
    assert data.points.shape == (4, 512, 3) and data.values.shape == (4, 512)
    assert data.voxels.dtype == data.points.dtype == data.values.dtype == torch.float32
    assert set(data.voxels.unique().tolist()) <= {0.0, 1.0}
    assert set(data.values.unique().tolist()) == {0.0, 1.0}
    assert data.surface_points[0].shape == (256, 3) and data.surface_points[0].dtype == np.float32
    assert data.surface_labels[0].dtype == np.int64 and data.part_names == CATEGORIES["chair"]
    assert len(data) == 4 and [t.shape for t in data[1]] == [(16, 16, 16), (512, 3), (512,)]
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=2)))
    assert batch[0].shape == (2, 16, 16, 16)


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_points_are_cell_centres_matching_the_voxels(category):
    data = make_toy_set(category, **SMALL)
    for s in range(len(data)):
        points = data.points[s].numpy()
        k = (points + 0.5) * 16 - 0.5  # grid index of a cell centre
        assert np.allclose(k, np.round(k), atol=1e-5)
        cells = _cells(points, 16)
        assert len(np.unique(cells, axis=0)) == len(cells)  # no cell drawn twice
        looked_up = data.voxels[s].numpy()[cells[:, 0], cells[:, 1], cells[:, 2]]
        assert np.array_equal(looked_up, data.values[s].numpy())


def test_query_cells_cover_the_surface_band_first():
    data = make_toy_set("table", n_shapes=2, n_points=2048, n_surface=64)
    for s in range(2):
        grid = data.voxels[s].numpy() > 0
        band = toy_data._dilate(grid) & toy_data._dilate(~grid)  # (16, 16, 16)
        drawn = np.zeros_like(grid)
        cells = _cells(data.points[s].numpy(), 16)
        drawn[cells[:, 0], cells[:, 1], cells[:, 2]] = True
        if band.sum() <= 2048:
            assert drawn[band].all()  # every near-surface cell is a query point
        else:
            assert drawn[band].sum() == 2048


def test_coarser_grids_are_max_pooled():
    fine = make_toy_set("lamp", voxel_resolution=32, sample_resolution=32, **SMALL)
    coarse = make_toy_set("lamp", voxel_resolution=16, sample_resolution=32, **SMALL)
    pooled = np.stack([max_pool_grid(v.numpy(), 2) for v in fine.voxels])
    assert np.array_equal(pooled, coarse.voxels.numpy())
    for s in range(len(coarse)):  # a point occupied at 32^3 lies in an occupied 16^3 cell
        inside = coarse.points[s][coarse.values[s] > 0].numpy()
        cells = _cells(inside, 16)
        assert coarse.voxels[s].numpy()[cells[:, 0], cells[:, 1], cells[:, 2]].all()


def test_a_cell_filled_by_its_centre_does_not_grow_the_part():
    # A 0.3-wide cube at the origin: 4 of the 16^3 cell centres per axis lie inside
    # (|x| = 1/32, 3/32 < 0.15; 5/32 > 0.15), but max-pooling from 64^3 fills 6 per axis, as
    # the 64^3 sub-cells just inside x = 0.15 reach into the next coarse cell.
    cube = [box((0, 0, 0), (0.3, 0.3, 0.3), 0)]
    assert toy_data.occupancy(cube, 16).sum() == 4 ** 3
    assert max_pool_grid(toy_data.occupancy(cube, 64), 4).sum() == 6 ** 3


def test_a_fraction_filled_cell_holds_the_share_of_it_inside():
    # The same 0.3 cube: its 64^3 sub-cells inside are 22..41 per axis, so the coarse cells
    # 5 and 10 hold 2 of their 4 sub-cells per axis and 6..9 all 4.
    fraction = mean_pool_grid(toy_data.occupancy([box((0, 0, 0), (0.3, 0.3, 0.3), 0)], 64), 4)
    per_axis = np.zeros(16)
    per_axis[5:11] = [0.5, 1, 1, 1, 1, 0.5]
    expected = per_axis[:, None, None] * per_axis[None, :, None] * per_axis[None, None, :]
    assert fraction.dtype == np.float32 and np.array_equal(fraction, expected)
    assert fraction[5, 5, 5] == 0.125 and fraction[5, 7, 7] == 0.5 and fraction[7, 7, 7] == 1


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_fraction_filled_cells_change_only_the_query_values(category):
    pooled = make_toy_set(category, **SMALL)
    fraction = make_toy_set(category, **SMALL, cells="fraction")
    for name in ("voxels", "points"):  # the encoder's V and the query cells are max's
        assert torch.equal(getattr(pooled, name), getattr(fraction, name)), name
    assert all(np.array_equal(a, b) for a, b in zip(pooled.surface_points, fraction.surface_points))
    assert all(np.array_equal(a, b) for a, b in zip(pooled.surface_labels, fraction.surface_labels))
    v, binary = fraction.values, pooled.values
    assert torch.equal(v > 0, binary > 0)  # a cell with any sub-cell inside, as max-pooled
    assert ((v >= 0) & (v <= 1)).all()
    assert ((v > 0) & (v < 1)).float().mean() > 0.1  # the near-surface cells are partial
    assert (v == 1).any()


def test_a_grown_cell_takes_in_the_sub_cells_beside_the_part():
    # The 0.3 cube's 64^3 sub-cells inside are 22..41 per axis; grown, 21..42, which reach
    # the coarse cells 5..10 as max-pooling does (21 // 4 = 5, 42 // 4 = 10): no change here.
    # A box whose face x = 3/16 + 1/256 lies inside coarse cell 11 (x from 3/16 to 4/16) but
    # short of its first sub-cell centre (3/16 + 1/128) leaves that cell empty by "max";
    # "grown" fills it, as the cell holds part of the box.
    cube = [box((0, 0, 0), (0.3, 0.3, 0.3), 0)]
    assert toy_data.cell_grid(cube, 16, "grown").sum() == 6 ** 3
    half = 3 / 16 + 1 / 256
    wider = [box((half / 2 - 0.075, 0, 0), (half + 0.15, 0.3, 0.3), 0)]  # x from -0.15 to `half`
    assert toy_data.cell_grid(wider, 16, "max")[11].sum() == 0
    assert toy_data.cell_grid(wider, 16, "grown")[11].sum() == 6 * 6


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_grown_cells_hold_every_labelled_surface_point(category):
    # 2,048 query points: more than some shapes' surface band holds, so the draws that top it
    # up differ between the rules; the surface points must not
    pooled = make_toy_set(category, **{**SMALL, "n_points": 2048})
    grown = make_toy_set(category, **{**SMALL, "n_points": 2048}, cells="grown")
    assert all(np.array_equal(a, b) for a, b in zip(pooled.surface_points, grown.surface_points))
    assert all(np.array_equal(a, b) for a, b in zip(pooled.surface_labels, grown.surface_labels))
    assert (pooled.voxels <= grown.voxels).all() and grown.voxels.sum() > pooled.voxels.sum()
    missing = []
    for s in range(len(grown)):
        cells = _cells(grown.surface_points[s], 16)
        for shapes, out in ((pooled, missing), (grown, None)):
            inside = shapes.voxels[s].numpy()[cells[:, 0], cells[:, 1], cells[:, 2]]
            if out is None:
                assert inside.all()  # every scored point lies in a cell of V that is inside
            else:
                out.append(1 - inside.mean())
        looked_up = grown.voxels[s].numpy()[tuple(_cells(grown.points[s].numpy(), 16).T)]
        assert np.array_equal(looked_up, grown.values[s].numpy())  # V[p] is V at the query cell
    assert np.mean(missing) > 0.02  # "max" leaves some of them in empty cells


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_centre_filled_cells_keep_the_shapes_and_the_queries_consistent(category):
    pooled = make_toy_set(category, **SMALL)
    centre = make_toy_set(category, **SMALL, cells="centre")
    for a, b in zip(pooled.surface_points, centre.surface_points):  # the same shapes, scored alike
        assert np.array_equal(a, b)
    assert all(np.array_equal(a, b) for a, b in zip(pooled.surface_labels, centre.surface_labels))
    assert centre.voxels.sum() < pooled.voxels.sum()  # no growth
    assert (centre.voxels <= pooled.voxels).float().mean() > 0.99  # and (nearly) inside it
    for s in range(len(centre)):  # V[p] is still V at the query cell
        cells = _cells(centre.points[s].numpy(), 16)
        looked_up = centre.voxels[s].numpy()[cells[:, 0], cells[:, 1], cells[:, 2]]
        assert np.array_equal(looked_up, centre.values[s].numpy())
        assert centre.voxels[s].sum() > 0
    with pytest.raises(ValueError, match="cells"):
        make_toy_set(category, **SMALL, cells="mean")


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_surface_points_lie_on_the_outer_surface(category):
    data = make_toy_set(category, voxel_resolution=64, sample_resolution=16, **SMALL)
    for s in range(len(data)):
        grid = np.pad(data.voxels[s].numpy() > 0, 1)  # (66, 66, 66), index + 1
        cells = _cells(data.surface_points[s], 64) + 1
        offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1)
        offsets = offsets.reshape(-1, 3)  # (27, 3)
        around = (cells[:, None, :] + offsets).reshape(-1, 3)
        near = grid[around[:, 0], around[:, 1], around[:, 2]].reshape(-1, 27)  # (Q, 27)
        assert near.any(axis=1).all(), "a surface point with no occupied cell around it"
        assert (~near).any(axis=1).all(), "a surface point buried inside the shape"


@pytest.mark.parametrize("kind", ["box", "cylinder", "frustum", "ellipsoid"])
def test_primitive_surface_samples_lie_on_the_surface(kind):
    make = {"box": lambda: box((0.1, 0, 0), (0.2, 0.4, 0.3), 0),
            "cylinder": lambda: cylinder((0, 0.1, 0), 0.15, 0.4, 0),
            "frustum": lambda: frustum((0, 0, 0.1), 0.3, 0.1, 0.3, 0),
            "ellipsoid": lambda: ellipsoid((0, 0, 0), (0.3, 0.1, 0.2), 0)}
    prim = make[kind]()
    points = prim.sample_surface(2000, np.random.default_rng(0))
    assert np.abs(prim.depth(points)).max() < 1e-9
    assert prim.depth(prim.centre[None])[0] > 0 and prim.depth(prim.centre[None] + 1.0)[0] < 0


def test_surface_samples_are_uniform_by_area_and_hide_inner_faces():
    a = box((0, 0, 0), (0.2, 0.4, 0.6), 0)
    b = box((0, 0.25, 0), (0.1, 0.3, 0.1), 1)  # pokes out of a's top face (y = 0.2)
    points = a.sample_surface(30000, np.random.default_rng(0))
    on_x_face = np.isclose(np.abs(points[:, 0]), 0.1).mean()
    assert abs(on_x_face - 0.4 * 0.6 / (0.4 * 0.6 + 0.2 * 0.6 + 0.2 * 0.4)) < 0.01
    q, labels = toy_data.sample_surface([a, b], 500, np.random.default_rng(1))
    assert set(labels.tolist()) == {0, 1}
    assert (a.depth(q) <= toy_data.INSIDE_MARGIN).all()
    assert (b.depth(q) <= toy_data.INSIDE_MARGIN).all()
    assert (q[labels == 1, 1] >= 0.2 - 1e-6).all()  # only b's part above a's top survives


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_every_part_label_and_several_structures_occur(category):
    data = make_toy_set(category, n_shapes=40, n_points=64, n_surface=128, base_resolution=32)
    labels = np.concatenate(data.surface_labels)
    assert labels.min() >= 0 and labels.max() < len(CATEGORIES[category])
    assert set(labels.tolist()) == set(range(len(CATEGORIES[category])))
    assert len(set(data.structures)) >= 2
    assert all(s.startswith(category + "/") for s in data.structures)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="category.*chair"):
        make_toy_set("sofa")
    with pytest.raises(ValueError, match="split"):
        make_toy_set("chair", split="val")
    with pytest.raises(ValueError, match=r"voxel_resolution.*\[16, 32, 64\].*20"):
        make_toy_set("chair", voxel_resolution=20)
    with pytest.raises(ValueError, match="sample_resolution"):
        make_toy_set("chair", sample_resolution=20)
    with pytest.raises(ValueError, match="n_points"):
        make_toy_set("chair", n_points=16 ** 3 + 1)
    with pytest.raises(ValueError, match="tables only.*lamp"):
        make_toy_set("lamp", table_feet=False)


def _drawn(category, n=300, seed=0):
    """n shapes of a category straight from its builder (before `_normalise`)."""
    rng = np.random.default_rng(seed)
    return [toy_data.BUILDERS[category](rng) for _ in range(n)]


def _top(p):
    return p.world_bounds()[1][1]


def _bottom(p):
    return p.world_bounds()[0][1]


def test_parts_that_look_alike_are_kept_apart():
    """A disc on the floor is never both: a pedestal's foot is legs, and a shelf is clear above
    it; an arc lamp's shade hangs clear above its base, never standing beside it."""
    TOP, LEGS, SHELF = range(3)
    pedestal_shelves = 0
    for prims, structure in _drawn("table"):
        if structure == "table/shelf/pedestal":
            pedestal_shelves += 1
            # the foot: the legs' primitives below the column's top (a disc or a cross of bars)
            column = max(_top(p) for p in prims if p.label == LEGS)
            foot = max(_top(p) for p in prims if p.label == LEGS and _top(p) < column)
            shelf = min(_bottom(p) for p in prims if p.label == SHELF)
            assert shelf >= foot + toy_data.SHELF_CLEARANCE - 1e-9, structure
    BASE, POLE, SHADE = range(3)
    arcs = 0
    for prims, structure in _drawn("lamp"):
        if structure.startswith("lamp/arc/"):
            arcs += 1
            base = max(_top(p) for p in prims if p.label == BASE)
            shade = min(_bottom(p) for p in prims if p.label == SHADE)
            assert shade >= base + toy_data.ARC_CLEARANCE - 1e-9, structure
    assert pedestal_shelves > 5 and arcs > 50  # both cases were really drawn


def test_tables_without_feet_lose_only_the_pedestals_foot():
    """`table_feet=False` keeps every random draw: the same structures, the same non-pedestal
    tables to the bit, and each pedestal table's primitives minus its foot, so that its legs
    are the column alone and stand on the floor where the foot stood."""
    LEGS = 1
    rngs = lambda: [np.random.default_rng([5, i]) for i in range(200)]
    described = lambda prims, but=None: [(p.kind, p.label, *p.centre, *p.size) for p in prims
                                         if p.label != but]
    pedestals = 0
    for a, b in zip(rngs(), rngs()):
        (feet, structure), (none, same) = toy_data._table(a), toy_data._table(b, feet=False)
        assert same == structure
        if "pedestal" not in structure:
            assert described(feet) == described(none)
            continue
        pedestals += 1
        legs = [p for p in none if p.label == LEGS]
        assert len(legs) == 1 and legs[0].kind == "cylinder"  # the column
        assert len(feet) - len(none) in (1, 2)  # a round foot or a cross of two bars
        assert _bottom(legs[0]) == pytest.approx(0.0)
        assert described(feet, but=LEGS) == described(none, but=LEGS)
    assert pedestals > 20


def test_tables_without_feet_have_their_legs_points_on_the_column_only():
    """On the scored data: without a foot, a pedestal's legs points lie on its column (the
    y axis, where `_normalise` keeps it), none farther out than the column's side; with the
    foot, some lie farther out."""
    kw = dict(n_shapes=12, n_points=512, n_surface=256)
    feet, none = make_toy_set("table", **kw), make_toy_set("table", table_feet=False, **kw)
    assert feet.structures == none.structures and "pedestal" in " ".join(feet.structures)
    for i, structure in enumerate(feet.structures):
        if "pedestal" not in structure:
            assert torch.equal(feet.voxels[i], none.voxels[i])
            continue
        reach = [np.linalg.norm(data.surface_points[i][data.surface_labels[i] == 1][:, [0, 2]], axis=1)
                 for data in (feet, none)]  # each legs point's distance from the y axis
        assert reach[1].max() - np.median(reach[1]) < 1e-4, structure  # the column's side
        assert reach[0].max() > reach[1].max() + 0.01, structure
        assert feet.voxels[i].sum() > none.voxels[i].sum()


def test_the_table_feet_option_is_only_for_tables():
    from config import TrainConfig
    with pytest.raises(ValueError, match="table"):
        TrainConfig(category="chair", toy_table_feet=False).validate()
    TrainConfig(category="table", toy_table_feet=False).validate()


def test_a_mirrored_primitive_is_the_mirror_image():
    rng = np.random.default_rng(0)
    prim = toy_data.rotated([frustum((0.2, 0.1, -0.1), 0.2, 0.08, 0.3, 0)], (0, 0, 0), 0.5, axis=2)[0]
    points = rng.uniform(-0.5, 0.5, (5000, 3))
    mirror = np.array([-1.0, 1.0, 1.0])
    assert np.allclose(toy_data.mirrored_x(prim).depth(points * mirror), prim.depth(points))
    assert (prim.depth(points) > 0).sum() > 50  # the test really probes the inside


def test_subset_keeps_the_chosen_shapes_in_order():
    from shapes import subset

    shapes = make_toy_set("chair", **SMALL)
    two = subset(shapes, [3, 1])
    assert len(two) == 2 and two.names == [shapes.names[3], shapes.names[1]]
    assert torch.equal(two.voxels[0], shapes.voxels[3]) and torch.equal(two.values[1], shapes.values[1])
    assert np.array_equal(two.surface_points[0], shapes.surface_points[3])
    assert two.structures == [shapes.structures[3], shapes.structures[1]]
    assert two.part_names == shapes.part_names
    assert len(subset(shapes, range(2))) == 2  # any iterable of indices


# The fast grid code (session 12) against the plain definitions it replaced: the toy data
# must stay bit-identical, or every measured result in the README would silently move.
def _random_primitive(kind, rng, turn):
    """A primitive of `kind` near the origin; rotated about x and z by random angles if `turn`."""
    centre, size = rng.uniform(-0.2, 0.2, 3), rng.uniform(0.05, 0.3, 3)
    prim = {"box": lambda: box(centre, 2 * size, 0),
            "cylinder": lambda: cylinder(centre, size[0], 2 * size[1], 0),
            "frustum": lambda: frustum(centre, size[0], size[2], 2 * size[1], 0),
            "ellipsoid": lambda: ellipsoid(centre, size, 0)}[kind]()
    if turn:
        prim = toy_data.rotated(toy_data.rotated([prim], centre, rng.uniform(-1, 1), axis=0),
                                (0, 0, 0), rng.uniform(-1, 1), axis=2)[0]
    return prim


@pytest.mark.parametrize("kind", ["box", "cylinder", "frustum", "ellipsoid"])
@pytest.mark.parametrize("turn", [False, True])
def test_the_inside_test_on_a_grid_is_depth_above_zero_at_every_grid_point(kind, turn):
    rng = np.random.default_rng(7)
    for _ in range(20):
        prim = _random_primitive(kind, rng, turn)
        axes = [cell_centres(np.arange(rng.integers(0, 8), rng.integers(40, 64)), 64) for _ in range(3)]
        xyz = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # (nx, ny, nz, 3)
        by_points = prim.depth(xyz.reshape(-1, 3)).reshape(xyz.shape[:3]) > 0
        on_grid = prim.inside_on_grid(axes)
        assert on_grid.shape == by_points.shape and np.array_equal(on_grid, by_points)
        assert 0 < on_grid.sum() < on_grid.size  # the grid crosses the primitive's surface


def test_a_box_depth_is_the_least_of_its_three_sides_depths():
    b = box((0.1, 0.0, 0.0), (0.4, 0.2, 0.6), 0)  # half sides 0.2, 0.1, 0.3
    q = np.array([[0.1, 0.0, 0.0], [0.25, 0.05, 0.0], [0.1, 0.0, 0.35], [0.5, 0.0, 0.0]])
    assert np.allclose(b.depth(q), [0.1, 0.05, -0.05, -0.2])  # by hand: min(h - |q - c|)


@pytest.mark.parametrize("dtype", [bool, np.uint8, np.float32])
def test_max_pooling_is_the_max_over_each_coarse_cell(dtype):
    rng = np.random.default_rng(3)
    for R, f in [(4, 2), (16, 4), (32, 2), (64, 4), (64, 2)]:
        grid = (rng.random((R, R, R)) > 0.95).astype(dtype)
        n = R // f
        expected = grid.reshape(n, f, n, f, n, f).max(axis=(1, 3, 5))  # the definition
        pooled = max_pool_grid(grid, f)
        assert pooled.dtype == grid.dtype and np.array_equal(pooled, expected)
    with pytest.raises(ValueError, match="cannot be pooled"):
        max_pool_grid(np.zeros((6, 6, 6), dtype=dtype), 4)


def test_dilation_sets_every_cell_with_a_set_cell_in_its_3x3x3_block():
    rng = np.random.default_rng(5)
    grid = rng.random((7, 6, 5)) > 0.9
    padded = np.pad(grid, 1)
    expected = np.zeros_like(grid)
    for dx in range(3):  # the definition: any of the 27 neighbours (itself included) is set
        for dy in range(3):
            for dz in range(3):
                expected |= padded[dx:dx + 7, dy:dy + 6, dz:dz + 5]
    assert np.array_equal(toy_data._dilate(grid), expected)
