"""paper_data.py: BAE-Net's HDF5 layout, labelled points, binvox, and the toy export.

Hand-made files pin the conventions (cell centres (k + 0.5) / R - 0.5, labelled points
(X, Y, Z) -> (Z, Y, -X), sorted label remapping, binvox's x-z-y order); the three real
sample chairs in ../shared pin that we read and rebuild BAE-Net's files exactly.
"""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import paper_data
from shapes import max_pool_grid
from toy_data import make_toy_set

h5py = pytest.importorskip("h5py")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(ROOT, "..", "shared", "data", "samplechair")
SAMPLE_HDF5 = os.path.join(SAMPLE, "samplechair_vox.hdf5")
needs_sample = pytest.mark.skipif(not os.path.isfile(SAMPLE_HDF5), reason="../shared/data/samplechair is absent")


# ----------------------------------------------------------------------------- hand-made files
def write_bae_file(folder, stem="set_vox", voxels=None, points=None, values=None, names=("a", "b"),
                   skip=()):
    """A file in BAE-Net's layout with only `points_16`/`values_16` unless told otherwise."""
    S = len(names)
    voxels = np.zeros((S, 64, 64, 64, 1), np.uint8) if voxels is None else voxels
    points = np.zeros((S, 3, 3), np.uint8) if points is None else points
    values = np.zeros((S, 3, 1), np.uint8) if values is None else values
    path = os.path.join(folder, stem + ".hdf5")
    with h5py.File(path, "w") as f:
        for key, data in (("voxels", voxels), ("points_16", points), ("values_16", values)):
            if key not in skip:
                f.create_dataset(key, data=data)
    with open(os.path.join(folder, stem + ".txt"), "w") as f:
        f.writelines(n + "\n" for n in names)
    return path


def write_points_file(folder, name, lines):
    os.makedirs(os.path.join(folder, "points"), exist_ok=True)
    with open(os.path.join(folder, "points", name + ".txt"), "w") as f:
        f.write("\n".join(lines) + "\n")


def hand_made_set(tmp_path):
    voxels = np.zeros((2, 64, 64, 64, 1), np.uint8)
    voxels[0, 0, 0, 0] = 1  # -> 16^3 cell (0, 0, 0)
    voxels[0, 63, 5, 40] = 1  # -> 16^3 cell (15, 1, 10)
    voxels[1, 32:36, 32:36, 32:36] = 1  # exactly 16^3 cell (8, 8, 8)
    points = np.array([[[0, 0, 0], [15, 1, 10], [8, 8, 8]],
                       [[8, 8, 8], [0, 15, 3], [15, 15, 15]]], np.uint8)  # (2, 3, 3)
    values = np.array([[1, 1, 0], [1, 0, 0]], np.uint8)[..., None]  # (2, 3, 1)
    path = write_bae_file(str(tmp_path), voxels=voxels, points=points, values=values)
    write_points_file(str(tmp_path), "a", ["0.1 0.2 0.3 0 0 1 15", "-0.4 0.0 0.25 1 0 0 12"])
    write_points_file(str(tmp_path), "b", ["0.0 0.5 -0.5 0 1 0 13"])
    return path, points, values


def test_hand_made_file_loads_cell_centres_values_and_labels(tmp_path):
    path, points, values = hand_made_set(tmp_path)
    s = paper_data.load_hdf5_set(path, sample_resolution=16, voxel_resolution=16, shuffle_seed=None)
    assert s.voxels.shape == (2, 16, 16, 16) and s.voxels.dtype == torch.float32
    assert s.points.shape == (2, 3, 3) and s.values.shape == (2, 3)
    # (k + 0.5) / 16 - 0.5 by hand: 0 -> -0.46875, 15 -> 0.46875, 8 -> 0.03125, 1 -> -0.40625
    assert s.points[0].tolist() == [[-0.46875] * 3, [0.46875, -0.40625, 0.15625], [0.03125] * 3]
    assert s.values.tolist() == [[1, 1, 0], [1, 0, 0]]
    # max pooling 64 -> 16: a single fine voxel marks its whole coarse cell
    assert torch.nonzero(s.voxels[0]).tolist() == [[0, 0, 0], [15, 1, 10]]
    assert torch.nonzero(s.voxels[1]).tolist() == [[8, 8, 8]]
    assert s.names == ["a", "b"] and s.structures is None
    # (X, Y, Z) -> (Z, Y, -X): "0.1 0.2 0.3" is (0.3, 0.2, -0.1); labels {12, 13, 15} -> {0, 1, 2}
    np.testing.assert_allclose(s.surface_points[0], [[0.3, 0.2, -0.1], [0.25, 0.0, 0.4]], atol=1e-7)
    np.testing.assert_allclose(s.surface_points[1], [[-0.5, 0.5, 0.0]], atol=1e-7)
    assert [l.tolist() for l in s.surface_labels] == [[2, 0], [1]]
    assert s.surface_labels[0].dtype == np.int64 and s.surface_points[0].dtype == np.float32
    assert s.part_names == ["part0", "part1", "part2"]


