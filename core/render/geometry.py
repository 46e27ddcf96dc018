"""Where rays meet the volume: ray-box clipping, clip boxes and clip planes.

Everything here works in *index space* (continuous voxel indices, the
volume's own axes).  A ray is ``x(t) = origin + t * direction`` with the
direction the image of a *unit* LPS direction, so ``t`` stays in patient
millimetres.  The volume occupies the voxel-edge box ``[-0.5, n - 0.5]`` on
every axis (a voxel is a cube of material; samples in the outer half voxel
take the edge value).  Clip boxes and clip planes are convex, so every ray
meets the clipped volume in one interval ``[t_in, t_out]`` (empty when
``t_out <= t_in``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import GeometryError, ValidationError
from ..volume import Volume

__all__ = ["ClipRegion", "clip_region", "ray_intervals"]


@dataclass(frozen=True)
class ClipRegion:
    """The part of a volume that is rendered, in index space.

    Attributes
    ----------
    lo, hi : (3,) float64
        Axis-aligned index box (the voxel-edge box, possibly cut by a clip box
        that is aligned with the volume axes).
    planes : (m, 4) float64
        Half-spaces kept: ``planes[:, :3] @ ijk + planes[:, 3] >= 0``.
    """

    lo: np.ndarray
    hi: np.ndarray
    planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    @property
    def empty(self) -> bool:
        return bool(np.any(self.hi <= self.lo))

    def contains(self, ijk) -> np.ndarray:
        """True for index-space points inside the region."""
        p = np.asarray(ijk, dtype=np.float64)
        inside = np.all((p >= self.lo) & (p <= self.hi), axis=-1)
        for pl in self.planes:
            inside &= (p @ pl[:3] + pl[3]) >= 0
        return inside


def clip_region(volume: Volume, *, clip_box_mm=None, clip_planes=None) -> ClipRegion:
    """Index-space render region of ``volume``.

    Parameters
    ----------
    clip_box_mm : ((x0, y0, z0), (x1, y1, z1)) LPS mm, optional
        Keep only this box (any corner order).  When the volume axes follow
        the patient axes the box stays an index box, otherwise it becomes
        six clip planes.
    clip_planes : iterable of (point_mm, normal), optional
        Keep the half-space ``(x - point) . normal >= 0`` of each plane (LPS).
    """
    n = np.asarray(volume.shape, dtype=np.float64)
    lo = np.full(3, -0.5)
    hi = n - 0.5
    a = volume.affine
    m = a[:3, :3]
    raw = []
    if clip_box_mm is not None:
        box = np.asarray(clip_box_mm, dtype=np.float64)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)):
            raise ValidationError(f"clip box must be two finite LPS corners, got {np.asarray(clip_box_mm).tolist()}")
        b_lo = box.min(axis=0)
        b_hi = box.max(axis=0)
        d = volume.direction
        axis_aligned = np.allclose(np.abs(d), np.round(np.abs(d)), atol=1e-6)
        if axis_aligned:
            corners = np.array([[x, y, z] for x in (b_lo[0], b_hi[0]) for y in (b_lo[1], b_hi[1])
                                for z in (b_lo[2], b_hi[2])])
            idx = volume.patient_to_index(corners)
            lo = np.maximum(lo, idx.min(axis=0))
            hi = np.minimum(hi, idx.max(axis=0))
        else:
            for ax in range(3):
                nrm = np.zeros(3)
                nrm[ax] = 1.0
                raw.append((b_lo, nrm))
                raw.append((b_hi, -nrm))
    rows = []
    for item in raw + list(clip_planes or []):
        try:
            point, normal = item
        except (TypeError, ValueError):
            raise ValidationError(f"a clip plane must be (point_mm, normal), got {item!r}") from None
        point = np.asarray(point, dtype=np.float64).reshape(-1)
        normal = np.asarray(normal, dtype=np.float64).reshape(-1)
        if point.shape != (3,) or normal.shape != (3,) or not (np.all(np.isfinite(point)) and np.all(np.isfinite(normal))):
            raise ValidationError("a clip plane needs a finite 3D point and normal")
        if np.linalg.norm(normal) < 1e-12:
            raise ValidationError("a clip plane normal must not be zero")
        # (A i + o - p) . nrm >= 0  <=>  i . (A^T nrm) + (o - p) . nrm >= 0
        coef = m.T @ normal
        const = float((a[:3, 3] - point) @ normal)
        s = float(np.linalg.norm(coef))
        rows.append(np.concatenate([coef / s, [const / s]]))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return ClipRegion(lo=np.asarray(lo, dtype=np.float64), hi=np.asarray(hi, dtype=np.float64), planes=arr)


def ray_intervals(origin_idx, dir_idx, region: ClipRegion, *, t_min: float | np.ndarray = 0.0):
    """Entry and exit parameters of rays through ``region`` (vectorised).

    Parameters
    ----------
    origin_idx, dir_idx : (..., 3) index-space origins and directions.
    region : :class:`ClipRegion`
    t_min : rays start here (0: at their origin; ``-inf``: whole lines).

    Returns
    -------
    t_in, t_out : float64 arrays of shape ``(...)``; ``t_out <= t_in`` means a miss.
    """
    o = np.asarray(origin_idx, dtype=np.float64)
    d = np.asarray(dir_idx, dtype=np.float64)
    if o.shape != d.shape or o.shape[-1] != 3:
        raise GeometryError(f"ray origins and directions must both be (..., 3), got {o.shape} and {d.shape}")
    shape = o.shape[:-1]
    t_in = np.full(shape, -np.inf)
    t_out = np.full(shape, np.inf)
    t_in = np.maximum(t_in, t_min)
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            da = d[..., ax]
            oa = o[..., ax]
            par = np.abs(da) < 1e-15
            t0 = (region.lo[ax] - oa) / np.where(par, 1.0, da)
            t1 = (region.hi[ax] - oa) / np.where(par, 1.0, da)
            near = np.minimum(t0, t1)
            far = np.maximum(t0, t1)
            inside = (oa >= region.lo[ax]) & (oa <= region.hi[ax])
            near = np.where(par, np.where(inside, -np.inf, np.inf), near)
            far = np.where(par, np.where(inside, np.inf, -np.inf), far)
            t_in = np.maximum(t_in, near)
            t_out = np.minimum(t_out, far)
        for pl in region.planes:
            nd = d @ pl[:3]
            no = o @ pl[:3] + pl[3]
            par = np.abs(nd) < 1e-15
            t = -no / np.where(par, 1.0, nd)
            # nd > 0: inside for t >= t ; nd < 0: inside for t <= t
            t_in = np.where(~par & (nd > 0), np.maximum(t_in, t), t_in)
            t_out = np.where(~par & (nd < 0), np.minimum(t_out, t), t_out)
            outside = par & (no < 0)
            t_out = np.where(outside, -np.inf, t_out)
    return t_in, t_out
