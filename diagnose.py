"""Why a score is what it is: where a trained model's co-segmentation goes wrong.

The paper's metric (Sec. 4.1, `evaluate.py`) is one number per category. This file splits
it the five ways that explained the toy runs of this project (EXPERIMENTS.md, "Reading it
honestly"), and reads one thing that needs no labels (6) and one that needs only the branch
-> part mapping (7):

1. **By structure.** The toy shapes carry a structure id (`chair/arms/4legs`,
   `lamp/arc/cone`, ...). A structure that scores far below the others points at the data
   (two parts that look alike, a part moved beyond what `A_i` can reach) or at a branch
   that means different parts in different shapes.
2. **Stray optional parts.** A part that some shapes lack (chair arms, table shelves): on
   the shapes without it, any point labelled with it makes that part's IoU 0 for the shape
   (the metric counts a part as 1 only when absent from both prediction and truth). This
   counts those shapes and points, says which true parts the stray points lie on, and
   reads the existence P_i of the part's branches there.

3. **Where the wrong points lie.** The confusion of true and predicted parts over all
   points, and for each wrongly labelled point its distance to the nearest point that truly
   carries the label it was given, in cells of the grid the run trained on: wrong points
   within a cell or two of that part are a boundary that bleeds (a part's branch reaching
   over its neighbour's edge), far ones are a branch that means another part there.

4. **Unclaimed points.** A labelled point where every O_i is below UNCLAIMED_BELOW lies
   where the network reconstructs no surface, and its argmax picks among near-zero values:
   often the branch of an absent optional part, whose G_i is high there and whose small
   P_i is still larger than the others' O_i. This counts them on the test shapes and, for
   comparison, on as many training shapes: if the training shapes have them too, the
   network is imprecise between the cell centres it is fitted at, not only on new shapes.

5. **Branches in another role.** Per structure group, the branches that mostly carry a
   part other than the one the branch -> part mapping gives them: a branch that is the
   shade in most lamps and the pole in arc lamps. The mapping is one part per branch for
   the whole category (Sec. 4.1), so such a branch loses all those points at once, however
   well the shape is reconstructed.

6. **A_i at its bound.** Every entry of A_i - [I | 0] comes out of a sigmoid and lies within
   a bound (encoder.RELEASE_AFFINE_BOUND: a scale of 0.5-1.5, a move of half the cube).
   Near the bound the sigmoid is flat, so the reconstruction can hardly pull that entry
   further: a part that would need to move or stretch further has to be drawn by another
   branch, or bent by D_i. This counts, on the shapes where P_i > 0.5, the entries within
   AT_BOUND of their bound, for the 3 x 3 part and the translation. It needs no labels.
   Widening the bound (`--affine-bound`, `--translation-bound`) did not free the 3 x 3
   entries: as many sat at a bound of 1 as at 0.5 (EXPERIMENTS.md, "What was tried",
   session 19).

7. **Template tops.** Each template G_i = sigmoid(g_i) levels off inside its part at a
   value of its own, below 1: the squared error of Eq. 2-3 pulls ever more weakly as the
   sigmoid saturates. In the chair runs these tops lie between 0.75 and 0.97, the seat's
   highest. Where two parts fill the same cells, the branch with the higher top explains
   them at less loss, and there the seat's branch takes the tops of the legs (section 3's
   confusion). This prints, per labelled part, the top of each of its branches: the highest
   G_i at the labelled points of the shapes where P_i > 0.5. It needs no labels but the
   mapping.

It also prints the mIoU when the argmax ignores the branches a shape's own P_i says are
absent (P_i < 0.5, the existence threshold of Sec. 4.3). That is NOT the paper's label
rule (Sec. 4.1 takes argmax_i O_i with O_i = P_i G_i), so no score in this project uses it;
it measures how much of the loss the stray parts cause.

    python diagnose.py --checkpoint RUN/checkpoint.pt [--depth 2] [--side-of PART] [--carriers]

`--side-of PART` splits the groups of 1 and 5 by the side of the shape that PART lies on
(-x or +x): `toy_data.py` mirrors half of the desk and arc lamps, and a branch in another
role on one side only is a part that `A_i` cannot carry to both. `--carriers` lists, per
group and part, the branches that draw it: two runs that reconstruct alike can split the
parts among their branches differently (one branch for every lamp shade, or one for the
shades at the top and others for the arc lamps' shades at the side).

Fed by: a run folder (`evaluate.load_run`), `evaluate.label_parts`, `metrics.py`.
Shape legend: S shapes, Q labelled points of one shape, N branches, K parts.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict

import numpy as np
import torch

from encoder import RELEASE_AFFINE_BOUND, identity_affine
from evaluate import LABEL_BATCH, PAPER_EXISTENCE_THRESHOLD, label_parts, load_run, segment_with_best
from metrics import branch_part_counts, mean_iou, per_shape_part_iou
from shapes import subset


# A branch that holds less than this share of a structure group's points there is not
# a role: such points are strays or a boundary that bleeds (sections 2 and 3), not a branch
# that means another part (`role_changes`).
ROLE_MIN_SHARE = 0.01

# `--carriers` lists, per structure group and part, the branches that carry at least this
# share of the part's points there: enough to name every branch that draws a real piece of
# the part (an arm of a lamp's pole is a few percent of it), few enough to leave out strays.
CARRIER_MIN_SHARE = 0.05

# max_i O_i(p) at or below this: no branch puts the point inside. 0.1 lies far below the 0.5
# that decides inside, so the argmax there compares values that all say "empty".
UNCLAIMED_BELOW = 0.1


# An entry of A_i - [I | 0] beyond this share of its bound is at the bound: there
# sigmoid(.) is above 0.95 or below 0.05, and its slope under a fifth of its slope at 0.5.
AT_BOUND = 0.9


def bound_shares(offset: np.ndarray, existence: np.ndarray, bounds: np.ndarray,
                 near: float = AT_BOUND) -> np.ndarray:
    """offset A_i - [I | 0] (S, N, 3, 4), existence P_i (S, N), bounds (3, 4) -> (N, 2): per
    branch, over the shapes where P_i > 0.5, the share of the 3 x 3 part's entries and of
    the translation's entries with |entry| > near * bound (nan where no shape has it)."""
    at = np.abs(offset) > near * bounds  # (S, N, 3, 4)
    shares = np.full((offset.shape[1], 2), np.nan)
    for i in range(offset.shape[1]):
        on = existence[:, i] > PAPER_EXISTENCE_THRESHOLD
        if on.any():
            shares[i] = at[on, i, :, :3].mean(), at[on, i, :, 3].mean()
    return shares