def test_default_load_shuffles_points_with_their_values(tmp_path):
    path, _, _ = hand_made_set(tmp_path)
    kept = paper_data.load_hdf5_set(path, shuffle_seed=None)
    rows = lambda s, i: sorted(zip(map(tuple, s.points[i].tolist()), s.values[i].tolist()))
    orders = set()
    for seed in range(6):  # 3 points: some seed must move them, every seed keeps the pairs
        s = paper_data.load_hdf5_set(path, shuffle_seed=seed)
        assert all(rows(s, i) == rows(kept, i) for i in range(2))
        orders.add(tuple(map(tuple, s.points[0].tolist())))
    assert len(orders) > 1


def test_no_points_folder_or_with_labels_false_means_no_labels(tmp_path):
    path = write_bae_file(str(tmp_path))
    s = paper_data.load_hdf5_set(path)
    assert s.surface_points is None and s.surface_labels is None and s.part_names is None
    write_points_file(str(tmp_path), "a", ["0 0 0 0 0 1 3"])  # b's file is missing: not read
    s = paper_data.load_hdf5_set(path, with_labels=False)
    assert s.surface_points is None and s.part_names is None


def test_import_and_toy_path_work_without_h5py_and_reading_says_how_to_install(tmp_path):
    code = ("import sys; sys.modules['h5py'] = None\n"
            "import paper_data, toy_data\n"
            "toy_data.make_toy_set(n_shapes=1, n_surface=8, base_resolution=32)\n"
            "try:\n"
            f"    paper_data.load_hdf5_set({SAMPLE_HDF5!r})\n"
            "except ImportError as e:\n"
            "    print(e)\n")
    if not os.path.isfile(SAMPLE_HDF5):  # any existing file: the import fails before reading
        code = code.replace(repr(SAMPLE_HDF5), repr(__file__))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "pip install h5py" in out.stdout


