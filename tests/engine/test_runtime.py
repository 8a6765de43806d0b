import pytest

from gscd.runtime import available_cores, torch_threads


def test_torch_threads_reads_the_environment(monkeypatch):
    monkeypatch.setenv("GSCD_TORCH_THREADS", "3")
    assert torch_threads() == 3
    monkeypatch.setenv("GSCD_TORCH_THREADS", "auto")
    assert torch_threads() == min(8, available_cores())
    monkeypatch.delenv("GSCD_TORCH_THREADS")
    assert torch_threads() == 1  # the default: reproducible training


@pytest.mark.parametrize("raw", ["0", "-2", "two", "1.5"])
def test_torch_threads_rejects_bad_values(monkeypatch, raw):
    monkeypatch.setenv("GSCD_TORCH_THREADS", raw)
    with pytest.raises(ValueError, match="GSCD_TORCH_THREADS"):
        torch_threads()


def test_tune_allocator_runs_once_and_can_be_switched_off(monkeypatch):
    import sys

    from gscd import runtime

    monkeypatch.setattr(runtime, "_allocator_tuned", None)
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "0")
    assert runtime.tune_allocator() is False
    monkeypatch.setattr(runtime, "_allocator_tuned", None)
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "1")
    tuned = runtime.tune_allocator()
    if sys.platform.startswith("linux"):
        import platform

        assert tuned is (platform.libc_ver()[0] == "glibc")
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "0")
    assert runtime.tune_allocator() is tuned  # decided once per process


def test_worker_count_reads_the_environment(monkeypatch):
    from gscd.runtime import worker_count

    monkeypatch.setenv("GSCD_WORKERS", "3")
    assert worker_count() == 3
    monkeypatch.delenv("GSCD_WORKERS")
    assert worker_count() == min(8, available_cores())  # the default: every core
    for raw in ("0", "x"):
        monkeypatch.setenv("GSCD_WORKERS", raw)
        with pytest.raises(ValueError, match="GSCD_WORKERS"):
            worker_count()


def _pid_and_square(x):
    import os

    return os.getpid(), x * x


def test_parallel_map_keeps_order_and_runs_in_other_processes():
    import os

    from gscd.runtime import parallel_map

    scale = 3  # a closure over local state reaches the forked workers
    got = list(parallel_map(lambda x: (*_pid_and_square(x), scale * x), range(7), workers=2))
    assert [g[1:] for g in got] == [(x * x, 3 * x) for x in range(7)]
    assert os.getpid() not in {g[0] for g in got}
    # One worker (or one item): a plain loop in this process.
    assert {p for p, _ in parallel_map(_pid_and_square, range(3), workers=1)} == {os.getpid()}
    assert list(parallel_map(_pid_and_square, [], workers=2)) == []


def test_parallel_map_results_equal_a_loop_bit_for_bit():
    """Workers run torch at one thread, as a loop does by default: the same floats come back."""
    import torch

    from gscd.runtime import parallel_map

    def work(seed):
        g = torch.Generator().manual_seed(seed)
        a = torch.randn(300, 300, generator=g)
        return (a @ a).softmax(-1).sum(0)

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        want = [work(s) for s in range(4)]
    finally:
        torch.set_num_threads(before)
    got = list(parallel_map(work, range(4), workers=2))
    assert all(torch.equal(a, b) for a, b in zip(want, got))


def test_parallel_map_raises_the_workers_error():
    from gscd.engine import InputError
    from gscd.runtime import parallel_map

    def fail_on_two(x):
        if x == 2:
            raise InputError(f"item {x}: bad")
        return x

    with pytest.raises(InputError, match="item 2: bad"):
        list(parallel_map(fail_on_two, range(5), workers=2))


def test_parallel_map_inside_a_worker_runs_a_loop():
    import os

    from gscd.runtime import parallel_map

    def inner(x):  # the pids the nested call's items ran in, and this worker's own
        return list(parallel_map(lambda y: os.getpid(), range(3), workers=2)), os.getpid()

    for pids, me in parallel_map(inner, range(2), workers=2):
        assert me != os.getpid() and set(pids) == {me}  # no nested pool


def test_parallel_map_loops_while_two_stages_run():
    import os

    from gscd.runtime import parallel_map, stage_running

    with stage_running():
        assert os.getpid() not in set(parallel_map(lambda x: os.getpid(), range(2), workers=2))
        with stage_running():  # a second stage in another thread (--jobs 2)
            assert set(parallel_map(lambda x: os.getpid(), range(2), workers=2)) == {os.getpid()}


