"""Runtime settings shared by stages: torch thread count, worker processes and device choice.

torch is never imported here unless a caller asks for a device; ``gscd --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _count_from_env(var: str, default: str) -> int:
    """Env ``var`` (``default`` when unset): a positive int, or ``auto`` for every available core
    (at most 8)."""
    raw = os.environ.get(var, default).strip()
    if raw == "auto":
        return min(8, available_cores())
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"{var}: expected a positive int or 'auto', got {raw!r}") from None
    if n < 1:
        raise ValueError(f"{var}: expected a positive int or 'auto', got {n}")
    return n


def torch_threads() -> int:
    """Torch intra-op thread count: env ``GSCD_TORCH_THREADS``, a positive int or ``auto`` (every
    available core, at most 8). Default 1, which gives byte-identical artifacts from run to run
    on one machine (not across CPU models, whose float kernels differ): at 2 threads the trained
    model of a clean clone differed from one trained earlier under the same cache key (demo F1
    0.73 against 0.86), so results were not reproducible."""
    return _count_from_env("GSCD_TORCH_THREADS", "1")


def worker_count() -> int:
    """Processes `parallel_map` may use: env ``GSCD_WORKERS``, a positive int or ``auto`` (the
    default: every available core, at most 8). 1 runs everything in the calling process."""
    return _count_from_env("GSCD_WORKERS", "auto")


def render_threads() -> int:
    """Threads of the CPU rasterizer's own pool (`gscd.splat._cpu`): env ``GSCD_RENDER_THREADS``,
    a positive int or ``auto`` (the default: every available core, at most 8); 1 in a
    `parallel_map` worker, whose siblings hold the other cores. Not a cache-key fact: the
    rasterizer gives the same bits at any count, so it may use every core where torch runs at
    one thread (torch's own thread count does change float rounding)."""
    return 1 if _in_worker else _count_from_env("GSCD_RENDER_THREADS", "auto")


def check_env() -> None:
    """ValueError naming the first of GSCD_TORCH_THREADS, GSCD_WORKERS and GSCD_RENDER_THREADS
    whose value is not a positive int or ``auto`` (run_dag checks them before any stage runs)."""
    torch_threads()
    worker_count()
    render_threads()


_TASKS: dict[int, tuple] = {}  # token -> (fn, items); forked workers inherit it
_open = {"stages": 0, "no_fork": 0, "side_by_side": 0}  # blocks open in this process, by kind
_open_lock = threading.Lock()


@contextlib.contextmanager
def _counted(kind: str):
    with _open_lock:
        _open[kind] += 1
    try:
        yield
    finally:
        with _open_lock:
            _open[kind] -= 1


def stage_running():
    """Counts the stages running in this process (the engine wraps each build in it): with two
    at once (``--jobs``), a fork could copy a lock the other holds, so `parallel_map` loops."""
    return _counted("stages")


def no_fork():
    """`parallel_map` loops in the calling process inside this block (process-wide): for callers
    with threads of their own that a fork would copy mid-work (the Dask executor, whose tasks may
    also run side by side: see `side_by_side`)."""
    return _counted("no_fork")


def side_by_side():
    """Stages may run side by side in this process inside this block (``--jobs`` > 1; Dask tasks
    are run under `no_fork`, which counts too): `parallel_map` then computes its items at the
    process's torch thread count (see `map_item_threads`)."""
    return _counted("side_by_side")


def _stages_side_by_side() -> bool:
    return bool(_open["side_by_side"] or _open["no_fork"])


def map_item_threads() -> int:
    """Torch threads at which `parallel_map` computes each item: 1, so that a result is the same
    whether its item ran in a worker or in a loop, and whatever the item count (float rounding
    depends on the thread count); `torch_threads` where stages may run side by side in this
    process (`side_by_side`, `no_fork`), as torch's thread count is process-wide and cannot be
    lowered for one stage's items there."""
    return torch_threads() if _stages_side_by_side() else 1


def threads_fact():
    """The environment fact ``torch_threads`` of cache keys: the int 1 at one thread (nothing
    then depends on where an item ran); at more, a dict that also says at how many threads the
    map items ran."""
    n = torch_threads()
    return n if n == 1 else {"threads": n, "map_items": map_item_threads()}


@contextlib.contextmanager
def _torch_threads_at(n: int):
    """torch (when loaded) at ``n`` intra-op threads inside this block."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else n
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


_in_worker = False  # set in a worker: a map inside it loops (no workers of workers)


def _worker_init() -> None:
    import signal

    global _in_worker
    _in_worker = True

    # pycolmap's glog prints a stack trace on SIGTERM; a worker told to stop just stops.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(1)
    # (OpenCV keeps its own thread count: cv2.setNumThreads in a forked child waits forever on
    # the parent's thread pool, which the child does not have.)


def _worker_run(job: tuple[int, int]):
    fn, items = _TASKS[job[0]]
    return fn(items[job[1]])


def _can_fork() -> bool:
    import multiprocessing

    # A daemon process (e.g. a multiprocessing Pool's worker) may not have children.
    if "fork" not in multiprocessing.get_all_start_methods() or multiprocessing.current_process().daemon:
        return False
    if "torch" in sys.modules:  # a forked child cannot use a CUDA context its parent made
        import torch

        if torch.cuda.is_initialized():
            return False
    return True


def parallel_map(fn, items, workers: int | None = None):
    """Yield ``fn(item)`` for each of ``items``, in order, from forked worker processes.

    For per-view and per-object work of the 2-core machines: two processes at one torch thread
    each do 1.9x the MobileSAM embeddings of one process, two threads in one process 1.5x.
    Every item is computed alone, in the order of its operations, at one torch thread, in a
    worker or, where the map loops, in this process (`map_item_threads`): its result is that of
    a plain loop at one thread, bit for bit, so neither GSCD_WORKERS nor the item count changes a
    result. The workers are forked, so ``fn`` may close over loaded models and arrays; whatever
    it changes stays in the worker, and its results travel back pickled. An exception in ``fn``
    is raised here, a worker's death as a RuntimeError.

    Runs a loop instead when ``workers`` (default `worker_count`) or the item count is 1, in
    another call's worker or a daemon process, where fork is not available or CUDA is in use;
    and where stages may run side by side (`side_by_side`, ``--jobs``; `no_fork`, a Dask task),
    at the process's thread count there.
    """
    items = list(items)
    n = min(worker_count() if workers is None else workers, len(items))
    if _stages_side_by_side() or _open["stages"] > 1:
        # (Two stages running outside `side_by_side` is a caller's error; the items then loop at
        # the process's threads as there, since lowering them would change the other stage's.)
        for item in items:
            yield fn(item)
        return
    if n <= 1 or _in_worker or not _can_fork():
        for item in items:
            with _torch_threads_at(1):  # as in a worker (`map_item_threads`)
                result = fn(item)
            yield result
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    token = id(items)
    _TASKS[token] = (fn, items)
    # (An executor, not a multiprocessing Pool: a Pool waits forever for an item whose worker
    # was killed, e.g. by the kernel out of memory.)
    ex = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("fork"), initializer=_worker_init)
    try:
        for f in [ex.submit(_worker_run, (token, i)) for i in range(len(items))]:
            try:
                result = f.result()
            except BrokenProcessPool:
                raise RuntimeError("parallel_map: a worker process died (killed, e.g. out of memory); "
                                   "GSCD_WORKERS=1 runs the work in the main process") from None
            yield result
    except BaseException:  # an error, or the caller left the loop: no new items start
        ex.shutdown(wait=True, cancel_futures=True)
        raise
    else:
        ex.shutdown(wait=True)
    finally:
        del _TASKS[token]


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers
_allocator_tuned: bool | None = None


def tune_allocator() -> bool:
    """Make glibc's malloc keep freed blocks of up to 1 GiB for reuse (``mallopt`` of its mmap and
    trim thresholds), once per process. Returns whether the settings are in force; False off
    glibc or with env ``GSCD_MALLOC_TUNE=0``.

    Why: by default every block above 32 MiB is a fresh ``mmap`` and goes back to the OS when
    freed, so each large tensor (MobileSAM's first stage holds 64 MiB activations) pays its page
    faults and zeroing again. Measured on the 2-core machine, one thread: a MobileSAM embedding
    2.24 s -> 1.70 s, peak memory +0.1 GB. Results do not change (only where memory comes from)."""
    global _allocator_tuned
    if _allocator_tuned is not None:
        return _allocator_tuned
    _allocator_tuned = False
    if os.environ.get("GSCD_MALLOC_TUNE", "1").strip() == "0" or not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    # Either setting switches off glibc's dynamic mmap threshold, so both are set: the trim
    # threshold alone left every block above 128 KiB to mmap (3.7 s per embedding).
    _allocator_tuned = bool(mallopt(_M_MMAP_THRESHOLD, 1 << 30)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    return _allocator_tuned


def configure_threads(import_torch: bool = False) -> int | None:
    """Set ``torch.set_num_threads(torch_threads())`` if torch is already imported (or
    ``import_torch``), and tune the allocator (`tune_allocator`). Returns the thread count set,
    or None when torch is not loaded."""
    tune_allocator()
    if "torch" not in sys.modules and not import_torch:
        return None
    import torch

    n = torch_threads()
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def choose_device(preference: str = "auto") -> str:
    """'cuda' when ``preference`` is 'auto' and CUDA is available, else 'cpu'; 'cpu'/'cuda' as asked
    (ValueError when 'cuda' is asked and not available)."""
    if preference not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda', got {preference!r}")
    if preference == "cpu":
        return "cpu"
    import torch

    has_cuda = torch.cuda.is_available()
    if preference == "cuda" and not has_cuda:
        raise ValueError("device: 'cuda' requested but torch.cuda.is_available() is False")
    return "cuda" if has_cuda else "cpu"
