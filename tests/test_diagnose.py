"""diagnose.py: scores by structure, stray optional parts, wrong points, and its command line."""
import numpy as np
import pytest

import diagnose
import trainer
from test_trainer import tiny_args


def test_by_structure_groups_by_the_id_prefix():
    iou = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])  # (S=3, K=2)
    structures = ["chair/arms/4legs", "chair/arms/pedestal", "chair/noarms/4legs"]
    rows = diagnose.by_structure(iou, structures, depth=2)
    assert [(name, n) for name, n, _ in rows] == [("chair/arms", 2), ("chair/noarms", 1)]
    assert np.allclose(rows[0][2], [0.75, 0.25]) and np.allclose(rows[1][2], [0.0, 1.0])
    assert [name for name, _, _ in diagnose.by_structure(iou, structures)] == structures


def test_sided_structures_split_a_group_by_the_side_its_part_lies_on():
    # parts 0 pole, 1 shade. Shape 0's shade lies at x = 0.6 and 0.8, its pole at 0: the
    # shape's mean x is (0 + 0 + 0.6 + 0.8) / 4 = 0.35, so the shade is at +x. Shape 1 is
    # shape 0 mirrored (-x). Shape 2 has no shade.
    right = np.array([[0.0, 0, 0], [0.0, 0.5, 0], [0.6, 0.3, 0], [0.8, 0.3, 0]])
    left = right * [-1, 1, 1]
    points = [right, left, right[:2]]
    truth = [np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1]), np.array([0, 0])]
    structures = ["lamp/arc/cone", "lamp/arc/drum", "lamp/floor/cone"]
    sided = diagnose.sided_structures(structures, points, truth, 1, "shade", depth=2)
    assert sided == ["lamp/arc/shade at +x", "lamp/arc/shade at -x", "lamp/floor/no shade"]
    assert diagnose.sided_structures(structures, points, truth, 0, "pole")[0] == "lamp/arc/cone/pole at -x"


def test_part_carriers_name_the_branches_that_draw_each_part_per_group():
    # parts 0 pole, 1 shade. lamp/arc (shapes 1, 2): pole points go to branch 2 (3 + 2 = 5)
    # and branch 0 (1); shade points to branch 1 (2 + 3 = 5). lamp/desk (shape 0): pole to
    # branch 0 (2), shade to branch 1 (2).
    structures = ["lamp/desk/cone", "lamp/arc/cone", "lamp/arc/drum"]
    truth = [np.array([0, 0, 1, 1]), np.array([0, 0, 0, 0, 1, 1]), np.array([0, 0, 1, 1, 1])]
    branch = [np.array([0, 0, 1, 1]), np.array([2, 2, 2, 0, 1, 1]), np.array([2, 2, 1, 1, 1])]
    found = diagnose.part_carriers(branch, truth, structures, n_branches=3, n_parts=2, depth=2)
    assert found == [("lamp/arc", [(0, [(2, 5), (0, 1)]), (1, [(1, 5)])]),
                     ("lamp/desk", [(0, [(0, 2)]), (1, [(1, 2)])])]
    # branch 0's 1 of the arc lamps' 6 pole points is below a share of 0.2: left out
    found = diagnose.part_carriers(branch, truth, structures, 3, 2, depth=2, min_share=0.2)
    assert found[0][1][0] == (0, [(2, 5)])


def test_stray_points_are_counted_on_the_shapes_that_lack_the_part():
    # parts 0 seat, 1 arms; branches 0, 1 -> seat, branch 2 -> arms
    mapping = np.array([0, 0, 1])
    truth = [np.array([0, 0, 1]), np.array([0, 0, 0, 0]), np.array([0, 0])]
    predicted = [np.array([0, 1, 1]),  # has arms: its arms points are not strays
                 np.array([0, 1, 1, 0]),  # no arms, 2 stray points, both on the seat
                 np.array([0, 0])]  # no arms, none predicted
    existence = np.array([[1, 1, 0.9], [1, 1, 0.3], [1, 1, 0.1]])  # (S, N)
    found = diagnose.stray_points(predicted, truth, existence, mapping, part=1)
    assert found["shapes_lacking"] == 2 and found["shapes_with_strays"] == 1
    assert found["counts"] == [2] and found["on_parts"] == {0: 2}
    assert found["existence"] == (0.3, 0.3)  # the arms branch's P_i on that one shape
    assert diagnose.optional_parts(truth, 2) == [1]


def test_confusion_counts_true_parts_by_row_and_predictions_by_column():
    truth = [np.array([0, 0, 1]), np.array([1, 2])]
    predicted = [np.array([0, 1, 1]), np.array([0, 2])]
    assert diagnose.confusion(predicted, truth, 3).tolist() == [[1, 1, 0], [1, 1, 0], [0, 0, 1]]


