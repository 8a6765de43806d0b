"""Textured triangle meshes of the synthetic scene's primitives, with exact surface geometry.

Every shape is centred on its own frame's origin (the object frame); ``T @ p`` puts object-frame
points in the world. Each shape can sample points on its surface and measure the distance of
object-frame points to its (faceted) surface, which the tests use as ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """A triangle mesh with per-vertex UVs, as PyBullet's ``GEOM_MESH`` visual shape wants it."""

    vertices: np.ndarray
    """(V, 3) float64 vertex positions in the object frame, metres."""
    normals: np.ndarray
    """(V, 3) float64 unit normals."""
    uvs: np.ndarray
    """(V, 2) float64 texture coordinates in [0, 1]."""
    indices: np.ndarray
    """(F*3,) int triangle corner indices, counter-clockwise seen from outside."""


def _quad(corners: np.ndarray, uv_rect: tuple[float, float, float, float], normal: np.ndarray):
    """Four corners (4, 3), counter-clockwise seen from outside -> (verts, normals, uvs, tris)."""
    u0, v0, u1, v1 = uv_rect
    uvs = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
    return corners, np.repeat(normal[None], 4, 0), uvs, np.array([0, 1, 2, 0, 2, 3])


def _assemble(parts) -> Mesh:
    verts, norms, uvs, idx, off = [], [], [], [], 0
    for v, n, t, i in parts:
        verts.append(v)
        norms.append(n)
        uvs.append(t)
        idx.append(i + off)
        off += len(v)
    return Mesh(np.concatenate(verts), np.concatenate(norms), np.concatenate(uvs), np.concatenate(idx))


@dataclass
class Box:
    """Axis-aligned box centred on the origin with full side lengths ``size`` (sx, sy, sz) metres."""

    size: tuple[float, float, float]

    @property
    def half(self) -> np.ndarray:
        return np.asarray(self.size, np.float64) / 2

    @property
    def footprint_radius(self) -> float:
        """Radius of the smallest vertical cylinder holding the box (for collision-free placement)."""
        return float(np.hypot(*self.half[:2]))

    def mesh(self, faces_inward: bool = False) -> Mesh:
        """Six faces, each mapping a distinct tile of the texture (a 3x2 atlas) so no two faces
        look the same. ``faces_inward`` flips the winding and normals (a room seen from inside)."""
        hx, hy, hz = self.half
        c = np.array([[sx * hx, sy * hy, sz * hz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
        # Corner order per face is counter-clockwise seen from outside.
        faces = [
            ([1, 3, 7, 5], [1, 0, 0]),
            ([2, 0, 4, 6], [-1, 0, 0]),
            ([3, 2, 6, 7], [0, 1, 0]),
            ([0, 1, 5, 4], [0, -1, 0]),
            ([4, 5, 7, 6], [0, 0, 1]),
            ([2, 3, 1, 0], [0, 0, -1]),
        ]
        parts = []
        for k, (ids, n) in enumerate(faces):
            col, row = k % 3, k // 3
            rect = (col / 3, row / 2, (col + 1) / 3, (row + 1) / 2)
            corners = c[ids]
            normal = np.asarray(n, np.float64)
            if faces_inward:
                corners, normal = corners[::-1], -normal
            parts.append(_quad(corners, rect, normal))
        return _assemble(parts)

    def surface_distance(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) object-frame points -> (N,) unsigned distance to the box surface, metres."""
        q = np.abs(np.asarray(p, np.float64)) - self.half
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        inside = np.minimum(q.max(axis=1), 0)
        return np.abs(outside + inside)

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points uniformly distributed over the surface area."""
        h = self.half
        areas = np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1], h[0] * h[1]])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(n, 3)) * h
        axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
        p[np.arange(n), axis] = sign * h[axis]
        return p


