"""meshes.py: surfaces land in world coordinates, meshes take the right branches, PLY files
round-trip.

A freshly initialised DAENet reconstructs nothing (P_i ~ 3e-4, G_i <= 0.5), so most tests use
`awake_model`: a tiny DAENet whose last layers are set by hand so that every part exists
(P_i ~ 1), A_i = [I | t_i] for every shape, and G_i is an octahedron |p - (-t_i)|_1 < 0.25: four
blobs at four corners of a square, i.e. four branches that each win somewhere. The figure
tests in `test_visualize.py` use the same model.
"""
import numpy as np
import pytest
import torch

import meshes as ms
from branches import DAENet
from encoder import AFFINE_ENTRIES, Z_DIM
from toy_data import make_toy_set

N = 4
# translation t_i of branch i (x, y, z): the blob of G_i sits at p = -t_i
TRANSLATIONS = [(0.2, 0.2, 0.0), (-0.2, 0.2, 0.0), (0.2, -0.2, 0.0), (-0.2, -0.2, 0.0)]


def tiny_model():
    torch.manual_seed(0)
    return DAENet(n_branches=N, resolution=16, encoder_width=2, hidden=8)


def awake_model():
    model = tiny_model()
    enc = model.encoder
    with torch.no_grad():
        enc.existence_head.weight.zero_()
        enc.existence_head.bias.fill_(16.0)  # P_i = sigmoid(16 - 8) ~ 0.9997
        enc.pose_head.weight.zero_()  # the same A_i, Z_i for every shape
        bias = enc.pose_head.bias.view(N, Z_DIM + AFFINE_ENTRIES)
        bias.zero_()  # sigmoid(0) - 0.5 = 0: A_i = [I | 0]
        t = torch.tensor(TRANSLATIONS)
        # A_i's translation column is entries 3, 7, 11 of the row-major 3 x 4 block
        bias[:, Z_DIM + 3::4] = torch.logit(t + 0.5)  # sigmoid(b) - 0.5 = t
        # G_i(p) = sigmoid(2.5 - 10 |p|_1): layer 1 makes relu(+-x), relu(+-y), relu(+-z),
        # layer 2 sums them to |p|_1, so G_i > 0.5 inside the octahedron |p|_1 < 0.25;
        # neighbours (0.4 apart) overlap, so the argmax has boundaries inside the surface
        (w1, w2, w3), biases = model.branches.template.weights, model.branches.template.biases
        for w in (w1, w2, w3, *biases):
            w.zero_()
        for axis in range(3):
            w1[:, axis, 2 * axis], w1[:, axis, 2 * axis + 1] = 1.0, -1.0
        w2[:, :6, 0] = 1.0
        w3[:, 0, 0], biases[-1][:] = -10.0, 2.5
    return model


@pytest.fixture(scope="module")
def shapes():
    return make_toy_set("chair", "test", n_shapes=4, n_surface=64, base_resolution=32)


# --- meshes ------------------------------------------------------------------------------


def test_surface_lands_in_world_coordinates():
    # a ball of radius 0.25 at (0.2, -0.1, 0), as an occupancy that falls linearly through
    # 0.5 at the sphere, sampled at the 32^3 cell centres of [-0.5, 0.5]^3 (cells of 1/32)
    p = ms.grid_points(0.5, 32).numpy()
    d = np.linalg.norm(p - [0.2, -0.1, 0.0], axis=1)
    mesh = ms.surface(np.clip(0.5 + 2 * (0.25 - d), 0, 1).reshape(32, 32, 32), 0.5)
    centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    # axis order x, y, z and no half-cell shift (that would be off by 1/64 ~ 0.016)
    assert centre == pytest.approx([0.2, -0.1, 0.0], abs=0.005)
    radius = np.linalg.norm(mesh.vertices - [0.2, -0.1, 0.0], axis=1)
    assert radius == pytest.approx(np.full(len(radius), 0.25), abs=0.005)
    assert len(ms.surface(np.zeros((8, 8, 8)), 0.5).faces) == 0  # nothing occupied: empty


def test_branch_colours_are_distinct():
    assert len(np.unique(ms.BRANCH_COLOURS, axis=0)) == len(ms.BRANCH_COLOURS) >= 16
    with pytest.raises(ValueError):
        ms.branch_rgb([len(ms.BRANCH_COLOURS)])


def test_reconstruction_is_the_level_set_of_o_max(shapes):
    model = awake_model()
    mesh = ms.reconstructions(model, shapes.voxels[:1])[0]
    with torch.no_grad():
        o_max = model(shapes.voxels[:1], torch.tensor(mesh.vertices[None], dtype=torch.float32)).o_max
    assert o_max.numpy() == pytest.approx(np.full(o_max.shape, 0.5), abs=0.1)


# --- PLY ---------------------------------------------------------------------------------

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32) * 0.25
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TETRA_C = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [7, 8, 9]], np.uint8)


@pytest.mark.parametrize("binary", [False, True])
def test_ply_round_trip(tmp_path, binary):
    path = str(tmp_path / "t.ply")
    ms.export_ply(TETRA_V, TETRA_F, TETRA_C, path, binary=binary)
    with open(path, "rb") as f:
        head = f.read(1000).split(b"end_header")[0].decode().split("\n")
    fmt = "binary_little_endian" if binary else "ascii"
    assert head[:3] == ["ply", f"format {fmt} 1.0", "element vertex 4"]
    assert "element face 4" in head and "property list uchar int vertex_indices" in head
    v, f, c = ms.read_ply(path)
    assert v == pytest.approx(TETRA_V) and (f == TETRA_F).all() and (c == TETRA_C).all()


def test_segmentation_ply_vertex_colours_are_the_branches(tmp_path, shapes):
    model = awake_model()
    path = str(tmp_path / "seg.ply")
    mesh = ms.segmentation_ply(model, shapes.voxels[1], path, binary=True)
    v, f, c = ms.read_ply(path)
    assert len(v) == len(mesh.vertices) > 0 and len(f) == len(mesh.faces) > 0
    with torch.no_grad():
        best = model(shapes.voxels[1:2], torch.from_numpy(v)[None]).part_occupancy.argmax(1)[0]
    assert len(np.unique(best.numpy())) > 1
    assert (c == np.round(255 * ms.BRANCH_COLOURS[best.numpy()])).all()
