"""The catalog's objects as exact solids: closest surface points and camera rays' first hits.

Every object of the catalog is a union of boxes and cylinders (`scenes.catalog.Part`), so the
two questions the amodal completion asks of a shape, for thousands of points per fit, have
closed-form answers:

- where is the surface nearest a point, and which way does it face there (ICP, point to plane);
- how far along a camera ray is the shape first hit (its depth image).

The per-point math is written out in plain loops and compiled with numba: numpy's many small
array operations cost some 10 times more here. A solid is one row of a `parts` array (see
`encode`); lengths are in metres. A cylinder is the true one; the rendered mesh
(`scenes.assets`, 24 facets) lies within 0.9% of its radius of it.
"""
from __future__ import annotations

import numba
import numpy as np

from scenes.assets import rpy_matrix
from scenes.catalog import Part

BOX, CYLINDER = 0.0, 1.0
# a row of `parts`: kind, then the part-to-object rotation (9, row-major), its offset (3) and
# its half extents (3: a box's; a cylinder's radius, radius, half length)
KIND, ROTATION, OFFSET, HALF = 0, slice(1, 10), slice(10, 13), slice(13, 16)
ROW = 16


def encode(parts: tuple[Part, ...]) -> np.ndarray:
    """The object's parts as the rows (P x ROW) that the compiled functions read."""
    rows = np.zeros((len(parts), ROW))
    for row, part in zip(rows, parts):
        if part.kind == "box":
            row[KIND], row[HALF] = BOX, np.asarray(part.size) / 2
        elif part.kind == "cylinder":
            radius, length = part.size
            row[KIND], row[HALF] = CYLINDER, (radius, radius, length / 2)
        else:
            raise ValueError(f"unknown part kind {part.kind!r}; valid: box, cylinder")
        row[ROTATION] = np.asarray(rpy_matrix(part.rpy), float).ravel()
        row[OFFSET] = part.offset
    return rows


