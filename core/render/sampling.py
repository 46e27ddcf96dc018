"""Reading values out of a volume: trilinear / nearest point samples and float32 slice blocks.

Positions are continuous voxel indices.  The volume is edge-clamped: a
position in the outer half voxel (or further out) takes the value of the
nearest edge, which is what makes the voxel-edge box ``[-0.5, n - 0.5]``
render every voxel at full thickness.

Nothing here makes a float64 (or any full-size) copy of the voxels:
point samples gather the 8 neighbours directly from the (int16) array,
and :func:`extract_block` converts only the requested sub-block of slices
to float32.
"""

from __future__ import annotations

import numpy as np

from ..small_linalg import rows_times

__all__ = ["sample_points", "gradient_points", "extract_block", "fastest_axis", "INTERPOLATIONS"]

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
