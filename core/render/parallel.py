"""Work split over forked worker processes, results returned through shared memory.

Why processes: the slice-order engine is a long chain of numpy calls on plane-sized arrays.  Two
threads in one process measured 0.8-1.0x the speed of one on the 2-core bench machine (each
thread's CPU time grew 1.6x when both ran: the interpreter lock and per-call overhead between the
array loops), while two processes rendering side by side each kept their solo speed for MIP.

Why fork: a child made by ``fork`` shares the parent's memory copy-on-write, so the volume (often
hundreds of megabytes) is neither copied nor pickled, and nothing is imported again.  Only the
children's results travel: arrays through anonymous shared mappings made before the fork
(:func:`shared_empty`), small values pickled through a pipe.

:func:`fork_available` says where this is offered: Linux only (macOS system frameworks are not
fork-safe).  :func:`choose_processes` does not fork automatically inside Blender, whose process
runs native threads of its own.
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import sys
import traceback

import numpy as np

__all__ = ["fork_available", "choose_processes", "shared_empty", "run_forked", "WorkQueue", "StealingRanges",
           "WorkerError",
           "AUTO_MAX_PROCESSES", "AUTO_MIN_SAMPLES"]

#: most worker processes chosen automatically (each band repeats the per-plane work that does not
#: shrink with it: on the bench machine one of two bands cost 0.6-0.7x the whole image)
AUTO_MAX_PROCESSES = 2
#: renders with fewer brute-force samples stay in one process (forking costs a few milliseconds)
AUTO_MIN_SAMPLES = 4_000_000


class WorkerError(RuntimeError):
    """A forked worker failed: the message carries its exception and traceback."""


def fork_available() -> bool:
    """True where :func:`run_forked` may fork: Linux with ``os.fork``."""
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - platforms without affinity
        return os.cpu_count() or 1


def choose_processes(requested, samples: int) -> int:
    """How many worker processes a render of ``samples`` brute-force samples uses.

    ``requested`` None: automatic, :data:`AUTO_MAX_PROCESSES` at most and no more than the CPUs this
    process may use, on renders of at least :data:`AUTO_MIN_SAMPLES`, and never inside Blender (its
    process runs native threads of its own; asking for processes explicitly still forks there).
    An explicit number is kept where :func:`fork_available`, else 1.
    """
    if requested is None:
        if not fork_available() or "bpy" in sys.modules or samples < AUTO_MIN_SAMPLES:
            return 1
        return max(1, min(AUTO_MAX_PROCESSES, _cpu_count()))
    n = int(requested)
    if n < 1:
        raise ValueError(f"processes must be at least 1, got {n}")
    return n if (n == 1 or fork_available()) else 1


def shared_empty(shape, dtype=np.float32) -> np.ndarray:
    """An uninitialised array in an anonymous shared mapping: a forked child's writes reach the parent."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    buf = mmap.mmap(-1, max(n, 1), flags=mmap.MAP_SHARED | mmap.MAP_ANONYMOUS)
    return np.frombuffer(buf, dtype=dtype, count=int(np.prod(shape, dtype=np.int64))).reshape(shape)


