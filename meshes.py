"""Surfaces of what the network learned (paper Section 3.1 and the teaser, Figure 1), as
triangle meshes, and PLY files of them.

- `reconstructions`: the surface O_max = 0.5 of each shape, O_max(p) = max_i O_i(p)
  (Sec. 3.1), each vertex and face in the branch of largest O_i there (label(p) =
  argmax_i O_i(p), Sec. 4.1).
- the templates G_i = 0.5 in their canonical frame (teaser Figure 1 (a)): `surface` of G_i
  on `grid_points(TEMPLATE_HALF, TEMPLATE_RESOLUTION)`.
- `parts_after`: one shape's parts O_i = 0.5 after the affine transform A_i alone, or after
  the deformation D_i as well (Sec. 3.1; teaser (b) and (c)).
- `export_ply` / `read_ply`, `write_mesh_ply` / `segmentation_ply`: a mesh as a PLY file with
  one colour per vertex, ASCII or binary, readable by MeshLab and Blender.

Colour is the point of co-segmentation: branch i has the colour BRANCH_COLOURS[i] in every
figure and mesh, so one colour across shapes means one corresponded part. The palettes live
here, where the PLY colours need them; `visualize.py` draws with the same ones.

Fed by: `branches.DAENet` (O_i, G_i, A_i, D_i; its `encoder` gives `EncoderOutput`). Consumed
by: `visualize.py` (every 3D panel, and the PLY meshes written by `draw_all`).

Coordinates: world points p in [-0.5, 0.5]^3, columns x, y, z, with y UP; grids are indexed
[x, y, z]. Shape legend: B shapes, N branches, G grid cells per side, Q points, V vertices,
F faces.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import matplotlib
import numpy as np
import torch
from skimage.measure import marching_cubes

from encoder import EncoderOutput

# --- Constants --------------------------------------------------------------------------

# One colour per branch index, the same in every figure. tab20's saturated members first,
# then their light partners, so N <= 10 branches get ten clearly different hues.
_TAB20 = np.array(matplotlib.colormaps["tab20"].colors)  # (20, 3) in [0, 1]
BRANCH_COLOURS = np.concatenate([_TAB20[0::2], _TAB20[1::2]])  # (20, 3) RGB in [0, 1]
# Ground-truth part labels get another palette: a part label is not a branch id.
PART_COLOURS = np.array(matplotlib.colormaps["Set2"].colors)  # (8, 3)

OCCUPIED = 0.5  # inside where an occupancy exceeds 0.5 (trainer.OCCUPIED, Sec. 3.3's IoU)

WORLD_HALF = 0.5  # shapes live in [-0.5, 0.5]^3 (shapes.py, BAE-Net's normalisation)
# Reconstructions are marched on a 32^3 grid over the world cube: twice the 16^3 voxels a
# CPU run trains on, and 8 shapes of it mesh and render in a few seconds.
GRID_RESOLUTION = 32
# Templates live in their own canonical frame, which A_i maps the shape into; on a trained
# toy chair (8 eras) every G_i > 0.5 region lies inside [-0.6, 0.6]^3, so [-1, 1]^3 leaves
# room. A template that still reaches the box is drawn cut, and its title says so.
TEMPLATE_HALF = 1.0
TEMPLATE_RESOLUTION = 48  # cells of 2/48 ~ 0.04: about the 32^3 world grid's spacing
# Query points per forward pass of the branches: B * N * chunk * H floats stay near 2^24
# (64 MB) whatever the number of shapes on the grid.
MAX_ACTIVATIONS = 2**24


# --- Querying the model on grids ----------------------------------------------------------


@contextmanager
def evaluating(model):
    """model.eval() inside, no gradients, the previous mode restored after."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


def grid_points(half: float, resolution: int) -> torch.Tensor:
    """Cell centres of a G^3 grid over [-half, half]^3, indexed [x, y, z]: (G^3, 3)."""
    h = 2 * half / resolution
    axis = -half + h * (torch.arange(resolution, dtype=torch.float32) + 0.5)  # (G,)
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).view(-1, 3)


