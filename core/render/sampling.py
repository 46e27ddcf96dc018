"""Reading values out of a volume: trilinear / nearest point samples and float32 slice blocks.

Positions are continuous voxel indices.  The volume is edge-clamped: a
position in the outer half voxel (or further out) takes the value of the
nearest edge, which is what makes the voxel-edge box ``[-0.5, n - 0.5]``
render every voxel at full thickness.

Nothing here makes a float64 copy of the voxels: point samples gather the
8 neighbours directly from the (int16) array, and :func:`extract_block`
converts only the requested sub-block of slices to float32.  The one
full-size copy is :func:`slab_order_volume`'s, for renders that repeat: one
float32 volume in slab order at a time, within :data:`SLAB_CACHE_MAX_MB`.
"""

from __future__ import annotations

import sys
import threading
import weakref

import numpy as np

from ..small_linalg import rows_times
from . import parallel

__all__ = ["sample_points", "gradient_points", "extract_block", "fastest_axis", "INTERPOLATIONS",
           "slab_order_volume", "kept_slab_volume", "clear_slab_cache", "SLAB_CACHE_MAX_MB",
           "SLAB_CACHE_IN_BLENDER"]

#: largest float32 copy of a volume in slab order that :func:`slab_order_volume` keeps, in MB (0: none)
SLAB_CACHE_MAX_MB = 512
#: keep it inside Blender too (off: Blender holds the study as a VDB grid already, and its previews
#: are small renders that gain little from it)
SLAB_CACHE_IN_BLENDER = False
_SLAB_LOCK = threading.Lock()
parallel.renew_lock_in_children(globals(), "_SLAB_LOCK")  # see there: kept workers take it
_SLAB_KEPT = {}  # "key", "ref", "array": the one copy kept
_SLAB_ASKED = {}  # key -> (weak reference to the voxels, times asked)

INTERPOLATIONS = ("linear", "nearest")


