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

Kept workers (:func:`run_tasks`): renders of the same volume in a row reuse the workers forked for
the first of them, so that neither process pays for the fork again, nor for the copy-on-write faults
of the pages both write after it (bench machine, interleaved against a fork per render: system time
4-18 ms instead of 24-48 ms per render, wall time 0.86-1.00 as the median of the pairs).  A task then
travels as a pickle over a socket: the volume by reference (the worker has it from the fork), shared
arrays by their memory file and offset, file descriptors beside the message, everything else by
value.
"""

from __future__ import annotations

import atexit
import functools
import gc
import io
import mmap
import os
import pickle
import select
import signal
import socket
import struct
import sys
import threading
import time
import traceback
import weakref

import numpy as np

__all__ = ["fork_available", "choose_processes", "shared_empty", "shared_empties", "run_forked", "run_tasks",
           "WorkQueue", "StealingRanges", "SharedFd", "WorkerError", "NotPortable", "kept_workers", "invalidate_workers",
           "shutdown_workers", "renew_lock_in_children", "AUTO_MAX_PROCESSES", "AUTO_MIN_SAMPLES", "KEEP_WORKERS",
           "KEEP_WORKERS_IN_BLENDER", "REPLY_POLL_S",
           "PORTABLE_MAX_ARRAY_MB"]

#: most worker processes chosen automatically (each band repeats the per-plane work that does not
#: shrink with it: on the bench machine one of two bands cost 0.6-0.7x the whole image)
AUTO_MAX_PROCESSES = 2
#: renders with fewer brute-force samples stay in one process (forking costs a few milliseconds)
AUTO_MIN_SAMPLES = 4_000_000


class WorkerError(RuntimeError):
    """A forked worker failed: the message carries its exception and traceback."""


class _WorkerLost(WorkerError):
    """A worker process ended without replying (killed, or its loop failed)."""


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


#: the memory file behind each live :func:`shared_empty` mapping: id(mmap) -> (fd, size, address)
_REGIONS: dict = {}


def _forget_region(key: int, fd: int) -> None:
    _REGIONS.pop(key, None)
    os.close(fd)


def shared_empty(shape, dtype=np.float32) -> np.ndarray:
    """An uninitialised array in shared memory: a forked child's writes reach the parent.

    Where the platform has ``memfd_create`` (Linux) the memory is an anonymous memory file, so that
    a kept worker forked before the array was made can map it too (:func:`run_tasks` sends the file
    with the task); elsewhere an anonymous shared mapping.
    """
    dtype = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64))
    n = max(count * dtype.itemsize, 1)
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("voxelvoyage-shared", getattr(os, "MFD_CLOEXEC", 0))
        try:
            os.ftruncate(fd, n)
            buf = mmap.mmap(fd, n, flags=mmap.MAP_SHARED)
        except BaseException:
            os.close(fd)
            raise
        addr = np.frombuffer(buf, dtype=np.uint8, count=1).ctypes.data
        _REGIONS[id(buf)] = (fd, n, addr)
        weakref.finalize(buf, _forget_region, id(buf), fd)
    else:  # pragma: no cover - platforms without memory files
        buf = mmap.mmap(-1, n, flags=mmap.MAP_SHARED | mmap.MAP_ANONYMOUS)
    return np.frombuffer(buf, dtype=dtype, count=count).reshape(shape)


def shared_empties(specs) -> list:
    """Uninitialised arrays of the ``(shape, dtype)`` pairs ``specs`` in one memory file of
    :func:`shared_empty`, each on pages of its own (a page never written takes no memory, and reads
    as zeros): one file to make, send to a kept worker (which maps it once) and close for all of
    them.  (The chest CT's two-process composite made 16 files a render for its run states and ray
    masks, most of them never written, and closed them in the 2 ms before its image was warped.)"""
    page = mmap.PAGESIZE
    layout = []
    total = 0
    for shape, dtype in specs:
        dtype = np.dtype(dtype)
        shape = tuple(int(n) for n in np.atleast_1d(shape))
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        layout.append((total, nbytes, shape, dtype))
        total += -(-max(nbytes, 1) // page) * page
    raw = shared_empty((max(total, 1),), np.uint8)
    return [raw[off:off + nbytes].view(dtype).reshape(shape) for off, nbytes, shape, dtype in layout]


def _region_of(arr: np.ndarray):
    """(fd, size, address) of the :func:`shared_empty` memory file that holds ``arr``, or None."""
    base = arr
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    if isinstance(base, mmap.mmap):
        return _REGIONS.get(id(base))
    return None


#: held while a process holds a pipe or socket end that the children forked next must not inherit
#: (renders from several threads: a kept worker that inherited another render's write end would keep
#: that render's reader from ever seeing its end)
_FORK_LOCK = threading.Lock()


def renew_lock_in_children(namespace: dict, name: str) -> None:
    """Give every child forked from now on a fresh ``threading.Lock`` as ``namespace[name]``.

    A child has only the thread that forked it: a module lock another thread held at the fork
    would stay held there for good, and a kept worker that takes it (its view cache, its kept
    slab-order copy) would wait for ever.  The state the lock guards is consistent at the fork
    (the interpreter lock is held), so a fresh lock is all the child needs."""
    if hasattr(os, "register_at_fork"):
        os.register_at_fork(after_in_child=lambda: namespace.__setitem__(name, threading.Lock()))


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
    torn), and an empty pipe reads as the end, never blocks (the read end does not block either:
    a process forked by another thread while the write end was open would hold it open).  A
    worker that finishes early takes more tasks, which evens out workers that run at different
    speeds.  Use as a context manager
    (or call :meth:`close`) in the process that made it; children exit without closing.
    """

    _ITEM = 4

    def __init__(self, tasks):
        tasks = np.asarray(list(tasks), dtype="<i4")
        payload = tasks.tobytes()
        if len(payload) > 65536:
            raise ValueError(f"at most {65536 // self._ITEM} tasks fit in one queue, got {tasks.size}")
        with _FORK_LOCK:  # no fork of another thread's render may inherit the write end
            self._rfd, wfd = os.pipe()
            try:
                written = 0
                while written < len(payload):
                    written += os.write(wfd, payload[written:])
            finally:
                os.close(wfd)
        os.set_blocking(self._rfd, False)

    def take(self):
        """The next task number, or None when every task has been taken."""
        if self._rfd is None:
            return None
        try:
            data = os.read(self._rfd, self._ITEM)
        except BlockingIOError:  # empty: every number was in the pipe before anyone read
            return None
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
            if getattr(self, "_owned", True):
                os.close(self._rfd)
            self._rfd = None

    def __reduce__(self):
        # to a kept worker (run_tasks): the read end travels beside the task
        if self._rfd is None:
            raise ValueError("a closed work queue cannot be sent to a worker")
        return (_attached_queue, (SharedFd(self._rfd),))