# ----------------------------------------------------------------------------- the sample chairs
@needs_sample
@pytest.mark.parametrize("R", [16, 32, 64])
def test_sample_chairs_values_are_the_max_pooled_voxels_at_their_cells(R):
    s = paper_data.load_hdf5_set(SAMPLE_HDF5, sample_resolution=R, voxel_resolution=64)
    assert s.names == ["1", "2", "3"] and s.surface_points is None
    assert s.points.shape == (3, paper_data.POINTS_PER_RESOLUTION[R], 3)
    k = torch.round((s.points + 0.5) * R - 0.5).long()  # back to grid indices, (S, P, 3)
    assert torch.allclose((k + 0.5) / R - 0.5, s.points)
    for i in range(3):
        grid = torch.from_numpy(max_pool_grid(s.voxels[i].numpy(), 64 // R))  # (R, R, R)
        expected = grid[k[i, :, 0], k[i, :, 1], k[i, :, 2]]  # (P,)
        assert torch.equal(expected, s.values[i])
    assert 0.02 < s.values.mean() < 0.3  # the chairs occupy some, not all, of the cells


@needs_sample
@pytest.mark.parametrize("R", [16, 32, 64])
def test_sample_chairs_voxel_resolution(R):
    s = paper_data.load_hdf5_set(SAMPLE_HDF5, voxel_resolution=R)
    assert s.voxels.shape == (3, R, R, R)
    with h5py.File(SAMPLE_HDF5, "r") as f:
        fine = f["voxels"][..., 0]
    for i in range(3):
        assert np.array_equal(s.voxels[i].numpy(), max_pool_grid(fine[i], 64 // R))


# ----------------------------------------------------------------------------- binvox
def write_binvox(path, runs, dims=(2, 2, 2), header=None):
    header = header or f"#binvox 1\ndim {dims[0]} {dims[1]} {dims[2]}\ntranslate -0.5 -0.5 -0.5\nscale 1\ndata\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii") + bytes(np.array(runs, np.uint8).ravel()))


def test_read_binvox_orders_axes_x_y_z(tmp_path):
    # the 2nd voxel of binvox's stream is x=0, z=0, y=1 (y runs fastest, then z, then x)
    path = str(tmp_path / "t.binvox")
    write_binvox(path, [(0, 1), (1, 1), (0, 6)])
    grid, translate, scale = paper_data.read_binvox(path)
    assert grid.dtype == bool and np.argwhere(grid).tolist() == [[0, 1, 0]]
    assert translate.tolist() == [-0.5, -0.5, -0.5] and scale == 1.0
    write_binvox(path, [(0, 2), (1, 1), (0, 5)])  # 3rd voxel: x=0, z=1, y=0
    assert np.argwhere(paper_data.read_binvox(path)[0]).tolist() == [[0, 0, 1]]


def test_fill_solid_fills_cavities_closed_to_six_neighbours():
    shell = np.zeros((7, 7, 7), bool)
    shell[1:6, 1:6, 1:6] = True
    shell[2:5, 2:5, 2:5] = False  # a closed hollow box
    assert fill_count(shell) == 125
    opened = shell.copy()
    opened[3, 3, 1] = False  # a hole through one face: the cavity reaches the outside
    assert not paper_data.fill_solid(opened)[3, 3, 3] and paper_data.fill_solid(opened).sum() == opened.sum()
    pocket = np.ones((3, 3, 3), bool)
    pocket[1, 1, 1] = False  # touches empty border cells only diagonally...
    pocket[0, 0, 0] = False
    assert paper_data.fill_solid(pocket)[1, 1, 1]  # ...so under 6-connectivity it is inside
    assert not paper_data.fill_solid(pocket)[0, 0, 0]


def fill_count(grid):
    return int(paper_data.fill_solid(grid).sum())


@needs_sample
def test_sample_binvox_files_rebuild_the_hdf5_voxels_exactly(tmp_path):
    with h5py.File(SAMPLE_HDF5, "r") as f:
        voxels = f["voxels"][..., 0].astype(bool)  # (3, 64, 64, 64)
    for i in range(3):
        surface, translate, scale = paper_data.read_binvox(os.path.join(SAMPLE, "binvox", f"{i + 1}.binvox"))
        assert surface.shape == (64, 64, 64) and translate.tolist() == [-0.5] * 3 and scale == 1.0
        assert (surface != voxels[i]).sum() > 100  # the files hold surfaces: filling matters
        assert np.array_equal(paper_data.fill_solid(surface), voxels[i])  # every voxel
    out = str(tmp_path / "chairs_vox.hdf5")
    assert paper_data.main(["from-binvox", os.path.join(SAMPLE, "binvox"), out]) == 0
    with h5py.File(out, "r") as f:
        assert np.array_equal(f["voxels"][:], voxels.astype(np.uint8)[..., None])
        for R, P in paper_data.POINTS_PER_RESOLUTION.items():
            idx, val = f[f"points_{R}"][:], f[f"values_{R}"][:]
            assert idx.shape == (3, P, 3) and idx.dtype == np.uint8 and val.shape == (3, P, 1)
            for i in range(3):
                grid = max_pool_grid(voxels[i], 64 // R)
                assert np.array_equal(grid[tuple(idx[i].T.astype(int))], val[i, :, 0].astype(bool))
                assert len(np.unique(idx[i].astype(int) @ [R * R, R, 1])) == P  # distinct cells
    assert open(str(tmp_path / "chairs_vox.txt")).read().split() == ["1", "2", "3"]
    back = paper_data.load_hdf5_set(out, sample_resolution=64, voxel_resolution=64)
    assert np.array_equal(back.voxels.numpy(), voxels)


# ----------------------------------------------------------------------------- the toy export
def test_exported_toy_set_reads_back_to_the_same_labelled_points_and_miou(tmp_path):
    from branches import DAENet
    from evaluate import evaluate_model

    out = str(tmp_path / "chair_test_vox.hdf5")
    assert paper_data.main(["export-toy", "chair", out, "--n-shapes", "6"]) == 0
    toy = make_toy_set("chair", "test", n_shapes=6)  # the trainer's default test set, 16^3
    assert len(np.unique(np.concatenate(toy.surface_labels))) == 4  # all parts occur: no renumbering
    back = paper_data.load_hdf5_set(out)
    assert back.names == toy.names and torch.equal(back.voxels, toy.voxels)
    for p, q, l, m in zip(toy.surface_points, back.surface_points, toy.surface_labels, back.surface_labels):
        np.testing.assert_allclose(q, p, atol=1e-7)
        assert np.array_equal(l, m)
    # the text file is in BAE-Net's frame: the voxel-frame point (x, y, z) is written (-z, y, x)
    first = np.loadtxt(str(tmp_path / "points" / f"{toy.names[0]}.txt"))[0]
    x, y, z = toy.surface_points[0][0]
    np.testing.assert_allclose(first, [-z, y, x, 0, 0, 0, toy.surface_labels[0][0]], atol=1e-7)
    torch.manual_seed(0)
    model = DAENet(n_branches=4, resolution=16, encoder_width=2, hidden=8)
    direct, read_back = evaluate_model(model, toy), evaluate_model(model, back)
    assert read_back["miou"] == pytest.approx(direct["miou"], abs=1e-12)
    assert read_back["mapping"] == direct["mapping"]


# ----------------------------------------------------------------------------- malformed inputs
def raises_naming(path, *words):
    """Context: a ValueError whose message names `path` and every word."""
    class Check:
        def __enter__(self):
            self.ctx = pytest.raises(ValueError)
            self.info = self.ctx.__enter__()

        def __exit__(self, *exc):
            handled = self.ctx.__exit__(*exc)
            message = str(self.info.value)
            assert str(path) in message and all(w in message for w in words), message
            return handled
    return Check()


def test_missing_dataset_key(tmp_path):
    path = write_bae_file(str(tmp_path))
    with raises_naming(path, "points_32"):
        paper_data.load_hdf5_set(path, sample_resolution=32)
    path = write_bae_file(str(tmp_path), stem="novox", skip=("voxels",))
    with raises_naming(path, "voxels"):
        paper_data.load_hdf5_set(path)


def test_wrong_shapes(tmp_path):
    path = write_bae_file(str(tmp_path), voxels=np.zeros((2, 32, 32, 32, 1), np.uint8))
    with raises_naming(path, "'voxels'", "(2, 32, 32, 32, 1)"):
        paper_data.load_hdf5_set(path)
    path = write_bae_file(str(tmp_path), stem="count", values=np.zeros((2, 2, 1), np.uint8))
    with raises_naming(path, "values_16", "points_16"):
        paper_data.load_hdf5_set(path)
    path = write_bae_file(str(tmp_path), stem="index", points=np.full((2, 3, 3), 16, np.uint8))
    with raises_naming(path, "points_16", "index 16"):
        paper_data.load_hdf5_set(path)


def test_names_list_length_and_presence(tmp_path):
    path = write_bae_file(str(tmp_path))
    with open(str(tmp_path / "set_vox.txt"), "w") as f:
        f.write("a\nb\nc\n")
    with raises_naming(str(tmp_path / "set_vox.txt"), "3 shape names", "2 shapes"):
        paper_data.load_hdf5_set(path)
    os.remove(str(tmp_path / "set_vox.txt"))
    with raises_naming(str(tmp_path / "set_vox.txt"), "missing"):
        paper_data.load_hdf5_set(path)


def test_points_folder_count_mismatch_and_malformed_lines(tmp_path):
    path = write_bae_file(str(tmp_path))
    write_points_file(str(tmp_path), "a", ["0 0 0 0 0 1 3"])
    folder = str(tmp_path / "points")
    with raises_naming(folder, "1 of the 2", "missing ['b']"):
        paper_data.load_hdf5_set(path)
    write_points_file(str(tmp_path), "b", ["0 0 0 0 0 1"])  # the label column is missing
    with raises_naming(os.path.join(folder, "b.txt"), "X Y Z nx ny nz label"):
        paper_data.load_hdf5_set(path)
    write_points_file(str(tmp_path), "b", ["0 0 0 0 0 1 2.5"])
    with raises_naming(os.path.join(folder, "b.txt"), "integers"):
        paper_data.load_hdf5_set(path)


def test_malformed_binvox(tmp_path):
    path = str(tmp_path / "bad.binvox")
    write_binvox(path, [(0, 8)], header="#binvox 2\ndim 2 2 2\ntranslate 0 0 0\nscale 1\ndata\n")
    with raises_naming(path, "header", "#binvox 2"):
        paper_data.read_binvox(path)
    write_binvox(path, [(0, 8)], header="#binvox 1\ntranslate 0 0 0\ndim 2 2 2\nscale 1\ndata\n")
    with raises_naming(path, "header", "dim"):
        paper_data.read_binvox(path)
    write_binvox(path, [(0, 7)])  # runs cover 7 of the 8 voxels
    with raises_naming(path, "7 voxels"):
        paper_data.read_binvox(path)


def test_writer_rejects_wrong_inputs(tmp_path):
    out = str(tmp_path / "w.hdf5")
    with raises_naming(out, "(S, 64, 64, 64)"):
        paper_data.write_hdf5_set(out, np.zeros((1, 32, 32, 32), bool), ["a"])
    with raises_naming(out, "2 names for 1 shapes"):
        paper_data.write_hdf5_set(out, np.zeros((1, 64, 64, 64), bool), ["a", "b"])
