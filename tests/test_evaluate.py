"""Tests for evaluate.py: shape clustering (Sec. 4.3), and segmenting and scoring a
stand-in model (Sec. 4.1).

Expected values are worked out by hand in the comments.
"""

import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import evaluate as ev  # noqa: E402

# --- Shape clustering (Sec. 4.3) --------------------------------------------------------

EXISTENCE = np.array([
    [0.90, 0.90, 0.90],  # 0.5 -> (1,1,1)   0.4 -> (1,1,1)
    [0.10, 0.60, 0.40],  #        (0,1,0)          (0,1,0)  (0.4 is not > 0.4)
    [0.55, 0.45, 0.95],  #        (1,0,1)          (1,1,1)
    [0.30, 0.80, 0.20],  #        (0,1,0)          (0,1,0)
    [0.60, 0.10, 0.51],  #        (1,0,1)          (1,0,1)
    [0.70, 0.30, 0.60],  #        (1,0,1)          (1,0,1)
])


def test_cluster_shapes_groups_equal_codes_largest_first():
    groups = ev.cluster_shapes(EXISTENCE)
    assert [(g.code, g.members) for g in groups] == [
        ((1, 0, 1), [2, 4, 5]), ((0, 1, 0), [1, 3]), ((1, 1, 1), [0])]


def test_cluster_shapes_official_threshold():
    groups = ev.cluster_shapes(EXISTENCE, threshold=ev.OFFICIAL_EXISTENCE_THRESHOLD)
    # three groups of two: equal sizes keep first-appearance order
    assert [(g.code, g.members) for g in groups] == [
        ((1, 1, 1), [0, 2]), ((0, 1, 0), [1, 3]), ((1, 0, 1), [4, 5])]


def test_cluster_purity_by_hand():
    groups = [ev.ShapeGroup((1, 0), [0, 1]), ev.ShapeGroup((0, 1), [2, 3, 4])]
    # contingency [[2, 0], [1, 2]]: majorities 2 + 2 of 5 -> purity 4/5.
    # ARI: sum C(n_ij,2) = 1 + 1 = 2; rows C(2,2)+C(3,2) = 4; cols C(3,2)+C(2,2) = 4;
    # E = 4*4/C(5,2) = 1.6; max = 4 -> (2 - 1.6) / (4 - 1.6) = 1/6.
    result = ev.cluster_purity(groups, [7, 7, 7, 9, 9])
    assert result["purity"] == pytest.approx(0.8)
    assert result["ari"] == pytest.approx(1 / 6)
    assert (result["n_groups"], result["n_structures"]) == (2, 2)


def test_cluster_purity_perfect():
    groups = [ev.ShapeGroup((1,), [0, 2]), ev.ShapeGroup((0,), [1])]
    result = ev.cluster_purity(groups, ["a", "b", "a"])
    assert result["purity"] == 1.0 and result["ari"] == pytest.approx(1.0)


# --- Labelling with a trained model ------------------------------------------------------

class FakeShapes(SimpleNamespace):
    def __len__(self):
        return len(self.surface_points)


class SlabModel:
    """A stand-in network: branch i is the slab x in [-0.5 + i/N, -0.5 + (i+1)/N)."""

    n_branches = 4

    def parameters(self):
        import torch
        yield torch.zeros(1)

    def eval(self):
        pass

    def train(self):
        pass

    def __call__(self, voxels, points):
        import torch
        slab = ((points[..., 0] + 0.5) * self.n_branches).long().clamp(0, 3)  # (B, Q)
        occ = torch.nn.functional.one_hot(slab, self.n_branches).permute(0, 2, 1).float()
        existence = torch.tensor([[1.0, 1.0, 0.0, 0.0]]).expand(len(points), -1)
        return SimpleNamespace(part_occupancy=0.2 + 0.7 * occ, existence=existence)


def test_segment_labels_points_by_the_argmax_branch_and_scores_them():
    import torch
    rng = np.random.default_rng(0)
    points = [rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32) for n in (30, 17, 25)]
    # ground truth: part 0 on the left half, part 1 on the right half
    labels = [(p[:, 0] > 0).astype(np.int64) for p in points]
    shapes = FakeShapes(surface_points=points, surface_labels=labels, part_names=["l", "r"],
                        voxels=torch.zeros(3, 16, 16, 16), structures=["a", "a", "b"])
    branches, existence = ev.segment(SlabModel(), shapes, batch_size=2)  # padding across batches
    assert [len(b) for b in branches] == [30, 17, 25]
    for b, p in zip(branches, points):
        assert np.array_equal(b, np.clip(((p[:, 0] + 0.5) * 4).astype(int), 0, 3))
    result = ev.evaluate_model(SlabModel(), shapes)
    assert result["miou"] == pytest.approx(1.0) and result["mapping"] == [0, 0, 1, 1]
    assert result["protocol"] == "held-out" and result["n_shapes"] == 3
    # existence (1, 1, 0, 0) for every shape: one cluster of 3
    assert [c["size"] for c in result["clusters"]] == [3]


def test_unsure_points_take_the_branch_of_their_nearest_sure_neighbour():
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [0.45, 0, 0]])
    branch = np.array([1, 2, 3, 0])
    best = np.array([0.9, 0.3, 0.8, 0.1])  # points 1 and 3 are unsure (<= 0.4)
    # point 1 is nearest to point 0 (branch 1), point 3 nearest to point 2 (branch 3)
    assert ev.reassign_unsure_points(branch, best, points, 0.4).tolist() == [1, 1, 3, 3]
    assert ev.reassign_unsure_points(branch, best, points, 0.05).tolist() == [1, 2, 3, 0]
    all_unsure = ev.reassign_unsure_points(branch, np.zeros(4), points, 0.4)
    assert all_unsure.tolist() == [1, 2, 3, 0]  # nobody to copy from: left alone
