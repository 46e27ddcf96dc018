"""Kept worker processes (`parallel.run_tasks`): forked once, reused by the next renders of a volume.

A kept worker must give the image a worker forked for the render gives, see shared memory made
after its fork, travel the work queues, report failures like a forked child, and go away with its
volume, with a changed volume and with its parent.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

import _worker_tasks as wt
from _render_helpers import blob_volume, needs_fork, ramp_classifier  # noqa: F401
from voxel_voyage.core.render import render, view_camera
from voxel_voyage.core.render import parallel, sampling, shearwarp

pytestmark = needs_fork


@pytest.fixture(autouse=True)
def no_workers_around(monkeypatch):
    """Each test starts and ends without kept workers and with them allowed (also where an earlier
    test of the session imported bpy, which turns them off)."""
    parallel.shutdown_workers()
    monkeypatch.setattr(parallel, "KEEP_WORKERS", True)
    monkeypatch.setattr(parallel, "KEEP_WORKERS_IN_BLENDER", True)
    yield
    parallel.shutdown_workers()


def _gone(pid: int) -> bool:
    """The process has exited (reaped, or a zombie of a parent that is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def _reaped(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


# ----------------------------------------------------------------------------- run_tasks
def test_workers_are_kept_for_the_same_context_and_read_it():
    ctx = wt.Holder(np.arange(10.0))
    info = {}
    out = parallel.run_tasks([(wt.sum_of_context, (ctx, 1.0)), (wt.sum_of_context, (ctx, 2.0)),
                              (wt.pid_of_worker, ())], context=ctx, info=info)
    assert out[:2] == [45.0, 90.0]
    assert info["kept"] == 2 and info["new_workers"]
    pids = parallel.kept_workers()["pids"]
    assert out[2] == pids[1] and os.getpid() not in pids
    info = {}
    again = parallel.run_tasks([(wt.pid_of_worker, ()), (wt.pid_of_worker, ()), (wt.pid_of_worker, ())],
                               context=ctx, info=info)
    assert again[1:] == pids and info["kept"] == 2 and not info["new_workers"]
    assert parallel.kept_workers()["tasks_served"] == 4


def test_the_workers_report_the_cpu_time_of_their_tasks(monkeypatch):
    """A kept worker is never reaped, so the children times miss it: it reports its tasks' CPU time
    itself, and so does a child forked per task (the bench adds it to the parent's own)."""
    ctx = wt.Holder([1.0])
    tasks = [(wt.identity, (0,)), (wt.burn_cpu, (0.15,)), (wt.burn_cpu, (0.05,))]
    for keep in (True, False):
        monkeypatch.setattr(parallel, "KEEP_WORKERS", keep)
        info = {}
        parallel.run_tasks(tasks, context=ctx, info=info)
        assert info["kept"] == (2 if keep else 0)
        assert 0.2 <= info["worker_cpu_s"] < 5.0
    vol = blob_volume(n=(40, 40, 32), dtype=np.float32)
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=64)
    monkeypatch.setattr(parallel, "KEEP_WORKERS", True)
    two = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, processes=2)
    assert two.stats["processes"] == 2 and two.stats["worker_cpu_seconds"] > 0
    one = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, processes=1)
    assert one.stats.get("worker_cpu_seconds", 0.0) == 0.0


