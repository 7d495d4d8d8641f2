"""baseline.py: k-means and the spatial baseline that learns nothing about parts."""
from types import SimpleNamespace

import numpy as np
import pytest

import baseline as ev
from primitives import box

def test_kmeans_finds_two_blobs():
    rng = np.random.default_rng(0)
    centres = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    points = np.concatenate([c + 0.01 * rng.standard_normal((50, 3)) for c in centres])
    found = ev.kmeans(points, 2, seed=0)
    found = found[np.argsort(found[:, 0])]
    assert found == pytest.approx(centres, abs=0.01)


def fake_set(n_shapes, rng, labels_random):
    """Three parts at fixed places (tight blobs), or uniform points with random labels."""
    centres = np.array([[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.4, 0.0]])
    points, labels = [], []
    for _ in range(n_shapes):
        label = rng.integers(0, 3, size=90)
        if labels_random:
            point = rng.uniform(-0.5, 0.5, size=(90, 3))
        else:
            point = centres[label] + 0.03 * rng.standard_normal((90, 3))
        points.append(point)
        labels.append(label)
    return SimpleNamespace(surface_points=points, surface_labels=labels,
                           part_names=["a", "b", "c"])


def test_spatial_baseline_perfect_when_parts_fixed_in_space():
    rng = np.random.default_rng(0)
    train, test = fake_set(6, rng, False), fake_set(4, rng, False)
    assert ev.spatial_baseline(train, test, n_centroids=8, seed=0) > 0.99


def test_spatial_baseline_low_when_labels_random():
    # Any space split of random labels: each part IoU ~ (1/9)/(1/3 + 1/3 - 1/9) = 0.2.
    rng = np.random.default_rng(0)
    train, test = fake_set(6, rng, True), fake_set(4, rng, True)
    assert ev.spatial_baseline(train, test, n_centroids=8, seed=0) < 0.35


# Two boxes stacked at y = 0.045, part 0 below and part 1 above. At 16^3 the cell 8 of y
# (y in [0, 0.0625]) holds 64^3 sub-cells 32..35 (centres 0.0078 + 0.0156 k): 32-34 are
# part 0's, 35 part 1's. Max-pooled, both parts fill cell 8; as fractions, 3/4 and 1/4.
JUNCTION = 0.045
STACK = [box((0, (-0.4 + JUNCTION) / 2, 0), (0.4, 0.4 + JUNCTION, 0.4), 0),
         box((0, (0.4 + JUNCTION) / 2, 0), (0.4, 0.4 - JUNCTION, 0.4), 1)]
# On the side face x = 0.2: far below, far above, and 0.01 below the junction (between the
# centres of y-cells 8 and 9, 0.94 of the way to cell 8's).
SIDE_POINTS = np.array([[0.2, -0.3, 0.0], [0.2, 0.3, 0.0], [0.2, JUNCTION - 0.01, 0.0]])


def test_a_max_pooled_learner_gives_a_point_below_the_junction_to_the_part_above():
    grids = ev.part_grids(STACK, 2, 16, "max")
    assert grids[:, 0, 8, 8].tolist() == [0, 0] and grids[:, 8, 8, 8].tolist() == [1, 1]
    # at the third point, part 0: 0.94 * 1 + 0.06 * 0; part 1: 0.94 * 1 + 0.06 * 1
    labels = ev.ideal_labels(grids, SIDE_POINTS, np.random.default_rng(0))
    assert labels.tolist() == [0, 1, 1]


def test_a_fraction_learner_gives_it_to_the_part_it_is_on():
    grids = ev.part_grids(STACK, 2, 16, "fraction")
    assert grids[:, 8, 8, 8].tolist() == [0.75, 0.25] and grids[:, 8, 9, 8].tolist() == [0, 1]
    # part 0: 0.94 * 0.75 + 0.06 * 0 = 0.70; part 1: 0.94 * 0.25 + 0.06 * 1 = 0.29
    labels = ev.ideal_labels(grids, SIDE_POINTS, np.random.default_rng(0))
    assert labels.tolist() == [0, 1, 0]


def test_one_owner_per_cell_gives_the_shared_cell_and_the_point_beyond_it_to_the_owner():
    grids = ev.one_owner_per_cell(ev.part_grids(STACK, 2, 16, "max"), order=[0, 1])
    assert grids[:, 8, 8, 8].tolist() == [1, 0] and grids[:, 8, 9, 8].tolist() == [0, 1]
    # at the third point, part 0: 0.94 * 1 + 0.06 * 0; part 1: 0.94 * 0 + 0.06 * 1
    assert ev.ideal_labels(grids, SIDE_POINTS, np.random.default_rng(0)).tolist() == [0, 1, 0]
    grids = ev.one_owner_per_cell(ev.part_grids(STACK, 2, 16, "max"), order=[1, 0])
    assert grids[:, 8, 8, 8].tolist() == [0, 1]
    assert ev.ideal_labels(grids, SIDE_POINTS, np.random.default_rng(0)).tolist() == [0, 1, 1]


def test_the_ceiling_of_toy_chairs_is_below_one_and_higher_with_fractions():
    by_max = ev.resolution_ceiling("chair", n_shapes=6, cells="max")
    by_fraction = ev.resolution_ceiling("chair", n_shapes=6, cells="fraction")
    assert 0.5 < by_max < by_fraction < 1  # parts meet in every chair
    assert ev.resolution_ceiling("chair", n_shapes=6, cells="max") == by_max  # seeded ties
    one_owner = ev.resolution_ceiling("chair", n_shapes=6, cells="max", owners="random")
    assert 0.5 < one_owner < by_max  # losing the shared cells costs one part the points beyond them
    seat_first = ev.resolution_ceiling("chair", n_shapes=6, cells="max", owners=[0, 1, 2, 3])
    assert seat_first != one_owner
