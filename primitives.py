"""Solid primitives with analytic inside-tests and area-uniform surface samples.

The building blocks of `toy_data.py`'s shapes (the stand-in for the paper's ShapeNet Part
data, Section 4): boxes, cylinders, frusta and ellipsoids, each with a part label, placed
by a centre, a size and an optional rotation. `toy_data.py` evaluates their inside-tests at
voxel centres to make the occupancy grid V and samples their surfaces for labelled points.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

INSIDE_MARGIN = 1e-4  # "strictly inside": deeper than float noise on the primitive's surface
# An ellipsoid's area has no closed form; Knud Thomsen's p = 1.6075 approximation is within
# 1.1%, and the area only shares the surface samples out among a shape's primitives.
THOMSEN_EXPONENT = 1.6075
# The 8 corners of the cube [-1, 1]^3, (8, 3): scaled by a primitive's half box, its local
# bounding box's corners. Made once, not at every call of `world_bounds`.
UNIT_CORNERS = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T


@dataclass
class Primitive:
    """One solid. `size` is half-extents in the local frame: box (hx, hy, hz), cylinder
    (r, h/2, r), ellipsoid (rx, ry, rz), frustum (r_bottom, h/2, r_top); axis y is the
    cylinder/frustum axis. `rotation` columns are the local axes in world coordinates."""
    kind: str
    centre: np.ndarray  # (3,)
    size: np.ndarray  # (3,)
    label: int
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3)

    def local(self, p):  # world (n, 3) -> local (n, 3)
        return (p - self.centre) @ self.rotation

    def depth(self, p):
        """Signed depth of each point of p (n, 3): > 0 inside, 0 on the surface, < 0 outside
        (exact in sign, not a Euclidean distance)."""
        q, (a, b, c) = self.local(p), self.size  # (n, 3)
        if self.kind == "box":  # the least of the three sides' depths (np.min over axis 1 is slower)
            d = self.size - np.abs(q)  # (n, 3)
            return np.minimum(np.minimum(d[:, 0], d[:, 1]), d[:, 2])
        if self.kind == "ellipsoid":
            return (1.0 - np.linalg.norm(q / self.size, axis=1)) * self.size.min()
        radial = np.hypot(q[:, 0], q[:, 2])
        radius = a if self.kind == "cylinder" else a + (c - a) * (q[:, 1] + b) / (2 * b)
        return np.minimum(radius - radial, b - np.abs(q[:, 1]))

    def inside_on_grid(self, axes):
        """(nx, ny, nz) bool: depth > 0 at every point of the grid axes[0] x axes[1] x axes[2]
        (three 1-D float64 coordinate arrays), the same values as `depth` on the meshgrid.

        An unrotated box, cylinder or frustum is tested axis by axis and broadcast: its
        local coordinates are world coordinates minus the centre on each axis separately
        (multiplying by the identity rotation is exact), and min(d_1, d_2) > 0 holds exactly
        where d_1 > 0 and d_2 > 0, so no (nx * ny * nz, 3) array is made. Anything else is
        tested point by point."""
        if self.kind == "ellipsoid" or not np.array_equal(self.rotation, np.eye(3)):
            xyz = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # (nx, ny, nz, 3)
            return self.depth(xyz.reshape(-1, 3)).reshape(xyz.shape[:3]) > 0
        qx, qy, qz = (np.asarray(x, dtype=np.float64) - c for x, c in zip(axes, self.centre))
        qx, qy, qz = qx[:, None, None], qy[None, :, None], qz[None, None, :]  # broadcastable
        a, b, c = self.size
        if self.kind == "box":
            return (a - np.abs(qx) > 0) & (b - np.abs(qy) > 0) & (c - np.abs(qz) > 0)
        radius = a if self.kind == "cylinder" else a + (c - a) * (qy + b) / (2 * b)
        return (radius - np.hypot(qx, qz) > 0) & (b - np.abs(qy) > 0)

    def half_box(self):  # half-extents of the local bounding box
        a, b, c = self.size
        return np.array([max(a, c), b, max(a, c)]) if self.kind == "frustum" else self.size

    def thickness(self):  # thinnest side of the local bounding box (a frustum: its wide end)
        return 2 * self.half_box().min()

    def world_bounds(self):  # (2, 3) min and max corners of the world bounding box
        world = UNIT_CORNERS * self.half_box() @ self.rotation.T + self.centre  # (8, 3)
        return np.stack([world.min(0), world.max(0)])

    def area(self):
        a, b, c = self.size
        if self.kind == "box":
            return 8 * (a * b + b * c + a * c)
        if self.kind == "cylinder":
            return 2 * np.pi * a * (2 * b) + 2 * np.pi * a * a
        if self.kind == "frustum":
            return np.pi * (a + c) * np.hypot(a - c, 2 * b) + np.pi * (a * a + c * c)
        k = THOMSEN_EXPONENT  # ellipsoid: Thomsen's approximation
        return 4 * np.pi * (((a * b) ** k + (b * c) ** k + (a * c) ** k) / 3) ** (1 / k)

    def sample_surface(self, n, rng):
        """n points (n, 3) uniform by area on the surface, in world coordinates."""
        a, b, c = self.size
        if self.kind == "box":
            faces = np.array([b * c, a * c, a * b])  # area of the face pair normal to x, y, z
            axis = rng.choice(3, n, p=faces / faces.sum())  # (n,)
            q = (2 * rng.random((n, 3)) - 1) * self.size  # (n, 3) uniform in the box
            q[np.arange(n), axis] = rng.choice([-1.0, 1.0], n) * self.size[axis]  # onto a face
        elif self.kind == "ellipsoid":
            q = np.zeros((0, 3))
            while len(q) < n:  # rejection: acceptance >= (min radius / max radius)
                unit = rng.normal(size=(2 * n, 3))
                unit /= np.linalg.norm(unit, axis=1, keepdims=True)  # (2n, 3) uniform on the sphere
                # u -> diag(a, b, c) u scales area by abc * |u / (a, b, c)|: accept in proportion
                stretch = np.linalg.norm(unit / self.size, axis=1) * self.size.min()  # in (0, 1]
                q = np.concatenate([q, unit[rng.random(2 * n) < stretch] * self.size])
            q = q[:n]
        else:  # cylinder or frustum: side, bottom cap, top cap
            r_top = a if self.kind == "cylinder" else c
            side = np.pi * (a + r_top) * np.hypot(a - r_top, 2 * b)
            areas = np.array([side, np.pi * a * a, np.pi * r_top ** 2])
            part = rng.choice(3, n, p=areas / areas.sum())  # 0 side, 1 bottom, 2 top
            angle, u, v = 2 * np.pi * rng.random(n), rng.random(n), rng.random(n)
            # side: height fraction t with density ~ radius(t), by the inverse CDF
            if abs(r_top - a) < 1e-9:
                t = u
            else:
                t = (np.sqrt(a * a + u * (r_top ** 2 - a * a)) - a) / (r_top - a)
            cap_radius = np.where(part == 1, a, r_top) * np.sqrt(v)  # uniform on a disc
            radius = np.where(part == 0, a + (r_top - a) * t, cap_radius)
            y = np.where(part == 0, (2 * t - 1) * b, np.where(part == 1, -b, b))
            q = np.stack([radius * np.cos(angle), y, radius * np.sin(angle)], axis=1)  # (n, 3)
        return q @ self.rotation.T + self.centre


def box(centre, size, label):  # size: full extents (x, y, z)
    return Primitive("box", np.asarray(centre, float), np.asarray(size, float) / 2, label)


def cylinder(centre, radius, height, label):  # axis y
    size = np.array([radius, height / 2, radius])
    return Primitive("cylinder", np.asarray(centre, float), size, label)


def frustum(centre, r_bottom, r_top, height, label):  # axis y, a cone with its tip cut off
    size = np.array([r_bottom, height / 2, r_top])
    return Primitive("frustum", np.asarray(centre, float), size, label)


def ellipsoid(centre, radii, label):
    return Primitive("ellipsoid", np.asarray(centre, float), np.asarray(radii, float), label)


def rotated(prims, pivot, angle, axis):
    """Rotate primitives by `angle` (radians) about world axis 0 (x) or 2 (z) through pivot."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == 0:
        turn = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    else:
        turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pivot = np.asarray(pivot, float)
    return [Primitive(p.kind, pivot + turn @ (p.centre - pivot), p.size, p.label, turn @ p.rotation)
            for p in prims]
