"""What the `pair` stage's searches decide: classify's object rows after the accepted pairs, the
replaced PnP poses, the moved objects no cue supports, and the rows left out.

Pure bookkeeping on `gscd.change.classify.ChangedObject` rows; the searches themselves are in
`gscd.change.pair_search`, and every rule is a `stages.pair.PairStageParams` field documented
there.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from gscd.change.classify import ChangedObject


@dataclass
class OutcomeRules:
    """The stage params the decision reads (`stages.pair.PairStageParams` documents each)."""

    max_appearance_ratio: float = 0.65
    min_silhouette_iou: float = 0.5
    demote_unsupported: bool = True
    drop_maskless_inserted: bool = True
    given_up_covered: float | None = 0.5


@dataclass
class Outcome:
    """``objects``: one row per input row (changed where a pair, a check or a demotion says);
    ``drop``: the rows left out; ``extra``: new inserted rows (groups given up); ``demoted``:
    rows that became removed; ``took``: rows that took another object's group; ``lost``,
    ``kept_by_views``, ``unpaired``, ``maskless``, ``from_held`` (held rows kept as inserted
    objects): object ids, for the stage's stats."""

    objects: list
    drop: set = field(default_factory=set)
    extra: list = field(default_factory=list)
    demoted: set = field(default_factory=set)
    took: set = field(default_factory=set)
    lost: list = field(default_factory=list)
    kept_by_views: list = field(default_factory=list)
    unpaired: list = field(default_factory=list)
    maskless: list = field(default_factory=list)
    from_held: list = field(default_factory=list)