def _flat(vox: np.ndarray):
    """(1-D view in memory order, element strides) for C- or Fortran-contiguous arrays, else (None, None)."""
    if vox.flags.c_contiguous or vox.flags.f_contiguous:
        st = tuple(s // vox.itemsize for s in vox.strides)
        return vox.ravel(order="K"), st
    return None, None


def fastest_axis(vox: np.ndarray) -> int:
    """The axis along which neighbouring voxels are adjacent in memory."""
    return int(np.argmin([abs(s) for s in vox.strides]))


def sample_points(vox: np.ndarray, ijk: np.ndarray, *, interpolation: str = "linear") -> np.ndarray:
    """Values at index-space points ``ijk`` (n, 3), float32 (n,)."""
    p = np.asarray(ijk)
    n = np.asarray(vox.shape)
    flat, strides = _flat(vox)
    if interpolation == "nearest":
        idx = [np.clip(np.floor(p[:, a] + 0.5), 0, n[a] - 1).astype(np.intp) for a in range(3)]
        if flat is not None:
            return flat.take(idx[0] * strides[0] + idx[1] * strides[1] + idx[2] * strides[2]).astype(np.float32)
        return vox[idx[0], idx[1], idx[2]].astype(np.float32)
    i0 = []
    fr = []
    i1 = []
    for a in range(3):
        c = np.clip(p[:, a], 0.0, n[a] - 1.0)
        f = np.floor(c)
        lo = f.astype(np.intp)
        hi = np.minimum(lo + 1, n[a] - 1)
        i0.append(lo)
        i1.append(hi)
        fr.append((c - f).astype(np.float32))
    out = np.zeros(p.shape[0], np.float32)
    fx, fy, fz = fr
    wx = (1.0 - fx, fx)
    wy = (1.0 - fy, fy)
    wz = (1.0 - fz, fz)
    ix = (i0[0], i1[0])
    iy = (i0[1], i1[1])
    iz = (i0[2], i1[2])
    for a in (0, 1):
        for b in (0, 1):
            wab = wx[a] * wy[b]
            if flat is not None:
                base = ix[a] * strides[0] + iy[b] * strides[1]
            for c in (0, 1):
                if flat is not None:
                    val = flat.take(base + iz[c] * strides[2])
                else:
                    val = vox[ix[a], iy[b], iz[c]]
                out += wab * wz[c] * val
    return out


def gradient_points(vox: np.ndarray, ijk: np.ndarray, minv_t: np.ndarray, *, interpolation: str = "linear",
                    h: float = 1.0) -> np.ndarray:
    """Central-difference gradient (value per mm, LPS) at index-space points, (n, 3) float32.

    Differences of the interpolated field at +-h voxels along each index
    axis; ``minv_t`` is the transpose of the inverse index->LPS matrix.
    """
    p = np.asarray(ijk, dtype=np.float64)
    g = np.empty((p.shape[0], 3), np.float32)
    for a in range(3):
        q = p.copy()
        q[:, a] += h
        fp = sample_points(vox, q, interpolation=interpolation)
        q[:, a] -= 2 * h
        fm = sample_points(vox, q, interpolation=interpolation)
        g[:, a] = (fp - fm) / np.float32(2 * h)
    return rows_times(g, minv_t.T.astype(np.float32)).astype(np.float32)


def extract_block(vox: np.ndarray, axis: int, k_range: tuple, u_range: tuple, v_range: tuple, *,
                  dtype=np.float32, axes=None) -> np.ndarray:
    """A block of slices along ``axis`` as a (nk, nu, nv) array, edge-replicated outside the volume.

    ``k_range``, ``u_range``, ``v_range`` are inclusive index ranges along the
    principal axis and the two in-plane axes ``axes`` = (u_axis, v_axis)
    (default: increasing axis order); indices outside the volume repeat the
    edge voxel.
    """
    axes = [a for a in range(3) if a != axis] if axes is None else list(axes)
    shape = vox.shape
    k0, k1 = k_range
    u0, u1 = u_range
    v0, v1 = v_range
    nk, nu, nv = k1 - k0 + 1, u1 - u0 + 1, v1 - v0 + 1
    out = np.empty((nk, nu, nv), dtype)
    # the part inside the volume
    ck0, ck1 = max(k0, 0), min(k1, shape[axis] - 1)
    cu0, cu1 = max(u0, 0), min(u1, shape[axes[0]] - 1)
    cv0, cv1 = max(v0, 0), min(v1, shape[axes[1]] - 1)
    if ck1 < ck0 or cu1 < cu0 or cv1 < cv0:
        # block entirely outside: nearest edge values
        kk = np.clip(np.arange(k0, k1 + 1), 0, shape[axis] - 1)
        uu = np.clip(np.arange(u0, u1 + 1), 0, shape[axes[0]] - 1)
        vv = np.clip(np.arange(v0, v1 + 1), 0, shape[axes[1]] - 1)
        src = np.moveaxis(vox, [axis] + axes, [0, 1, 2])
        out[...] = src[np.ix_(kk, uu, vv)]
        return out
    dk, du, dv = ck0 - k0, cu0 - u0, cv0 - v0
    sl = [slice(None)] * 3
    sl[axis] = slice(ck0, ck1 + 1)
    sl[axes[0]] = slice(cu0, cu1 + 1)
    sl[axes[1]] = slice(cv0, cv1 + 1)
    src = np.moveaxis(vox[tuple(sl)], [axis] + axes, [0, 1, 2])  # (k, u, v) view
    dst = out[dk:dk + (ck1 - ck0 + 1), du:du + (cu1 - cu0 + 1), dv:dv + (cv1 - cv0 + 1)]
    if fastest_axis(vox) == axis and nk > 1:
        # the principal axis is the fastest in memory: copy in row blocks to stay in cache
        step = 8
        for r in range(0, src.shape[1], step):
            dst[:, r:r + step, :] = src[:, r:r + step, :]
    else:
        dst[...] = src
    # replicate edges
    ke, ue, ve = dk + (ck1 - ck0 + 1), du + (cu1 - cu0 + 1), dv + (cv1 - cv0 + 1)
    if dk > 0:
        out[:dk] = out[dk:dk + 1]
    if ke < nk:
        out[ke:] = out[ke - 1:ke]
    if du > 0:
        out[:, :du] = out[:, du:du + 1]
    if ue < nu:
        out[:, ue:] = out[:, ue - 1:ue]
    if dv > 0:
        out[:, :, :dv] = out[:, :, dv:dv + 1]
    if ve < nv:
        out[:, :, ve:] = out[:, :, ve - 1:ve]
    return out


def _slab_key(vox: np.ndarray, axis: int, axes) -> tuple:
    return (id(vox), int(axis), tuple(int(a) for a in axes), vox.shape, vox.strides, vox.dtype.str)


def _kept(key, vox):
    """The kept copy if it is of ``vox`` under ``key`` (call with the lock held), else None."""
    ref = _SLAB_KEPT.get("ref")
    if _SLAB_KEPT.get("key") == key and ref is not None and ref() is vox:
        return _SLAB_KEPT["array"]
    return None


def slab_order_volume(vox: np.ndarray, axis: int, axes) -> np.ndarray | None:
    """The voxels as one read-only float32 C-order array in (``axis``, ``axes[0]``, ``axes[1]``) order,
    or None.

    A slab's block is then a view of it instead of a converted copy (about 0.8 ms per slab block of
    2.4 M voxels on the bench machine).  The copy is made only the second time the same voxels and
    axis are asked for (a render that is not repeated converts no whole volume), only where it fits
    :data:`SLAB_CACHE_MAX_MB`, and one is kept at a time (asking for another volume or axis
    replaces it), and not inside Blender unless :data:`SLAB_CACHE_IN_BLENDER`.  Making it costs a
    conversion pass and the first touch of its memory (0.4-0.65 s for 141-400 MB on the bench
    machine); each render after that saves the blocks' conversion (oblique MIP 0.82-0.92x, composite
    0.92-0.96x the time).  Like the brick grid, it assumes the voxels are not changed in place.
    """
    if SLAB_CACHE_MAX_MB <= 0 or vox.ndim != 3 or vox.size * 4 > SLAB_CACHE_MAX_MB * 2 ** 20:
        return None
    if "bpy" in sys.modules and not SLAB_CACHE_IN_BLENDER:
        return None
    key = _slab_key(vox, axis, axes)
    with _SLAB_LOCK:
        hit = _kept(key, vox)
        if hit is not None:
            return hit
        seen = _SLAB_ASKED.get(key)
        count = seen[1] + 1 if seen is not None and seen[0]() is vox else 1
        if len(_SLAB_ASKED) > 16:
            _SLAB_ASKED.clear()
        try:
            _SLAB_ASKED[key] = (weakref.ref(vox), count)
        except TypeError:  # an array type without weak references: never kept
            return None
        if count < 2:
            return None
        _SLAB_KEPT.clear()  # the old copy goes before the new one is made
        order = [int(axis)] + [int(a) for a in axes]
        arr = np.ascontiguousarray(np.moveaxis(vox, order, [0, 1, 2]), dtype=np.float32)
        arr.setflags(write=False)
        _SLAB_KEPT.update(key=key, ref=weakref.ref(vox), array=arr)
    # kept workers forked before hold the old copy (or none): the next split forks them afresh
    parallel.invalidate_workers()
    return arr


def kept_slab_volume(vox: np.ndarray, axis: int, axes) -> np.ndarray | None:
    """The copy :func:`slab_order_volume` keeps for these voxels and axis, if it keeps one (never makes it)."""
    with _SLAB_LOCK:
        return _kept(_slab_key(vox, axis, axes), vox)


def clear_slab_cache() -> None:
    """Drop the kept slab-order copy (and what was asked for)."""
    with _SLAB_LOCK:
        _SLAB_KEPT.clear()
        _SLAB_ASKED.clear()
    parallel.invalidate_workers()