@dataclass
class Cylinder:
    """Vertical prism with ``segments`` sides approximating a cylinder of ``radius``, ``height``."""

    radius: float
    height: float
    segments: int = 32

    @property
    def footprint_radius(self) -> float:
        return float(self.radius)

    def _angles(self) -> np.ndarray:
        return np.linspace(0, 2 * np.pi, self.segments + 1)

    def mesh(self) -> Mesh:
        a = self._angles()
        r, hz = self.radius, self.height / 2
        parts = []
        for k in range(self.segments):
            p0 = np.array([r * np.cos(a[k]), r * np.sin(a[k])])
            p1 = np.array([r * np.cos(a[k + 1]), r * np.sin(a[k + 1])])
            corners = np.array([[*p0, -hz], [*p1, -hz], [*p1, hz], [*p0, hz]])
            mid = (a[k] + a[k + 1]) / 2
            # The side wraps the lower 2/3 of the texture once around.
            rect = (k / self.segments, 0.0, (k + 1) / self.segments, 2 / 3)
            parts.append(_quad(corners, rect, np.array([np.cos(mid), np.sin(mid), 0.0])))
        # Caps: fans whose UVs map the disc into the top third of the texture (left / right half).
        for sign, u_off in ((1.0, 0.0), (-1.0, 0.5)):
            ring = np.stack([r * np.cos(a[:-1]), r * np.sin(a[:-1]), np.full(self.segments, sign * hz)], 1)
            v = np.concatenate([[[0, 0, sign * hz]], ring])
            uv = np.concatenate([[[0.25, 5 / 6]], np.stack([0.25 + 0.24 * np.cos(a[:-1]), 5 / 6 + 0.16 * np.sin(a[:-1])], 1)])
            uv[:, 0] += u_off
            tris = []
            for k in range(self.segments):
                i, j = 1 + k, 1 + (k + 1) % self.segments
                tris += [0, i, j] if sign > 0 else [0, j, i]
            parts.append((v, np.repeat([[0, 0, sign]], len(v), 0).astype(float), uv, np.array(tris)))
        return _assemble(parts)

    def surface_distance(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) object-frame points -> (N,) unsigned distance to the faceted prism surface."""
        p = np.asarray(p, np.float64)
        n = self.segments
        mids = (self._angles()[:-1] + self._angles()[1:]) / 2
        apothem = self.radius * np.cos(np.pi / n)
        # Signed distance of a convex prism ~ max over its face planes (exact on/near the surface
        # away from edges, which is where the tests sample).
        radial = p[:, :2] @ np.stack([np.cos(mids), np.sin(mids)], 0) - apothem
        sd = np.maximum(radial.max(axis=1), np.abs(p[:, 2]) - self.height / 2)
        return np.abs(sd)

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points on the faceted surface, uniform over area."""
        seg = self.segments
        side_len = 2 * self.radius * np.sin(np.pi / seg)
        side_area = seg * side_len * self.height
        cap_area = 0.5 * seg * self.radius**2 * np.sin(2 * np.pi / seg)
        kind = rng.choice(3, size=n, p=np.array([side_area, cap_area, cap_area]) / (side_area + 2 * cap_area))
        a = self._angles()
        k = rng.integers(0, seg, size=n)
        p0 = np.stack([np.cos(a[k]), np.sin(a[k])], 1) * self.radius
        p1 = np.stack([np.cos(a[k + 1]), np.sin(a[k + 1])], 1) * self.radius
        t = rng.uniform(0, 1, size=(n, 1))
        out = np.zeros((n, 3))
        side = kind == 0
        out[side, :2] = (p0 + t * (p1 - p0))[side]
        out[side, 2] = rng.uniform(-self.height / 2, self.height / 2, size=side.sum())
        # Uniform point in triangle (0, p0, p1) for the caps.
        s1, s2 = rng.uniform(0, 1, size=(2, n))
        flip = s1 + s2 > 1
        s1[flip], s2[flip] = 1 - s1[flip], 1 - s2[flip]
        cap_xy = s1[:, None] * p0 + s2[:, None] * p1
        cap = ~side
        out[cap, :2] = cap_xy[cap]
        out[cap, 2] = np.where(kind[cap] == 1, self.height / 2, -self.height / 2)
        return out


Shape = Box | Cylinder
