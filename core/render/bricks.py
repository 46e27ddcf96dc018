"""Min-max brick grid for empty-space skipping (Grimm et al. 2004 style, one level).

Brick ``(bi, bj, bk)`` of size ``B`` holds the minimum and maximum voxel
value over indices ``[b*B, b*B + B]`` on each axis (both ends included: the
one-voxel apron makes every trilinear sample whose position lies in the
brick's cell range ``[b*B, (b+1)*B]`` fall inside ``[min, max]``; the outer
half voxel of the volume belongs to the first and last bricks).  The grid is
built in one pass over the voxels (in int16/float32 chunks, no float64
copy) and cached per voxel array; re-classifying it after a transfer
function change only reads the small brick arrays, never the voxels.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np

from ..errors import ValidationError
from . import parallel

__all__ = ["BrickGrid", "brick_grid", "label_masks"]

#: id(voxel array) -> (weak reference to it, {brick size: BrickGrid}); entries go with their arrays.
_CACHE: dict = {}
_LOCK = threading.Lock()
parallel.renew_lock_in_children(globals(), "_LOCK")  # see there: kept workers take it


def _cached(voxels, brick):
    with _LOCK:
        hit = _CACHE.get(id(voxels))
        if hit is not None and hit[0]() is voxels:
            return hit[1].get(brick)
    return None


def _store(voxels, brick, grid):
    with _LOCK:
        hit = _CACHE.get(id(voxels))
        if hit is None or hit[0]() is not voxels:
            try:
                ref = weakref.ref(voxels)
            except TypeError:
                return
            hit = (ref, {})
            _CACHE[id(voxels)] = hit
            weakref.finalize(voxels, _CACHE.pop, id(voxels), None)
        hit[1][brick] = grid


def _block_reduce_overlap(a: np.ndarray, axis: int, b: int, fn) -> np.ndarray:
    """Reduce ``a`` along ``axis`` in blocks [k*b, k*b + b] (apron of one element)."""
    n = a.shape[axis]
    starts = np.arange(0, n, b)
    red = fn.reduceat(a, starts, axis=axis)
    if len(starts) > 1:
        edge = np.take(a, starts[1:], axis=axis)
        sl = [slice(None)] * a.ndim
        sl[axis] = slice(0, len(starts) - 1)
        red[tuple(sl)] = fn(red[tuple(sl)], edge)
    return red


@dataclass(eq=False)
class BrickGrid:
    """Per-brick minimum and maximum of a volume.

    Attributes
    ----------
    brick : int
        Brick edge in voxels.
    vmin, vmax : (nbi, nbj, nbk) float32
    shape : voxel shape (nx, ny, nz)
    """

    brick: int
    vmin: np.ndarray
    vmax: np.ndarray
    shape: tuple

    @property
    def grid_shape(self) -> tuple:
        return tuple(int(s) for s in self.vmin.shape)

    def empty_for(self, classifier) -> np.ndarray:
        """True for bricks whose every value has zero opacity under ``classifier`` (no voxel pass)."""
        return classifier.zero_between(self.vmin, self.vmax)

    def _portable_ref(self, context):
        """How a kept worker gets this grid (:func:`.parallel.run_tasks`): the grid cached for the
        voxels of the task's context (a volume), which the worker has from its fork or else makes
        once (the same values), instead of the grid pickled with what is kept with it: 0.6-0.9 MB
        for the chest CT, 1.2 ms to pickle and 0.8 ms to send before the worker of every
        two-process render could start, and the worker then found again what the parent keeps with
        the grid.  None (pickled by value) where this is not the grid cached for those voxels."""
        voxels = getattr(context, "voxels", None)
        if not isinstance(voxels, np.ndarray) or _cached(voxels, self.brick) is not self:
            return None
        return _grid_in_worker, (int(self.brick),)

    def brick_of(self, index_coord: np.ndarray, axis: int) -> np.ndarray:
        """Brick index along ``axis`` of continuous index coordinates (clamped to the grid)."""
        nb = self.vmin.shape[axis]
        return np.clip(np.floor(np.asarray(index_coord) / self.brick), 0, nb - 1).astype(np.int64)


def brick_grid(voxels: np.ndarray, *, brick: int = 8, progress=None) -> BrickGrid:
    """The min-max grid of ``voxels`` with bricks of ``brick`` voxels.

    Cached per voxel array (voxels are assumed not to change in place; pass
    a fresh array, or build a grid yourself, after editing voxels).
    """
    if brick < 2 or brick > 256:
        raise ValidationError(f"brick size must be in 2..256 voxels, got {brick}")
    hit = _cached(voxels, brick)
    if hit is not None:
        return hit
    nx, ny, nz = voxels.shape
    nb = [-(-n // brick) for n in voxels.shape]
    vmin = np.empty(nb, np.float32)
    vmax = np.empty_like(vmin)
    # chunk along the axis slowest in memory, so every chunk is a contiguous run of bytes
    ax = int(np.argmax([abs(s) for s in voxels.strides]))
    src = np.moveaxis(voxels, ax, 0)
    dmin = np.moveaxis(vmin, ax, 0)
    dmax = np.moveaxis(vmax, ax, 0)
    n0 = src.shape[0]
    for bi in range(nb[ax]):
        chunk = src[bi * brick: min(bi * brick + brick + 1, n0)]
        lo = chunk.min(axis=0)
        hi = chunk.max(axis=0)
        dmin[bi] = _block_reduce_overlap(_block_reduce_overlap(lo, 0, brick, np.minimum), 1, brick, np.minimum)
        dmax[bi] = _block_reduce_overlap(_block_reduce_overlap(hi, 0, brick, np.maximum), 1, brick, np.maximum)
        if progress and bi % 8 == 0:
            progress(bi / nb[ax], "min-max bricks")
    grid = BrickGrid(brick=int(brick), vmin=vmin, vmax=vmax, shape=(nx, ny, nz))
    _store(voxels, brick, grid)
    return grid


def _grid_in_worker(context, brick: int) -> BrickGrid:
    """A kept worker's grid of its context's voxels (see :meth:`BrickGrid._portable_ref`)."""
    return brick_grid(context.voxels, brick=brick)


def label_masks(labels: np.ndarray, *, brick: int = 8) -> np.ndarray:
    """Per-brick bit masks of the labels present (labels 0..63), with the same apron as :func:`brick_grid`."""
    if labels.dtype.kind not in "iub":
        raise ValidationError(f"a label map must be integer, got {labels.dtype}")
    lmax = int(labels.max()) if labels.size else 0
    lmin = int(labels.min()) if labels.size else 0
    if lmin < 0 or lmax > 63:
        raise ValidationError(f"label values must be 0..63, got {lmin}..{lmax}")
    nx, ny, nz = labels.shape
    out = np.zeros((-(-nx // brick), -(-ny // brick), -(-nz // brick)), np.uint64)
    for lab in np.unique(labels):
        m = (labels == lab)
        for bi in range(out.shape[0]):
            chunk = m[bi * brick: min(bi * brick + brick + 1, nx)].any(axis=0)
            red = _block_reduce_overlap(_block_reduce_overlap(chunk, 0, brick, np.logical_or), 1, brick,
                                        np.logical_or)
            out[bi] |= np.where(red, np.uint64(1) << np.uint64(int(lab)), np.uint64(0))
    return out
