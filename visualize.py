"""Figures of a trained DAE-Net, drawn the way the paper draws them.

- `templates_figure`: the part templates G_i in their canonical frames (teaser Figure 1 (a):
  "The network learns a set of part templates shared by all shapes in the collection").
- `assembly_figure`: one shape's parts after the affine transform A_i alone and after the
  deformation D_i as well (teaser (b) "assembles them via affine transforms" and (c) "Each
  transformed part is further refined through constrained deformation").
- `segmentation_grid`: ground truth, the predicted branch of every labelled surface point
  (label(p) = argmax_i O_i(p), Sec. 4.1) and the reconstruction O_max > 0.5 coloured the same
  way, for several shapes (Figure 3: "same color indicates the parts are from the same branch
  of the network, thus are considered to be corresponded").
- `clusters_figure`: the groups of equal binarised existence vectors [P_i > 0.5] (Sec. 4.3,
  Figure 10 "Shape clustering using the part existence score").
- `training_curves`: the era-by-era record of `trainer.py` (Sec. 3.3: eras, revive, keep or
  revert).
- `draw_all`: all of the above, and a few segmented PLY meshes (`meshes.write_mesh_ply`).

Colour is the point of co-segmentation: branch i has the colour BRANCH_COLOURS[i] (from
`meshes.py`, which colours the PLY files the same way) in every figure and mesh, so one
colour across shapes means one corresponded part.

Fed by: `meshes.py` (grids, marching-cubes surfaces, existence rates, palettes, PLY),
`branches.DAENet` (G_i), `evaluate.segment` / `evaluate.cluster_shapes`, a
`shapes.ShapeSet` and `trainer.py`'s history. Consumed by: `trainer.py` (end of a run) and
`evaluate.py --figures`, through `draw_all`.

Coordinates: world points p in [-0.5, 0.5]^3, columns x, y, z, with y UP; grids are indexed
[x, y, z]. Every 3D plot puts y on the vertical axis, with one camera for all plots.
Shape legend: B shapes, N branches, G grid cells per side, Q points, V vertices, F faces.
"""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import torch
from matplotlib.collections import PathCollection
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from meshes import (PART_COLOURS, TEMPLATE_HALF, TEMPLATE_RESOLUTION, WORLD_HALF, Mesh,
                    branch_rgb, evaluating, existence_rates, grid_points, mean_latents, merge,
                    parts_after, reconstructions, surface, write_mesh_ply)
from shapes import subset

# --- Constants --------------------------------------------------------------------------

# A branch is alive when its mean existence over the training shapes reaches 10%
# (Sec. 3.3: "lower than a threshold (10%), the branch is considered 'dead'";
# config.TrainConfig.dead_threshold; tests/test_visualize.py checks that the two agree).
DEAD_THRESHOLD = 0.1

VIEW = dict(elev=20, azim=35, vertical_axis="y")  # y up; a chair (back at -z) from the front right
LIGHT = np.array([0.4, 0.8, 0.6]) / np.linalg.norm([0.4, 0.8, 0.6])  # from above and front
AMBIENT = 0.35  # the darkest a face gets when it is turned away from the light
POINT_SIZE = 5  # scatter marker area for surface points (1024 per shape)
PANEL_INCHES = 2.6  # side of one 3D panel
PANEL_ZOOM = 1.2  # matplotlib leaves a wide margin round a 3D box (hidden); more zoom cuts shapes
DPI = 110


# --- Drawing helpers ----------------------------------------------------------------------


def new_axes(fig, where, half: float = WORLD_HALF, title: str = ""):
    """A 3D panel at `where` (a grid-spec cell) with equal axes over [-half, half]^3, y up,
    the common camera."""
    ax = fig.add_subplot(where, projection="3d")
    ax.view_init(**VIEW)
    for set_lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        set_lim(-half, half)
    ax.set_box_aspect((1, 1, 1), zoom=PANEL_ZOOM)  # equal axes: a unit is as long on x, y and z
    ax.set_axis_off()
    ax.set_title(title, fontsize=8)
    return ax


def shaded(mesh: Mesh, rgb: np.ndarray) -> np.ndarray:
    """Face colours (F, 3) times a two-sided Lambert term, so a flat colour still shows depth."""
    tri = mesh.vertices[mesh.faces]  # (F, 3 corners, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    light = AMBIENT + (1 - AMBIENT) * np.abs(normal @ LIGHT)  # (F,)
    return rgb * light[:, None]


