"""Visual meshes (OBJ with texture coordinates) and texture images of the catalog's objects.

pybullet's primitive visual shapes map a texture onto a box in a way that hides most of it; our
own meshes put the whole texture on every face. Collision shapes stay pybullet primitives.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from scenes.catalog import ObjectSpec, Part
from scenes.files import replaced_atomically
from scenes.textures import texture

CYLINDER_SEGMENTS = 24  # facets around a cylinder


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx  # pybullet's (and URDF's) fixed-axis roll, pitch, yaw


def _box_mesh(size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, uvs and triangles of a box whose every face shows the whole texture, unmirrored
    when seen from outside: on each face the texture's (u, v) axes and the outward normal form a
    right-handed frame."""
    half = np.asarray(size) / 2
    verts, uvs, tris = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_axis, v_axis = (axis + 1) % 3, (axis + 2) % 3  # e_u × e_v = e_axis
            base = len(verts)
            for cu, cv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):  # counter-clockwise from outside
                p = np.zeros(3)
                p[axis] = sign * half[axis]
                p[u_axis] = sign * cu * half[u_axis]  # u runs backwards on the negative face
                p[v_axis] = cv * half[v_axis]
                verts.append(p)
                uvs.append(((cu + 1) / 2, (cv + 1) / 2))
            tris += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.array(verts), np.array(uvs), np.array(tris)


def _cylinder_mesh(radius: float, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A cylinder along z: the texture wraps once around the side; each cap shows it whole."""
    n = CYLINDER_SEGMENTS
    verts, uvs, tris = [], [], []
    for i in range(n + 1):  # side, with a duplicated seam column for the wrap
        a = 2 * np.pi * i / n
        for z, v in ((-length / 2, 0.0), (length / 2, 1.0)):
            verts.append((radius * np.cos(a), radius * np.sin(a), z))
            uvs.append((i / n, v))
    for i in range(n):
        b = 2 * i
        tris += [(b, b + 2, b + 3), (b, b + 3, b + 1)]
    for z, flip in ((-length / 2, True), (length / 2, False)):
        centre = len(verts)
        verts.append((0.0, 0.0, z))
        uvs.append((0.5, 0.5))
        u_sign = -1.0 if flip else 1.0  # the bottom cap is seen from below: mirror its u
        for i in range(n):
            a = 2 * np.pi * i / n
            verts.append((radius * np.cos(a), radius * np.sin(a), z))
            uvs.append((0.5 + u_sign * 0.5 * np.cos(a), 0.5 + 0.5 * np.sin(a)))
        for i in range(n):
            t = (centre, centre + 1 + i, centre + 1 + (i + 1) % n)
            tris.append((t[0], t[2], t[1]) if flip else t)
    return np.array(verts, float), np.array(uvs, float), np.array(tris)


def part_mesh(part: Part) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part's triangle mesh in the object's frame."""
    if part.kind == "box":
        v, uv, t = _box_mesh(part.size)
    elif part.kind == "cylinder":
        v, uv, t = _cylinder_mesh(*part.size)
    else:
        raise ValueError(f"unknown part kind {part.kind!r}; valid: box, cylinder")
    return v @ rpy_matrix(part.rpy).T + np.asarray(part.offset), uv, t


def object_obj_text(spec: ObjectSpec) -> str:
    """All parts of the object merged into one Wavefront OBJ."""
    lines, base = [f"# {spec.name}"], 0
    for part in spec.parts:
        v, uv, t = part_mesh(part)
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
        lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in t + base + 1]
        base += len(v)
    return "\n".join(lines) + "\n"


@dataclass
class AssetDir:
    """A folder of generated meshes and textures, removed with the object (or on `cleanup`)."""

    _tmp: tempfile.TemporaryDirectory = field(
        default_factory=lambda: tempfile.TemporaryDirectory(prefix="occlpick_assets_"))

    @property
    def root(self) -> Path:
        return Path(self._tmp.name)

    def mesh(self, spec: ObjectSpec) -> str:
        path = self.root / f"{spec.id:02d}_{spec.name}.obj"
        if not path.exists():
            with replaced_atomically(path) as tmp:  # a scratch file: no fsync
                tmp.write_text(object_obj_text(spec))
        return str(path)

    def texture(self, spec: ObjectSpec) -> str:
        path = self.root / f"{spec.id:02d}_{spec.name}.png"
        if not path.exists():
            with replaced_atomically(path) as tmp:
                if not cv2.imwrite(str(tmp), texture(spec)[:, :, ::-1]):
                    raise OSError(f"cannot write the texture {path}")
        return str(path)

    def cleanup(self) -> None:
        self._tmp.cleanup()