@torch.no_grad()
def affine_offsets(model, shapes) -> tuple[np.ndarray, np.ndarray]:
    """E's A_i - [I | 0] (S, N, 3, 4) and P_i (S, N) on `shapes`, in batches."""
    offsets, existence = [], []
    for start in range(0, len(shapes), LABEL_BATCH):
        code = model.encoder(shapes.voxels[start:start + LABEL_BATCH])
        offsets.append((code.affine - identity_affine()).numpy())
        existence.append(code.existence.numpy())
    return np.concatenate(offsets), np.concatenate(existence)


def unclaimed(model, shapes) -> np.ndarray:
    """(sum Q_s,) bool: the labelled points of `shapes` where max_i O_i(p) <= UNCLAIMED_BELOW."""
    _, _, best = segment_with_best(model, shapes)
    return np.concatenate(best) <= UNCLAIMED_BELOW


@torch.no_grad()
def template_tops(model, shapes) -> np.ndarray:
    """(N,) per branch, the highest G_i(p_hat_i) at the labelled points of the shapes where
    its P_i > 0.5 (nan where it exists on none), one shape at a time."""
    tops = np.full(model.n_branches, -np.inf)
    for s, points in enumerate(shapes.surface_points):
        out = model(shapes.voxels[s:s + 1], torch.as_tensor(np.asarray(points, np.float32))[None])
        here = out.existence[0].numpy() > PAPER_EXISTENCE_THRESHOLD  # (N,)
        G = out.template_occupancy[0].numpy()  # (N, Q)
        tops[here] = np.maximum(tops[here], G[here].max(axis=1))
    return np.where(np.isfinite(tops), tops, np.nan)