def test_a_kept_worker_writes_into_shared_memory_made_after_its_fork():
    ctx = wt.Holder([1.0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    bufs = [parallel.shared_empty((5, 3), np.float32) for _ in range(2)]
    views = [bufs[0][1:4], bufs[1][:, 1]]  # views travel with their offsets
    info = {}
    counts = parallel.run_tasks([(wt.fill, (views[0], 7.0)), (wt.fill, (views[1], 9.0))], context=ctx, info=info)
    assert info["kept"] == 1 and counts == [9, 5]
    assert np.all(bufs[0][1:4] == 7.0) and np.all(bufs[1][:, 1] == 9.0)


def test_arrays_of_one_shared_file_start_as_zeros_on_pages_of_their_own_and_travel_as_one():
    ctx = wt.Holder([1.0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    a, b, c = parallel.shared_empties([((5, 3), np.float32), (7, np.bool_), ((2, 2, 2), np.int64)])
    assert (a.shape, b.shape, c.shape) == ((5, 3), (7,), (2, 2, 2))
    assert (a.dtype, b.dtype, c.dtype) == (np.float32, np.bool_, np.int64)
    assert not a.any() and not b.any() and not c.any()
    regions = {parallel._region_of(x)[0] for x in (a, b, c)}
    assert len(regions) == 1  # one memory file
    starts = [x.__array_interface__["data"][0] for x in (a, b, c)]
    assert all(s % parallel.mmap.PAGESIZE == 0 for s in starts) and len(set(starts)) == 3
    msg, fds = parallel._pack_task(wt.fill, (b, True), ctx)
    assert len(fds) == 1
    info = {}
    counts = parallel.run_tasks([(wt.fill, (a, 2.0)), (wt.fill, (b[2:5], True))], context=ctx, info=info)
    assert info["kept"] == 1 and counts == [15, 3]
    assert np.all(a == 2.0) and b.tolist() == [False, False, True, True, True, False, False] and not c.any()


def test_the_parent_polls_for_a_reply_for_a_bounded_time_then_sleeps_on_it(monkeypatch):
    import socket

    a, b = socket.socketpair()
    try:
        t = time.perf_counter()
        parallel._await_reply(a, 0.05)  # nothing comes: it gives up after its time
        assert 0.05 <= time.perf_counter() - t < 2.0
        b.sendall(b"x")
        t = time.perf_counter()
        parallel._await_reply(a, 30.0)  # data waiting: at once
        assert time.perf_counter() - t < 2.0
        b.close()
        a.recv(1)
        t = time.perf_counter()
        parallel._await_reply(a, 30.0)  # a closed end reads as ready too
        assert time.perf_counter() - t < 2.0
    finally:
        a.close()
        b.close()
    ctx = wt.Holder([2.0])
    for poll_s in (0.0, 0.5):  # off, and longer than the task
        monkeypatch.setattr(parallel, "REPLY_POLL_S", poll_s)
        assert parallel.run_tasks([(wt.sum_of_context, (ctx, 1.0)), (wt.sum_of_context, (ctx, 3.0))],
                                  context=ctx) == [2.0, 6.0]
    assert parallel.kept_workers()["tasks_served"] == 2


def test_work_queues_and_stealing_ranges_travel_to_kept_workers():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    with parallel.WorkQueue(range(500)) as queue:
        parts = parallel.run_tasks([(wt.take_all, (queue,)), (wt.take_all, (queue,))], context=ctx)
    assert sorted(parts[0] + parts[1]) == list(range(500))
    with parallel.StealingRanges([(0, 40), (40, 80)], max_ranges=20) as ranges:
        got = parallel.run_tasks([(wt.take_ranges, (ranges, 0)), (wt.take_ranges, (ranges, 1))], context=ctx)
    assert sorted(got[0] + got[1]) == list(range(80))
    assert parallel.kept_workers()["tasks_served"] == 3


def test_a_failing_task_raises_its_traceback_here_and_the_worker_stays():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    pids = parallel.kept_workers()["pids"]
    with pytest.raises(parallel.WorkerError, match="ValueError: band 1 broke") as info:
        parallel.run_tasks([(wt.identity, (0,)), (wt.fail, ("band 1 broke",))], context=ctx)
    assert "Traceback" in str(info.value)
    assert parallel.kept_workers()["pids"] == pids
    assert parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (5,))], context=ctx) == [0, 5]


def test_a_worker_killed_in_its_task_is_reported_and_replaced():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    (pid,) = parallel.kept_workers()["pids"]
    with pytest.raises(parallel.WorkerError, match="signal 9"):
        parallel.run_tasks([(wt.identity, (0,)), (wt.die, ())], context=ctx)
    assert parallel.kept_workers()["workers"] == 0 and _reaped(pid)
    info = {}
    assert parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (2,))], context=ctx, info=info) == [0, 2]
    assert info["new_workers"] and parallel.kept_workers()["pids"] != [pid]


def test_a_worker_that_died_between_renders_is_replaced_silently():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    (pid,) = parallel.kept_workers()["pids"]
    os.kill(pid, signal.SIGKILL)
    while not _gone(pid):
        time.sleep(0.01)
    info = {}
    assert parallel.run_tasks([(wt.identity, (0,)), (wt.pid_of_worker, ())], context=ctx, info=info)[1] != pid
    assert info["new_workers"] and _reaped(pid)


def test_when_the_first_task_fails_the_workers_are_stopped():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    (pid,) = parallel.kept_workers()["pids"]
    with pytest.raises(ValueError, match="here"):
        parallel.run_tasks([(wt.fail, ("here",)), (wt.identity, (1,))], context=ctx)
    assert parallel.kept_workers()["workers"] == 0 and _reaped(pid)


