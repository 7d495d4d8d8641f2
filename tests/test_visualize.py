"""visualize.py: the figures hold the right colours and surfaces, draw_all writes every file.

The tests use `awake_model` from `test_meshes.py` (every part exists, A_i = [I | t_i], G_i an
octahedron: four blobs at four corners of a square, four branches that each win somewhere)
and `tiny_model`, a fresh DAENet that reconstructs nothing.
"""
import os

import numpy as np
import pytest
import torch

import evaluate
import meshes as ms
import visualize as vz
from config import TrainConfig
from test_meshes import N, TRANSLATIONS, awake_model, tiny_model
from toy_data import make_toy_set


@pytest.fixture(scope="module")
def shapes():
    return make_toy_set("chair", "test", n_shapes=4, n_surface=64, base_resolution=32)


def rgb(colours):
    return np.asarray(colours)[:, :3]


# --- segmentation figure -----------------------------------------------------------------


def test_segmentation_colours_are_the_predicted_branches(tmp_path, shapes):
    model = awake_model()
    drawn = vz.segmentation_grid(model, shapes, str(tmp_path / "seg.png"), n_shapes=3)
    assert os.path.getsize(tmp_path / "seg.png") > 0 and len(drawn["indices"]) == 3
    branch_of_point, _ = evaluate.segment(model, shapes)
    assert len(set(np.concatenate(branch_of_point).tolist())) > 1  # several colours at stake
    for c, s in enumerate(drawn["indices"]):
        assert rgb(drawn["branch_colours"][c]) == pytest.approx(ms.BRANCH_COLOURS[branch_of_point[s]])
        assert rgb(drawn["truth_colours"][c]) == pytest.approx(ms.PART_COLOURS[shapes.surface_labels[s]])
        # each face of the reconstruction is in the colour of argmax_i O_i at its centroid
        mesh = drawn["meshes"][c]
        assert len(mesh.faces) > 0
        centroids = torch.tensor(mesh.vertices[mesh.faces].mean(axis=1), dtype=torch.float32)
        with torch.no_grad():
            best = model(shapes.voxels[s:s + 1], centroids[None]).part_occupancy.argmax(1)[0]
        assert drawn["face_colours"][c] == pytest.approx(ms.BRANCH_COLOURS[best.numpy()])


# --- templates ---------------------------------------------------------------------------


def test_dead_threshold_is_the_trainers():
    assert vz.DEAD_THRESHOLD == TrainConfig().dead_threshold


def test_templates_only_for_alive_branches(tmp_path, shapes):
    model = awake_model()
    rates = [0.5, 0.05, 0.1, 0.0]  # alive: 0 (50%) and 2 (exactly the 10% threshold)
    meshes = vz.templates_figure(model, shapes, str(tmp_path / "t.png"), existence_rate=rates)
    assert sorted(meshes) == [0, 2]
    for i, mesh in meshes.items():
        assert len(mesh.faces) > 0 and (mesh.face_branch == i).all()
        # the surface is G_i = 0.5 in the canonical frame (no A_i: blobs sit at the origin)
        G = model.query_templates(torch.tensor(mesh.vertices, dtype=torch.float32))[i]
        assert G.numpy() == pytest.approx(np.full(len(G), 0.5), abs=0.1)
        assert np.abs(mesh.vertices).max() < 0.3
    # computed from the shapes: the awake model has every part in every shape
    assert sorted(vz.templates_figure(model, shapes, str(tmp_path / "t2.png"))) == [0, 1, 2, 3]
    # and a fresh model (P_i ~ 3e-4) has none alive
    assert vz.templates_figure(tiny_model(), shapes, str(tmp_path / "t3.png")) == {}


def test_assembly_parts_sit_where_a_i_puts_them(tmp_path, shapes):
    drawn = vz.assembly_figure(awake_model(), shapes.voxels[0], str(tmp_path / "a.png"))
    for i, mesh in enumerate(drawn["affine"]):
        centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
        assert centre == pytest.approx(-np.array(TRANSLATIONS[i]), abs=0.05)  # p_local = p + t_i
    assert len(drawn["deformed"]) == N and (drawn["offset"] > 0).all()  # D_i moves a little


# --- training curves ---------------------------------------------------------------------


def era(k, decision, revived, alive=4):
    losses = dict(loss=0.1 / (k + 1), recon_sum=0.05, recon_max=0.1, deform=1e-4, sparse=-0.1)
    return dict(era=k, step=100 * (k + 1), losses=losses, iou=0.5 + 0.1 * k, kept_iou=0.5,
                decision=decision, revived=revived, dead=[], ages=[0] * 4,
                existence_rate=[0.5] * 4, alive=alive)


