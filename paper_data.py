"""The paper's data files: BAE-Net's pre-processed ShapeNet Part (paper Section 4, "Dataset").

DAE-Net is trained and scored on the data BAE-Net released (OFFICIAL_NOTES.md, "Data"):

- `<set>.hdf5`: `voxels` (S, 64, 64, 64, 1) uint8, the occupancy grid V the encoder sees;
  for R in 16/32/64, `points_R` (S, P_R, 3) uint8 grid indices of query cells and
  `values_R` (S, P_R, 1) uint8, the 64^3 grid max-pooled to R at those cells (V[p]).
  Index k at resolution R is the cell centre (k + 0.5) / R - 0.5; voxel axis 0 is x.
- `<set>.txt` beside it: the S shape names, one a line.
- `points/<name>.txt` beside it (optional): labelled surface points, one a line
  `X Y Z nx ny nz label`, in a frame where the voxel-frame point is (Z, Y, -X). They are
  used only to score the co-segmentation (mIoU, Section 4.1).

`load_hdf5_set` turns such a file into the same `shapes.ShapeSet` the toy shapes use, so
`trainer.py` and `evaluate.py` need not know which data they got. The other half of this
file goes the other way: `read_binvox` + `fill_solid` rebuild BAE-Net's voxels from the
64^3 `.binvox` surface voxelisations, `write_hdf5_set` samples query points as the toy data
does and writes the layout, and `python paper_data.py export-toy ...` writes a toy
collection (with labelled points) in it, so the file path can be tested end to end.

Fed by: files on disk (and `toy_data.make_toy_set` for `export-toy`).
Feeds: `trainer.py` and `evaluate.py` (`--data FILE`), through a `ShapeSet`.
Shape legend: S shapes, R resolution, P query points, Q labelled surface points.

    python paper_data.py from-binvox FOLDER OUT.hdf5
    python paper_data.py export-toy chair OUT.hdf5 --n-shapes 100
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import time

import numpy as np
import torch

from shapes import RESOLUTIONS, ShapeSet, cell_centres, max_pool_grid
from toy_data import CATEGORIES, SPLITS, make_toy_set, sample_query_cells

FILE_RESOLUTION = 64  # BAE-Net's `voxels` are 64^3; coarser grids are max-pooled from them
# Query points per shape in BAE-Net's files: all 16^3 cells, then 8,192 and 32,768 cells
# sampled near the surface (IM-NET / BAE-Net point sampling).
POINTS_PER_RESOLUTION = {16: 4096, 32: 8192, 64: 32768}
POINTS_DIR = "points"  # folder of labelled surface points beside the HDF5 file
LABELLED_POINT_COLUMNS = 7  # X Y Z nx ny nz label
LABEL_COLUMN = 6  # the part label is the last of the seven; columns 0-2 are the point
# The toy shapes carry no normals; `export-toy` writes this in the nx ny nz columns
# (the reader ignores them, as the evaluation needs positions and labels only).
NO_NORMAL = 0.0
# BAE-Net's files list query points in sampling order (near-surface cells in raster order,
# then the rest), so a prefix is not a fair subsample. `load_hdf5_set` shuffles each shape's
# points with this seed, which gives the toy data's contract: any prefix is a fair sample
# (`trainer.measure` scores the first points of every shape).
SHUFFLE_SEED = 0
COMPRESSION = "gzip"  # what BAE-Net's own files use (read from the sample chairs)
FLOAT_FORMAT = "%.9g"  # 9 significant digits: a float32 survives the text round trip exactly
BINVOX_MAGIC = "#binvox 1"
LOAD_CHUNK = 64  # shapes read and max-pooled at a time: bounds the uint8 copy of the file


# ----------------------------------------------------------------------------- h5py
def _h5py():
    """h5py is imported here only, so the toy path runs without it."""
    try:
        import h5py
    except ImportError as e:
        raise ImportError("reading or writing BAE-Net's HDF5 files needs h5py: pip install h5py") from e
    return h5py


def names_path(path: str) -> str:
    """`chair_vox.hdf5` -> `chair_vox.txt`, the shape-name list BAE-Net keeps beside it."""
    return os.path.splitext(path)[0] + ".txt"


def read_names(path: str) -> list[str]:
    if not os.path.isfile(path):
        raise ValueError(f"{path}: the shape-name list is missing (one name per line, beside the HDF5 file)")
    with open(path) as f:
        return [line.strip() for line in f if line.strip()]


def _check_resolution(what: str, R: int) -> None:
    if R not in RESOLUTIONS:
        raise ValueError(f"{what} must be one of {list(RESOLUTIONS)}, got {R}")


# ----------------------------------------------------------------------------- reading HDF5
def _dataset(f, key: str, path: str):
    if key not in f:
        raise ValueError(f"{path}: no dataset '{key}' (it holds {sorted(f.keys())})")
    return f[key]


def _check_voxels(voxels, path: str) -> int:
    """Number of shapes S of a `voxels` dataset of shape (S, 64, 64, 64, 1)."""
    if voxels.ndim != 5 or voxels.shape[1:] != (FILE_RESOLUTION,) * 3 + (1,):
        raise ValueError(f"{path}: 'voxels' must have shape (S, 64, 64, 64, 1), got {voxels.shape}")
    return voxels.shape[0]


def read_encoder_voxels(f, path: str, R: int) -> np.ndarray:
    """The encoder's input V: (S, R, R, R) float32, the 64^3 grid max-pooled to R (so thin
    parts survive), read LOAD_CHUNK shapes at a time."""
    voxels = _dataset(f, "voxels", path)
    S = _check_voxels(voxels, path)
    out = np.empty((S, R, R, R), np.float32)
    for start in range(0, S, LOAD_CHUNK):
        chunk = voxels[start:start + LOAD_CHUNK, ..., 0]  # (s, 64, 64, 64) uint8
        out[start:start + len(chunk)] = [max_pool_grid(g, FILE_RESOLUTION // R) for g in chunk]
    return out


def read_query_points(f, path: str, R: int, n_shapes: int) -> tuple[np.ndarray, np.ndarray]:
    """`points_R` -> cell centres (S, P, 3) float32 and `values_R` -> V[p] (S, P) float32."""
    indices = _dataset(f, f"points_{R}", path)[:]  # (S, P, 3) uint8
    values = _dataset(f, f"values_{R}", path)[:]  # (S, P, 1) uint8
    if indices.ndim != 3 or indices.shape[0] != n_shapes or indices.shape[2] != 3:
        raise ValueError(f"{path}: 'points_{R}' must have shape ({n_shapes}, P, 3), got {indices.shape}")
    if values.shape != indices.shape[:2] + (1,):
        raise ValueError(f"{path}: 'values_{R}' must have shape {indices.shape[:2] + (1,)} to match "
                         f"'points_{R}' {indices.shape}, got {values.shape}")
    if indices.size and indices.max() >= R:
        raise ValueError(f"{path}: 'points_{R}' holds grid index {indices.max()}, beyond 0..{R - 1}")
    if not np.isin(values, (0, 1)).all():
        raise ValueError(f"{path}: 'values_{R}' must hold occupancies 0 or 1")
    return cell_centres(indices, R).astype(np.float32), values[..., 0].astype(np.float32)


def shuffle_points(points: np.ndarray, values: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The same shapes with each shape's query points in a random order (see SHUFFLE_SEED)."""
    rng = np.random.default_rng(seed)
    points, values = points.copy(), values.copy()
    for s in range(len(values)):  # one shape at a time: no (S, P) index array for big files
        order = rng.permutation(values.shape[1])  # (P,)
        points[s], values[s] = points[s, order], values[s, order]
    return points, values


