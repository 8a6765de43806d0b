"""gscd.change.pair_outcome.decide on hand-made rows: what each accepted pair, pose check and rule
does to the object table."""

import numpy as np

from gscd.change.classify import ChangedObject
from gscd.change.pair_outcome import OutcomeRules, decide
from gscd.change.pair_search import PoseCheck
from gscd.change.pairing import PairResult

GROUP_VIEWS = {0: [0, 1, 2], 1: [1, 3], 2: [2, 3]}


def _row(cls, template=-1, group=-1, views=(0, 1)):
    return ChangedObject(cls, np.eye(4), 5 if cls == "moved" else 0, list(views), template, group, -1)


def _shift(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def _check(row, ratio_pnp, ratio_fit, sil_pnp, sil_search, replaced=False, dT=None):
    return PoseCheck(row, ratio_pnp, ratio_fit, sil_search, replaced, np.eye(4) if dT is None else dT, ratio_fit,
                     sil_pnp)


def _decide(objs, results=(), checks=(), rules=OutcomeRules(), **kw):
    lines = []
    oc = decide(objs, list(range(10, 10 + len(objs))), list(results), list(checks), rules, GROUP_VIEWS.get,
                lines.append, **kw)
    return oc, lines


def test_an_accepted_pair_makes_the_removed_row_moved_with_the_inserted_group_and_drops_that_row():
    objs = [_row("removed", template=0), _row("inserted", group=1, views=(1, 3))]
    oc, lines = _decide(objs, [PairResult(0, 1, _shift(0.3), 0.9, 0.4, accepted=True)])
    moved = oc.objects[0]
    assert moved.cls == "moved" and moved.move_in_group == 1 and moved.views == [0, 1, 3]
    assert np.allclose(moved.dT, _shift(0.3)) and oc.drop == {1} and oc.took == {0} and not oc.extra
    assert "one object, moved" in lines[0]
    rejected, _ = _decide(objs, [PairResult(0, 1, _shift(0.3), 0.2, 0.9, accepted=False)])
    assert [o.cls for o in rejected.objects] == ["removed", "inserted"] and not rejected.drop


def test_a_moved_row_that_takes_another_group_gives_its_own_up_as_an_inserted_row():
    objs = [_row("moved", template=0, group=0), _row("inserted", group=1)]
    oc, _ = _decide(objs, [PairResult(0, 1, _shift(0.1), 0.9, 0.4, accepted=True)], has_mask={11})
    assert oc.objects[0].move_in_group == 1 and oc.drop == {1}
    assert [(e.cls, e.move_in_group, e.views) for e in oc.extra] == [("inserted", 0, [0, 1, 2])]


def test_a_replaced_pose_is_kept_and_an_unsupported_moved_row_becomes_removed():
    objs = [_row("moved", template=0, group=0), _row("moved", template=1, group=2)]
    checks = [_check(0, 0.8, 0.4, 0.7, 0.9, replaced=True, dT=_shift(0.2)),
              _check(1, 0.9, 0.95, 0.1, 0.2)]  # bad at both poses and no silhouette fits
    oc, lines = _decide(objs, checks=checks)
    assert oc.objects[0].cls == "moved" and np.allclose(oc.objects[0].dT, _shift(0.2))
    assert oc.objects[1].cls == "removed" and oc.demoted == {1} and oc.lost == [11]
    assert any("explains its group: removed" in line for line in lines)
    kept, _ = _decide(objs, checks=checks, rules=OutcomeRules(demote_unsupported=False))
    assert kept.objects[1].cls == "moved" and not kept.demoted
    # With a view left out the group fits: it stays moved at that search's pose.
    left_out, lines = _decide(objs, checks=checks, leave_one_out=lambda km: (_shift(0.5), 0.8, 0.3, 1))
    assert left_out.objects[1].cls == "moved" and np.allclose(left_out.objects[1].dT, _shift(0.5))
    assert left_out.kept_by_views == [11] and "with view 3 of its group left out" in lines[-1]


def test_unpaired_candidates_and_maskless_inserted_rows_leave_the_table():
    objs = [_row("candidate", template=0), _row("inserted", group=1), _row("inserted", group=2)]
    oc, _ = _decide(objs, has_mask={12})
    assert oc.drop == {0, 1} and oc.unpaired == [10] and oc.maskless == [11]
    kept, _ = _decide(objs, has_mask=None)  # pair disabled: maskless rows stay
    assert kept.drop == {0} and not kept.maskless


def test_a_given_up_group_another_row_holds_or_a_moved_grid_covers_gets_no_row():
    objs = [_row("moved", template=0, group=0), _row("inserted", group=1), _row("inserted", group=0)]
    oc, lines = _decide(objs, [PairResult(0, 1, _shift(0.1), 0.9, 0.4, accepted=True)], has_mask={11, 12})
    assert not oc.extra and any("held by another object" in line for line in lines)
    objs = objs[:2]
    covered, _ = _decide(objs, [PairResult(0, 1, _shift(0.1), 0.9, 0.4, accepted=True)], has_mask={11},
                         covered=lambda e, kept: e.move_in_group == 0)
    assert not covered.extra


def test_a_demoted_moved_objects_group_becomes_its_held_row_an_inserted_object():
    """Classify's 'held' row of a moved object's group: an inserted object where pair reports that
    moved object removed for want of support, and gone elsewhere."""
    objs = [_row("moved", template=0, group=0), _row("moved", template=1, group=2),
            _row("held", group=0, views=(0, 1, 2)), _row("held", group=2, views=(2, 3))]
    unsupported = _check(0, 0.9, 0.95, 0.1, 0.2)
    oc, lines = _decide(objs, checks=[unsupported, _check(1, 0.4, 0.4, 0.8, 0.8)], has_mask={12, 13})
    assert oc.objects[0].cls == "removed" and oc.objects[1].cls == "moved"
    assert oc.objects[2].cls == "inserted" and oc.objects[2].move_in_group == 0 and oc.from_held == [12]
    assert oc.drop == {3} and not oc.extra and any("inserted object 12" in line for line in lines)
    # Without a 3D mask it leaves the table, as such a group did before held rows.
    maskless, _ = _decide(objs, checks=[unsupported], has_mask={13})
    assert {2, 3} <= maskless.drop and not maskless.from_held and maskless.maskless == [12]
    # Where a kept moved object's grid covers the group's masks it is that object seen again.
    covered, _ = _decide(objs, checks=[unsupported], has_mask={12, 13}, covered=lambda e, kept: True)
    assert 2 in covered.drop and not covered.from_held
    # Pair disabled (no checks): every held row goes.
    off, _ = _decide(objs, has_mask=None)
    assert {2, 3} <= off.drop and [o.cls for o in off.objects[:2]] == ["moved", "moved"]
