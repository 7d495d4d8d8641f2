"""Tests for metrics.py: mIoU and branch -> part labelling (paper Sec. 4.1).

Expected values are worked out by hand in the comments.
"""

import itertools
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import metrics as ev  # noqa: E402


def arrays(*lists):
    return [np.array(x, dtype=np.int64) for x in lists]


# --- mean_iou / per_part_iou -----------------------------------------------------------

# Shape 0: gt [0,0,1,1], pred [0,1,1,1], 3 parts.
#   part 0: |∩| = 1, |∪| = 2 -> 1/2; part 1: |∩| = 2, |∪| = 3 -> 2/3;
#   part 2: absent from both -> 1.          shape mIoU = (1/2 + 2/3 + 1) / 3 = 13/18.
# Shape 1: gt [0,0], pred [0,2].
#   part 0: 1/2; part 1: absent from both -> 1; part 2: predicted, not in gt -> 0.
#                                           shape mIoU = 1/2 = 9/18.
# Category mIoU = (13/18 + 9/18) / 2 = 11/18.
PRED = arrays([0, 1, 1, 1], [0, 2])
TRUTH = arrays([0, 0, 1, 1], [0, 0])


def test_mean_iou_by_hand_with_absent_parts():
    assert ev.mean_iou(PRED, TRUTH, 3) == pytest.approx(11 / 18)


def test_absent_from_both_counts_one_predicted_only_counts_zero():
    # one part only in the prediction: its IoU is 0; part 1 absent from both: 1.
    assert ev.per_part_iou(arrays([0, 0]), arrays([1, 1]), 3) == pytest.approx([0, 0, 1])
    assert ev.mean_iou(arrays([2, 2]), arrays([2, 2]), 3) == pytest.approx(1.0)


def test_per_part_iou_by_hand():
    # part 0: (1/2 + 1/2)/2; part 1: (2/3 + 1)/2 = 5/6; part 2: (1 + 0)/2.
    assert ev.per_part_iou(PRED, TRUTH, 3) == pytest.approx([0.5, 5 / 6, 0.5])


def test_mean_iou_rejects_mismatched_inputs():
    with pytest.raises(ValueError):
        ev.mean_iou(arrays([0, 1]), arrays([0]), 2)
    with pytest.raises(ValueError):
        ev.mean_iou([], [], 2)


# --- assign_labels ----------------------------------------------------------------------

# One shape: part 0 has 11 points, part 1 has 2. Branch 0 holds 8 points of part 0;
# branch 1 holds 3 points of part 0 and the 2 points of part 1.
#   vote (argmax per branch, 3 > 2): (0, 0) -> all 13 points predicted part 0:
#           part 0 IoU 11/13, part 1 IoU 0                  -> mIoU 11/26 ~ 0.423.
#   (0, 1): part 0 8/11, part 1 |∩| 2, |∪| 5 -> 2/5
#                                           -> mIoU (8/11 + 2/5)/2 = 31/55 ~ 0.564.
#   (1, 0): part 0 3/13, part 1 0; (1, 1): part 0 0, part 1 2/13: both worse.
VOTE_WRONG_BRANCH = arrays([0] * 8 + [1] * 5)
VOTE_WRONG_PART = arrays([0] * 8 + [0] * 3 + [1] * 2)


def test_vote_alone_is_wrong_on_the_hand_case():
    counts = ev.branch_part_counts(VOTE_WRONG_BRANCH, VOTE_WRONG_PART, 2, 2)
    assert list(ev.vote_mapping(counts)) == [0, 0]
    assert ev.mean_iou_of_mappings(np.array([[0, 0]]), counts)[0] == pytest.approx(11 / 26)
    assert ev.mean_iou(ev.apply_mapping(VOTE_WRONG_BRANCH, [0, 0]), VOTE_WRONG_PART, 2) \
        == pytest.approx(11 / 26)


@pytest.mark.parametrize("max_candidates, method",
                         [(ev.EXHAUSTIVE_MAX_CANDIDATES, "exhaustive"), (0, "vote+greedy")])
def test_search_fixes_the_vote(max_candidates, method):
    mapping, used_method = ev.assign_labels_with_method(
        VOTE_WRONG_BRANCH, VOTE_WRONG_PART, 2, 2, max_candidates=max_candidates)
    assert used_method == method
    assert list(mapping) == [0, 1]
    predicted = ev.apply_mapping(VOTE_WRONG_BRANCH, mapping)
    assert ev.mean_iou(predicted, VOTE_WRONG_PART, 2) == pytest.approx(31 / 55)


def test_permuted_perfect_segmentation_and_unused_branch():
    # branches 0 and 2 cover part 1, branch 1 covers part 0, branch 3 predicts nothing.
    branch = arrays([0, 0, 1, 2], [1, 2, 2])
    part = arrays([1, 1, 0, 1], [0, 1, 1])
    mapping = ev.assign_labels(branch, part, n_branches=4, n_parts=2)
    assert mapping.shape == (4,)
    assert list(mapping[:3]) == [1, 0, 1]
    assert mapping[3] == 0  # unused: its (empty) vote
    assert ev.mean_iou(ev.apply_mapping(branch, mapping), part, 2) == 1.0