# ----------------------------------------------------------------------------- labelled points
def bae_to_voxel_frame(xyz: np.ndarray) -> np.ndarray:
    """BAE-Net's labelled point (X, Y, Z) is the voxel-frame point (Z, Y, -X)."""
    return np.stack([xyz[:, 2], xyz[:, 1], -xyz[:, 0]], axis=1)  # (Q, 3)


def voxel_to_bae_frame(p: np.ndarray) -> np.ndarray:
    """The inverse: a voxel-frame point (x, y, z) is written as (X, Y, Z) = (-z, y, x)."""
    return np.stack([-p[:, 2], p[:, 1], p[:, 0]], axis=1)  # (Q, 3)


def read_labelled_points(path: str) -> tuple[np.ndarray, np.ndarray]:
    """One `points/<name>.txt`: voxel-frame points (Q, 3) float32 and raw labels (Q,) int64."""
    with open(path) as f:
        text = f.read()
    if not text.strip():
        raise ValueError(f"{path}: no labelled points")
    try:
        rows = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)  # (Q, 7)
    except ValueError as e:
        raise ValueError(f"{path}: not lines of '{LABELLED_POINT_COLUMNS} numbers' X Y Z nx ny nz label: {e}") from e
    if rows.shape[1] != LABELLED_POINT_COLUMNS:
        raise ValueError(f"{path}: lines must be X Y Z nx ny nz label ({LABELLED_POINT_COLUMNS} "
                         f"numbers), got {rows.shape[1]}")
    labels = rows[:, LABEL_COLUMN]
    if not np.array_equal(labels, np.round(labels)):
        raise ValueError(f"{path}: part labels (last column) must be integers")
    return bae_to_voxel_frame(rows[:, :3]).astype(np.float32), labels.astype(np.int64)