def part_occupancy(model, code: EncoderOutput, points: torch.Tensor,
                   deform: bool | None = None) -> torch.Tensor:
    """O_i(p) = P_i G_i(A_i p' + D_i) for points (B, Q, 3) -> (B, N, Q), chunked over Q.

    deform=False drops D_i (dp = 0): the parts placed by A_i alone. Default: the model's own.
    """
    deform = model.use_deform if deform is None else deform
    B, Q, _ = points.shape
    chunk = max(1, MAX_ACTIVATIONS // (B * model.n_branches * model.branches.hidden))
    parts = [model.branches(points[:, s:s + chunk], code, deform=deform).part_occupancy
             for s in range(0, Q, chunk)]
    return torch.cat(parts, dim=2)  # (B, N, Q)


def encode(model, voxels: torch.Tensor) -> EncoderOutput:
    """A_i, Z_i, P_i of voxels (B, R, R, R), on the model's device."""
    return model.encoder(voxels.to(next(model.parameters()).device))


def existence_rates(model, shapes, batch_size: int = 64) -> np.ndarray:
    """E_V P_i^V over a shape set, (N,): the fraction of shapes that have part i (Sec. 3.3)."""
    with evaluating(model):
        rates = [encode(model, shapes.voxels[s:s + batch_size]).existence
                 for s in range(0, len(shapes), batch_size)]
    return torch.cat(rates).mean(0).cpu().numpy()


def mean_latents(model, shapes, batch_size: int = 64) -> torch.Tensor:
    """E_V Z_i^V over a shape set, (N, Z): the code at which to draw the base model's
    G_i(p, Z_i), which has no shape-free template (ablation B, Sec. 4.2)."""
    with evaluating(model):
        codes = [encode(model, shapes.voxels[s:s + batch_size]).latent
                 for s in range(0, len(shapes), batch_size)]
    return torch.cat(codes).mean(0)  # (N, Z)


# --- Meshes -------------------------------------------------------------------------------


@dataclass
class Mesh:
    """A triangle mesh with the branch of each vertex and face (-1: not coloured by branch)."""

    vertices: np.ndarray  # (V, 3) float world (or canonical) coordinates x, y, z
    faces: np.ndarray  # (F, 3) int vertex indices
    vertex_branch: np.ndarray  # (V,) int
    face_branch: np.ndarray  # (F,) int


def surface(field: np.ndarray, half: float, branch: int = -1) -> Mesh:
    """The level-OCCUPIED surface of a G^3 field sampled at the cell centres of [-half, half]^3.

    The field is padded with one layer of zeros so that surfaces cut by the box are closed.
    An empty mesh when nothing is occupied.
    """
    if field.max() <= OCCUPIED:
        empty = np.zeros((0,), np.int64)
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), empty, empty)
    h = 2 * half / field.shape[0]
    verts, faces, _, _ = marching_cubes(np.pad(field, 1), OCCUPIED, spacing=(h, h, h))
    # padded index k' sits at the centre of original cell k' - 1: -half + (k' - 0.5) h
    verts = verts - half - 0.5 * h  # (V, 3)
    return Mesh(verts, faces, np.full(len(verts), branch), np.full(len(faces), branch))


def argmax_branch(model, code: EncoderOutput, points: list) -> list:
    """argmax_i O_i(p) at each shape's points: list of B (Q_b, 3) arrays -> list of (Q_b,)."""
    Q = max(1, max(len(p) for p in points))
    padded = torch.zeros(len(points), Q, 3)  # (B, Q, 3), zero rows dropped after
    for b, p in enumerate(points):
        padded[b, :len(p)] = torch.as_tensor(p, dtype=torch.float32)
    best = part_occupancy(model, code, padded.to(code.affine.device)).argmax(dim=1)  # (B, Q)
    return [best[b, :len(p)].cpu().numpy() for b, p in enumerate(points)]


def reconstructions(model, voxels: torch.Tensor, resolution: int = GRID_RESOLUTION) -> list:
    """The surface O_max = 0.5 of each shape (B, R, R, R), its vertices and faces coloured by
    the argmax branch there (Sec. 4.1's rule, applied to the mesh): list of B Meshes."""
    with evaluating(model):
        code = encode(model, voxels)
        B = len(voxels)
        grid = grid_points(WORLD_HALF, resolution).to(code.affine.device)  # (G^3, 3)
        O = part_occupancy(model, code, grid.expand(B, -1, -1))  # (B, N, G^3)
        O_max = O.max(dim=1).values.view(B, resolution, resolution, resolution)  # O_max = max_i O_i
        meshes = [surface(O_max[b].cpu().numpy(), WORLD_HALF) for b in range(B)]
        # each vertex, and each face at its centroid, takes the branch of largest O_i there
        centroids = [m.vertices[m.faces].mean(axis=1) for m in meshes]  # (F_b, 3)
        labels = argmax_branch(model, code, [np.concatenate([m.vertices, c]) for m, c
                                             in zip(meshes, centroids)])
    for m, lab in zip(meshes, labels):
        m.vertex_branch, m.face_branch = lab[:len(m.vertices)], lab[len(m.vertices):]
    return meshes


def parts_after(model, voxels: torch.Tensor, deform: bool,
                resolution: int = GRID_RESOLUTION) -> tuple[list, np.ndarray]:
    """Each part's own surface O_i = 0.5 for one shape (R, R, R), with or without D_i, and
    the mean offset |dp_i^local| on that surface (0 without D_i): (list of N Meshes, (N,))."""
    with evaluating(model):
        code = encode(model, voxels.unsqueeze(0))
        grid = grid_points(WORLD_HALF, resolution).to(code.affine.device).unsqueeze(0)
        O = part_occupancy(model, code, grid, deform=deform)[0]  # (N, G^3)
        G = resolution
        meshes = [surface(O[i].view(G, G, G).cpu().numpy(), WORLD_HALF, branch=i)
                  for i in range(len(O))]
        offset = np.zeros(len(meshes))  # (N,)
        for i, m in enumerate(meshes):
            if deform and len(m.vertices):
                p = torch.as_tensor(m.vertices, dtype=torch.float32).to(code.affine.device)
                dp = model.branches(p.unsqueeze(0), code).offsets[0, i]  # dp_i^local, (V, 3)
                offset[i] = dp.norm(dim=1).mean().item()
    return meshes, offset