def random_case(rng):
    n_branches, n_parts = int(rng.integers(1, 6)), int(rng.integers(1, 4))
    n_active = int(rng.integers(1, n_branches + 1))  # the other branches stay unused
    active = rng.choice(n_branches, size=n_active, replace=False)
    branch, part = [], []
    for _ in range(int(rng.integers(1, 4))):
        n_points = int(rng.integers(0, 12))
        branch.append(rng.choice(active, size=n_points).astype(np.int64))
        part.append(rng.integers(0, n_parts, size=n_points))
    return branch, part, n_branches, n_parts


def brute_force_best(branch, part, n_branches, n_parts):
    return max(ev.mean_iou(ev.apply_mapping(branch, np.array(m)), part, n_parts)
               for m in itertools.product(range(n_parts), repeat=n_branches))


def test_exhaustive_matches_brute_force_and_greedy_beats_vote():
    rng = np.random.default_rng(0)
    for _ in range(20):
        branch, part, n_branches, n_parts = random_case(rng)
        best = brute_force_best(branch, part, n_branches, n_parts)

        mapping, method = ev.assign_labels_with_method(branch, part, n_branches, n_parts)
        assert method == "exhaustive"
        assert ev.mean_iou(ev.apply_mapping(branch, mapping), part, n_parts) \
            == pytest.approx(best, abs=1e-12)

        greedy, method = ev.assign_labels_with_method(branch, part, n_branches, n_parts,
                                                      max_candidates=0)
        vote = ev.vote_mapping(ev.branch_part_counts(branch, part, n_branches, n_parts))
        greedy_score = ev.mean_iou(ev.apply_mapping(branch, greedy), part, n_parts)
        vote_score = ev.mean_iou(ev.apply_mapping(branch, vote), part, n_parts)
        assert method == ("exhaustive" if n_parts == 1 else "vote+greedy")
        assert vote_score - 1e-12 <= greedy_score <= best + 1e-12


def test_greedy_ends_where_no_single_change_helps():
    rng = np.random.default_rng(1)
    branch = [rng.integers(0, 6, size=40) for _ in range(3)]
    part = [rng.integers(0, 3, size=40) for _ in range(3)]
    mapping, method = ev.assign_labels_with_method(branch, part, 6, 3, max_candidates=0)
    assert method == "vote+greedy"
    score = ev.mean_iou(ev.apply_mapping(branch, mapping), part, 3)
    for i, j in itertools.product(range(6), range(3)):
        changed = mapping.copy()
        changed[i] = j
        assert ev.mean_iou(ev.apply_mapping(branch, changed), part, 3) <= score + 1e-12


def test_count_scores_equal_relabelled_mean_iou():
    rng = np.random.default_rng(2)
    branch = [rng.integers(0, 5, size=30) for _ in range(4)]
    part = [rng.integers(0, 3, size=30) for _ in range(4)]
    counts = ev.branch_part_counts(branch, part, 5, 3)
    mappings = rng.integers(0, 3, size=(10, 5))
    expected = [ev.mean_iou(ev.apply_mapping(branch, m), part, 3) for m in mappings]
    assert ev.mean_iou_of_mappings(mappings, counts) == pytest.approx(expected)


def test_method_switches_at_the_candidate_limit():
    branch = [np.arange(64) % 16]
    part = [np.arange(64) % 5]
    # 16 used branches, 5 parts: 5^16 = 1.5e11 candidates -> vote + greedy.
    assert ev.assign_labels_with_method(branch, part, 16, 5)[1] == "vote+greedy"
    # 8 used branches, 4 parts: 4^8 = 65,536 candidates -> exhaustive.
    branch, part = [np.arange(64) % 8], [np.arange(64) % 4]
    assert ev.assign_labels_with_method(branch, part, 8, 4)[1] == "exhaustive"


def test_out_of_range_labels_raise():
    with pytest.raises(ValueError):
        ev.assign_labels(arrays([0, 3]), arrays([0, 1]), n_branches=2, n_parts=2)
    with pytest.raises(ValueError):
        ev.assign_labels(arrays([0, 1]), arrays([0, 2]), n_branches=2, n_parts=2)


def test_exhaustive_search_is_exact_across_many_chunks(monkeypatch):
    # Tiny chunks split both the subset table and the candidate scan into many pieces.
    monkeypatch.setattr(ev, "CHUNK_CELLS", 8)
    rng = np.random.default_rng(3)
    for _ in range(5):
        branch = [rng.integers(0, 5, size=25) for _ in range(2)]
        part = [rng.integers(0, 3, size=25) for _ in range(2)]
        mapping, method = ev.assign_labels_with_method(branch, part, 5, 3)
        assert method == "exhaustive"
        assert ev.mean_iou(ev.apply_mapping(branch, mapping), part, 3) \
            == pytest.approx(brute_force_best(branch, part, 5, 3), abs=1e-12)


def test_exhaustive_search_finds_the_best_of_all_mappings_of_seven_branches():
    # 7 used branches split 3 + 4 (unequal halves), 4 parts: 16,384 mappings, all scored.
    rng = np.random.default_rng(4)
    for _ in range(3):
        counts = rng.integers(0, 20, (6, 7, 4)) * (rng.random((6, 7, 4)) < 0.4)
        mapping = ev._exhaustive_search(counts)
        every = ev._all_mappings(7, 4)  # (16384, 7)
        scores = ev.mean_iou_of_mappings(every, counts)
        assert ev.mean_iou_of_mappings(mapping[None], counts)[0] == pytest.approx(scores.max(), abs=1e-12)