def corners(parts: np.ndarray) -> np.ndarray:
    """8 P x 3 corners of the parts' bounding boxes, in the object's frame."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)
    return np.concatenate([(signs * row[HALF]) @ row[ROTATION].reshape(3, 3).T + row[OFFSET]
                           for row in parts])


@numba.njit(cache=True)
def _closest_on_box(x, y, z, hx, hy, hz):
    """The point of the box [-h, h]'s surface nearest (x, y, z), and the surface's normal."""
    cx, cy, cz = min(max(x, -hx), hx), min(max(y, -hy), hy), min(max(z, -hz), hz)
    ox, oy, oz = x - cx, y - cy, z - cz
    gap = np.sqrt(ox * ox + oy * oy + oz * oz)
    if gap > 0.0:  # outside: from the surface to the point is the normal (off a face, an edge)
        return cx, cy, cz, ox / gap, oy / gap, oz / gap
    # inside: out to the nearest face
    fx, fy, fz = hx - abs(x), hy - abs(y), hz - abs(z)
    if fx <= fy and fx <= fz:
        s = 1.0 if x >= 0 else -1.0
        return s * hx, y, z, s, 0.0, 0.0
    if fy <= fz:
        s = 1.0 if y >= 0 else -1.0
        return x, s * hy, z, 0.0, s, 0.0
    s = 1.0 if z >= 0 else -1.0
    return x, y, s * hz, 0.0, 0.0, s


@numba.njit(cache=True)
def _closest_on_cylinder(x, y, z, radius, half_length):
    """The point of the surface of the cylinder along z nearest (x, y, z), and its normal."""
    rho = np.sqrt(x * x + y * y)
    ux, uy = (x / rho, y / rho) if rho > 1e-12 else (1.0, 0.0)
    # the side: the radius out to the wall, the height kept within the side
    sz = min(max(z, -half_length), half_length)
    d_side = np.sqrt((rho - radius) ** 2 + (z - sz) ** 2)
    # the nearer cap: its height, the radius kept within it
    cz = half_length if z >= 0 else -half_length
    cr = min(rho, radius)
    d_cap = np.sqrt((rho - cr) ** 2 + (z - cz) ** 2)
    if d_side <= d_cap:
        qx, qy, qz, d = radius * ux, radius * uy, sz, d_side
        if abs(z) <= half_length:
            return qx, qy, qz, ux, uy, 0.0
    else:
        qx, qy, qz, d = cr * ux, cr * uy, cz, d_cap
        if rho <= radius:
            return qx, qy, qz, 0.0, 0.0, 1.0 if cz > 0 else -1.0
    # beyond the rim: from the rim to the point
    return qx, qy, qz, (x - qx) / d, (y - qy) / d, (z - qz) / d


@numba.njit(cache=True)
def closest_point(parts, x, y, z):
    """The point of the union's surfaces nearest (x, y, z) (object frame), the surface's normal
    there and the distance: (qx, qy, qz, nx, ny, nz, d). Where parts overlap, their inner faces
    count as surface too, as in the mesh."""
    best = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0, np.inf)
    for k in range(parts.shape[0]):
        row = parts[k]
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = (row[1], row[2], row[3], row[4], row[5],
                                                       row[6], row[7], row[8], row[9])
        px, py, pz = x - row[10], y - row[11], z - row[12]
        # object to part frame: the transpose of the part's rotation
        lx = r00 * px + r10 * py + r20 * pz
        ly = r01 * px + r11 * py + r21 * pz
        lz = r02 * px + r12 * py + r22 * pz
        if row[0] == BOX:
            qx, qy, qz, nx, ny, nz = _closest_on_box(lx, ly, lz, row[13], row[14], row[15])
        else:
            qx, qy, qz, nx, ny, nz = _closest_on_cylinder(lx, ly, lz, row[13], row[15])
        d = np.sqrt((lx - qx) ** 2 + (ly - qy) ** 2 + (lz - qz) ** 2)
        if d < best[6]:
            best = (r00 * qx + r01 * qy + r02 * qz + row[10],
                    r10 * qx + r11 * qy + r12 * qz + row[11],
                    r20 * qx + r21 * qy + r22 * qz + row[12],
                    r00 * nx + r01 * ny + r02 * nz,
                    r10 * nx + r11 * ny + r12 * nz,
                    r20 * nx + r21 * ny + r22 * nz, d)
    return best


@numba.njit(cache=True)
def closest_points(parts, points):
    """`closest_point` of each of N points (N x 3): closest points (N x 3), normals (N x 3) and
    distances (N)."""
    n = points.shape[0]
    q, normals, d = np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
    for i in range(n):
        c = closest_point(parts, points[i, 0], points[i, 1], points[i, 2])
        q[i, 0], q[i, 1], q[i, 2] = c[0], c[1], c[2]
        normals[i, 0], normals[i, 1], normals[i, 2] = c[3], c[4], c[5]
        d[i] = c[6]
    return q, normals, d


@numba.njit(cache=True)
def _slab(o, d, h):
    """The interval of t where o + t d lies between the planes -h and h of one axis."""
    if d == 0.0:
        return (-np.inf, np.inf) if abs(o) <= h else (np.inf, -np.inf)
    t1, t2 = (-h - o) / d, (h - o) / d
    return (t1, t2) if t1 < t2 else (t2, t1)


@numba.njit(cache=True)
def _ray_box(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    """Distance along the ray o + t d to the box [-h, h]; inf where it misses."""
    a0, a1 = _slab(ox, dx, hx)
    b0, b1 = _slab(oy, dy, hy)
    c0, c1 = _slab(oz, dz, hz)
    near, far = max(a0, b0, c0), min(a1, b1, c1)
    return near if near <= far and near > 0 else np.inf


@numba.njit(cache=True)
def _ray_cylinder(ox, oy, oz, dx, dy, dz, radius, half_length):
    """Distance along the ray o + t d to the cylinder along z; inf where it misses."""
    best = np.inf
    a = dx * dx + dy * dy
    if a > 1e-12:  # the side: |o + t d|_xy = radius, entering
        b = 2 * (ox * dx + oy * dy)
        disc = b * b - 4 * a * (ox * ox + oy * oy - radius * radius)
        if disc >= 0:
            t = (-b - np.sqrt(disc)) / (2 * a)
            if t > 0 and abs(oz + t * dz) <= half_length:
                best = t
    if dz != 0.0:  # the caps
        for cap in (-half_length, half_length):
            t = (cap - oz) / dz
            x, y = ox + t * dx, oy + t * dy
            if 0 < t < best and x * x + y * y <= radius * radius:
                best = t
    return best


@numba.njit(cache=True)
def ray_hit(parts, ox, oy, oz, dx, dy, dz):
    """Distance (in units of d's length) along the ray o + t d (object frame) to the union's
    first hit; inf where it misses."""
    best = np.inf
    for k in range(parts.shape[0]):
        row = parts[k]
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = (row[1], row[2], row[3], row[4], row[5],
                                                       row[6], row[7], row[8], row[9])
        px, py, pz = ox - row[10], oy - row[11], oz - row[12]
        lox, loy, loz = (r00 * px + r10 * py + r20 * pz, r01 * px + r11 * py + r21 * pz,
                         r02 * px + r12 * py + r22 * pz)
        ldx, ldy, ldz = (r00 * dx + r10 * dy + r20 * dz, r01 * dx + r11 * dy + r21 * dz,
                         r02 * dx + r12 * dy + r22 * dz)
        if row[0] == BOX:
            t = _ray_box(lox, loy, loz, ldx, ldy, ldz, row[13], row[14], row[15])
        else:
            t = _ray_cylinder(lox, loy, loz, ldx, ldy, ldz, row[13], row[15])
        best = min(best, t)
    return best


@numba.njit(cache=True)
def ray_hits(parts, origin, directions):
    """`ray_hit` of the rays from `origin` (3) along each of N `directions` (N x 3)."""
    out = np.empty(directions.shape[0])
    for i in range(directions.shape[0]):
        out[i] = ray_hit(parts, origin[0], origin[1], origin[2], directions[i, 0],
                         directions[i, 1], directions[i, 2])
    return out