def merge(meshes: list) -> Mesh:
    """One mesh of several (so that matplotlib sorts all their faces by depth together)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.concatenate([m.vertices for m in meshes]).reshape(-1, 3),
                np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).reshape(-1, 3),
                np.concatenate([m.vertex_branch for m in meshes]),
                np.concatenate([m.face_branch for m in meshes]))


# --- PLY files ----------------------------------------------------------------------------

VERTEX_DTYPE = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])  # the header's vertex record
FACE_DTYPE = np.dtype([("n", "u1"), ("index", "<i4", 3)])  # a triangle: count 3, 3 indices


def export_ply(vertices, faces, colours, path: str, binary: bool = False) -> None:
    """A PLY mesh with per-vertex colours: vertices (V, 3) float, faces (F, 3) int,
    colours (V, 3) uint8. ASCII or binary little-endian, as MeshLab and Blender read them."""
    vertices, faces = np.asarray(vertices, np.float32), np.asarray(faces, np.int32)
    colours = np.asarray(colours, np.uint8)
    if len(colours) != len(vertices):
        raise ValueError(f"{len(colours)} colours for {len(vertices)} vertices")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              f"element vertex {len(vertices)}", "property float x", "property float y",
              "property float z", "property uchar red", "property uchar green",
              "property uchar blue", f"element face {len(faces)}",
              "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            vertex = np.empty(len(vertices), VERTEX_DTYPE)
            vertex["xyz"], vertex["rgb"] = vertices, colours
            face = np.empty(len(faces), FACE_DTYPE)
            face["n"], face["index"] = 3, faces
            f.write(vertex.tobytes() + face.tobytes())
        else:
            lines = [f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b}"
                     for (x, y, z), (r, g, b) in zip(vertices.tolist(), colours.tolist())]
            lines += [f"3 {a} {b} {c}" for a, b, c in faces.tolist()]
            f.write(("\n".join(lines) + "\n").encode("ascii") if lines else b"")


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, faces (F, 3) int32, colours (V, 3) uint8) of a file written by
    `export_ply` (triangles, either format)."""
    with open(path, "rb") as f:
        header = []
        while not header or header[-1] != "end_header":
            header.append(f.readline().decode("ascii").strip())
        body = f.read()
    counts = {w[1]: int(w[2]) for w in (line.split() for line in header) if w[0] == "element"}
    V, F = counts["vertex"], counts["face"]
    if "format binary_little_endian 1.0" in header:
        vertex = np.frombuffer(body, VERTEX_DTYPE, count=V)
        face = np.frombuffer(body, FACE_DTYPE, count=F, offset=V * VERTEX_DTYPE.itemsize)
        if (face["n"] != 3).any():
            raise ValueError(f"{path}: only triangle faces are supported")
        return vertex["xyz"].copy(), face["index"].copy(), vertex["rgb"].copy()
    rows = body.decode("ascii").split("\n")
    vertex = np.array([r.split() for r in rows[:V]], np.float64).reshape(V, 6)
    face = np.array([r.split() for r in rows[V:V + F]], np.int64).reshape(F, 4)
    if (face[:, 0] != 3).any():
        raise ValueError(f"{path}: only triangle faces are supported")
    return (vertex[:, :3].astype(np.float32), face[:, 1:].astype(np.int32),
            vertex[:, 3:].astype(np.uint8))


def branch_rgb(branch: np.ndarray) -> np.ndarray:
    """BRANCH_COLOURS[branch] as float RGB (..., 3); refuses more branches than colours."""
    branch = np.asarray(branch, np.int64)
    if branch.size and branch.max() >= len(BRANCH_COLOURS):
        raise ValueError(f"only {len(BRANCH_COLOURS)} distinct branch colours, "
                         f"got branch {branch.max()}")
    return BRANCH_COLOURS[branch]


def segmentation_ply(model, voxels: torch.Tensor, path: str, binary: bool = False) -> Mesh:
    """The reconstruction surface of one shape (R, R, R), each vertex in its argmax branch's colour."""
    mesh = reconstructions(model, voxels.unsqueeze(0))[0]
    write_mesh_ply(mesh, path, binary)
    return mesh


def write_mesh_ply(mesh: Mesh, path: str, binary: bool = False) -> None:
    """A Mesh as PLY, each vertex in the colour of its branch."""
    colours = np.round(255 * branch_rgb(mesh.vertex_branch)).astype(np.uint8)  # (V, 3)
    export_ply(mesh.vertices, mesh.faces, colours, path, binary=binary)
