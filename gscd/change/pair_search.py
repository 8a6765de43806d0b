"""The searches of the `pair` stage: each moved object's pose check and each (object, move-in
group) pair's best pose, as independent jobs (`gscd.runtime.parallel_map` runs them in workers).

`PairSearch` holds what every job reads; `run_searches` orders the jobs so that those that do not
wait on the pose checks run beside them. Conventions: `gscd.cameras` (OpenCV axes,
world-to-camera 4x4); poses are 4x4 pose changes in the pre-change world frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from gscd.change import pairing as pg


class PoseCheck(NamedTuple):
    """One moved object's pose check: its row in classify's table, the appearance ratio at the
    PnP pose and after the search, the search's silhouette IoU, whether the search's pose
    replaces PnP's (and that pose), the search's ratio where its silhouettes fit (inf where they
    do not), and the silhouette IoU at the PnP pose."""

    row: int
    appearance_pnp: float
    appearance_search: float
    silhouette_search: float
    replaced: bool
    dT: np.ndarray
    appearance_fit: float
    silhouette_pnp: float


@dataclass
class SearchRules:
    """The stage params the searches read (`stages.pair.PairStageParams` documents each)."""

    check_moved_from_masks: bool = True
    min_improvement: float = 0.1
    restart_fitting_silhouettes: bool = True
    max_points: int = 4000


class PairSearch:
    """Scores and searches of object rows against move-in groups.

    Args:
        objs: classify's `ChangedObject` rows; ids: their object ids; grids: {id: VoxelGrid};
        gaussians: {"o<id>": Gaussian indices}; move_in_groups: associate's group arrays;
        per_view: per detection view, its (M, H, W) move-in masks; cams: the post-change
        `CameraSet`; det: its rows of the detection views; scene: `PairScene`; up: (3,) the
        support's normal; lib: `pairing.PairParams`; rules: `SearchRules`.
    """

    def __init__(self, objs, ids, grids, gaussians, move_in_groups, per_view, cams, det, scene, up: np.ndarray,
                 lib: pg.PairParams, rules: SearchRules):
        self.objs, self.ids, self.grids, self.gaussians = objs, ids, grids, gaussians
        self.groups, self.per_view, self.cams, self.det = move_in_groups, per_view, cams, det
        self.scene, self.up, self.lib, self.rules = scene, up, lib, rules
        self._surfaces: dict[int, tuple] = {}  # row -> (surface points projected, count of all)

    def scores(self, k_obj: int, group: int):
        """(points, silhouette score, appearance score, move-in masks' centre, a function giving
        the centres with each view left out) of object row k_obj against move-in group ``group``;
        None when there is nothing to compare. ValueError names a group missing from the arrays
        (the stage checks them first)."""
        g = self.grids.get(self.ids[k_obj])
        if g is None:
            return None
        if k_obj not in self._surfaces:
            self._surfaces[k_obj] = pg.surface_points(g.occupancy, g.bbox_min, g.spacing, self.rules.max_points)
        pts, n_surf = self._surfaces[k_obj]
        if f"g{group}.views" not in self.groups:
            raise ValueError(f"associate.move_in_groups: no g{group}.views (object {self.ids[k_obj]})")
        views = np.asarray(self.groups[f"g{group}.views"]).astype(int)
        midx = np.asarray(self.groups[f"g{group}.mask_index"]).astype(int)
        if len(views) < 1 or len(pts) == 0:
            return None
        ms = np.stack([self.per_view[v][j] > 0 for v, j in zip(views, midx)])
        rows = [self.det[v] for v in views]
        Ks, w2cs = self.cams.K[rows], self.cams.w2c[rows]
        radii = [pg.footprint_radius(pts, g.spacing.max(), K, w, len(pts), n_surf) for K, w in zip(Ks, w2cs)]
        try:
            center = pg.ray_center(ms, Ks, w2cs) if len(views) >= 2 else one_view_center(pts, ms[0], Ks[0], w2cs[0])
        except ValueError:
            return None
        app = self.scene.appearance(self.ids[k_obj], np.asarray(self.gaussians[f"o{self.ids[k_obj]}"], np.int64),
                                    views, ms)
        return (pts, pg.SilhouetteScore(pts, Ks, w2cs, ms, radii), app, center,
                lambda: pg.leave_one_out_centers(ms, Ks, w2cs))

    def check(self, km: int) -> tuple[PoseCheck | None, list[str]]:
        """(PoseCheck or None, log lines) of moved object row km: a search from where its PnP pose
        puts it (and from its masks' centre when that one explains the captures badly too)."""
        lib, ids = self.lib, self.ids
        sc = self.scores(km, self.objs[km].move_in_group)
        if sc is None:
            return None, []
        pts, sil, app, mask_center, other_centers = sc
        dT0 = self.objs[km].dT
        a0 = app(dT0)
        center = dT0[:3, :3] @ pts.mean(0) + dT0[:3, 3]
        dT, s, a = pg.best_pose(pts, center, sil, app, self.up, lib)
        # A search's pose counts only where its silhouettes fit (`PairStageParams.check_moved`).
        a_fit = a if s >= lib.min_silhouette_iou else np.inf
        lines = []
        if self.rules.check_moved_from_masks and a_fit > lib.max_appearance_ratio:
            # PnP may have put the object elsewhere: search from the masks' centre too.
            dT2, s2, a2 = pg.best_pose_restarted(pts, mask_center, other_centers, sil, app, self.up, lib)
            lines.append(f"moved {ids[km]}: search from the masks' centre {a2:.3f} (from the PnP pose {a:.3f})")
            if s2 >= lib.min_silhouette_iou and a2 < a_fit:
                dT, s, a, a_fit = dT2, s2, a2, a2
        better = a_fit <= lib.max_appearance_ratio and a_fit < a0 - self.rules.min_improvement
        lines.append(f"moved {ids[km]}: PnP pose appearance ratio {a0:.3f}, search {a:.3f} (silhouette IoU "
                     f"{s:.3f})" + (" -> the search's pose" if better else ""))
        return PoseCheck(km, a0, a, s, better, dT, a_fit, sil(dT0)), lines

    def try_pair(self, job: tuple[int, int]) -> pg.PairResult | None:
        """The best pose of object row ``job[0]`` on the move-in group of row ``job[1]``."""
        kr, ki = job
        sc = self.scores(kr, self.objs[ki].move_in_group)
        if sc is None:
            return None
        pts, sil, app, center, other_centers = sc
        if self.rules.restart_fitting_silhouettes:
            dT, s, a = pg.best_pose_restarted(pts, center, other_centers, sil, app, self.up, self.lib)
        else:
            dT, s, a = pg.best_pose(pts, center, sil, app, self.up, self.lib)
        # Both texture tests are measured (the pairs table shows them); the params say which count.
        return pg.PairResult(kr, ki, dT, s, a, flat=app.flat_ratio(dT), correlation=app.texture_correlation(dT))

    def run_job(self, job: tuple[str, object]):
        """``("check", row)`` or ``("pair", (row, row))``: `check` or `try_pair`."""
        kind, arg = job
        return self.check(arg) if kind == "check" else self.try_pair(arg)


def run_searches(search: PairSearch, checked: list[int], sources_before: list[tuple[int, list[int]]],
                 sources_after: Callable[[list[PoseCheck]], list[tuple[int, list[int]]]], map_fn, progress=None):
    """The pose checks of rows ``checked`` and the pair searches of ``sources_before`` (row,
    rows whose groups it tries) in one map, then those of ``sources_after(checks)`` (which may
    depend on the checks) not run yet. Returns (log lines, checks, pair results in the order of
    ``sources_after``'s jobs, without the Nones), the same whatever ran beside what: every job is
    computed alone. ``map_fn(fn, items)`` yields in order (`gscd.runtime.parallel_map`);
    ``progress(iterable, total)`` wraps each map's results as they come."""
    progress = progress or (lambda it, total: it)
    first = [("check", k) for k in checked] + [("pair", (k, t)) for k, tried in sources_before for t in tried]
    lines, checks, done = [], [], {}
    for i, r in enumerate(progress(map_fn(search.run_job, first), len(first))):
        kind, arg = first[i]
        if kind == "pair":
            done[arg] = r
            continue
        c, log = r
        lines += log
        if c is not None:
            checks.append(c)
    jobs = [(k, t) for k, tried in sources_after(checks) for t in tried]
    rest = [j for j in jobs if j not in done]
    for i, r in enumerate(progress(map_fn(search.try_pair, rest), len(rest))):
        done[rest[i]] = r
    return lines, checks, [done[j] for j in jobs if done[j] is not None]


def one_view_center(points: np.ndarray, mask: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    """With one view, the new centre is on the mask centroid's ray at the object's old depth:
    points (N, 3) world, mask (H, W) bool, K (3, 3), w2c (4, 4); returns (3,)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        raise ValueError("empty mask")
    z = float(np.median(points @ w2c[2, :3] + w2c[2, 3]))
    xc = np.linalg.solve(K, [xs.mean() + 0.5, ys.mean() + 0.5, 1.0]) * z
    return w2c[:3, :3].T @ (xc - w2c[:3, 3])