def test_another_context_gets_new_workers_and_the_old_ones_are_reaped():
    a, b = wt.Holder([1.0]), wt.Holder([2.0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=a)
    (pid_a,) = parallel.kept_workers()["pids"]
    out = parallel.run_tasks([(wt.sum_of_context, (b, 1.0)), (wt.sum_of_context, (b, 1.0))], context=b)
    assert out == [2.0, 2.0]
    assert parallel.kept_workers()["pids"] != [pid_a] and _reaped(pid_a)
    # the same object with another key or another array: new workers as well
    (pid_b,) = parallel.kept_workers()["pids"]
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=b, context_key=("moved",))
    assert _reaped(pid_b)
    (pid_c,) = parallel.kept_workers()["pids"]
    arr = np.zeros(3)
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=b, context_key=("moved",),
                       context_arrays=(arr,))
    assert _reaped(pid_c)


def test_the_workers_go_when_their_context_is_freed():
    ctx = wt.Holder(np.zeros(1000))
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    (pid,) = parallel.kept_workers()["pids"]
    del ctx
    gc.collect()
    assert parallel.kept_workers()["workers"] == 0 and _reaped(pid)


def test_what_cannot_travel_forks_instead():
    ctx = wt.Holder([0])
    info = {}
    out = parallel.run_tasks([(wt.identity, (0,)), (wt.call, (lambda: 1,))], context=ctx, info=info)
    assert out == [0, 1]  # the forked child ran the lambda
    assert info["kept"] == 0 and info["forked"] == 1 and "lambda" in info["not_portable"]
    big = np.zeros(int(parallel.PORTABLE_MAX_ARRAY_MB * 2 ** 20 // 8) + 1)
    info = {}
    assert parallel.run_tasks([(wt.identity, (0,)), (wt.sum_of_context, (wt.Holder(big), 1.0))], context=ctx,
                              info=info) == [0, 0.0]
    assert info["kept"] == 0 and "not in shared memory" in info["not_portable"]
    assert parallel.kept_workers()["workers"] == 0


def test_no_kept_workers_without_a_context_while_another_render_holds_them_or_in_blender(monkeypatch):
    ctx = wt.Holder([0])
    info = {}
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], info=info)
    assert info["kept"] == 0 and info["forked"] == 1
    with parallel._KEPT_LOCK:  # another thread's render is using them
        info = {}
        parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx, info=info)
        assert info["kept"] == 0 and info["forked"] == 1
    info = {}  # a context without weak references (the workers could not go with it)
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=(1, 2), info=info)
    assert info["kept"] == 0 and info["forked"] == 1
    monkeypatch.setitem(sys.modules, "bpy", type(sys)("bpy"))
    monkeypatch.setattr(parallel, "KEEP_WORKERS_IN_BLENDER", False)
    info = {}
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx, info=info)
    assert info["kept"] == 0 and info["forked"] == 1
    monkeypatch.setattr(parallel, "KEEP_WORKERS_IN_BLENDER", True)
    info = {}
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx, info=info)
    assert info["kept"] == 1


def test_invalidating_stops_the_workers():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    (pid,) = parallel.kept_workers()["pids"]
    parallel.invalidate_workers()
    assert parallel.kept_workers()["workers"] == 0 and _reaped(pid)


@pytest.mark.parametrize("module, lock", [("voxel_voyage.core.render.shearwarp", "_VIEW_CACHE_LOCK"),
                                          ("voxel_voyage.core.render.sampling", "_SLAB_LOCK"),
                                          ("voxel_voyage.core.render.bricks", "_LOCK")])
def test_a_module_lock_held_by_another_thread_at_the_fork_is_free_in_the_worker(module, lock):
    import importlib

    held, release = threading.Event(), threading.Event()
    the_lock = getattr(importlib.import_module(module), lock)

    def hold():
        with the_lock:
            held.set()
            release.wait(30)

    t = threading.Thread(target=hold, daemon=True)
    t.start()
    held.wait(30)
    try:
        ctx = wt.Holder([0])
        out = parallel.run_tasks([(wt.identity, (0,)), (wt.module_lock_free, (module, lock, 5.0))], context=ctx)
    finally:
        release.set()
        t.join(30)
    assert out == [0, True]