def _attached_queue(fd: "SharedFd") -> WorkQueue:
    """A kept worker's handle on a :class:`WorkQueue` (the descriptor belongs to the task's message)."""
    queue = WorkQueue.__new__(WorkQueue)
    queue._rfd = fd.fd
    queue._owned = False
    return queue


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
        self._tab, self._count = shared_empties([((max_ranges, 3), np.int64), ((1,), np.int64)])
        for r, (lo, hi) in enumerate(bounds):
            self._tab[r] = (lo, hi, lo)
        self._count[0] = len(bounds)
        self._file = tempfile.TemporaryFile()
        self._lock_fd = self._file.fileno()

    def __reduce__(self):
        # to a kept worker (run_tasks): the table travels as shared memory, the lock file beside the task
        if self._file is None:
            raise ValueError("closed stealing ranges cannot be sent to a worker")
        return (_attached_ranges, (self._tab, self._count, SharedFd(self._lock_fd)))

    def _lock(self):
        self._fcntl.lockf(self._lock_fd, self._fcntl.LOCK_EX)

    def _unlock(self):
        self._fcntl.lockf(self._lock_fd, self._fcntl.LOCK_UN)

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
        """A new range made of the back half of the largest open range, or None where no range has a
        task left.  The thief gets the larger half (its victim is still busy with a task it took);
        a last task left is taken whole."""
        self._lock()
        try:
            n = int(self._count[0])
            if n >= self._tab.shape[0]:
                return None
            left = self._tab[:n, 1] - self._tab[:n, 0]
            v = int(np.argmax(left))
            if left[v] < 1:
                return None
            mid = int(self._tab[v, 0] + left[v] // 2)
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


def _attached_ranges(tab, count, fd: "SharedFd") -> StealingRanges:
    """A kept worker's handle on :class:`StealingRanges` (the lock file belongs to the task's message)."""
    import fcntl

    ranges = StealingRanges.__new__(StealingRanges)
    ranges._fcntl = fcntl
    ranges._tab, ranges._count = tab, count
    ranges._file = None
    ranges._lock_fd = fd.fd
    return ranges


def _child(job, wfd: int) -> None:  # pragma: no cover - runs in the forked child (coverage does not follow)
    status = 0
    try:
        value = job()
        # the child's CPU time since the fork (its page copies included): a reaped child's is in the
        # parent's children times as well, but a kept worker is never reaped between renders
        payload = pickle.dumps(("ok", value, time.process_time()), protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException as exc:  # noqa: BLE001 - every failure is sent to the parent, which raises it
        status = 1
        payload = pickle.dumps(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    try:
        with os.fdopen(wfd, "wb") as f:
            f.write(payload)
    finally:
        os._exit(status)


def _collect(pid: int, rfd: int, *, kill: bool):
    """Read one child's pickled reply and reap it; ``kill``: stop it first (the parent failed).
    Returns ``(value, CPU seconds the child spent)``."""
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
    return _reply_value(data, pid, status)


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


def _before_fork() -> None:
    """What a process does before it forks workers: flush its output, which would otherwise be
    written twice (by the parent and by nobody: children use _exit), and hand the free heap pages
    back to the kernel.  The heap keeps the pages of freed arrays (earlier renders' blocks and
    planes); after the fork both processes share them copy-on-write, and every page either one
    writes again is copied first.  Released now, they come back as fresh pages where they are
    touched.  Oblique phantom MIP, interleaved: page faults per render 14.9 k -> 9.9 k here and
    13.5 k -> 8.2 k in the child, system time 43 -> 34 and 37 -> 26 ms, wall 0.96x."""
    sys.stdout.flush()
    sys.stderr.flush()
    if TRIM_BEFORE_FORK and _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def _reply_value(data: bytes, pid: int, status):
    """``(value, CPU seconds of the task)`` of a worker's pickled reply ``data``, or :class:`WorkerError`
    for a failure, or :class:`_WorkerLost` where there is no reply (``status``: its wait status, None
    if unknown)."""
    if not data:
        if status is not None and os.WIFSIGNALED(status):
            raise _WorkerLost(f"render worker process {pid} was killed by signal {os.WTERMSIG(status)}")
        if status is not None:
            raise _WorkerLost(f"render worker process {pid} exited with status "
                              f"{os.waitstatus_to_exitcode(status)} and no reply")
        raise _WorkerLost(f"render worker process {pid} ended without a reply")
    reply = pickle.loads(data)
    if reply[0] == "ok":
        return reply[1], float(reply[2])
    raise WorkerError(f"render worker process failed: {reply[1]}\n{reply[2]}")


def run_forked(jobs, *, info: dict | None = None):
    """Run zero-argument callables at once: the first here, each other one in a forked child.

    Returns their return values in order (children's values are pickled back, so keep them small;
    arrays go into :func:`shared_empty` buffers made before the call).  Where ``fork`` fails (no
    memory or process slots), that job and the ones after it run here, one after another;
    ``info["forked"]`` (when a dict is given) says how many children ran and ``info["worker_cpu_s"]``
    the CPU seconds they spent.  A child's exception is raised
    here as :class:`WorkerError` with the child's traceback; if the parent's own job raises, the
    children are killed and reaped before the exception propagates.
    """
    jobs = list(jobs)
    if info is not None:
        info.update(forked=0, worker_cpu_s=0.0)
    if not jobs:
        return []
    if len(jobs) > 1 and not hasattr(os, "fork"):
        raise WorkerError("this platform cannot fork worker processes")
    if len(jobs) > 1:
        _before_fork()
    else:
        sys.stdout.flush()
        sys.stderr.flush()
    children = []  # (index, pid, read end) of each forked job
    local = []  # jobs that could not be forked (no memory or process slots): run here afterwards
    try:
        for n, job in enumerate(jobs[1:], start=1):
            if local:
                local.append(n)
                continue
            with _FORK_LOCK:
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
            results[n], cpu_s = _collect(pid, rfd, kill=False)
        except WorkerError as exc:  # reap every child before raising the first failure
            error = error or exc
            continue
        if info is not None:
            info["worker_cpu_s"] += cpu_s
    if error is not None:
        raise error
    return results


# ----------------------------------------------------------------------------- kept workers

#: keep the workers forked for a render alive for the next renders of the same volume
#: (:func:`run_tasks`; False: fork for every render)
KEEP_WORKERS = True
#: keep workers inside Blender too (off: its process runs native threads of its own, and an explicit
#: ``processes`` there forks for each render)
KEEP_WORKERS_IN_BLENDER = False
#: a task's arrays that are not in shared memory travel by value up to this size (larger: the render
#: forks instead, e.g. a label volume)
PORTABLE_MAX_ARRAY_MB = 16


class NotPortable(Exception):
    """A task cannot travel to a kept worker (an unpicklable or too large argument): fork instead."""


class SharedFd:
    """A file descriptor that travels with a task to a kept worker, beside its message (in the worker
    it is the worker's own descriptor, valid while the task runs)."""

    __slots__ = ("fd",)

    def __init__(self, fd: int):
        self.fd = int(fd)


class _TaskPickler(pickle.Pickler):
    """Pickles a task for a kept worker: ``context`` by reference, shared arrays by memory file and
    offset, :class:`SharedFd` by descriptor (collected in :attr:`fds`), objects with a
    ``_portable_ref(context)`` method as the call ``fn(context, *args)`` it returns as ``(fn, args)``,
    which makes them again in the worker (where it returns None, the object is pickled by value)."""

    def __init__(self, file, context):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.context = context
        self.fds = []
        self._fd_index = {}

    def _fd(self, fd: int) -> int:
        k = self._fd_index.get(fd)
        if k is None:
            k = self._fd_index[fd] = len(self.fds)
            self.fds.append(fd)
        return k

    def persistent_id(self, obj):
        if obj is self.context:
            return ("ctx",)
        if isinstance(obj, SharedFd):
            return ("fd", self._fd(obj.fd))
        if isinstance(obj, np.ndarray):
            region = _region_of(obj)
            if region is not None:
                fd, size, addr = region
                offset = int(obj.__array_interface__["data"][0]) - addr
                return ("shm", self._fd(fd), size, offset, obj.shape, obj.strides, obj.dtype.str)
            if obj.nbytes > PORTABLE_MAX_ARRAY_MB * 2 ** 20:
                raise NotPortable(f"an array of {obj.nbytes / 2 ** 20:.0f} MB is not in shared memory")
            return None
        ref = getattr(obj, "_portable_ref", None)
        if ref is not None and not isinstance(obj, type):
            made = ref(self.context)
            if made is not None:
                fn, args = made
                return ("ref", fn, args)
        return None


class _TaskUnpickler(pickle.Unpickler):
    def __init__(self, file, context, fds):
        super().__init__(file)
        self.context = context
        self.fds = fds
        self._maps = {}

    def persistent_load(self, pid):
        kind = pid[0]
        if kind == "ctx":
            return self.context
        if kind == "fd":
            return SharedFd(self.fds[pid[1]])
        if kind == "shm":
            _, k, size, offset, shape, strides, dtype = pid
            buf = self._maps.get(k)
            if buf is None:
                buf = self._maps[k] = mmap.mmap(self.fds[k], size, flags=mmap.MAP_SHARED)
            return np.ndarray(shape, dtype=np.dtype(dtype), buffer=buf, offset=offset, strides=strides)
        if kind == "ref":
            return pid[1](self.context, *pid[2])
        raise pickle.UnpicklingError(f"unknown reference {kind!r} in a task")


def _pack_task(fn, args, context):
    """(message, fds) of one task for a kept worker; raises :class:`NotPortable`."""
    out = io.BytesIO()
    pickler = _TaskPickler(out, context)
    try:
        pickler.dump((fn, tuple(args)))
    except NotPortable:
        raise
    except (pickle.PicklingError, TypeError, AttributeError) as exc:  # e.g. a lambda in a mode
        raise NotPortable(f"{type(exc).__name__}: {exc}") from None
    if len(pickler.fds) > _MAX_FDS:
        raise NotPortable(f"a task with {len(pickler.fds)} shared files (at most {_MAX_FDS} travel with it)")
    return out.getvalue(), list(pickler.fds)


_HEADER = struct.Struct("<Q")
#: SCM_RIGHTS carries at most this many descriptors per message (Linux: 253)
_MAX_FDS = 250


def _send_message(sock, data: bytes, fds=()) -> None:
    fds = list(fds)  # at most _MAX_FDS (_pack_task checks)
    header = _HEADER.pack(len(data))
    if fds:
        sent = socket.send_fds(sock, [header], fds)
        if sent < len(header):
            sock.sendall(header[sent:])
    else:
        sock.sendall(header)
    sock.sendall(data)


def _recv_exact(sock, n: int, buf: bytearray) -> bool:
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            return False
        buf += chunk
    return True


def _recv_message(sock, *, with_fds: bool):
    """(data, fds) of one message, or None where the other end closed the socket."""
    fds = []
    head = bytearray()
    if with_fds:
        data, fds, flags, _ = socket.recv_fds(sock, _HEADER.size, _MAX_FDS)
        if flags & getattr(socket, "MSG_CTRUNC", 0):
            for fd in fds:
                os.close(fd)
            raise WorkerError("a task's descriptors were cut short")
        if not data:
            return None
        head += data
    try:
        if not _recv_exact(sock, _HEADER.size, head):
            raise EOFError
        (n,) = _HEADER.unpack(bytes(head))
        body = bytearray()
        if not _recv_exact(sock, n, body):
            raise EOFError
    except EOFError:
        for fd in fds:
            os.close(fd)
        return None
    return bytes(body), fds


def _serve(sock, context, parent_pid: int) -> None:  # pragma: no cover - runs in the kept worker
    """A kept worker's loop: run each task that arrives and send back its value or its error; return
    when the parent closes the socket or is gone."""
    while True:
        ready, _, _ = select.select([sock], [], [], 2.0)
        if not ready:
            if os.getppid() != parent_pid:
                return
            continue
        msg = _recv_message(sock, with_fds=True)
        if msg is None:
            return
        data, fds = msg
        fn = args = reply = None
        try:
            try:
                cpu0 = time.process_time()
                fn, args = _TaskUnpickler(io.BytesIO(data), context, fds).load()
                value = fn(*args)
                reply = ("ok", value, time.process_time() - cpu0)
                value = None
            except BaseException as exc:  # noqa: BLE001 - every failure goes to the parent, which raises it
                reply = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc())
            payload = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as exc:  # noqa: BLE001 - e.g. a value that does not pickle
            payload = pickle.dumps(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        try:
            _send_message(sock, payload)
        finally:
            # the task's shared arrays and descriptors go once the reply is on its way, before the next
            # task comes (unmapping them took 0.3-0.5 ms of a two-process chest CT render while its
            # parent waited for the reply)
            fn = args = reply = None
            for fd in fds:
                os.close(fd)


class _KeptWorkers:
    """Worker processes forked once for a context (a volume) that serve tasks until closed."""

    def __init__(self, context, n: int, epoch: int, key=None, arrays=()):
        self.context_ref = weakref.ref(context)
        self.array_refs = [weakref.ref(a) for a in arrays]
        self.key = key
        self.n = int(n)
        self.epoch = epoch
        self.parent_pid = os.getpid()
        self.workers = []  # (pid, socket) of each worker
        self.tasks_served = 0
        self._finalizer = None
        try:
            for _ in range(self.n):
                self._fork_one(context)
        except BaseException:
            self.close(kill=True)
            raise
        self._finalizer = weakref.finalize(context, _drop_workers_of, self)

    def _fork_one(self, context) -> None:
        with _FORK_LOCK:
            mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                pid = os.fork()
            except BaseException:
                mine.close()
                theirs.close()
                raise
            if pid != 0:
                theirs.close()
        if pid == 0:  # pragma: no cover - the kept worker
            status = 0
            try:
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles ^C and stops us
                # the collector would otherwise write into every inherited object's header, copying
                # the parent's pages one by one
                gc.freeze()
                mine.close()
                for _, other in self.workers:
                    other.close()
                _serve(theirs, context, self.parent_pid)
            except BaseException:  # noqa: BLE001 - nothing to report to: the parent sees the socket close
                status = 1
            finally:
                os._exit(status)
        self.workers.append((pid, mine))

    def fits(self, context, n: int, key, arrays) -> bool:
        """Whether these workers hold ``context`` as it is now (same object, same ``key``, the same
        ``arrays`` objects), are ``n``, were forked by this process after the last invalidation, and live."""
        return (self.context_ref() is context and self.n == n and self.epoch == _EPOCH and self.key == key
                and len(self.array_refs) == len(arrays)
                and all(ref() is a for ref, a in zip(self.array_refs, arrays))
                and self.parent_pid == os.getpid() and self.alive())

    def alive(self) -> bool:
        for pid, _ in self.workers:
            try:
                done, _ = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                return False
            if done:
                return False
        return True

    def close(self, *, kill: bool = False) -> None:
        """Stop the workers (closing their sockets ends their loops; ``kill``: SIGKILL first) and reap them."""
        if self._finalizer is not None:
            self._finalizer.detach()
            self._finalizer = None
        workers, self.workers = self.workers, []
        if os.getpid() != self.parent_pid:  # a forked copy of this object: the workers are not ours
            for _, sock in workers:
                sock.close()
            return
        for pid, sock in workers:
            if kill:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            sock.close()
        for pid, _ in workers:
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass


_KEPT = None  # the one set of kept workers, or None
_KEPT_LOCK = threading.Lock()  # held while a render uses them (another thread's render forks instead)
_EPOCH = 0  # bumped by invalidate_workers(): workers forked before see stale caches


def _stop_kept(kept: _KeptWorkers, *, kill: bool = True) -> None:
    """Stop ``kept`` (the kept workers, or a set replaced before) and forget them."""
    global _KEPT
    if _KEPT is kept:
        _KEPT = None
    kept.close(kill=kill)


def _forked(tasks, info):
    """:func:`run_tasks` without kept workers: a child forked for each task but the first."""
    return run_forked([functools.partial(fn, *args) for fn, args in tasks], info=info)


def _drop_workers_of(workers: _KeptWorkers) -> None:
    """The context (volume) of ``workers`` is gone: stop them, so its memory goes too."""
    _stop_kept(workers, kill=False)


def _forget_in_child() -> None:
    """In any forked child: the kept workers belong to the parent (close only our copies of their sockets)."""
    global _KEPT
    kept, _KEPT = _KEPT, None
    if kept is not None:
        kept.close()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)
# the locks another thread of the parent held are not held in a child
renew_lock_in_children(globals(), "_KEPT_LOCK")
renew_lock_in_children(globals(), "_FORK_LOCK")


def kept_workers() -> dict:
    """What the kept workers are: ``{"workers": n, "pids": [...], "tasks_served": k}`` (n = 0: none)."""
    kept = _KEPT
    if kept is None or not kept.workers:
        return {"workers": 0, "pids": [], "tasks_served": 0}
    return {"workers": len(kept.workers), "pids": [pid for pid, _ in kept.workers], "tasks_served": kept.tasks_served}


def invalidate_workers() -> None:
    """Caches the workers should share have changed (a kept slab-order copy made or dropped, the view
    cache cleared): stop the kept workers, and fork afresh for the next render that needs them."""
    global _EPOCH
    _EPOCH += 1
    if _KEPT is not None and _KEPT_LOCK.acquire(blocking=False):
        try:
            if _KEPT is not None:
                _stop_kept(_KEPT, kill=False)
        finally:
            _KEPT_LOCK.release()


def shutdown_workers() -> None:
    """Stop the kept workers now (they also stop when their volume is freed and when this process exits)."""
    with _KEPT_LOCK:
        if _KEPT is not None:
            _stop_kept(_KEPT, kill=False)


atexit.register(shutdown_workers)


def _keeping_allowed() -> bool:
    return (KEEP_WORKERS and fork_available() and hasattr(os, "memfd_create") and hasattr(socket, "send_fds")
            and ("bpy" not in sys.modules or KEEP_WORKERS_IN_BLENDER))


def _weakly_referable(*objs) -> bool:
    """Kept workers go with their context: it (and its arrays) must take weak references."""
    try:
        for obj in objs:
            weakref.ref(obj)
    except TypeError:
        return False
    return True


def _workers_for(context, n: int, key, arrays):
    """(workers, forked now): the kept workers for ``context``, forked now where there are none that
    fit (call with the lock held)."""
    global _KEPT
    kept = _KEPT
    if kept is not None and kept.fits(context, n, key, arrays):
        return kept, False
    if kept is not None:
        _stop_kept(kept)  # idle (the lock is held): nothing of theirs is lost
    _before_fork()
    kept = _KEPT = _KeptWorkers(context, n, _EPOCH, key, arrays)
    return kept, True


#: a process done with its own task polls a worker's socket for up to this long before it sleeps
#: on it: on the bench machine a process woke 1-2 ms after the reply it slept on had been sent (an
#: idle virtual CPU is slow to wake), while the other process's last slab ends 3 ms after its own
#: in the median of a two-process chest CT composite (0 disables)
REPLY_POLL_S = 0.01


def _await_reply(sock, seconds: float) -> None:
    """Return once ``sock`` has data (or is closed), or after ``seconds`` of polling."""
    end = time.perf_counter() + seconds
    while True:
        ready, _, _ = select.select([sock], [], [], 0)
        if ready or time.perf_counter() >= end:
            return


def _collect_reply(pid: int, sock):
    if REPLY_POLL_S > 0:
        _await_reply(sock, REPLY_POLL_S)
    msg = _recv_message(sock, with_fds=False)
    if msg is not None:
        return _reply_value(msg[0], pid, None)
    try:
        _, status = os.waitpid(pid, 0)
    except ChildProcessError:
        status = None
    return _reply_value(b"", pid, status)


def run_tasks(tasks, *, context=None, context_key=None, context_arrays=(), info: dict | None = None):
    """Run ``(fn, args)`` tasks at once: the first here, each other one in a worker process.

    With a ``context`` (the volume every task reads), the workers are kept (:data:`KEEP_WORKERS`):
    forked by the first render that needs them and reused by the next ones with the same context
    object, an equal ``context_key`` (e.g. its geometry) and the same ``context_arrays`` objects
    (e.g. its voxels; compared by identity), each task sent to its worker pickled (see
    :class:`_TaskPickler`; ``fn`` must be a module-level function).  The workers see the context as
    it was when they were forked: like the caches of a volume's bricks, this assumes that its
    arrays are not changed in place.  Where a task cannot travel (:class:`NotPortable`), where another thread's render
    holds the kept workers, inside Blender or without a context, every task but the first runs in a
    child forked for it (:func:`run_forked`).  Returns the values in order; a worker's exception is
    raised here as :class:`WorkerError` with its traceback; if the first task raises, the workers are
    killed and reaped before the exception propagates.

    ``info`` (a dict) gets ``forked`` (workers that ran a task), ``kept`` (of them, kept workers),
    ``new_workers`` (True where they were forked for this call), ``worker_cpu_s`` (the CPU seconds
    the workers spent on these tasks: a kept worker is not reaped, so the parent's children times
    miss it) and, where a task could not travel, ``not_portable`` (why).
    """
    tasks = [(fn, tuple(args)) for fn, args in tasks]
    if info is not None:
        info.update(forked=0, kept=0, new_workers=False, worker_cpu_s=0.0)
    if (len(tasks) > 1 and context is not None and _keeping_allowed() and _weakly_referable(context, *context_arrays)
            and _KEPT_LOCK.acquire(blocking=False)):
        try:
            try:
                packed = [_pack_task(fn, args, context) for fn, args in tasks[1:]]
            except NotPortable as exc:
                packed = None
                if info is not None:
                    info["not_portable"] = str(exc)
            if packed is not None:
                return _run_kept(tasks, packed, context, context_key, tuple(context_arrays), info)
        finally:
            _KEPT_LOCK.release()
    return _forked(tasks, info)


def _run_kept(tasks, packed, context, key, arrays, info):
    try:
        kept, new = _workers_for(context, len(packed), key, arrays)
    except OSError:  # no memory or process slots for the workers: fork per task (which copes with that)
        return _forked(tasks, info)
    try:
        for (_, sock), (data, fds) in zip(kept.workers, packed):
            _send_message(sock, data, fds)
    except OSError:  # a worker went away before its task: none has run, so fork per task instead
        _stop_kept(kept)
        return _forked(tasks, info)
    if info is not None:
        info.update(forked=len(packed), kept=len(packed), new_workers=new)
    try:
        fn, args = tasks[0]
        results = [fn(*args)]
    except BaseException:
        _stop_kept(kept)
        raise
    error = None
    lost = False
    for pid, sock in kept.workers:
        try:
            value, cpu_s = _collect_reply(pid, sock)
        except WorkerError as exc:  # collect every reply before raising the first failure
            error = error or exc
            results.append(None)
            lost = lost or isinstance(exc, _WorkerLost)
            continue
        except BaseException:  # e.g. ^C while waiting: the workers' state is unknown
            _stop_kept(kept)
            raise
        results.append(value)
        if info is not None:
            info["worker_cpu_s"] += cpu_s
    kept.tasks_served += len(packed)
    if lost:  # a worker died: the others are not worth keeping either
        _stop_kept(kept)
    if error is not None:
        raise error
    return results