def structure_prefix(structure: str, depth: int | None = None) -> str:
    """A structure id cut to its first `depth` fields ("/"-separated; None = all of it)."""
    return "/".join(structure.split("/")[:depth])


def structure_groups(structures: list, depth: int | None = None) -> list:
    """The shapes of each structure id cut to its first `depth` fields ("/"-separated;
    None = all of it): [(structure, [shape indices])], sorted by structure."""
    groups = defaultdict(list)
    for s, structure in enumerate(structures):
        groups[structure_prefix(structure, depth)].append(s)
    return sorted(groups.items())


def sided_structures(structures: list, points: list, truth: list, part: int, part_name: str,
                     depth: int | None = None) -> list:
    """Each structure id cut to its first `depth` fields, then split by the side of the shape
    its part `part` lies on: "<id>/<part_name> at -x" or "at +x", by the sign of the part's
    mean first coordinate minus the shape's (x, the points' first coordinate, is the axis
    toy_data mirrors desk and arc lamps across), or "<id>/no <part_name>" on a shape that
    lacks it. The sign means something only where the part sits to one side."""
    sided = []
    for structure, p, t in zip(structures, points, truth):
        p, t = np.asarray(p), np.asarray(t)
        cut = structure_prefix(structure, depth)
        if not (t == part).any():
            sided.append(f"{cut}/no {part_name}")
            continue
        offset = p[t == part, 0].mean() - p[:, 0].mean()
        sided.append(f"{cut}/{part_name} at {'-' if offset < 0 else '+'}x")
    return sided


def by_structure(iou: np.ndarray, structures: list, depth: int | None = None) -> list:
    """Per structure group (`structure_groups`): the number of shapes and the mean IoU of
    each part, from per-shape IoUs (S, K). Returns [(structure, n_shapes, (K,) mean IoU)]."""
    return [(name, len(members), iou[members].mean(axis=0))
            for name, members in structure_groups(structures, depth)]


def group_counts(branch_of_point: list, truth: list, structures: list, n_branches: int,
                 n_parts: int, depth: int | None = None) -> list:
    """Per structure group (`structure_groups`): its points counted by branch and true part,
    c[i, j] = points of part j in branch i. Returns [(structure, (N, K) counts)]."""
    per_shape = branch_part_counts(branch_of_point, truth, n_branches, n_parts)  # (S, N, K)
    return [(name, per_shape[members].sum(axis=0))
            for name, members in structure_groups(structures, depth)]


def role_changes(branch_of_point: list, truth: list, structures: list, mapping: np.ndarray,
                 n_parts: int, depth: int | None = None, min_share: float = ROLE_MIN_SHARE) -> list:
    """The branches that, within a structure group, mostly carry a part other than the one
    the branch -> part mapping labels them with: the branch means one part in these shapes
    and another elsewhere. Only branches holding at least `min_share` of the group's points
    count. Returns [(structure, branch, labelled part, carried part, points of the carried
    part, points of the branch)], by structure then branch."""
    found = []
    for name, counts in group_counts(branch_of_point, truth, structures, len(mapping), n_parts, depth):
        held = counts.sum(axis=1)  # (N,)
        for i in np.flatnonzero(held >= min_share * counts.sum()):
            carried = int(counts[i].argmax())
            if carried != mapping[i]:
                found.append((name, int(i), int(mapping[i]), carried, int(counts[i, carried]),
                              int(held[i])))
    return found


def part_carriers(branch_of_point: list, truth: list, structures: list, n_branches: int,
                  n_parts: int, depth: int | None = None,
                  min_share: float = CARRIER_MIN_SHARE) -> list:
    """Who draws what: per structure group and true part, the branches that carry at least
    `min_share` of the part's points in the group, most first. Two runs with the same
    reconstruction can split a part among their branches differently, and this is where
    it shows. Returns [(structure, [(part, [(branch, points), ...]), ...])]."""
    found = []
    for name, counts in group_counts(branch_of_point, truth, structures, n_branches, n_parts, depth):
        parts = []
        for k in np.flatnonzero(counts.sum(axis=0)):
            least = min_share * counts[:, k].sum()
            order = np.argsort(-counts[:, k], kind="stable")
            parts.append((int(k), [(int(i), int(counts[i, k])) for i in order if counts[i, k] >= least]))
        found.append((name, parts))
    return found