def remap_labels(raw_labels: list) -> tuple[list, np.ndarray]:
    """Labels -> 0..K-1 in the order of the split's sorted distinct labels, e.g. ShapeNet Part's
    chair {12, 13, 14, 15} -> {0, 1, 2, 3}. Returns (per-shape (Q_s,) int64 labels, (K,) originals)."""
    distinct = np.unique(np.concatenate(raw_labels))  # (K,) sorted
    return [np.searchsorted(distinct, labels).astype(np.int64) for labels in raw_labels], distinct


def read_points_folder(folder: str, names: list[str]) -> tuple[list, list]:
    """The labelled points of every listed shape: (Q_s, 3) points and (Q_s,) labels in 0..K-1.
    Extra files are allowed (BAE-Net's full and test files can share one folder)."""
    files = [os.path.join(folder, name + ".txt") for name in names]
    missing = [name for name, file in zip(names, files) if not os.path.isfile(file)]
    if missing:
        n_found = len(names) - len(missing)
        raise ValueError(f"{folder}: holds points files for {n_found} of the {len(names)} listed shapes; "
                         f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    pairs = [read_labelled_points(file) for file in files]
    labels, _ = remap_labels([raw for _, raw in pairs])
    return [points for points, _ in pairs], labels


# ----------------------------------------------------------------------------- the loader
def load_hdf5_set(path: str, sample_resolution: int = 16, voxel_resolution: int = 16,
                  names_file: str | None = None, points_dir: str | None = None,
                  shuffle_seed: int | None = SHUFFLE_SEED, with_labels: bool = True) -> ShapeSet:
    """A BAE-Net HDF5 file as a ShapeSet: voxels (S, R_v, R_v, R_v) max-pooled from 64^3, query
    points (S, P, 3) and values (S, P) from `points_<sample_resolution>`, names from
    `names_file` (default: `<stem>.txt` beside the file), labelled surface points from
    `points_dir` (default: `points/` beside the file; absent -> no labels, None fields).
    `shuffle_seed=None` keeps the file's point order; `with_labels=False` skips the labelled
    points (training never uses them, and a shared `points/` may hold only the test shapes)."""
    _check_resolution("sample_resolution", sample_resolution)
    _check_resolution("voxel_resolution", voxel_resolution)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        voxels = read_encoder_voxels(f, path, voxel_resolution)  # (S, R, R, R)
        points, values = read_query_points(f, path, sample_resolution, len(voxels))  # (S, P, 3), (S, P)
    if shuffle_seed is not None:
        points, values = shuffle_points(points, values, shuffle_seed)
    names_file = names_file or names_path(path)
    names = read_names(names_file)
    if len(names) != len(voxels):
        raise ValueError(f"{names_file}: lists {len(names)} shape names but {path} holds {len(voxels)} shapes")
    if not with_labels:
        points_dir = None
    elif points_dir is None:
        default = os.path.join(os.path.dirname(os.path.abspath(path)), POINTS_DIR)
        points_dir = default if os.path.isdir(default) else None
    elif not os.path.isdir(points_dir):
        raise ValueError(f"{points_dir}: no such folder of labelled points")
    surface_points = surface_labels = part_names = None
    if points_dir is not None:
        surface_points, surface_labels = read_points_folder(points_dir, names)
        n_parts = int(max(labels.max() for labels in surface_labels)) + 1
        part_names = [f"part{k}" for k in range(n_parts)]  # the files name no parts
    return ShapeSet(voxels=torch.from_numpy(voxels), points=torch.from_numpy(points),
                    values=torch.from_numpy(values), surface_points=surface_points,
                    surface_labels=surface_labels, part_names=part_names, names=names, structures=None)


# ----------------------------------------------------------------------------- binvox
def _header_field(f, path: str, key: str) -> list[str]:
    line = f.readline().decode("ascii", "replace").split()
    if not line or line[0] != key:
        raise ValueError(f"{path}: malformed binvox header: expected a '{key}' line, got {' '.join(line)!r}")
    return line[1:]


def read_binvox(path: str) -> tuple[np.ndarray, np.ndarray, float]:
    """A `.binvox` file -> (occupancy (R, R, R) bool in this project's x, y, z axis order,
    translate (3,), scale). The voxels fill [translate, translate + scale]^3; BAE-Net's
    64^3 files use translate -0.5 and scale 1, the cube the cell centres live in."""
    with open(path, "rb") as f:
        magic = f.readline().decode("ascii", "replace").strip()
        if magic != BINVOX_MAGIC:
            raise ValueError(f"{path}: malformed binvox header: first line is {magic!r}, not {BINVOX_MAGIC!r}")
        try:
            dims = [int(d) for d in _header_field(f, path, "dim")]
            translate = np.array([float(t) for t in _header_field(f, path, "translate")])
            scale = float(_header_field(f, path, "scale")[0])
        except (IndexError, ValueError) as e:
            raise ValueError(f"{path}: malformed binvox header: {e}") from e
        if len(dims) != 3 or len(translate) != 3:
            raise ValueError(f"{path}: malformed binvox header: dim and translate need 3 numbers")
        _header_field(f, path, "data")
        runs = np.frombuffer(f.read(), dtype=np.uint8)
    if len(runs) % 2:
        raise ValueError(f"{path}: the run-length data is not (value, count) byte pairs")
    # Run-length encoding: (value, count) byte pairs, expanded in file order.
    flat = np.repeat(runs[0::2].astype(bool), runs[1::2])  # (d0 * d1 * d2,)
    if len(flat) != np.prod(dims):
        raise ValueError(f"{path}: the runs cover {len(flat)} voxels, dim {dims} needs {np.prod(dims)}")
    # binvox writes y fastest, then z, then x: read in C order, the array is indexed
    # [x, z, y]. Swapping the last two axes gives [x, y, z]. Checked against the sample
    # chairs: after fill_solid this is the only one of the 48 axis permutations and flips
    # that equals BAE-Net's `voxels` (and it equals them voxel for voxel).
    return flat.reshape(dims).transpose(0, 2, 1), translate, scale  # (R, R, R)


def fill_solid(grid: np.ndarray) -> np.ndarray:
    """BAE-Net's voxels are solid: an empty cell becomes occupied unless a 6-connected path
    of empty cells leads from it to the grid's border. (R, R, R) bool -> (R, R, R) bool."""
    from skimage.segmentation import flood

    shell = np.pad(grid.astype(bool), 1)  # an empty layer around: the outside is one region
    outside = flood(shell, (0, 0, 0), connectivity=1)  # connectivity 1 = 6 face neighbours
    return ~outside[1:-1, 1:-1, 1:-1]


# ----------------------------------------------------------------------------- writing HDF5
def sample_training_points(grid64: np.ndarray, rng) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """For R in 16/32/64: query cell indices (P_R, 3) uint8 and their values (P_R,) uint8 in
    the 64^3 grid max-pooled to R, sampled near the surface then uniformly (as toy_data)."""
    out = {}
    for R, n_points in POINTS_PER_RESOLUTION.items():
        grid = max_pool_grid(grid64, FILE_RESOLUTION // R)  # (R, R, R)
        cells = sample_query_cells(grid, n_points, rng)  # (P,) flat indices
        indices = np.stack(np.unravel_index(cells, grid.shape), axis=1)  # (P, 3)
        out[R] = indices.astype(np.uint8), grid.reshape(-1)[cells].astype(np.uint8)
    return out


def write_hdf5_set(path: str, voxels64: np.ndarray, names: list[str], rng_seed: int = 0) -> None:
    """Write shapes (S, 64, 64, 64) bool in BAE-Net's layout, plus the name list beside it.
    Shape i's points depend only on (rng_seed, i)."""
    voxels64 = np.asarray(voxels64)
    if voxels64.ndim != 4 or voxels64.shape[1:] != (FILE_RESOLUTION,) * 3:
        raise ValueError(f"{path}: shapes to write must be (S, 64, 64, 64), got {voxels64.shape}")
    if len(names) != len(voxels64):
        raise ValueError(f"{path}: {len(names)} names for {len(voxels64)} shapes")
    if any(not name.strip() or name != name.strip() or "\n" in name for name in names):
        raise ValueError(f"{path}: shape names must be non-empty single lines without outer spaces")
    h5py = _h5py()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    S = len(voxels64)
    samples = [sample_training_points(v.astype(bool), np.random.default_rng([rng_seed, i]))
               for i, v in enumerate(voxels64)]
    with h5py.File(path, "w") as f:
        f.create_dataset("voxels", data=voxels64.astype(np.uint8)[..., None], compression=COMPRESSION)
        for R, P in POINTS_PER_RESOLUTION.items():
            indices = np.stack([s[R][0] for s in samples])  # (S, P, 3)
            values = np.stack([s[R][1] for s in samples]).reshape(S, P, 1)  # (S, P, 1)
            f.create_dataset(f"points_{R}", data=indices, compression=COMPRESSION)
            f.create_dataset(f"values_{R}", data=values, compression=COMPRESSION)
    with open(names_path(path), "w") as f:
        f.writelines(name + "\n" for name in names)


def write_labelled_points(folder: str, names: list[str], surface_points: list, surface_labels: list) -> None:
    """`folder/<name>.txt` per shape, lines `X Y Z nx ny nz label` in BAE-Net's frame, so that
    `read_labelled_points` gives back the voxel-frame points."""
    for name, points, labels in zip(names, surface_points, surface_labels):
        file = os.path.join(folder, name + ".txt")
        os.makedirs(os.path.dirname(file), exist_ok=True)
        rows = np.concatenate([voxel_to_bae_frame(np.asarray(points, np.float64)),
                               np.full((len(points), 3), NO_NORMAL),
                               np.asarray(labels, np.float64)[:, None]], axis=1)  # (Q, 7)
        np.savetxt(file, rows, fmt=[FLOAT_FORMAT] * LABEL_COLUMN + ["%d"])


def convert_binvox_folder(folder: str, out: str, rng_seed: int = 0) -> list[str]:
    """Every `.binvox` of a folder (sorted by name; names = file stems) -> solid 64^3 voxels
    and query points in `out`. Returns the names."""
    if not os.path.isdir(folder):
        raise ValueError(f"{folder}: no such folder of .binvox files")
    files = sorted(name for name in os.listdir(folder) if name.endswith(".binvox"))
    if not files:
        raise ValueError(f"{folder}: no .binvox files")
    grids = []
    for name in files:
        grid, _, _ = read_binvox(os.path.join(folder, name))
        if grid.shape != (FILE_RESOLUTION,) * 3:
            raise ValueError(f"{os.path.join(folder, name)}: a {grid.shape} grid; BAE-Net's layout needs 64^3")
        grids.append(fill_solid(grid))
    names = [os.path.splitext(name)[0] for name in files]
    write_hdf5_set(out, np.stack(grids), names, rng_seed)
    return names


def export_toy(category: str, out: str, n_shapes: int = 100, split: str = "test", seed: int = 0,
               n_surface: int = 1024) -> ShapeSet:
    """A toy collection (64^3 voxels) in BAE-Net's layout, with `points/` labelled points.
    Its surface points are those of `make_toy_set` with the trainer's default sampling
    (sample_resolution 16, 2,048 points), so they equal the toy test set's. Returns the set."""
    toy = make_toy_set(category, split, n_shapes=n_shapes, seed=seed, voxel_resolution=FILE_RESOLUTION,
                       n_surface=n_surface, base_resolution=FILE_RESOLUTION)
    write_hdf5_set(out, toy.voxels.numpy() > 0.5, toy.names, rng_seed=seed)
    folder = os.path.join(os.path.dirname(os.path.abspath(out)), POINTS_DIR)
    write_labelled_points(folder, toy.names, toy.surface_points, toy.surface_labels)
    return toy


# ----------------------------------------------------------------------------- command line
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Write data in BAE-Net's HDF5 layout.")
    sub = ap.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("from-binvox", help="a folder of 64^3 .binvox files -> OUT.hdf5 (+ OUT.txt)")
    conv.add_argument("folder")
    conv.add_argument("out")
    conv.add_argument("--seed", type=int, default=0, help="seed of the query-point sampling")
    toy = sub.add_parser("export-toy", help="a toy collection -> OUT.hdf5 (+ OUT.txt, points/)")
    toy.add_argument("category", choices=sorted(CATEGORIES))
    toy.add_argument("out")
    toy.add_argument("--n-shapes", type=int, default=100, help="default: the trainer's n_test")
    toy.add_argument("--split", choices=SPLITS, default="test")
    toy.add_argument("--seed", type=int, default=0, help="toy data seed (the trainer's data_seed)")
    toy.add_argument("--n-surface", type=int, default=1024, help="labelled points per shape")
    args = ap.parse_args(argv)
    t0 = time.time()
    try:
        if args.command == "from-binvox":
            names = convert_binvox_folder(args.folder, args.out, args.seed)
            print(f"{args.out}: {len(names)} shapes from {args.folder} in {time.time() - t0:.1f} s")
        else:
            shapes = export_toy(args.category, args.out, args.n_shapes, args.split, args.seed, args.n_surface)
            present = np.unique(np.concatenate(shapes.surface_labels))
            print(f"{args.out}: {len(shapes)} toy {args.category} shapes with labelled points "
                  f"in {time.time() - t0:.1f} s")
            if len(present) < len(shapes.part_names):
                print(f"note: only parts {present.tolist()} of {shapes.part_names} occur; reading the "
                      f"file back numbers the occurring ones 0..{len(present) - 1}")
    except (ValueError, OSError) as e:
        print(f"paper_data.py: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