def test_workers_end_when_their_parent_is_gone():
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - an intermediate parent that dies without cleaning up
        try:
            os.close(r)
            ctx = wt.Holder([0])
            worker = parallel.run_tasks([(wt.identity, (0,)), (wt.pid_of_worker, ())], context=ctx)[1]
            os.write(w, str(worker).encode())
        finally:
            os._exit(0)
    os.close(w)
    worker = int(os.read(r, 64).decode())
    os.close(r)
    os.waitpid(pid, 0)
    deadline = time.monotonic() + 10.0
    while not _gone(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(worker)


def test_a_forked_child_does_not_use_its_parents_workers():
    ctx = wt.Holder([0])
    parallel.run_tasks([(wt.identity, (0,)), (wt.identity, (1,))], context=ctx)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        try:
            os.close(r)
            os.write(w, str(parallel.kept_workers()["workers"]).encode())
        finally:
            os._exit(0)
    os.close(w)
    seen = os.read(r, 16).decode()
    os.close(r)
    os.waitpid(pid, 0)
    assert seen == "0" and parallel.kept_workers()["workers"] == 1


# ----------------------------------------------------------------------------- renders
@pytest.fixture(scope="module")
def colon():
    from voxel_voyage.core.phantom import colon_phantom

    return colon_phantom(size=64, seed=1)[0]


def _cam(vol):
    return view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=96)


@pytest.mark.parametrize("kind", ["bands", "split", "runs"])
def test_kept_workers_render_the_image_of_workers_forked_per_render(colon, kind, monkeypatch):
    # bands: composite in row bands; split: MIP (order-free); runs: shaded composite (depth runs)
    kw = {"bands": dict(mode="dvr", tf="CT-Bone"), "split": dict(mode="mip"),
          "runs": dict(mode="dvr", tf="CT-Bone", shading="post")}[kind]
    monkeypatch.setattr(shearwarp, "BAND_REBALANCE_MIN_SHARE", 1e9)  # the same band cut every time
    if kind == "bands":  # row bands (CT-Bone is shaded: its limit is DEPTH_RUNS_MAX_OCCLUDED)
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", -1.0)
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED", -1.0)
    cam = _cam(colon)
    one = render(colon, camera=cam, step_mm=1.0, processes=1, **kw)
    monkeypatch.setattr(parallel, "KEEP_WORKERS", False)
    forked = render(colon, camera=cam, step_mm=1.0, processes=2, **kw)
    assert forked.stats["processes"] == 2 and forked.stats["kept_workers"] == 0
    assert (forked.stats.get("depth_runs", 0) > 1) == (kind == "runs")
    monkeypatch.setattr(parallel, "KEEP_WORKERS", True)
    kept = [render(colon, camera=cam, step_mm=1.0, processes=2, **kw) for _ in range(3)]
    pids = parallel.kept_workers()["pids"]
    assert len(pids) == 1 and all(r.stats["kept_workers"] == 1 for r in kept)
    assert parallel.kept_workers()["tasks_served"] >= 2  # the second render made the slab copy: forked again
    for r in kept:
        assert r.stats["processes"] == 2
        if kind == "runs":  # depth runs: rays behind a stolen run's front may take more samples
            np.testing.assert_allclose(r.image, forked.image, atol=1.0 - 0.99)
        else:
            np.testing.assert_allclose(r.image, forked.image, rtol=0, atol=1e-6)
        np.testing.assert_allclose(r.image, one.image, atol=1.0 - 0.99 + 1e-6)


def test_a_volumes_brick_grid_travels_to_kept_workers_by_reference(colon):
    from voxel_voyage.core.render.bricks import BrickGrid, brick_grid

    grid = brick_grid(colon.voxels, brick=8)
    own = BrickGrid(brick=8, vmin=grid.vmin.copy(), vmax=grid.vmax.copy(), shape=grid.shape)
    by_ref, _ = parallel._pack_task(wt.grid_facts, (grid, colon), colon)
    by_value, _ = parallel._pack_task(wt.grid_facts, (own, colon), colon)
    assert len(by_ref) < 500 < grid.vmin.nbytes < len(by_value)
    ctx = shearwarp._worker_context(colon)
    here, there = parallel.run_tasks([(wt.grid_facts, (grid, colon))] * 2, **ctx)
    assert there[0] != here[0] and there[1:] == here[1:]  # the worker's own cached grid: the same values
    assert there[4]
    # a grid made after the worker's fork: the worker makes it too, with the same values
    late = brick_grid(colon.voxels, brick=4)
    here, there = parallel.run_tasks([(wt.grid_facts, (late, colon))] * 2, **ctx)
    assert there[0] != here[0] and there[1:] == here[1:] and there[4]
    # a grid of the caller's own travels by value
    here, there = parallel.run_tasks([(wt.grid_facts, (own, colon))] * 2, **ctx)
    assert there[1:4] == here[1:4] and not there[4] and not here[4]
    assert parallel.kept_workers()["tasks_served"] == 3