def draw_mesh(ax, mesh: Mesh, rgb: np.ndarray | None = None) -> np.ndarray:
    """Draw a mesh with face colours rgb (F, 3) (default: its face branches' colours).
    Returns the unshaded face colours drawn."""
    rgb = branch_rgb(mesh.face_branch) if rgb is None else rgb
    if len(mesh.faces):
        ax.add_collection3d(Poly3DCollection(mesh.vertices[mesh.faces],
                                             facecolors=shaded(mesh, rgb), linewidths=0,
                                             antialiased=False))  # no seams between faces
    return rgb


def draw_points(ax, points: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Scatter points (Q, 3) in colours rgb (Q, 3); returns the colours the artist holds (Q, 4)."""
    artist = ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=rgb, s=POINT_SIZE,
                        depthshade=False, linewidths=0)
    # the colours in the order of `points`: Path3DCollection.get_facecolor returns them in
    # depth order (and, before the first draw, without the last point)
    return PathCollection.get_facecolor(artist).copy()


def new_figure(figsize) -> Figure:
    """A Figure outside pyplot: saved by the Agg canvas, no display and no global state."""
    return Figure(figsize=figsize)


def save(fig: Figure, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=DPI)  # a .png through matplotlib's Agg renderer
    return path


def varied_shapes(shapes, n: int) -> list:
    """n shape indices, one per known structure first (so the figure shows the variety)."""
    n = min(n, len(shapes))
    if shapes.structures is None:
        return list(range(n))
    first = {}
    for s, structure in enumerate(shapes.structures):
        first.setdefault(structure, s)
    chosen = sorted(first.values())[:n]
    return sorted(chosen + [s for s in range(len(shapes)) if s not in chosen][:n - len(chosen)])


def legend(fig, colours: np.ndarray, names: list, where: str, title: str) -> None:
    handles = [Patch(color=c, label=n) for c, n in zip(colours, names)]
    if not handles:  # e.g. an untrained model reconstructs no part
        return
    fig.legend(handles=handles, loc=where, ncol=len(handles), fontsize=7, title=title,
               title_fontsize=7, frameon=False)


# --- Figures ------------------------------------------------------------------------------


def segmentation_grid(model, shapes, path: str, n_shapes: int = 6,
                      indices: list | None = None) -> dict:
    """Figure 3's layout: per shape (columns) the ground-truth parts, the predicted branch
    argmax_i O_i(p) of each labelled surface point, and the reconstruction O_max > 0.5
    coloured by branch. Returns what was drawn: indices, and per shape the colours held by
    the artists (truth (Q, 4), branch (Q, 4), mesh faces (F, 3) before shading) and meshes."""
    from evaluate import segment  # late import: evaluate.py may import this file

    indices = varied_shapes(shapes, n_shapes) if indices is None else list(indices)
    shown = subset(shapes, indices)
    branch_of_point, _ = segment(model, shown)  # label(p) = argmax_i O_i(p), Sec. 4.1
    meshes = reconstructions(model, shown.voxels)
    cols = len(indices)
    fig = new_figure(figsize=(PANEL_INCHES * cols, PANEL_INCHES * 3 + 0.8))
    cell = fig.add_gridspec(3, cols, left=0.02, right=1, bottom=0.08, top=0.9, wspace=0,
                            hspace=0.08)
    drawn = {"indices": indices, "truth_colours": [], "branch_colours": [], "face_colours": [],
             "meshes": meshes}
    for c, s in enumerate(indices):
        points = shown.surface_points[c]
        truth = UNLABELLED_RGB[None].repeat(len(points), 0) if shown.surface_labels is None \
            else PART_COLOURS[shown.surface_labels[c]]
        ax = new_axes(fig, cell[0, c], title=shown.names[c])
        drawn["truth_colours"].append(draw_points(ax, points, truth))
        ax = new_axes(fig, cell[1, c])
        drawn["branch_colours"].append(draw_points(ax, points, branch_rgb(branch_of_point[c])))
        ax = new_axes(fig, cell[2, c])
        drawn["face_colours"].append(draw_mesh(ax, meshes[c]))
    if shapes.part_names is not None:
        legend(fig, PART_COLOURS, shapes.part_names, "upper center", "ground-truth parts")
    used = sorted(set(np.concatenate(branch_of_point).tolist()))
    legend(fig, branch_rgb(used), [f"branch {i}" for i in used], "lower center", "branches")
    for row, label in enumerate(["ground truth", "branch argmax$_i$ $O_i(p)$",
                                 "reconstruction $O_{max} > 0.5$"]):
        box = cell[row, 0].get_position(fig)
        fig.text(0.01, (box.y0 + box.y1) / 2, label, rotation=90, va="center", fontsize=8)
    save(fig, path)
    return drawn


def templates_figure(model, train_shapes, path: str, existence_rate=None,
                     dead_threshold: float = DEAD_THRESHOLD) -> dict:
    """Teaser (a): the surface G_i = 0.5 of every alive template in its canonical frame.

    A branch is alive when its existence rate E_V P_i^V over the training shapes (computed
    here unless given, (N,)) is at least dead_threshold. Returns {branch: Mesh} of the drawn.
    """
    rate = existence_rates(model, train_shapes) if existence_rate is None else existence_rate
    rate = np.asarray(rate, np.float64)
    alive = [i for i in range(model.n_branches) if rate[i] >= dead_threshold]
    # the ablation's base model has no shared template: draw G_i(p, Z_i) at the mean Z_i
    latent = mean_latents(model, train_shapes) if model.branches.use_template_latent else None
    with evaluating(model):
        grid = grid_points(TEMPLATE_HALF, TEMPLATE_RESOLUTION)
        G = model.query_templates(grid.to(next(model.parameters()).device), latent)  # (N, G^3)
    side = TEMPLATE_RESOLUTION
    meshes = {i: surface(G[i].view(side, side, side).cpu().numpy(), TEMPLATE_HALF, branch=i)
              for i in alive}
    # one zoom for all templates, so their sizes compare
    extent = max([np.abs(m.vertices).max() for m in meshes.values() if len(m.vertices)] + [0.1])
    cols = max(1, min(len(alive), 4))
    rows = max(1, -(-len(alive) // cols))
    fig = new_figure(figsize=(PANEL_INCHES * cols, PANEL_INCHES * rows + 0.5))
    cell = fig.add_gridspec(rows, cols)
    for k, i in enumerate(alive):
        reach = np.abs(meshes[i].vertices).max() if len(meshes[i].vertices) else 0.0
        cut = " (cut by the box)" if reach > TEMPLATE_HALF - 2 / side else ""
        ax = new_axes(fig, cell[k // cols, k % cols], half=1.05 * extent,
                      title=f"$G_{{{i}}}$, existence rate {rate[i]:.2f}{cut}")
        draw_mesh(ax, meshes[i])
    dead = [i for i in range(model.n_branches) if i not in alive]
    fig.suptitle("part templates in their canonical frames"
                 + (f" (dead, not drawn: {dead})" if dead else "")
                 + ("" if alive else ": no branch is alive"), fontsize=9)
    save(fig, path)
    return meshes


def assembly_figure(model, voxels: torch.Tensor, path: str) -> dict:
    """Teaser (b)-(c) for one shape V (R, R, R): its parts placed by A_i alone,
    P_i G_i(A_i p'), and after D_i, O_i = P_i G_i(A_i p' + D_i(A_i p', Z_i)).
    Returns {"affine": [Mesh per branch], "deformed": [Mesh per branch], "offset": (N,)}."""
    affine, _ = parts_after(model, voxels, deform=False)
    deformed, offset = parts_after(model, voxels, deform=model.use_deform)
    fig = new_figure(figsize=(PANEL_INCHES * 3, PANEL_INCHES + 0.8))
    cell = fig.add_gridspec(1, 3, left=0, right=1, bottom=0.14, top=0.9, wspace=0)
    target = surface(voxels.cpu().numpy(), WORLD_HALF)
    grey = np.full((len(target.faces), 3), 0.7)
    draw_mesh(new_axes(fig, cell[0, 0], title="input V"), target, grey)
    draw_mesh(new_axes(fig, cell[0, 1], title="(b) affine only: $P_i G_i(A_i p')$"),
              merge(affine))
    draw_mesh(new_axes(fig, cell[0, 2], title="(c) deformed: $P_i G_i(A_i p' + D_i)$"),
              merge(deformed))
    used = [i for i, m in enumerate(deformed) if len(m.faces) or len(affine[i].faces)]
    legend(fig, branch_rgb(used), [f"{i}: |dp| {offset[i]:.3f}" for i in used], "lower center",
           "branch i: mean |dp_i| on its deformed surface")
    save(fig, path)
    return {"affine": affine, "deformed": deformed, "offset": offset}


LOSS_NAMES = ("recon_sum", "recon_max", "deform")  # positive terms, drawn on a log scale


def training_curves(history: list, path: str) -> dict:
    """The era record of trainer.py: losses, reconstruction IoU and alive branches per step,
    era ends as vertical lines, reverted eras shaded, revived branch ids at each era start.
    Returns the marks as read back from the figure: era_lines (steps), reverted (era ids),
    reverted_spans ((start, end) steps), revive_texts ((step, text))."""
    fig = new_figure(figsize=(7, 8))
    axes = fig.subplots(4, 1, sharex=True)
    steps = [r["step"] for r in history]
    starts = [0] + steps[:-1]
    for name in LOSS_NAMES:
        values = [max(r["losses"][name], 1e-12) for r in history]  # log scale needs > 0
        axes[0].plot(steps, values, "o-", ms=3, label=name)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("loss terms")
    for name in ("loss", "sparse"):  # L_sparse can be negative: linear scale
        axes[1].plot(steps, [r["losses"][name] for r in history], "o-", ms=3, label=name)
    axes[1].set_ylabel("total, sparse")
    axes[2].plot(steps, [r["iou"] for r in history], "o-", ms=3, label="era IoU")
    axes[2].plot(steps, [r["kept_iou"] for r in history], "k--", lw=1, label="kept IoU")
    axes[2].set_ylabel("recon. IoU")
    axes[3].step(steps, [r["alive"] for r in history], "o-", where="post", ms=3)
    n_branches = max([len(r["existence_rate"]) for r in history] + [1])
    axes[3].set_ylim(0, n_branches + 0.5)
    axes[3].set_ylabel("alive branches")
    axes[3].set_xlabel("step")
    # Undone: a reverted era, and an era judged "grace" whose grace era was reverted or never
    # ran (the history ends on it: the budget stopped the run first, and trainer.Trainer.fit
    # ended it on the kept weights).
    after = [r["decision"] for r in history[1:]] + ["revert"]
    undone = [r["decision"] == "revert" or (r["decision"] == "grace" and nxt == "revert")
              for r, nxt in zip(history, after)]
    for r, start, reverted in zip(history, starts, undone):
        for ax in axes:
            ax.axvline(r["step"], color="0.8", lw=0.8, zorder=0, gid="era end")
            if reverted:
                ax.axvspan(start, r["step"], color="tab:red", alpha=0.12, lw=0, zorder=0,
                           gid="reverted")
        if r["revived"]:  # at the foot of the alive panel (alive counts sit near the top)
            every = len(r["revived"]) == len(r["ages"])
            ids = "all" if every else ",".join(map(str, r["revived"]))
            axes[3].text(start, 0.04, " revive " + ids, rotation=90, fontsize=6, ha="left",
                         va="bottom", transform=axes[3].get_xaxis_transform(), gid="revive")
    for ax in axes[:3]:
        ax.legend(fontsize=7, loc="best")
    axes[3].yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[3].set_xlim(0, 1.02 * max(steps + [1]))  # from step 0, where the first revive is
    axes[0].set_title("training: grey lines end eras, red spans are reverted eras", fontsize=9)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.07, top=0.95, hspace=0.12)
    marks = {"era_lines": [a.get_xdata()[0] for a in axes[3].lines if a.get_gid() == "era end"],
             "reverted_spans": [(a.get_x(), a.get_x() + a.get_width()) for a in axes[3].patches
                                if a.get_gid() == "reverted"],
             "revive_texts": [(a.get_position()[0], a.get_text()) for a in axes[3].texts
                              if a.get_gid() == "revive"]}
    marks["reverted"] = [r["era"] for r, start in zip(history, starts)
                         if (start, r["step"]) in marks["reverted_spans"]]
    save(fig, path)
    return marks


def clusters_figure(model, shapes, path: str, max_groups: int = 6, members: int = 4) -> list:
    """Figure 10: the shapes grouped by their binarised existence [P_i > 0.5] (Sec. 4.3), one
    row per group (largest first) with its size and code and a few members segmented.
    Returns [{"code", "size", "members"}] of the rows drawn."""
    from evaluate import cluster_shapes, segment

    branch_of_point, existence = segment(model, shapes)  # existence P_i, (S, N)
    groups = cluster_shapes(existence)[:max_groups]
    rows, cols = max(1, len(groups)), members + 1
    fig = new_figure(figsize=(PANEL_INCHES * 0.8 * (cols - 0.2), PANEL_INCHES * 0.8 * rows))
    cell = fig.add_gridspec(rows, cols, width_ratios=[0.8] + [1] * members, left=0.02, right=1,
                            bottom=0, top=0.95, wspace=0, hspace=0.1)
    drawn = []
    for g, group in enumerate(groups):
        parts = [i for i, bit in enumerate(group.code) if bit]
        ax = fig.add_subplot(cell[g, 0])
        ax.set_axis_off()
        text = (f"group {g}: {len(group.members)} shapes\ncode {''.join(map(str, group.code))}"
                f"\nparts {','.join(map(str, parts))}")
        ax.text(0.0, 0.5, text, fontsize=7, va="center", transform=ax.transAxes)
        for k, s in enumerate(group.members[:members]):
            ax = new_axes(fig, cell[g, k + 1], title=shapes.names[s])
            draw_points(ax, shapes.surface_points[s], branch_rgb(branch_of_point[s]))
        drawn.append({"code": group.code, "size": len(group.members),
                      "members": group.members[:members]})
    save(fig, path)
    return drawn


UNLABELLED_RGB = np.array([0.6, 0.6, 0.6])  # points of shapes that carry no part labels


def with_surface_points(shapes):
    """Shapes without labelled points (e.g. a user's own collection) get the centres of their
    surface voxels instead (occupied cells with an empty 6-neighbour), unlabelled, so the
    figures can still colour points by branch."""
    if shapes.surface_points is not None:
        return shapes
    R = shapes.voxels.shape[-1]
    occupied = shapes.voxels.numpy() > 0.5  # (S, R, R, R)
    padded = np.pad(occupied, ((0, 0), (1, 1), (1, 1), (1, 1)))
    inner = np.ones_like(occupied)
    for axis in (1, 2, 3):
        for step in (-1, 1):
            inner &= np.roll(padded, step, axis=axis)[:, 1:-1, 1:-1, 1:-1]
    points = [((np.argwhere(o & ~i) + 0.5) / R - 0.5).astype(np.float32)
              for o, i in zip(occupied, inner)]
    return replace(shapes, surface_points=points)


SHAPES_SHOWN = 6  # columns of the segmentation figure: few enough to mesh in a few seconds
N_MESHES = 3  # segmented PLY meshes written by draw_all, of the shapes in the first columns


def draw_all(model, train_shapes, test_shapes, history: list, out_dir: str,
             existence_rate=None) -> list:
    """Every figure above into out_dir, and a few segmented PLY meshes into out_dir/meshes.
    existence_rate (N,): the training-set rates if already known (else computed)."""
    os.makedirs(os.path.join(out_dir, "meshes"), exist_ok=True)
    join = lambda name: os.path.join(out_dir, name)
    test_shapes = with_surface_points(test_shapes)
    shown = varied_shapes(test_shapes, SHAPES_SHOWN)
    drawn = segmentation_grid(model, test_shapes, join("segmentation.png"), indices=shown)
    templates_figure(model, train_shapes, join("templates.png"), existence_rate)
    assembly_figure(model, test_shapes.voxels[shown[0]], join("assembly.png"))
    training_curves(history or [], join("curves.png"))
    clusters_figure(model, test_shapes, join("clusters.png"))
    paths = [join(n) for n in ("segmentation.png", "templates.png", "assembly.png",
                               "curves.png", "clusters.png")]
    for s, mesh in zip(shown[:N_MESHES], drawn["meshes"]):  # the meshes drawn in Figure 3's row
        paths.append(join(os.path.join("meshes", f"{test_shapes.names[s]}.ply")))
        write_mesh_ply(mesh, paths[-1])
    return paths