def test_a_wrong_point_is_measured_to_the_nearest_point_of_its_predicted_part():
    # shape 0 on the x axis: part 0 at x = 0 and 0.1, part 1 at x = 0.4 and 0.5.
    # The point at 0.4 is labelled 0: its nearest true part-0 point is at 0.1, 0.3 away.
    # Shape 1 lacks part 2, which one of its points is labelled: infinitely far.
    points = [np.array([[0.0, 0, 0], [0.1, 0, 0], [0.4, 0, 0], [0.5, 0, 0]]),
              np.array([[0.0, 0, 0], [0.2, 0, 0]])]
    truth = [np.array([0, 0, 1, 1]), np.array([0, 1])]
    predicted = [np.array([0, 0, 0, 1]), np.array([0, 2])]
    d = diagnose.wrong_point_distances(predicted, truth, points)
    assert len(d) == 2 and np.isclose(np.sort(d)[0], 0.3) and np.isinf(np.sort(d)[1])
    assert diagnose.wrong_point_distances(truth, truth, points).shape == (0,)


def test_a_branch_in_another_role_is_found_per_structure():
    # parts 0 pole, 1 shade; branch 0 -> pole, branch 1 -> shade (the mapping). Grouped by
    # "lamp/desk" and "lamp/arc". In lamp/arc, branch 0 carries pole 1 + 2 = 3 and shade 1,
    # branch 1 pole 2 and shade 1 + 3 = 4: each mostly its own part, so nothing is found.
    mapping = np.array([0, 1])
    structures = ["lamp/desk/cone", "lamp/arc/cone", "lamp/arc/drum"]
    truth = [np.array([0, 0, 1, 1]), np.array([0, 0, 0, 1, 1]), np.array([0, 0, 1, 1, 1])]
    branch = [np.array([0, 0, 1, 1]), np.array([1, 1, 0, 1, 0]), np.array([0, 0, 1, 1, 1])]
    found = diagnose.role_changes(branch, truth, structures, mapping, n_parts=2, depth=2,
                                  min_share=0.1)
    assert found == []
    branch[2] = np.array([1, 1, 0, 0, 0])  # shape 2: its poles to branch 1, its shades to 0
    found = diagnose.role_changes(branch, truth, structures, mapping, n_parts=2, depth=2,
                                  min_share=0.1)
    # lamp/arc now: branch 0 carries pole 1, shade 1 + 3 = 4 (labelled pole: changed);
    # branch 1 carries pole 2 + 2 = 4, shade 1 (labelled shade: changed).
    assert found == [("lamp/arc", 0, 0, 1, 4, 5), ("lamp/arc", 1, 1, 0, 4, 5)]
    # a branch holding fewer than min_share of a group's points is left out (a stray)
    assert diagnose.role_changes(branch, truth, structures, mapping, n_parts=2, depth=2,
                                 min_share=0.6) == []