def test_parallel_map_after_multithreaded_torch():
    """The benchmark's case: the parent has run torch at two threads (its OpenMP pool exists)
    before forking; the workers must not wait on that pool."""
    import torch

    from gscd.runtime import parallel_map

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a = torch.randn(500, 500)
        (a @ a).sum()
        got = list(parallel_map(lambda s: float((torch.full((200, 200), float(s)) @ a[:200, :200]).sum()), range(3),
                                workers=2))
    finally:
        torch.set_num_threads(before)
    assert len(got) == 3


def test_parallel_map_loops_inside_no_fork():
    import os

    from gscd.runtime import no_fork, parallel_map

    with no_fork():
        assert set(parallel_map(lambda x: os.getpid(), range(2), workers=2)) == {os.getpid()}
    assert os.getpid() not in set(parallel_map(lambda x: os.getpid(), range(2), workers=2))


def test_parallel_map_raises_when_a_worker_dies():
    """A worker killed mid-item (as the kernel does out of memory) is an error, not a hang."""
    import os
    import signal

    from gscd.runtime import parallel_map

    def die_on_one(x):
        if x == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return x

    with pytest.raises(RuntimeError, match="worker process died"):
        list(parallel_map(die_on_one, range(4), workers=2))


def _threads_and_sum(seed):
    """(torch threads this ran at, a float32 sum whose rounding depends on that count)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    return torch.get_num_threads(), float(torch.randn(2_000_000, generator=g).sum())


def test_parallel_map_items_run_at_one_thread_whatever_the_workers(monkeypatch):
    """At GSCD_TORCH_THREADS=2 a map's items run at one thread in workers and in a loop alike
    (a single item too), so GSCD_WORKERS changes no result (it is not in the cache key). The sum
    of item 1 differs in its last bits at two threads on the 2-core machines."""
    import torch

    from gscd.runtime import parallel_map

    monkeypatch.setenv("GSCD_TORCH_THREADS", "2")
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        looped = list(parallel_map(_threads_and_sum, range(3), workers=1))
        assert torch.get_num_threads() == 2  # restored between and after the items
        forked = list(parallel_map(_threads_and_sum, range(3), workers=2))
        assert looped == forked and {t for t, _ in looped} == {1}
        assert list(parallel_map(_threads_and_sum, [1], workers=2)) == looped[1:2]  # one item: a loop
    finally:
        torch.set_num_threads(before)


def test_side_by_side_stages_compute_map_items_at_the_process_threads(monkeypatch):
    """Where stages may run side by side (--jobs 2) torch's process-wide thread count cannot be
    lowered for one stage's items: they loop at GSCD_TORCH_THREADS, and the cache keys' fact says so."""
    import os

    import torch

    from gscd.runtime import map_item_threads, parallel_map, side_by_side, threads_fact

    monkeypatch.setenv("GSCD_TORCH_THREADS", "2")
    assert threads_fact() == {"threads": 2, "map_items": 1} and map_item_threads() == 1
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with side_by_side():
            assert threads_fact() == {"threads": 2, "map_items": 2} and map_item_threads() == 2
            got = list(parallel_map(lambda s: (os.getpid(), _threads_and_sum(s)[0]), range(2), workers=2))
            assert got == [(os.getpid(), 2)] * 2
    finally:
        torch.set_num_threads(before)
    monkeypatch.setenv("GSCD_TORCH_THREADS", "1")
    with side_by_side():
        assert threads_fact() == 1  # one thread everywhere: nothing differs, keys unchanged


def test_run_with_jobs_keys_the_side_by_side_fact(tmp_path, monkeypatch):
    """run_dag(jobs=2) makes its keys inside `side_by_side`: at two torch threads a stage keyed on
    torch_threads gets another key (its map items ran at two threads, not one)."""
    from helpers import TOY, make_scene

    from gscd.engine import run_dag, spec
    from gscd.runtime import threads_fact

    scene = make_scene(tmp_path / "sc")
    run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "c0"), until="src")  # registers the toy stages
    monkeypatch.setitem(spec.ENV_FACTS, "toy_fact", threads_fact)
    monkeypatch.setenv("GSCD_TORCH_THREADS", "2")
    one = run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "c"), until="src")
    two = run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "c"), until="src", jobs=2)
    assert one[0].key != two[0].key and two[0].status == "ran"
    monkeypatch.setenv("GSCD_TORCH_THREADS", "1")
    assert run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "c1"), until="src")[0].key == \
        run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "c1"), until="src", jobs=2)[0].key