def stray_points(predicted: list, truth: list, existence: np.ndarray, mapping: np.ndarray,
                 part: int) -> dict:
    """On the shapes whose ground truth lacks `part`: how many have points predicted as it,
    how many such points each, the true parts they lie on (counts, (K,)-indexed Counter),
    and the P_i of the part's branches on those shapes (min, max)."""
    branches = np.flatnonzero(mapping == part)  # the branches labelled `part`
    lacking, counts, on_parts, p = 0, [], Counter(), []
    for s, (pred, gt) in enumerate(zip(predicted, truth)):
        pred, gt = np.asarray(pred), np.asarray(gt)
        if (gt == part).any():
            continue
        lacking += 1
        stray = pred == part
        if stray.any():
            counts.append(int(stray.sum()))
            on_parts.update(gt[stray].tolist())
            p.extend(existence[s, branches].tolist())
    return {"shapes_lacking": lacking, "shapes_with_strays": len(counts), "counts": counts,
            "on_parts": on_parts, "existence": (min(p), max(p)) if p else None}


def optional_parts(truth: list, n_parts: int) -> list[int]:
    """The parts that at least one shape lacks."""
    return [j for j in range(n_parts) if any(not (np.asarray(gt) == j).any() for gt in truth)]


def confusion(predicted: list, truth: list, n_parts: int) -> np.ndarray:
    """Point counts (K, K): row = the true part, column = the predicted part."""
    counts = np.zeros((n_parts, n_parts), np.int64)
    for pred, gt in zip(predicted, truth):
        np.add.at(counts, (np.asarray(gt), np.asarray(pred)), 1)
    return counts


def wrong_point_distances(predicted: list, truth: list, points: list) -> np.ndarray:
    """For every wrongly labelled point: the distance to the nearest point of the same shape
    whose true part is the predicted one (inf if the shape lacks that part). (W,)"""
    found = []
    for pred, gt, xyz in zip(predicted, truth, points):
        pred, gt, xyz = np.asarray(pred), np.asarray(gt), np.asarray(xyz, np.float64)
        wrong = pred != gt
        for j in np.unique(pred[wrong]):
            here = xyz[wrong & (pred == j)]  # wrong points labelled j, (W_j, 3)
            carriers = xyz[gt == j]  # points truly of part j, (Q_j, 3)
            if len(carriers) == 0:
                found.append(np.full(len(here), np.inf))
                continue
            d2 = ((here[:, None, :] - carriers[None, :, :]) ** 2).sum(-1)  # (W_j, Q_j)
            found.append(np.sqrt(d2.min(axis=1)))
    return np.concatenate(found) if found else np.zeros(0)


def print_wrong_points(labels, test, resolution: int) -> None:
    """`resolution`: the grid the run trained on (its sample_resolution); distances in its cells."""
    names, truth = test.part_names, test.surface_labels
    counts = confusion(labels.predicted, truth, len(names))
    n_wrong, n_all = counts.sum() - np.trace(counts), counts.sum()
    print(f"wrong points: {n_wrong} of {n_all} ({n_wrong / n_all:.1%}); "
          "confusion (rows: true part, columns: predicted part):")
    print("  " + " " * 8 + "".join(f"{n:>9s}" for n in names))
    for name, row in zip(names, counts):
        print(f"  {name:8s}" + "".join(f"{c:9d}" for c in row))
    d = wrong_point_distances(labels.predicted, truth, test.surface_points)
    near = d[np.isfinite(d)] * resolution  # in cells of the training grid (side 1 / resolution)
    if len(near):
        print(f"  distance of a wrong point to its predicted part (in cells of 1/{resolution}): "
              f"median {np.median(near):.2f}; within 1 cell {(near <= 1).mean():.0%}, "
              f"within 2 cells {(near <= 2).mean():.0%}; "
              f"{len(d) - len(near)} on shapes that lack the predicted part")


