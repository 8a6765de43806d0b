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


_TASKS: dict[int, tuple] = {}  # token -> (fn, items); forked workers inherit it
_running_stages = 0
_running_lock = threading.Lock()


@contextlib.contextmanager
def stage_running():
    """Counts the stages running in this process (the engine wraps each build in it): with two
    at once (``--jobs``), a fork could copy a lock the other holds, so `parallel_map` loops."""
    global _running_stages
    with _running_lock:
        _running_stages += 1
    try:
        yield
    finally:
        with _running_lock:
            _running_stages -= 1


_no_fork_depth = 0


@contextlib.contextmanager
def no_fork():
    """`parallel_map` loops in the calling process inside this block (process-wide): for callers
    with threads of their own that a fork would copy mid-work (the Dask executor)."""
    global _no_fork_depth
    with _running_lock:
        _no_fork_depth += 1
    try:
        yield
    finally:
        with _running_lock:
            _no_fork_depth -= 1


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
    Each worker runs torch at one thread, the default of `torch_threads`, and an item is
    computed alone, in the order of its operations, so the results are those of a plain loop
    at one thread, bit for bit. The workers are forked, so ``fn`` may close over loaded models
    and arrays; whatever it changes stays in the worker, and its results travel back pickled.
    An exception in ``fn`` is raised here, a worker's death as a RuntimeError. Runs a plain loop
    when ``workers`` (default `worker_count`) or the item count is 1, in another call's worker or
    a daemon process, while another stage runs in this process (``--jobs``) or inside `no_fork`
    (a Dask task), where fork is not available, or where CUDA is in use.
    """
    items = list(items)
    n = min(worker_count() if workers is None else workers, len(items))
    if n <= 1 or _in_worker or _running_stages > 1 or _no_fork_depth or not _can_fork():
        for item in items:
            yield fn(item)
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