def test_the_command_line_diagnoses_a_run_and_refuses_a_missing_one(tmp_path, capsys):
    assert trainer.main(tiny_args(tmp_path, n_test=6)) == 0
    capsys.readouterr()
    assert diagnose.main(["--checkpoint", str(tmp_path / "checkpoint.pt"), "--depth", "2"]) == 0
    out = capsys.readouterr().out
    assert "by structure" in out and "chair/" in out and "optional part 'arms'" in out
    assert "not the paper's rule" in out and "confusion (rows: true part" in out
    assert "unclaimed points (every O_i <= 0.1)" in out and "training shapes" in out
    assert "branches in another role" in out and "A_i at its bound" in out
    assert diagnose.main(["--checkpoint", str(tmp_path / "checkpoint.pt"), "--side-of", "arms",
                          "--carriers"]) == 0
    out = capsys.readouterr().out
    assert "/arms at " in out or "/no arms" in out
    assert "which branches carry each part" in out and "seat: " in out
    assert diagnose.main(["--checkpoint", str(tmp_path / "checkpoint.pt"), "--side-of", "shade"]) == 2
    assert "--side-of shade: not a part" in capsys.readouterr().err
    assert diagnose.main(["--checkpoint", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("diagnose.py:") and len(err.splitlines()) == 1


def shapes_and_model_with_existence(existence: list[float]):
    """Three small test chairs and an untrained DAENet with one branch per entry of
    `existence` (each in (0, 1)), whose P_i is that value for every shape: the existence
    head's weights zeroed and its biases set through P_i = sigmoid(bias - 8) (encoder.py)."""
    import math

    import torch

    from branches import DAENet
    from toy_data import make_toy_set

    torch.manual_seed(0)
    shapes = make_toy_set("chair", "test", n_shapes=3, n_surface=32, base_resolution=32)
    model = DAENet(n_branches=len(existence), resolution=16, encoder_width=2, hidden=8)
    with torch.no_grad():
        model.encoder.existence_head.weight.zero_()
        model.encoder.existence_head.bias.copy_(
            torch.tensor([8 + math.log(p / (1 - p)) for p in existence]))
    return shapes, model


def test_the_existence_gate_skips_absent_branches_only():
    import torch

    from evaluate import segment

    shapes, model = shapes_and_model_with_existence([1 - 1e-9, 0.4, 1e-12])  # P = (1, 0.4, ~0)
    with torch.no_grad():
        model.branches.template.biases[-1][1].fill_(20.0)  # G_1 = 1 everywhere: O_1 = 0.4
    plain, existence = segment(model, shapes)
    gated, _ = segment(model, shapes, existence_gate=0.5)
    assert np.allclose(existence[:, 1], 0.4, atol=1e-5)
    assert sum((p == 1).sum() for p in plain) > 0  # branch 1 wins where G_0 < 0.4 ...
    assert all((g == 0).all() for g in gated)  # ... unless P_1 = 0.4 < 0.5 removes it
    everything, _ = segment(model, shapes, existence_gate=1.5)  # no branch passes: none removed
    assert all((e == p).all() for e, p in zip(everything, plain))


def test_unclaimed_points_are_those_where_every_branch_says_empty():
    import torch

    from evaluate import segment_with_best
    from shapes import subset

    shapes, model = shapes_and_model_with_existence([0.05, 0.3])
    with torch.no_grad():
        for i, G in enumerate([1.0, 0.0]):  # G_0 = 1 and G_1 = 0 everywhere: O = (0.05, 0)
            model.branches.template.weights[-1][i].zero_()
            model.branches.template.biases[-1][i].fill_(20.0 if G else -20.0)
    _, _, best = segment_with_best(model, shapes)
    assert all(np.allclose(b, 0.05, atol=1e-4) for b in best)
    assert diagnose.unclaimed(model, shapes).all()  # 0.05 <= UNCLAIMED_BELOW at every point
    with torch.no_grad():  # G_1 = 1 too: O_1 = 0.3 > 0.1 everywhere, nothing unclaimed
        model.branches.template.biases[-1][1].fill_(20.0)
    assert not diagnose.unclaimed(model, shapes).any()
    assert len(diagnose.unclaimed(model, subset(shapes, [2, 0]))) == 64


def test_entries_of_a_i_at_their_bound_are_counted_where_the_branch_exists():
    """Bounds 0.5 (3 x 3) and 1.0 (translation), AT_BOUND 0.9: at means |entry| > 0.45 or
    > 0.9. Branch 0 exists on both shapes: 2 of its 18 3x3 entries are at (0.46, -0.47; 0.44
    is not) and 1 of its 6 translations (0.95; 0.5 is not). Branch 1 exists on none."""
    offset = np.zeros((2, 2, 3, 4))
    offset[0, 0, 0, 0], offset[0, 0, 1, 3], offset[0, 0, 2, 2] = 0.46, 0.95, 0.44
    offset[1, 0, 0, 0], offset[1, 0, 2, 3] = -0.47, 0.5
    offset[:, 1] = 0.49  # at every bound, but the branch is absent
    existence = np.array([[0.9, 0.2], [0.8, 0.1]])
    bounds = np.full((3, 4), 0.5)
    bounds[:, 3] = 1.0
    shares = diagnose.bound_shares(offset, existence, bounds)
    assert np.allclose(shares[0], [2 / 18, 1 / 6]) and np.isnan(shares[1]).all()


def test_affine_offsets_read_a_i_from_the_encoder():
    """Pose head fixed at log 3: sigmoid 3/4, so every entry of A_i - [I | 0] is 0.25, below
    0.9 of the release's 0.5; at 20 it is 0.5 - 2e-9, at the bound."""
    import torch

    shapes, model = shapes_and_model_with_existence([0.9, 0.2])
    with torch.no_grad():
        model.encoder.pose_head.weight.zero_()
        model.encoder.pose_head.bias.fill_(float(np.log(3.0)))
    offset, existence = diagnose.affine_offsets(model, shapes)
    assert offset.shape == (3, 2, 3, 4) and np.allclose(offset, 0.25, atol=1e-6)
    assert np.allclose(existence, [[0.9, 0.2]] * 3, atol=1e-6)
    with torch.no_grad():
        model.encoder.pose_head.bias.fill_(20.0)
    offset, existence = diagnose.affine_offsets(model, shapes)
    shares = diagnose.bound_shares(offset, existence, np.full((3, 4), 0.5))
    assert np.allclose(shares[0], [1.0, 1.0]) and np.isnan(shares[1]).all()


def test_a_template_top_is_its_highest_g_i_where_the_branch_exists(capsys):
    """Each template's last layer fixed at a constant logit: G_0 = sigmoid(1) = 0.7311 and
    G_1 = sigmoid(3) = 0.9526 at every point; G_2 = 0.9526 too, but its P_2 = 0.2 < 0.5 on
    every shape, so it has no top. The printed line lists the tops per labelled part."""
    import torch
    from types import SimpleNamespace

    shapes, model = shapes_and_model_with_existence([0.9, 0.8, 0.2])
    with torch.no_grad():
        model.branches.template.weights[-1].zero_()
        model.branches.template.biases[-1].copy_(torch.tensor([[1.0], [3.0], [3.0]]))
    tops = diagnose.template_tops(model, shapes)
    assert np.allclose(tops[:2], [0.7311, 0.9526], atol=1e-4) and np.isnan(tops[2])
    diagnose.print_template_tops(model, SimpleNamespace(mapping=np.array([1, 1, 0])), shapes)
    line = capsys.readouterr().out
    assert f"{shapes.part_names[1]} 0.953 (branch 1), 0.731 (branch 0)" in line
    assert "branch 2" not in line
