"""`gscd.change.pair_search.run_searches`: which searches run, in which map, in which order."""

from gscd.change.pair_search import PoseCheck, run_searches


class _FakeSearch:
    """Records the jobs; a pair's result is its job, a check is bad when its row is odd."""

    def __init__(self):
        self.calls = []

    def check(self, row):
        self.calls.append(("check", row))
        bad = row % 2 == 1
        return PoseCheck(row, 0.9 if bad else 0.3, 0.9 if bad else 0.3, 0.6, False, None, 0.9 if bad else 0.3,
                         0.6), [f"checked {row}"]

    def try_pair(self, job):
        self.calls.append(("pair", job))
        return None if job == (5, 2) else job

    def run_job(self, job):
        kind, arg = job
        return self.check(arg) if kind == "check" else self.try_pair(arg)


def test_run_searches_runs_independent_pairs_beside_the_checks_and_keeps_the_job_order():
    s, maps = _FakeSearch(), []

    def map_fn(fn, items):
        maps.append(list(items))
        return (fn(i) for i in items)

    def after(checks):  # removed rows 4 and 5 try inserted row 2 and the bad moved rows
        bad = [c.row for c in checks if c.appearance_fit > 0.65]
        return [(4, [2] + bad), (5, [2] + bad)] + [(b, [2]) for b in bad]

    lines, checks, results = run_searches(s, [0, 1], [(4, [2]), (5, [2])], after, map_fn)
    assert maps[0] == [("check", 0), ("check", 1), ("pair", (4, 2)), ("pair", (5, 2))]
    assert maps[1] == [(4, 1), (5, 1), (1, 2)]  # only what the checks made possible, once each
    assert [c.row for c in checks] == [0, 1] and lines == ["checked 0", "checked 1"]
    assert results == [(4, 2), (4, 1), (5, 1), (1, 2)]  # the order of after(checks)'s jobs, no None
    assert len(s.calls) == len(set(s.calls)) == 7


def test_run_searches_with_nothing_to_check():
    s = _FakeSearch()
    got = run_searches(s, [], [(4, [2, 3])], lambda checks: [(4, [2, 3])], lambda fn, it: map(fn, it))
    assert got == ([], [], [(4, 2), (4, 3)])