class _ClosedOnExit:
    """Context manager that calls ``close()`` on leaving the block."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class WorkQueue(_ClosedOnExit):
    """Task numbers shared by a process and the children it forks next: each task goes to whoever asks first.

    The numbers are written into a pipe before the fork and its write end is closed, so every
    :meth:`take` is one 4-byte read (pipe reads that small are atomic: no task is taken twice or
    torn), and an empty pipe reads as the end, never blocks.  A worker that finishes early takes
    more tasks, which evens out workers that run at different speeds.  Use as a context manager
    (or call :meth:`close`) in the process that made it; children exit without closing.
    """

    _ITEM = 4

    def __init__(self, tasks):
        tasks = np.asarray(list(tasks), dtype="<i4")
        payload = tasks.tobytes()
        if len(payload) > 65536:
            raise ValueError(f"at most {65536 // self._ITEM} tasks fit in one queue, got {tasks.size}")
        self._rfd, wfd = os.pipe()
        try:
            written = 0
            while written < len(payload):
                written += os.write(wfd, payload[written:])
        finally:
            os.close(wfd)

    def take(self):
        """The next task number, or None when every task has been taken."""
        if self._rfd is None:
            return None
        data = os.read(self._rfd, self._ITEM)
        if not data:
            return None
        if len(data) != self._ITEM:  # pragma: no cover - cannot happen with whole-item reads
            raise WorkerError(f"work queue read {len(data)} bytes of a {self._ITEM}-byte task")
        return int(np.frombuffer(data, dtype="<i4")[0])

    def __iter__(self):
        while True:
            task = self.take()
            if task is None:
                return
            yield task

    def close(self):
        if self._rfd is not None:
            os.close(self._rfd)
            self._rfd = None


class StealingRanges(_ClosedOnExit):
    """Ranges of consecutive task numbers shared by a process and the children it forks next.

    Range ``r`` hands out its tasks in order (:meth:`take`).  A worker whose range ran out takes the
    back half of the largest range still open (:meth:`steal`): that becomes a new range of its own,
    which starts where the rest of its victim's range now ends.  So the tasks stay in runs of
    consecutive numbers (one partial state each, merged in order of :meth:`start`), and workers that
    run at different speeds, or ranges whose cost was misjudged, even out.

    The table lives in a shared mapping made before the fork; every change happens under a POSIX
    record lock (``fcntl.lockf``) on an unlinked temporary file.  Such a lock belongs to one process
    and goes with it, so a worker that dies holding it blocks no one.  Use as a context manager.
    """

    def __init__(self, bounds, *, max_ranges: int):
        import fcntl
        import tempfile

        bounds = [(int(lo), int(hi)) for lo, hi in bounds]
        if max_ranges < len(bounds):
            raise ValueError(f"max_ranges {max_ranges} is below the {len(bounds)} initial ranges")
        self._fcntl = fcntl
        # rows: next task, end (exclusive), first task; row 0 of `_count` holds the ranges in use
        self._tab = shared_empty((max_ranges, 3), np.int64)
        self._count = shared_empty((1,), np.int64)
        for r, (lo, hi) in enumerate(bounds):
            self._tab[r] = (lo, hi, lo)
        self._count[0] = len(bounds)
        self._file = tempfile.TemporaryFile()

    def _lock(self):
        self._fcntl.lockf(self._file.fileno(), self._fcntl.LOCK_EX)

    def _unlock(self):
        self._fcntl.lockf(self._file.fileno(), self._fcntl.LOCK_UN)

    @property
    def n_ranges(self) -> int:
        return int(self._count[0])

    def start(self, r: int) -> int:
        """The first task of range ``r`` (ranges merge in this order)."""
        return int(self._tab[r, 2])

    def take(self, r: int):
        """The next task of range ``r``, or None when it has none left."""
        self._lock()
        try:
            t, end = int(self._tab[r, 0]), int(self._tab[r, 1])
            if t >= end:
                return None
            self._tab[r, 0] = t + 1
            return t
        finally:
            self._unlock()

    def steal(self):
        """A new range made of the back half of the largest open range (at least 2 tasks left), or None."""
        self._lock()
        try:
            n = int(self._count[0])
            if n >= self._tab.shape[0]:
                return None
            left = self._tab[:n, 1] - self._tab[:n, 0]
            v = int(np.argmax(left))
            if left[v] < 2:
                return None
            mid = int(self._tab[v, 0] + (left[v] + 1) // 2)
            self._tab[n] = (mid, self._tab[v, 1], mid)
            self._tab[v, 1] = mid
            self._count[0] = n + 1
            return n
        finally:
            self._unlock()

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None


def _child(job, wfd: int) -> None:  # pragma: no cover - runs in the forked child (coverage does not follow)
    status = 0
    try:
        payload = pickle.dumps(("ok", job()), protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException as exc:  # noqa: BLE001 - every failure is sent to the parent, which raises it
        status = 1
        payload = pickle.dumps(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    try:
        with os.fdopen(wfd, "wb") as f:
            f.write(payload)
    finally:
        os._exit(status)


def _collect(pid: int, rfd: int, *, kill: bool):
    """Read one child's pickled reply and reap it; ``kill``: stop it first (the parent failed)."""
    if kill:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    with os.fdopen(rfd, "rb") as f:
        data = f.read()
    _, status = os.waitpid(pid, 0)
    if kill:
        return None
    if not data:
        if os.WIFSIGNALED(status):
            raise WorkerError(f"render worker process {pid} was killed by signal {os.WTERMSIG(status)}")
        raise WorkerError(f"render worker process {pid} exited with status {os.waitstatus_to_exitcode(status)} "
                          "and no reply")
    reply = pickle.loads(data)
    if reply[0] == "ok":
        return reply[1]
    raise WorkerError(f"render worker process failed: {reply[1]}\n{reply[2]}")