def print_unclaimed(model, labels, test, train) -> None:
    """Section 4 of the docstring; `train` may be None or lack surface points (then skipped)."""
    here = unclaimed(model, test)
    wrong = np.concatenate(labels.predicted) != np.concatenate(test.surface_labels)
    line = (f"unclaimed points (every O_i <= {UNCLAIMED_BELOW}): {here.sum()} of {len(here)} "
            f"({here.mean():.1%}), {(here & wrong).sum()} of the {wrong.sum()} wrong points")
    if train is not None and train.surface_points is not None:
        seen = unclaimed(model, subset(train, range(min(len(test), len(train)))))
        line += f"; on {min(len(test), len(train))} training shapes {seen.mean():.1%}"
    print(line)


def print_role_changes(labels, test, structures: list, depth: int | None) -> None:
    """Section 5 of the docstring, grouped as the by-structure lines are."""
    names = test.part_names
    found = role_changes(labels.branch_of_point, test.surface_labels, structures,
                         labels.mapping, len(names), depth)
    print(f"branches in another role (holding >= {ROLE_MIN_SHARE:.0%} of a group's points, "
          f"mostly of a part other than their label):" + ("" if found else " none"))
    for name, i, labelled, carried, n_carried, n_held in found:
        print(f"  {name:28s} branch {i} (labelled {names[labelled]}) carries "
              f"{names[carried]} {n_carried} of its {n_held} points")


def print_carriers(labels, test, structures: list, depth: int | None) -> None:
    """`--carriers`: `part_carriers`, one line per structure group."""
    names = test.part_names
    print(f"which branches carry each part (per group, the branches with >= "
          f"{CARRIER_MIN_SHARE:.0%} of the part's points there):")
    for name, parts in part_carriers(labels.branch_of_point, test.surface_labels, structures,
                                     len(labels.mapping), len(names), depth):
        print(f"  {name:28s} " + "; ".join(
            f"{names[k]}: " + ", ".join(f"{i} ({n})" for i, n in carriers) for k, carriers in parts))


def print_bound_shares(model, test) -> None:
    """Section 6 of the docstring: all branches together, then the branch with the most
    entries at the bound."""
    offset, existence = affine_offsets(model, test)
    bounds = (model.encoder.offset_scale * RELEASE_AFFINE_BOUND).numpy()  # (3, 4)
    shares = bound_shares(offset, existence, bounds)
    on = existence > PAPER_EXISTENCE_THRESHOLD  # (S, N)
    if not on.any():
        print(f"A_i at its bound: no branch has P_i > {PAPER_EXISTENCE_THRESHOLD} on any shape")
        return
    weights = on.sum(axis=0)  # shapes per branch
    used = weights > 0
    linear, moved = (np.average(shares[used, k], weights=weights[used]) for k in (0, 1))
    # the branch with the most entries at the bound (share of its 12 times its shapes)
    worst = int(np.argmax(np.nan_to_num(shares @ np.array([9.0, 3.0])) * weights))
    print(f"A_i at its bound (entries of A_i - [I | 0] beyond {AT_BOUND:.0%} of their bound "
          f"{bounds[0, 0]:g} / {bounds[0, 3]:g}, on the shapes where P_i > "
          f"{PAPER_EXISTENCE_THRESHOLD}): 3x3 part {linear:.0%}, translation {moved:.0%}; most: "
          f"branch {worst} ({shares[worst, 0]:.0%}, {shares[worst, 1]:.0%} on {weights[worst]} shapes)")


def print_template_tops(model, labels, test) -> None:
    """Section 7 of the docstring: per labelled part, its branches' tops, highest first."""
    tops = template_tops(model, test)
    parts = []
    for k, name in enumerate(test.part_names):
        mine = [i for i in np.argsort(-np.nan_to_num(tops, nan=-1.0)) if labels.mapping[i] == k
                and np.isfinite(tops[i])]
        if mine:
            parts.append(f"{name} " + ", ".join(f"{tops[i]:.3f} (branch {i})" for i in mine))
    print(f"template tops (the highest G_i at the labelled points, on the shapes where P_i > "
          f"{PAPER_EXISTENCE_THRESHOLD}): " + ("; ".join(parts) if parts else "no branch exists"))


