"""Module-level tasks for kept-worker tests (a task travels to a kept worker by reference)."""

from __future__ import annotations

import os
import signal
import time

import numpy as np


class Holder:
    """A context object: what a kept worker holds from its fork (like a volume)."""

    def __init__(self, values):
        self.values = np.asarray(values)


def pid_of_worker(_ctx=None):
    return os.getpid()


def sum_of_context(ctx, scale):
    """Reads the context the worker holds since its fork."""
    return float(ctx.values.sum()) * scale


def fill(out, value, ctx=None):
    """Writes into a shared array made after the worker was forked."""
    out[...] = value
    return int(out.size)


def take_all(queue):
    return list(queue)


def take_ranges(ranges, r):
    """Every task of range ``r``, then of every range stolen after it."""
    got = []
    while r is not None:
        t = ranges.take(r)
        while t is not None:
            got.append(t)
            t = ranges.take(r)
        r = ranges.steal()
    return got


def fail(message):
    raise ValueError(message)


def die():
    os.kill(os.getpid(), signal.SIGKILL)


def identity(x):
    return x


def call(fn):
    return fn()


def module_lock_free(module_name, lock_name, timeout_s):
    """Whether this process can take a module's lock (a kept worker must, whoever held it at the fork)."""
    import importlib

    lock = getattr(importlib.import_module(module_name), lock_name)
    if not lock.acquire(timeout=timeout_s):
        return False
    lock.release()
    return True


def burn_cpu(seconds):
    """Spins for ``seconds`` of this process's CPU time; returns the pid."""
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass
    return os.getpid()


def grid_facts(grid, volume):
    """What a worker sees of a brick grid sent with a task: its pid, the grid's brick and sums, and
    whether it is the grid cached for the volume's voxels."""
    from voxel_voyage.core.render.bricks import brick_grid

    return (os.getpid(), int(grid.brick), float(grid.vmin.sum()), float(grid.vmax.sum()),
            brick_grid(volume.voxels, brick=grid.brick) is grid)