def _find_malloc_trim():
    """glibc's ``malloc_trim`` (None elsewhere, e.g. musl or macOS)."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_MALLOC_TRIM = _find_malloc_trim()
#: hand the free heap pages back to the kernel before forking (see :func:`run_forked`)
TRIM_BEFORE_FORK = True


def run_forked(jobs, *, info: dict | None = None):
    """Run zero-argument callables at once: the first here, each other one in a forked child.

    Returns their return values in order (children's values are pickled back, so keep them small;
    arrays go into :func:`shared_empty` buffers made before the call).  Where ``fork`` fails (no
    memory or process slots), that job and the ones after it run here, one after another;
    ``info["forked"]`` (when a dict is given) says how many children ran.  A child's exception is raised
    here as :class:`WorkerError` with the child's traceback; if the parent's own job raises, the
    children are killed and reaped before the exception propagates.
    """
    jobs = list(jobs)
    if info is not None:
        info["forked"] = 0
    if not jobs:
        return []
    if len(jobs) > 1 and not hasattr(os, "fork"):
        raise WorkerError("this platform cannot fork worker processes")
    # buffered output would otherwise be written twice (by the parent and by nobody: children use _exit)
    sys.stdout.flush()
    sys.stderr.flush()
    if len(jobs) > 1 and TRIM_BEFORE_FORK and _MALLOC_TRIM is not None:
        # The heap keeps the pages of freed arrays (earlier renders' blocks and planes).  After the
        # fork both processes share them copy-on-write, and every page either one writes again is
        # copied first.  Released now, they come back as fresh pages where they are touched.
        # Oblique phantom MIP, interleaved: page faults per render 14.9 k -> 9.9 k here and
        # 13.5 k -> 8.2 k in the child, system time 43 -> 34 and 37 -> 26 ms, wall 0.96x.
        _MALLOC_TRIM(0)
    children = []  # (index, pid, read end) of each forked job
    local = []  # jobs that could not be forked (no memory or process slots): run here afterwards
    try:
        for n, job in enumerate(jobs[1:], start=1):
            if local:
                local.append(n)
                continue
            rfd, wfd = os.pipe()
            try:
                pid = os.fork()
            except OSError:
                os.close(rfd)
                os.close(wfd)
                local.append(n)
                continue
            if pid == 0:  # pragma: no cover - child
                os.close(rfd)
                _child(job, wfd)
            os.close(wfd)
            children.append((n, pid, rfd))
        if info is not None:
            info["forked"] = len(children)
        results = [None] * len(jobs)
        results[0] = jobs[0]()
        for n in local:
            results[n] = jobs[n]()
    except BaseException:
        for _, pid, rfd in children:
            _collect(pid, rfd, kill=True)
        raise
    error = None
    for n, pid, rfd in children:
        try:
            results[n] = _collect(pid, rfd, kill=False)
        except WorkerError as exc:  # reap every child before raising the first failure
            error = error or exc
    if error is not None:
        raise error
    return results