def print_diagnosis(model, test, depth: int | None, resolution: int, train=None,
                    side_of: str | None = None, carriers: bool = False) -> None:
    """Every section of the docstring; with `side_of` (a part name) the structure groups of
    sections 1 and 5 are split by the side that part lies on (`sided_structures`), and with
    `carriers` each group's branches per part follow section 5 (`part_carriers`)."""
    names, truth = test.part_names, test.surface_labels
    labels = label_parts(model, test)
    iou = per_shape_part_iou(labels.predicted, truth, len(names))  # (S, K)
    print(f"test mIoU (the paper's rule): {iou.mean():.4f} on {len(test)} shapes")
    if test.structures is not None:
        structures = test.structures
        if side_of is not None:
            structures = sided_structures(structures, test.surface_points, truth,
                                          names.index(side_of), side_of, depth)
            depth = None  # already cut
        print("by structure (shapes, mIoU, per part):")
        for name, n, part_iou in by_structure(iou, structures, depth):
            parts = ", ".join(f"{p} {v:.3f}" for p, v in zip(names, part_iou))
            print(f"  {name:28s} {n:4d}  {part_iou.mean():.3f}   {parts}")
        print_role_changes(labels, test, structures, depth)
        if carriers:
            print_carriers(labels, test, structures, depth)
    for j in optional_parts(truth, len(names)):
        found = stray_points(labels.predicted, truth, labels.existence, labels.mapping, j)
        print(f"optional part {names[j]!r}: {found['shapes_with_strays']} of the "
              f"{found['shapes_lacking']} shapes without it have points labelled {names[j]!r}",
              end="")
        if found["counts"]:
            where = ", ".join(f"{names[k]} {c}" for k, c in found["on_parts"].most_common())
            low, high = found["existence"]
            print(f" ({min(found['counts'])} to {max(found['counts'])} points each; they lie "
                  f"on: {where}); P_i of its branches there: {low:.2f} to {high:.2f}")
        else:
            print()
    print_wrong_points(labels, test, resolution)
    print_unclaimed(model, labels, test, train)
    print_bound_shares(model, test)
    print_template_tops(model, labels, test)
    gated = label_parts(model, test, existence_gate=PAPER_EXISTENCE_THRESHOLD)
    print(f"mIoU if the argmax ignored branches with P_i < {PAPER_EXISTENCE_THRESHOLD} "
          f"(a diagnostic, not the paper's rule): "
          f"{mean_iou(gated.predicted, truth, len(names)):.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Where a trained DAE-Net's segmentation goes wrong.")
    ap.add_argument("--checkpoint", required=True, help="RUN/checkpoint.pt written by trainer.py")
    ap.add_argument("--data", default=None, help="a BAE-Net HDF5 test file (default: the run's)")
    ap.add_argument("--depth", type=int, default=None,
                    help="group structure ids by their first DEPTH fields (default: all)")
    ap.add_argument("--side-of", default=None, metavar="PART",
                    help="split the structure groups by the side (-x or +x) this part lies on")
    ap.add_argument("--carriers", action="store_true",
                    help="also list, per structure group and part, the branches that carry it")
    args = ap.parse_args(argv)
    try:
        model, cfg, _, train, test = load_run(args.checkpoint, data=args.data)
        if test is None or test.surface_labels is None:
            raise ValueError("the run has no labelled test shapes to diagnose")
        if args.side_of is not None and args.side_of not in test.part_names:
            raise ValueError(f"--side-of {args.side_of}: not a part of these shapes "
                             f"(they have {', '.join(test.part_names)})")
    except (FileNotFoundError, ValueError, ImportError) as e:
        print(f"diagnose.py: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print_diagnosis(model, test, args.depth, cfg.sample_resolution, train, args.side_of,
                    args.carriers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
