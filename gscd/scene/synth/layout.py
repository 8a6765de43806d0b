"""Seeded layout of the synthetic scene: room, table, objects, their changes, and camera paths.

World frame: metres, z up, origin on the floor under the table centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.cameras import look_at_w2c
from gscd.scene.synth.meshes import Box, Cylinder, Shape

ROOM_SIZE = (6.0, 6.0, 2.6)
"""Room interior (x, y, z) metres; the floor is z = 0."""
TABLE_SIZE = (1.0, 0.7, 0.04)
"""Table top (x, y, thickness) metres."""
TABLE_HEIGHT = 0.75
"""Height of the table's top surface above the floor, metres."""
SCENARIOS = ("mix", "swap", "multi_move", "insert_only")


@dataclass
class SceneObject:
    id: int
    """Label in the object-id images (>= 1; 0 is the static room and table)."""
    name: str
    shape: Shape
    change: str
    """moved | removed | inserted | unchanged."""
    T_pre: np.ndarray | None
    """(4, 4) object-to-world pose before the change; None when absent."""
    T_post: np.ndarray | None
    """(4, 4) object-to-world pose after the change; None when absent."""


def _pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def random_shape(rng: np.random.Generator) -> tuple[str, Shape]:
    """A box (5-20 cm sides) or a can (radius 3-5 cm, height 8-16 cm)."""
    if rng.random() < 0.55:
        size = tuple(float(v) for v in np.round(rng.uniform([0.06, 0.05, 0.04], [0.18, 0.14, 0.16]), 4))
        return "box", Box(size)
    return "can", Cylinder(float(round(rng.uniform(0.03, 0.05), 4)), float(round(rng.uniform(0.08, 0.16), 4)))


def _height(shape: Shape) -> float:
    return shape.size[2] if isinstance(shape, Box) else shape.height


class _Placer:
    """Rejection sampler of non-overlapping footprints on the table top."""

    def __init__(self, rng: np.random.Generator, margin: float = 0.03):
        self.rng, self.margin = rng, margin
        self.taken: list[tuple[float, float, float]] = []

    def free(self, x: float, y: float, r: float, ignore: tuple = ()) -> bool:
        half = np.array(TABLE_SIZE[:2]) / 2 - r - 0.02
        if abs(x) > half[0] or abs(y) > half[1]:
            return False
        return all(np.hypot(x - a, y - b) > r + c + self.margin for k, (a, b, c) in enumerate(self.taken) if k not in ignore)

    def sample(self, r: float, tries: int = 400) -> tuple[float, float]:
        half = np.array(TABLE_SIZE[:2]) / 2 - r - 0.02
        for _ in range(tries):
            x, y = self.rng.uniform(-half, half)
            if self.free(x, y, r):
                return float(x), float(y)
        raise RuntimeError("table too crowded for the requested objects")


def layout_objects(rng: np.random.Generator, scenario: str) -> list[SceneObject]:
    """Objects with their pre/post poses for ``scenario`` (see `SCENARIOS`)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: {scenario!r} is not one of {list(SCENARIOS)}")
    n_changed = {"mix": (1, 1, 1), "swap": (2, 0, 0), "multi_move": (int(rng.integers(2, 4)), 0, 0),
                 "insert_only": (0, 0, int(rng.integers(1, 3)))}[scenario]
    n_moved, n_removed, n_inserted = n_changed
    n_static = int(rng.integers(2, 4))
    n_pre = n_moved + n_removed + n_static
    for _attempt in range(50):
        placer = _Placer(rng)
        objs: list[SceneObject] = []
        kinds = ["moved"] * n_moved + ["removed"] * n_removed + ["unchanged"] * n_static
        try:
            for k, change in enumerate(kinds):
                kind, shape = random_shape(rng)
                x, y = placer.sample(shape.footprint_radius)
                placer.taken.append((x, y, shape.footprint_radius))
                T = _pose(x, y, TABLE_HEIGHT + _height(shape) / 2, rng.uniform(-np.pi, np.pi))
                objs.append(SceneObject(k + 1, f"{kind}_{k + 1}", shape, change, T, T.copy()))
            # Post-change poses: moved objects leave their footprint (it stays occupied, so a move
            # is always a visible displacement) and land somewhere free.
            if scenario == "swap":
                a, b = objs[0], objs[1]
                ra, rb = a.shape.footprint_radius, b.shape.footprint_radius
                pa, pb = a.T_pre[:2, 3].copy(), b.T_pre[:2, 3].copy()
                if not (placer.free(*pb, ra, ignore=(0, 1)) and placer.free(*pa, rb, ignore=(0, 1))):
                    raise RuntimeError("swap does not fit")
                a.T_post = _pose(*pb, a.T_pre[2, 3], rng.uniform(-np.pi, np.pi))
                b.T_post = _pose(*pa, b.T_pre[2, 3], rng.uniform(-np.pi, np.pi))
            else:
                for o in objs:
                    if o.change == "moved":
                        r = o.shape.footprint_radius
                        x, y = placer.sample(r)
                        placer.taken.append((x, y, r))
                        o.T_post = _pose(x, y, o.T_pre[2, 3], rng.uniform(-np.pi, np.pi))
                    elif o.change == "removed":
                        o.T_post = None
            for k in range(n_inserted):
                kind, shape = random_shape(rng)
                x, y = placer.sample(shape.footprint_radius)
                placer.taken.append((x, y, shape.footprint_radius))
                T = _pose(x, y, TABLE_HEIGHT + _height(shape) / 2, rng.uniform(-np.pi, np.pi))
                i = n_pre + k + 1
                objs.append(SceneObject(i, f"{kind}_{i}", shape, "inserted", None, T))
            return objs
        except RuntimeError:
            continue
    raise RuntimeError(f"could not lay out scenario {scenario!r} on the table")



def pre_orbit(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4, 4) w2c: three rings around the table at different heights and radii."""
    rings = [(1.05, 1.15), (1.3, 1.45), (1.15, 1.8)]  # (horizontal radius, eye height) metres
    per = [n - 2 * (n // 3), n // 3, n // 3]
    out = []
    phase = rng.uniform(0, 2 * np.pi)
    for (rad, h), m in zip(rings, per):
        for k in range(m):
            a = phase + 2 * np.pi * k / max(m, 1) + rng.uniform(-0.05, 0.05)
            eye = [rad * np.cos(a), rad * np.sin(a), h + rng.uniform(-0.04, 0.04)]
            target = [rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), TABLE_HEIGHT + rng.uniform(-0.02, 0.06)]
            out.append(look_at_w2c(eye, target))
    return np.stack(out) if out else np.zeros((0, 4, 4))


def post_views(rng: np.random.Generator, n: int, focus: np.ndarray) -> np.ndarray:
    """(n, 4, 4) w2c from varied azimuths/heights, looking at the changed objects' centroid."""
    out = []
    phase = rng.uniform(0, 2 * np.pi)
    for k in range(n):
        a = phase + 2 * np.pi * k / max(n, 1) + rng.uniform(-0.3, 0.3)
        rad, h = rng.uniform(0.8, 1.25), rng.uniform(1.15, 1.6)
        eye = [rad * np.cos(a), rad * np.sin(a), h]
        out.append(look_at_w2c(eye, focus + rng.uniform(-0.05, 0.05, 3) * [1, 1, 0.3]))
    return np.stack(out) if out else np.zeros((0, 4, 4))