def test_a_new_volume_or_new_voxels_fork_new_workers_that_see_them(colon):
    vol = blob_volume(n=(48, 48, 40), dtype=np.float32)
    cam = _cam(vol)
    first = render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    (pid,) = parallel.kept_workers()["pids"]
    render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    (pid,) = parallel.kept_workers()["pids"]
    changed = vol.voxels.copy()
    changed[4:12, 30:40, 5:15] = 900.0  # a bright box off the centre
    vol.voxels = changed  # new voxels in the same volume object
    flipped = render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    assert parallel.kept_workers()["pids"] != [pid] and _reaped(pid)
    np.testing.assert_array_equal(flipped.image, render(vol, camera=cam, mode="mip", step_mm=0.5,
                                                        processes=1).image)
    assert not np.array_equal(flipped.image, first.image)
    render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)  # (the slab copy of the new voxels is made)
    (pid,) = parallel.kept_workers()["pids"]
    vol.voxels += 50.0  # changed in place as a whole: the lattice sum in the key sees it
    raised = render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    assert parallel.kept_workers()["pids"] != [pid] and _reaped(pid)
    np.testing.assert_array_equal(raised.image, render(vol, camera=cam, mode="mip", step_mm=0.5,
                                                       processes=1).image)
    other = render(colon, camera=_cam(colon), mode="mip", step_mm=1.0, processes=2)
    assert other.stats["kept_workers"] == 1
    np.testing.assert_array_equal(other.image, render(colon, camera=_cam(colon), mode="mip", step_mm=1.0,
                                                      processes=1).image)


def test_a_label_volume_too_large_to_travel_renders_with_forked_workers(monkeypatch):
    vol = blob_volume(n=(48, 48, 40), dtype=np.float32)
    monkeypatch.setattr(parallel, "PORTABLE_MAX_ARRAY_MB", 0.01)  # the labels (92 KB) no longer travel
    labels = (vol.voxels > 0).astype(np.uint8)
    cam = _cam(vol)
    kw = dict(mode="twolevel", labels=labels, objects={1: dict(mode="dvr", tf="CT-Bone", shading="post")},
              step_mm=0.5)
    r = render(vol, camera=cam, processes=2, **kw)
    assert r.stats["processes"] == 2 and r.stats["kept_workers"] == 0
    assert "not in shared memory" in r.stats["workers_not_kept"]
    np.testing.assert_allclose(r.image, render(vol, camera=cam, processes=1, **kw).image, atol=1e-5)


def test_renders_from_threads_share_the_kept_workers_or_fork(colon):
    # Four threads render MIP and MinIP (work queues in pipes) over and over: one holds the kept
    # workers, the others fork.  Before the fork lock, a kept worker forked while another thread's
    # queue still had its write end open kept that end, and that render's worker never saw the end
    # of its queue (it hung in about one run of three).
    cam = _cam(colon)
    refs = {m: render(colon, camera=cam, mode=m, step_mm=1.0, processes=1).image for m in ("mip", "minip")}
    wrong = []
    done = []

    def go(i):
        for k in range(8):
            m = ("mip", "minip")[(i + k) % 2]
            r = render(colon, camera=cam, mode=m, step_mm=1.0, processes=2)
            if r.stats["processes"] != 2 or not np.array_equal(r.image, refs[m]):
                wrong.append((i, k, m))
        done.append(i)

    threads = [threading.Thread(target=go, args=(i,), daemon=True) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert sorted(done) == [0, 1, 2, 3], "a render from a thread hung"
    assert wrong == []


def test_a_new_slab_copy_or_a_cleared_cache_forks_afresh(colon, monkeypatch):
    monkeypatch.setattr(sampling, "SLAB_CACHE_IN_BLENDER", True)  # also where bpy was imported before
    cam = _cam(colon)
    sampling.clear_slab_cache()
    render(colon, camera=cam, mode="mip", step_mm=1.0, processes=2)
    (pid,) = parallel.kept_workers()["pids"]
    render(colon, camera=cam, mode="mip", step_mm=1.0, processes=2)  # the second ask makes the copy
    assert _reaped(pid)
    (pid,) = parallel.kept_workers()["pids"]
    render(colon, camera=cam, mode="mip", step_mm=1.0, processes=2)
    assert parallel.kept_workers()["pids"] == [pid]
    shearwarp.clear_view_cache()
    assert parallel.kept_workers()["workers"] == 0 and _reaped(pid)