def decide(objs, ids, results, checks, rules: OutcomeRules, group_views: Callable[[int], list],
           log: Callable[[str], None], leave_one_out=None, has_mask=None, covered=None) -> Outcome:
    """The object rows after pair's searches. Classify's 'held' rows (moved objects' groups) become
    inserted objects where their moved object is reported removed for want of support, and go
    elsewhere; 'candidate' rows that took no group go.

    Args:
        objs: classify's `ChangedObject` rows; ids: their object ids.
        results: the pair searches' `pairing.PairResult`s (``accepted`` set by `greedy_pairs`);
        checks: the moved objects' `pair_search.PoseCheck`s.
        group_views: move-in group -> its detection views (ints).
        log: one line per decision.
        leave_one_out: row -> (dT, silhouette IoU, appearance ratio, view index left out) of its
            group searched with a view left out, or None (`pairing.best_pose_leaving_views_out`);
            None: no such search.
        has_mask: ids of the objects whose 3D mask has an occupied node; None: the maskless
            inserted rows stay (the stage's pair step disabled).
        covered: (given-up inserted row, [(id, kept row)]) -> whether a kept moved object's grid
            covers that group's masks (`rules.given_up_covered`); None: not asked.
    """
    oc = Outcome(list(objs))
    out = oc.objects
    accepted = [r for r in results if r.accepted]
    oc.took = {r.removed for r in accepted}  # objects that took a group
    took_by_others = {r.inserted for r in accepted}  # objects whose group was taken
    for r in accepted:
        o, i = objs[r.removed], objs[r.inserted]
        out[r.removed] = ChangedObject("moved", r.dT, 0, sorted(set(o.views) | set(i.views)), o.template,
                                       i.move_in_group, -1)
        if o.cls == "moved" and r.removed not in took_by_others:  # the group it held stays an inserted object
            g = o.move_in_group
            oc.extra.append(ChangedObject("inserted", np.eye(4), 0, group_views(g), -1, g, -1))
        if i.cls == "inserted":
            oc.drop.add(r.inserted)
            log(f"objects {ids[r.removed]} ({o.cls}) and {ids[r.inserted]} (inserted): one object, moved"
                + (f"; group {o.move_in_group} stays an inserted object" if o.cls == "moved" else ""))
        elif r.inserted not in oc.took:  # an unexplained moved object gives its group away; its old place did change
            out[r.inserted] = ChangedObject("removed", np.eye(4), 0, i.views, i.template, -1, -1)
            oc.demoted.add(r.inserted)
            log(f"object {ids[r.removed]} (removed) takes moved {ids[r.inserted]}'s group; "
                f"{ids[r.inserted]} becomes removed")
    for c in checks:
        if c.replaced and c.row not in oc.demoted:
            o = objs[c.row]
            out[c.row] = ChangedObject("moved", c.dT, o.inliers, o.views, o.template, o.move_in_group, o.best_view)
    held_groups = {o.move_in_group for o in objs if o.cls == "held"}
    unsupported = []  # rows reported removed as no cue supports their pose
    for c in checks:  # moved objects whose pose neither cue supports / that a subset of views does
        km = c.row
        if not (rules.demote_unsupported and min(c.appearance_pnp, c.appearance_fit) > rules.max_appearance_ratio
                and max(c.silhouette_pnp, c.silhouette_search) < rules.min_silhouette_iou
                and km not in oc.took and km not in oc.demoted):
            continue
        o = objs[km]
        found = leave_one_out(km) if leave_one_out is not None else None
        if found is not None and found[2] <= rules.max_appearance_ratio:
            out[km] = ChangedObject("moved", found[0], o.inliers, o.views, o.template, o.move_in_group, o.best_view)
            oc.kept_by_views.append(ids[km])
            left = int(group_views(o.move_in_group)[found[3]])
            log(f"moved {ids[km]}: with view {left} of its group left out, silhouette IoU {found[1]:.3f} "
                f"and appearance ratio {found[2]:.3f}: stays moved there")
            continue
        out[km] = ChangedObject("removed", np.eye(4), 0, o.views, o.template, -1, -1)
        oc.demoted.add(km)
        oc.lost.append(ids[km])
        unsupported.append(km)
        log(f"moved {ids[km]}: neither its PnP pose (appearance {c.appearance_pnp:.3f}, silhouette IoU "
            f"{c.silhouette_pnp:.3f}) nor a search (silhouette IoU {c.silhouette_search:.3f}) explains its "
            "group: removed")
        if not rules.drop_maskless_inserted and o.move_in_group not in held_groups:  # with no 3D mask
            oc.extra.append(ChangedObject("inserted", np.eye(4), 0, group_views(o.move_in_group), -1,
                                          o.move_in_group, -1))
    # The group of a moved object reported so: the inserted object classify would have made of it
    # had PnP failed (its 'held' row, carved by segment3d as an inserted object's); the other
    # held rows go (their groups stay with their moved objects, or went to another object).
    lost_groups = {objs[k].move_in_group for k in unsupported}
    from_held = []
    for k, o in enumerate(objs):
        if o.cls != "held":
            continue
        if o.move_in_group in lost_groups:
            out[k] = replace(o, cls="inserted")
            from_held.append(k)
            log(f"group {o.move_in_group}, of a moved object reported removed: inserted object {ids[k]}")
        else:
            oc.drop.add(k)
    unpaired = [k for k, o in enumerate(objs) if o.cls == "candidate" and k not in oc.took]
    oc.drop.update(unpaired)
    oc.unpaired = [ids[k] for k in unpaired]
    if oc.unpaired:
        log(f"candidate templates {oc.unpaired} explain no move-in group: left out")
    if has_mask is not None and rules.drop_maskless_inserted:
        for k, o in enumerate(out):
            if k not in oc.drop and o.cls == "inserted" and ids[k] not in has_mask:
                oc.drop.add(k)
                oc.maskless.append(ids[k])
                log(f"inserted object {ids[k]} has no 3D mask (segment3d.objects says why): left out")
        for k in from_held:  # as a given-up group: not where another object holds it or is seen again
            if k in oc.drop:
                continue
            others = {out[j].move_in_group for j in range(len(out)) if j not in oc.drop and j != k}
            kept = [(ids[j], out[j]) for j in range(len(out)) if j not in oc.drop and j != k]
            if out[k].move_in_group in others:
                log(f"inserted object {ids[k]}: its group is held by another object: left out")
                oc.drop.add(k)
            elif covered is not None and rules.given_up_covered is not None and covered(out[k], kept):
                oc.drop.add(k)
        held = {out[k].move_in_group for k in range(len(out)) if k not in oc.drop}
        for e in oc.extra:
            if e.move_in_group in held:
                log(f"group {e.move_in_group}, given up, is held by another object: no inserted row for it")
        oc.extra = [e for e in oc.extra if e.move_in_group not in held]
        if covered is not None and rules.given_up_covered is not None and oc.extra:
            kept = [(ids[k], out[k]) for k in range(len(out)) if k not in oc.drop]
            oc.extra = [e for e in oc.extra if not covered(e, kept)]
    oc.from_held = [ids[k] for k in from_held if k not in oc.drop]
    return oc


def covered_by_moved(group_obj, objects, grids, cams, det, per_view, move_in_groups, min_cover: float, log) -> bool:
    """Whether some moved object of ``objects`` ((id, ChangedObject) pairs), its grid (``grids``
    by id) placed by its dT, covers a median of at least ``min_cover`` of the masks of the group
    ``group_obj`` holds (`gscd.change.inserted.mask_coverage` at each of the group's detection
    views ``det`` of ``cams``; ``per_view``: each view's (M, H, W) move-in masks)."""
    from gscd.change.inserted import mask_coverage

    g = group_obj.move_in_group
    views = np.asarray(move_in_groups[f"g{g}.views"]).astype(int)
    midx = np.asarray(move_in_groups[f"g{g}.mask_index"]).astype(int)
    ms = [per_view[v][j] > 0 for v, j in zip(views, midx)]
    Ks, w2cs = cams.K[[det[v] for v in views]], cams.w2c[[det[v] for v in views]]
    for oid, o in objects:
        grid = grids.get(oid)
        if o.cls != "moved" or grid is None or not grid.occupancy.any():
            continue
        # The grid is in the pre-change frame: moving it by dT is viewing it through w2c @ dT.
        cover = mask_coverage(grid, ms, Ks, w2cs @ np.asarray(o.dT, np.float64))
        if np.median(cover) >= min_cover:
            log(f"group {g}, given up, is moved object {oid} seen again (covers {np.median(cover):.2f} of its "
                "masks): no inserted row for it")
            return True
    return False
