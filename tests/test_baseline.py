"""baseline.py: k-means and the spatial baseline that learns nothing about parts."""
from types import SimpleNamespace

import numpy as np
import pytest

import baseline as ev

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