def test_a_grace_era_and_the_era_it_was_granted_to_are_shaded_when_reverted(tmp_path):
    history = [era(0, "keep", [0, 1, 2, 3]), era(1, "grace", [2]), era(2, "revert", []),
               era(3, "grace", [1]), era(4, "keep", [])]  # the second grace era was kept
    marks = vz.training_curves(history, str(tmp_path / "c.png"))
    assert marks["reverted"] == [1, 2] and marks["reverted_spans"] == [(100, 200), (200, 300)]


def test_an_era_whose_grace_era_never_ran_is_shaded_since_its_weights_were_not_kept(tmp_path):
    # the budget stopped the run before the grace era: Trainer.fit scores the kept weights
    history = [era(0, "keep", [0, 1, 2, 3]), era(1, "keep", [2]), era(2, "grace", [1])]
    marks = vz.training_curves(history, str(tmp_path / "c.png"))
    assert marks["reverted"] == [2] and marks["reverted_spans"] == [(200, 300)]


def test_training_curves_marks_reverts_and_revives(tmp_path):
    history = [era(0, "keep", [0, 1, 2, 3]), era(1, "keep", [2]), era(2, "revert", [1, 3], 3),
               era(3, "keep", [])]
    marks = vz.training_curves(history, str(tmp_path / "c.png"))
    assert os.path.getsize(tmp_path / "c.png") > 0
    assert marks["era_lines"] == [100, 200, 300, 400]
    assert marks["reverted"] == [2] and marks["reverted_spans"] == [(200, 300)]
    # revived ids written at each era's start step ("all" for all N); era 3 revived nothing
    assert marks["revive_texts"] == [(0, " revive all"), (100, " revive 2"), (200, " revive 1,3")]


# --- clusters ----------------------------------------------------------------------------


def test_clusters_one_row_per_existence_code(tmp_path, shapes, monkeypatch):
    existence = np.array([[0.9, 0.9, 0.1, 0.1], [0.9, 0.1, 0.9, 0.1],
                          [0.9, 0.9, 0.2, 0.3], [0.8, 0.7, 0.0, 0.4]])
    branches = [np.zeros(len(p), np.int64) for p in shapes.surface_points]
    monkeypatch.setattr(evaluate, "segment", lambda model, s: (branches, existence))
    rows = vz.clusters_figure(tiny_model(), shapes, str(tmp_path / "k.png"), members=2)
    assert [(r["code"], r["size"], r["members"]) for r in rows] == [
        ((1, 1, 0, 0), 3, [0, 2]), ((1, 0, 1, 0), 1, [1])]


# --- everything --------------------------------------------------------------------------


@pytest.mark.parametrize("make", [awake_model, tiny_model])  # tiny_model: every mesh empty
def test_draw_all_writes_every_file(tmp_path, shapes, make):
    history = [era(0, "keep", [0, 1, 2, 3]), era(1, "revert", [2])]
    paths = vz.draw_all(make(), shapes, shapes, history, str(tmp_path))
    names = {os.path.relpath(p, tmp_path) for p in paths}
    assert {"segmentation.png", "templates.png", "assembly.png", "curves.png",
            "clusters.png"} <= names
    plys = [p for p in paths if p.endswith(".ply")]
    assert len(plys) == vz.N_MESHES and all(p.startswith(str(tmp_path / "meshes")) for p in plys)
    for p in paths:
        assert os.path.getsize(p) > 0
    if make is awake_model:
        assert all(len(ms.read_ply(p)[1]) > 0 for p in plys)


def test_unlabelled_shapes_get_their_surface_voxels_as_points():
    from shapes import ShapeSet
    voxels = torch.zeros(1, 16, 16, 16)
    voxels[0, 4:8, 4:8, 4:8] = 1  # a solid 4^3 cube: 4^3 - 2^3 = 56 surface cells
    shapes = ShapeSet(voxels=voxels, points=torch.zeros(1, 1, 3), values=torch.zeros(1, 1),
                      surface_points=None, surface_labels=None, part_names=None, names=["c"],
                      structures=None)
    points = vz.with_surface_points(shapes).surface_points[0]
    assert points.shape == (56, 3)
    cells = np.round((points + 0.5) * 16 - 0.5).astype(int)
    assert cells.min() == 4 and cells.max() == 7
    assert not any((c > 4).all() and (c < 7).all() for c in cells)  # no interior cell
