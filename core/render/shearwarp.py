"""Slice-order rendering: the shear-warp factorisation (Lacroute & Levoy 1994) in numpy.

Why slice order: gathering trilinear samples ray by ray runs at a few
million samples per second in numpy, while whole-slice array operations
run near memory bandwidth.  So the volume is traversed slice by slice
along its *principal axis* (the index axis most parallel to the rays):

1. Every ray is identified by where it crosses a reference plane
   perpendicular to the principal axis: the *intermediate image*
   ``(a, b)``, a regular grid in slice coordinates.
2. Sample planes are perpendicular to the principal axis, ``dp`` slices
   apart (chosen so that the step along the central ray is ``step_mm``).
   On plane ``m`` a ray sits at ``u = off_u(m) + scale_u(m) * a`` (and
   likewise ``v``): a pure shear for parallel projection, shear plus scale
   for perspective.  The plane is resampled by linear interpolation between
   the two nearest slices and separable bilinear interpolation in-plane
   (= trilinear sampling), for a whole plane of rays at once.
3. Samples are composited plane by plane, front to back, into the
   intermediate image; one 2D warp (each final pixel's ray meets the
   reference plane at ``(a, b)``) gives the picture.

Effort control works on 8x8 tiles of the intermediate image and brick
layers of the min-max grid:

* slabs of planes follow the brick layers along the principal axis; for
  each slab and tile the bricks its rays can touch are looked up (a
  separable range query over the small brick grid) and the tile is skipped
  when the mode ignores them all (empty-space skipping);
* a tile is dropped when every ray in it has terminated (early ray
  termination as a mask over the intermediate image);
* active tiles are composited densely over their bounding rectangle, or
  (when few are active, or their sample steps differ) gathered into
  compact groups, so skipped and terminated rays really cost nothing;
* beta-acceleration and importance (focus/context) give each tile a step
  multiplier ``2**level`` per slab.

Axis-aligned parallel MIP/MinIP/X-ray/average with one voxel per
intermediate pixel reduce slabs of voxels directly (no resampling at all).
"""

from __future__ import annotations

import copy
import math
import threading
import time

import numpy as np
import scipy.sparse as _sp

from ..errors import GeometryError
from ..small_linalg import inv3, rows_times
from . import parallel
from .geometry import ClipRegion, ray_intervals
from .modes import MIP, Average, Composite, MinIP, Mode, SampleContext, XRay
from .sampling import extract_block, kept_slab_volume, slab_order_volume

__all__ = ["shear_warp", "ShearWarpPlan", "NotSupported", "view_plan", "clear_view_cache", "VIEW_CACHE_SIZE",
           "VIEW_CACHE_MAX_MB"]

TILE = 8


class NotSupported(Exception):
    """This camera/volume combination needs the ray caster (e.g. a field of view too wide for one axis)."""


# ----------------------------------------------------------------------------- geometry
def _snap_rational(h: float, align=None) -> float:
    """Intermediate spacing: a whole number of voxels when h is within 2 % of one, else h.

    When ``align`` = (start, pixel spacing) is given (the image axes follow the slice axes), the
    largest pixel spacing / k not coarser than h is used instead: grid points then fall on the
    final pixel centres and the warp interpolates nothing.
    """
    if h == 1.0:
        return 1.0
    if align is not None and align[1] > 0:
        # exact pixel alignment beats speed (the warp then interpolates nothing)
        k = max(1, math.ceil(align[1] / (h * 1.02) - 1e-9))
        return float(align[1] / k)
    # whole numbers of voxels resample by strided slices (no gathers); anything else stays as asked
    n = math.floor(h * 1.02 + 1e-9)
    if n >= 1 and h * 1.02 >= n and h <= n * 1.02 + 1e-9:
        return float(n)
    return float(h)


def _as_fraction(h: float, max_den: int = 4):
    for q in range(1, max_den + 1):
        pnum = round(h * q)
        if pnum >= 1 and abs(h * q - pnum) < 1e-9:
            return int(pnum), q
    return None


class ShearWarpPlan:
    """Factorisation of one view: principal axis, sample planes, intermediate grid, per-ray intervals."""

    def __init__(self, volume, camera, region: ClipRegion, step_mm: float, *, plane_offset: float = 0.5,
                 intermediate_scale: float | None = None, tile: int | None = None, _swap_axes: bool | None = None):
        self.camera = camera
        self.region = region
        self.tile = TILE if tile is None else int(tile)
        tile = self.tile
        a4 = volume.affine
        self.A = a4[:3, :3]
        self.origin = a4[:3, 3]
        self.Minv = inv3(self.A)
        self.perspective = camera.perspective
        self.off = float(plane_offset)
        fwd = camera.forward
        d_c = self.Minv @ fwd
        p = int(np.argmax(np.abs(d_c)))
        # in-plane axes: v is the one faster in memory, so slice blocks copy contiguous runs
        strides = [abs(x) for x in volume.voxels.strides]
        u, v = sorted([ax for ax in range(3) if ax != p], key=lambda ax: (-strides[ax], ax))
        if _swap_axes is not None and _swap_axes:
            u, v = v, u
        self.p, self.u, self.v = p, u, v
        self.perm = (u, v, p)
        self.sigma = 1.0 if d_c[p] > 0 else -1.0
        lo = region.lo
        hi = region.hi
        self.lo_uvp = np.array([lo[u], lo[v], lo[p]])
        self.hi_uvp = np.array([hi[u], hi[v], hi[p]])
        self.n_uvp = np.array([volume.shape[u], volume.shape[v], volume.shape[p]])
        extent = hi[p] - lo[p]
        if extent <= 0:
            raise GeometryError("the clipped volume is empty along the viewing axis")
        self.p_front = lo[p] if self.sigma > 0 else hi[p]
        w, h = camera.image_size
        if not self.perspective:
            dp = step_mm * abs(d_c[p])
            self.d_uvp = np.array([d_c[u], d_c[v], d_c[p]])
        else:
            # every image ray must go forward along p, and not too obliquely
            cx = np.array([0.0, w, 0.0, w, w / 2.0])
            cy = np.array([0.0, 0.0, h, h, h / 2.0])
            _, dirs = camera.rays(cx, cy)
            di = dirs @ self.Minv.T
            comp = self.sigma * di[:, p]
            ratio = comp / np.linalg.norm(di, axis=1)
            if np.any(ratio < 0.3):
                raise NotSupported("field of view too wide for one principal axis")
            dp = step_mm * float(np.min(comp))
            self.eye = self.Minv @ (camera.eye - self.origin)
            self.e_uvp = np.array([self.eye[u], self.eye[v], self.eye[p]])
        self.n_cells = max(1, int(math.ceil(extent / dp - 1e-6)))
        self.dp = extent / self.n_cells
        self.step_mm = self.dp / abs(d_c[p]) if not self.perspective else None
        # reference plane
        if not self.perspective:
            self.P_ref = self.p_front
            self.c_eye = -np.inf
        else:
            self.c_eye = self.sigma * (self.e_uvp[2] - self.p_front) / self.dp
            if self.c_eye < 0:
                self.P_ref = self.p_front
                self.c_ref = 0.0
            else:
                self.c_ref = math.floor(self.c_eye) + 1.0
                if self.c_ref >= self.n_cells + 1:
                    raise NotSupported("the eye is behind the volume along the principal axis")
                self.P_ref = self.p_front + self.sigma * self.c_ref * self.dp
        self._intermediate_grid(intermediate_scale)
        if _swap_axes is None and not self.perspective and self.hu == 1.0 and self.hv != round(self.hv):
            # the slicing fast path works along the column axis only when its spacing is whole:
            # give that role to the axis that has it (block copies get a little slower, planes faster)
            self.__init__(volume, camera, region, step_mm, plane_offset=plane_offset,
                          intermediate_scale=intermediate_scale, tile=tile, _swap_axes=True)
            return
        self._pixel_rays()

    # ------------------------------------------------------------------ helpers
    def _to_uvp(self, ijk):
        ijk = np.asarray(ijk)
        return ijk[..., list(self.perm)]

    def _from_uvp(self, uvp):
        uvp = np.asarray(uvp)
        out = np.empty_like(uvp)
        for n, ax in enumerate(self.perm):
            out[..., ax] = uvp[..., n]
        return out

    def P_of(self, m):
        """Principal coordinate of plane ``m`` (cell midpoints or boundaries, see plane_offset)."""
        return self.p_front + self.sigma * (np.asarray(m, dtype=np.float64) + self.off) * self.dp

    def plane_map(self, P):
        """(off_u, scale_u, off_v, scale_v): u = off_u + scale_u * a on the plane at principal coordinate P."""
        if not self.perspective:
            du = self.d_uvp[0] / self.d_uvp[2]
            dv = self.d_uvp[1] / self.d_uvp[2]
            return (self.U0 + du * (P - self.P_ref), self.hu, self.V0 + dv * (P - self.P_ref), self.hv)
        e = self.e_uvp
        lam = (P - e[2]) / (self.P_ref - e[2])
        return (e[0] + (self.U0 - e[0]) * lam, self.hu * lam, e[1] + (self.V0 - e[1]) * lam, self.hv * lam)

    def ref_hits(self, o_mm, d_mm):
        """Where LPS rays cross the reference plane, as (U, V) slice coordinates."""
        oi = rows_times(np.asarray(o_mm) - self.origin, self.Minv.T)
        di = rows_times(d_mm, self.Minv.T)
        ou, ov, op = oi[..., self.u], oi[..., self.v], oi[..., self.p]
        du, dv, dpp = di[..., self.u], di[..., self.v], di[..., self.p]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.P_ref - op) / dpp
        return ou + t * du, ov + t * dv

    def _intermediate_grid(self, intermediate_scale):
        cam = self.camera
        w, h = cam.image_size
        # spacing needed to keep the final image's detail (see docs/accuracy.md)
        xs = np.array([w / 2.0, w / 2.0 + 1.0, w / 2.0, 0.5, w - 0.5, 0.5, w - 0.5])
        ys = np.array([h / 2.0, h / 2.0, h / 2.0 + 1.0, 0.5, 0.5, h - 0.5, h - 0.5])
        o, d = cam.rays(xs, ys)
        U, V = self.ref_hits(o, d)
        J = np.array([[U[1] - U[0], U[2] - U[0]], [V[1] - V[0], V[2] - V[0]]])
        hs = []
        pts = [(w / 2.0, h / 2.0)] + ([(0.5, 0.5), (w - 0.5, 0.5), (0.5, h - 0.5), (w - 0.5, h - 0.5)]
                                       if self.perspective else [])
        for (x0, y0) in pts:
            oo, dd = cam.rays(np.array([x0, x0 + 1.0, x0]), np.array([y0, y0, y0 + 1.0]))
            UU, VV = self.ref_hits(oo, dd)
            J = np.array([[UU[1] - UU[0], UU[2] - UU[0]], [VV[1] - VV[0], VV[2] - VV[0]]])
            det = float(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0])  # closed-form 2x2 inverse (see core.small_linalg)
            if not math.isfinite(det) or abs(det) <= 1e-12 * float(np.max(np.abs(J))) ** 2:
                raise NotSupported("degenerate view for the intermediate image")
            Ji = np.array([[J[1, 1], -J[0, 1]], [-J[1, 0], J[0, 0]]]) / det
            hs.append((1.0 / (abs(Ji[0, 0]) + abs(Ji[1, 0])), 1.0 / (abs(Ji[0, 1]) + abs(Ji[1, 1]))))
        hu = min(x[0] for x in hs)
        hv = min(x[1] for x in hs)
        # image axes along the slice axes (no in-plane rotation): put grid points on the pixel centres
        Jc = np.array([[U[1] - U[0], U[2] - U[0]], [V[1] - V[0], V[2] - V[0]]])
        tol = 1e-9 * max(1.0, float(np.abs(Jc).max()))
        self._align_u = self._align_v = None
        if not self.perspective:
            if abs(Jc[0, 1]) < tol and abs(Jc[1, 0]) < tol:
                self._align_u, self._align_v = (U[3], abs(Jc[0, 0])), (V[3], abs(Jc[1, 1]))
            elif abs(Jc[0, 0]) < tol and abs(Jc[1, 1]) < tol:
                self._align_u, self._align_v = (U[3], abs(Jc[0, 1])), (V[3], abs(Jc[1, 0]))
        if intermediate_scale is not None:
            hu *= float(intermediate_scale)
            hv *= float(intermediate_scale)
        else:
            # Lacroute's choice (one intermediate pixel per voxel) when the image asks for about that
            if 0.8 <= hu <= 1.25:
                hu = 1.0
            if 0.8 <= hv <= 1.25:
                hv = 1.0
        if not self.perspective:
            # small rationals p/q make every in-plane resampling a set of strided slices (no gathers)
            hu = _snap_rational(hu, self._align_u)
            hv = _snap_rational(hv, self._align_v)
        # footprint: image corners and (parallel or eye outside) the box
        Uimg, Vimg = U[3:], V[3:]
        if not (np.all(np.isfinite(Uimg)) and np.all(np.isfinite(Vimg))):
            raise NotSupported("image corners do not reach the reference plane")
        umin, umax = Uimg.min(), Uimg.max()
        vmin, vmax = Vimg.min(), Vimg.max()
        lo, hi = self.lo_uvp, self.hi_uvp
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        if not self.perspective:
            du = self.d_uvp[0] / self.d_uvp[2]
            dv = self.d_uvp[1] / self.d_uvp[2]
            bu = corners[:, 0] - du * (corners[:, 2] - self.P_ref)
            bv = corners[:, 1] - dv * (corners[:, 2] - self.P_ref)
            box_ok = True
        else:
            e = self.e_uvp
            lam = (corners[:, 2] - e[2]) / (self.P_ref - e[2])
            box_ok = bool(np.all(lam > 1e-6))
            if box_ok:
                bu = e[0] + (corners[:, 0] - e[0]) / lam
                bv = e[1] + (corners[:, 1] - e[1]) / lam
        if box_ok:
            umin, umax = max(umin, bu.min()), min(umax, bu.max())
            vmin, vmax = max(vmin, bv.min()), min(vmax, bv.max())
        if umax < umin or vmax < vmin:
            umin = umax = vmin = vmax = 0.0
        # cap the grid size (a huge image of a tiny volume, or a grazing view)
        cap = max(4 * w * h, 1024 * 1024)
        while ((umax - umin) / hu + 4) * ((vmax - vmin) / hv + 4) > cap:
            hu *= 1.25
            hv *= 1.25
        pad = 4  # intermediate pixels beyond the footprint: neighbour lookups never leave the grid

        def origin(lo_val, h, align):
            if h == 1.0:
                return math.floor(lo_val) - float(pad)
            if align is not None and align[1] > 0:
                ratio = align[1] / h
                if abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1:
                    # pixel centres (spacing a whole number of grid steps) fall on grid points
                    return align[0] - math.ceil((align[0] - lo_val) / h + pad) * h
            return lo_val - pad * h

        self.U0 = origin(umin, hu, self._align_u)
        self.V0 = origin(vmin, hv, self._align_v)
        t = self.tile
        na = int(math.ceil((umax - self.U0) / hu)) + 1 + pad
        nb = int(math.ceil((vmax - self.V0) / hv)) + 1 + pad
        self.NA = max(t, -(-na // t) * t)
        self.NB = max(t, -(-nb // t) * t)
        self.hu, self.hv = float(hu), float(hv)

    def _pixel_rays(self):
        NA, NB = self.NA, self.NB
        a = np.arange(NA, dtype=np.float64)
        b = np.arange(NB, dtype=np.float64)
        qu = self.U0 + a * self.hu
        qv = self.V0 + b * self.hv
        cam = self.camera
        if not self.perspective:
            # every quantity is separable or affine in (a, b): outer sums instead of per-ray vectors
            d_ijk = self.Minv @ cam.forward
            d = np.array([d_ijk[self.u], d_ijk[self.v], d_ijk[self.p]])
            o0 = np.zeros(3)
            o0[self.p] = self.P_ref
            eu = np.zeros(3)
            eu[self.u] = 1.0
            ev = np.zeros(3)
            ev[self.v] = 1.0
            # camera plane: t_min = -((A o + origin - eye) . f)  (o = o0 + qu e_u + qv e_v)
            f = cam.forward
            af = self.A.T @ f
            c0 = -((self.A @ o0 + self.origin - cam.eye) @ f)
            t_min = c0 - np.add.outer(qu * af[self.u], qv * af[self.v])
            t_in = t_min.copy()
            t_out = np.full((NA, NB), np.inf)
            lo, hi = self.lo_uvp, self.hi_uvp
            with np.errstate(divide="ignore", invalid="ignore"):
                for k, (coord, shape) in enumerate(((qu, (NA, 1)), (qv, (1, NB)), (np.array([self.P_ref]), (1, 1)))):
                    dk = d[k]
                    if abs(dk) < 1e-15:
                        inside = (coord >= lo[k]) & (coord <= hi[k])
                        near = np.where(inside, -np.inf, np.inf).reshape(shape)
                        far = np.where(inside, np.inf, -np.inf).reshape(shape)
                    else:
                        t0 = ((lo[k] - coord) / dk).reshape(shape)
                        t1 = ((hi[k] - coord) / dk).reshape(shape)
                        near, far = np.minimum(t0, t1), np.maximum(t0, t1)
                    np.maximum(t_in, near, out=t_in)
                    np.minimum(t_out, far, out=t_out)
                for pl in self.region.planes:
                    n_ijk, cst = pl[:3], pl[3]
                    nd = float(n_ijk @ d_ijk)
                    no = cst + float(n_ijk @ o0) + np.add.outer(qu * n_ijk[self.u], qv * n_ijk[self.v])
                    if abs(nd) < 1e-15:
                        t_out = np.where(no < 0, -np.inf, t_out)
                    elif nd > 0:
                        np.maximum(t_in, -no / nd, out=t_in)
                    else:
                        np.minimum(t_out, -no / nd, out=t_out)
            self.delta = float(self.dp / abs(self.d_uvp[2]))
            c_in = t_in / self.delta
            c_out = t_out / self.delta
            self.depth_scale = self.delta
            self.depth_base = (-t_min).astype(np.float32)
            self.view_dir = (-cam.forward).astype(np.float32)
            self.dudm = self.sigma * self.dp * self.d_uvp[0] / self.d_uvp[2]
            self.dvdm = self.sigma * self.dp * self.d_uvp[1] / self.d_uvp[2]
            # does the camera plane cut the region?  (then per-pixel validity masks are needed)
            self.need_mask = bool(self.region.planes.shape[0]) or bool(np.any((t_out > t_in) & (t_in <= t_min + 1e-9)))
        else:
            uvp = np.empty((NA, NB, 3))
            uvp[..., 0] = qu[:, None]
            uvp[..., 1] = qv[None, :]
            uvp[..., 2] = self.P_ref
            q_ijk = self._from_uvp(uvp)
            r = q_ijk - self.eye
            r_mm = rows_times(r, self.A.T)
            nr = np.linalg.norm(r_mm, axis=-1, keepdims=True)
            d_ijk = r / nr
            o_ijk = np.broadcast_to(self.eye, d_ijk.shape)
            t_in, t_out = ray_intervals(o_ijk, d_ijk, self.region, t_min=1e-6)
            dpp = d_ijk[..., self.p]
            c0 = self.sigma * (self.eye[self.p] - self.p_front) / self.dp
            k = self.sigma * dpp / self.dp
            fwd_ok = k > 1e-9
            k = np.where(fwd_ok, k, 1.0)
            t_out = np.where(fwd_ok, t_out, -np.inf)
            c_in = c0 + t_in * k
            c_out = c0 + t_out * k
            self.delta = (1.0 / k).astype(np.float32)  # mm per cell, per ray
            self.depth_scale = self.delta
            self.depth_base = (-c0 / k).astype(np.float32)
            self.view_dir = (-(r_mm / nr)).astype(np.float32)
            self.dudm = (self.sigma * self.dp * (qu[:, None] - self.e_uvp[0]) / (self.P_ref - self.e_uvp[2])
                         * np.ones((1, NB))).astype(np.float32)
            self.dvdm = (self.sigma * self.dp * (qv[None, :] - self.e_uvp[1]) / (self.P_ref - self.e_uvp[2])
                         * np.ones((NA, 1))).astype(np.float32)
            corners = np.array([[x, y, z] for x in (self.region.lo[0], self.region.hi[0])
                                for y in (self.region.lo[1], self.region.hi[1])
                                for z in (self.region.lo[2], self.region.hi[2])])
            cm = corners @ self.A.T + self.origin
            depth = (cm - cam.eye) @ cam.forward
            self.need_mask = bool(self.region.planes.shape[0]) or bool(np.any(depth <= 1e-6))
        self.frame_scale, self.frame = self.local_frame()
        if self.perspective:
            self.view_local = rows_times(self.view_dir, self.frame).astype(np.float32)
        else:
            self.view_local = (self.frame.T @ self.view_dir).astype(np.float32)
        hit = t_out > t_in + 1e-9
        off = self.off
        if off > 0:
            mf = np.ceil(c_in - off - 1e-7)
            me = np.ceil(c_out - off - 1e-7)
        else:
            mf = np.ceil(c_in - 1e-5)
            me = np.floor(c_out + 1e-5) + 1
        n_planes = self.n_cells if off > 0 else self.n_cells + 1
        mf = np.clip(mf, 0, n_planes)
        me = np.clip(me, 0, n_planes)
        mf = np.where(hit, mf, 0).astype(np.int32)
        me = np.where(hit & (me > mf), me, 0).astype(np.int32)
        mf = np.where(me > 0, mf, 0).astype(np.int32)
        self.mf, self.me = mf, me
        self.n_planes = n_planes
        if np.any(me > 0):
            self.m_lo = int(mf[me > 0].min())
            self.m_hi = int(me.max())
        else:
            self.m_lo = self.m_hi = 0

    def band(self, a_lo: int, a_hi: int, h_lo: int = 0, h_hi: int = 0) -> "ShearWarpPlan":
        """The same factorisation restricted to intermediate rows a_lo - h_lo : a_hi + h_hi.

        The halo rows (whole tiles) carry no samples: they are there so that
        resampling margins (gradient neighbours) exist at the band's edges.
        """
        import copy

        b = copy.copy(self)
        b.__dict__.pop("_valid_rects", None)  # they depend on the rows
        b.__dict__.pop("_band_rates", None)
        b.__dict__.pop("_memo", None)
        b._view_memo = {}
        b._band_rows = (int(a_lo), int(a_hi), int(h_lo), int(h_hi))
        r0, r1 = a_lo - h_lo, a_hi + h_hi
        b.U0 = self.U0 + r0 * self.hu
        b.NA = r1 - r0
        for name in ("mf", "me", "depth_base", "delta", "depth_scale", "view_dir", "view_local", "dudm", "dvdm"):
            val = getattr(self, name, None)
            if isinstance(val, np.ndarray) and val.ndim >= 2 and val.shape[0] == self.NA:
                setattr(b, name, val[r0:r1])
        if h_lo or h_hi:
            b.mf = b.mf.copy()
            b.me = b.me.copy()
            b.mf[:h_lo] = 0
            b.me[:h_lo] = 0
            if h_hi:
                b.mf[-h_hi:] = 0
                b.me[-h_hi:] = 0
        if np.any(b.me > 0):
            b.m_lo = int(b.mf[b.me > 0].min())
            b.m_hi = int(b.me.max())
        else:
            b.m_lo = b.m_hi = 0
        return b

    def memo(self, key, make):
        """``make()``, computed once per render and key (a forked worker finds what its parent computed)."""
        memo = self.__dict__.setdefault("_memo", {})
        if key not in memo:
            memo[key] = make()
        return memo[key]

    def view_memo(self, key, make):
        """``make()``, computed once per view: it stays with the plan in the view cache
        (:func:`view_plan`), so it must depend on the geometry alone (the rays, planes and slabs),
        never on the mode, its transfer function or the voxel values, and nobody may change it."""
        memo = self.__dict__.setdefault("_view_memo", {})
        hit = memo.get(key)
        if hit is None:
            hit = memo[key] = make()
        return hit

    def band_plan(self, a_lo: int, a_hi: int, h_lo: int = 0, h_hi: int = 0) -> "ShearWarpPlan":
        """:meth:`band` for one render (the band's geometry is remembered with this view)."""
        return self.view_memo(("band", a_lo, a_hi, h_lo, h_hi), lambda: self.band(a_lo, a_hi, h_lo, h_hi)).for_render()

    def _portable_ref(self, context=None):
        """How a kept worker makes this plan again (:func:`.parallel.run_tasks`): from its own view
        cache, by the view's arguments (and the band's rows), never by pickling the plan."""
        args = self.__dict__.get("_view_args")
        if args is None:
            raise parallel.NotPortable("a plan not made by view_plan")
        return _plan_in_worker, (args, self.__dict__.get("_band_rows"))

    def for_render(self) -> "ShearWarpPlan":
        """A shallow copy for one render: its own :meth:`memo`, the view's :meth:`view_memo` shared."""
        import copy

        self.__dict__.setdefault("_view_memo", {})
        self.__dict__.setdefault("_valid_rects", {})
        self.__dict__.setdefault("_band_rates", {})
        b = copy.copy(self)
        b.__dict__.pop("_memo", None)
        return b

    @property
    def brute_force_samples(self) -> int:
        """Samples of every ray between its first and last plane (no skipping, no termination)."""
        return self.view_memo("brute_force_samples", lambda: int(np.maximum(self.me - self.mf, 0).sum()))

    def warp(self) -> "_Warp":
        """The final warp of this view (intermediate image to picture), made once per view."""
        return self.view_memo("warp", lambda: _Warp(self.NA, self.NB, *self.final_coords()))

    def valid_rects(self, m0: int, m1: int) -> list:
        """:meth:`valid_rect` of planes m0..m1 - 1 in one vectorised pass (also remembered for it)."""
        ms = np.arange(m0, m1)
        if ms.size == 0:
            return []
        ou, su, ov, sv = self.plane_map(self.P_of(ms))
        lo, hi = self.lo_uvp, self.hi_uvp
        a0 = np.maximum(0, np.ceil((lo[0] - ou) / su - 1e-9)).astype(np.int64)
        a1 = np.minimum(self.NA, np.floor((hi[0] - ou) / su + 1e-9).astype(np.int64) + 1)
        b0 = np.maximum(0, np.ceil((lo[1] - ov) / sv - 1e-9)).astype(np.int64)
        b1 = np.minimum(self.NB, np.floor((hi[1] - ov) / sv + 1e-9).astype(np.int64) + 1)
        empty = (a1 <= a0) | (b1 <= b0) | (ms < self.m_lo) | (ms >= self.m_hi)
        rects = np.where(empty[:, None], 0, np.stack([a0, a1, b0, b1], axis=1)).tolist()
        out = [tuple(r) for r in rects]
        cache = self.__dict__.setdefault("_valid_rects", {})
        if len(cache) > 4096:
            cache.clear()
        cache.update(zip(ms.tolist(), out))
        return out

    def valid_rect(self, m):
        """(a0, a1, b0, b1): intermediate pixels whose sample on plane m lies in the region's index box."""
        hit = self.__dict__.get("_valid_rects", {}).get(m)
        if hit is not None:
            return hit
        if m < self.m_lo or m >= self.m_hi:
            return (0, 0, 0, 0)
        P = float(self.P_of(m))
        ou, su, ov, sv = self.plane_map(P)
        lo, hi = self.lo_uvp, self.hi_uvp
        a0 = max(0, int(math.ceil((lo[0] - ou) / su - 1e-9)))
        a1 = min(self.NA, int(math.floor((hi[0] - ou) / su + 1e-9)) + 1)
        b0 = max(0, int(math.ceil((lo[1] - ov) / sv - 1e-9)))
        b1 = min(self.NB, int(math.floor((hi[1] - ov) / sv + 1e-9)) + 1)
        if a1 <= a0 or b1 <= b0:
            return (0, 0, 0, 0)
        return (a0, a1, b0, b1)

    def final_coords(self):
        """Intermediate-image coordinates (a, b) of every final pixel's ray, (H, W) each."""
        cam = self.camera
        w, h = cam.image_size
        if not self.perspective:
            # affine in the pixel coordinates
            o, d = cam.rays(np.array([0.5, 1.5, 0.5]), np.array([0.5, 0.5, 1.5]))
            U, V = self.ref_hits(o, d)
            x = np.arange(w, dtype=np.float64)
            y = np.arange(h, dtype=np.float64)
            a = (U[0] - self.U0) / self.hu + np.add.outer(y * ((U[2] - U[0]) / self.hu), x * ((U[1] - U[0]) / self.hu))
            b = (V[0] - self.V0) / self.hv + np.add.outer(y * ((V[2] - V[0]) / self.hv), x * ((V[1] - V[0]) / self.hv))
            return a, b
        o, d = cam.pixel_rays()
        U, V = self.ref_hits(o, d)
        return (U - self.U0) / self.hu, (V - self.V0) / self.hv

    def grad_matrix(self):
        """(3, 3) float32 taking (g_u, g_v, g_p) in index units to the LPS gradient (value per mm)."""
        P = np.zeros((3, 3))
        for n, ax in enumerate(self.perm):
            P[ax, n] = 1.0
        return (self.Minv.T @ P).astype(np.float32)

    def local_frame(self):
        """(scale (3,), F (3, 3)): e = g_uvp * scale is the gradient in the orthonormal frame F (g_LPS = F e)."""
        G = self.Minv.T.astype(np.float64)
        P = np.zeros((3, 3))
        for n, ax in enumerate(self.perm):
            P[ax, n] = 1.0
        GP = G @ P
        scale = np.linalg.norm(GP, axis=0)  # 1 / spacing along u, v, p
        F = GP / scale
        return scale.astype(np.float32), F.astype(np.float32)

    def describe(self) -> dict:
        return {"principal_axis": "ijk"[self.p], "direction": int(self.sigma), "planes": int(self.m_hi - self.m_lo),
                "plane_spacing_slices": float(self.dp), "intermediate": [int(self.NA), int(self.NB)],
                "intermediate_spacing_voxels": [self.hu, self.hv]}


# ----------------------------------------------------------------------------- resampling
#: views whose plans are kept (re-rendering a view with another mode or transfer function, as the
#: panel's preview and a batch of presets do, skips the per-view set-up: rays, slab tile counts, warp)
VIEW_CACHE_SIZE = 3
#: and at most this much memory in all (a 512^2 view holds about 14 MB)
VIEW_CACHE_MAX_MB = 256.0
_VIEW_CACHE: "dict[tuple, ShearWarpPlan]" = {}
_VIEW_CACHE_LOCK = threading.Lock()
parallel.renew_lock_in_children(globals(), "_VIEW_CACHE_LOCK")  # see there: kept workers take it


def _held_bytes(obj, depth: int = 0) -> int:
    """Bytes of the arrays a cached plan holds (its attributes, view memo, band plans and warp)."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if depth > 4:
        return 0
    # snapshots: another thread's render of a cached view may be adding to its memo
    if isinstance(obj, dict):
        vals = list(obj.values())
    elif isinstance(obj, (list, tuple)):
        vals = obj
    elif isinstance(obj, (ShearWarpPlan, _Warp)):
        vals = list(obj.__dict__.values())
    else:
        return 0
    return sum(_held_bytes(v, depth + 1) for v in vals)


def _view_key(volume, camera, region: ClipRegion, step_mm: float, plane_offset: float, intermediate_scale):
    up = tuple(float(x) for x in np.asarray(camera.up, dtype=np.float64).reshape(-1))
    return (np.asarray(volume.affine, np.float64).tobytes(), tuple(volume.shape), tuple(volume.voxels.strides),
            camera.position_mm, camera.look_at_mm, up, camera.projection,
            None if camera.width_mm is None else float(camera.width_mm),
            None if camera.fov_deg is None else float(camera.fov_deg), tuple(camera.image_size),
            np.asarray(region.lo, np.float64).tobytes(), np.asarray(region.hi, np.float64).tobytes(),
            np.asarray(region.planes, np.float64).shape, np.asarray(region.planes, np.float64).tobytes(),
            float(step_mm), float(plane_offset), None if intermediate_scale is None else float(intermediate_scale))


def view_plan(volume, camera, region: ClipRegion, step_mm: float, *, plane_offset: float = 0.5,
              intermediate_scale: float | None = None) -> ShearWarpPlan:
    """The :class:`ShearWarpPlan` of a view for one render, from the view cache where it was made before.

    The plan depends only on the geometry (the volume's shape, memory layout and affine, the
    camera, the clip region, the step and the plane offset), never on the voxel values, so a hit
    is exact; the :data:`VIEW_CACHE_SIZE` views used last are kept, within
    :data:`VIEW_CACHE_MAX_MB` (the view just asked for always stays).
    """
    key = _view_key(volume, camera, region, step_mm, plane_offset, intermediate_scale)
    with _VIEW_CACHE_LOCK:
        plan = _VIEW_CACHE.pop(key, None)
    if plan is None:
        plan = ShearWarpPlan(volume, camera, region, step_mm, plane_offset=plane_offset,
                             intermediate_scale=intermediate_scale)
        for val in plan.__dict__.values():
            if isinstance(val, np.ndarray):
                val.setflags(write=False)  # shared by every render of the view
        plan._view_args = (camera, region, float(step_mm), float(plane_offset),
                           None if intermediate_scale is None else float(intermediate_scale))
    with _VIEW_CACHE_LOCK:
        _VIEW_CACHE[key] = plan  # the newest last
        while len(_VIEW_CACHE) > max(0, int(VIEW_CACHE_SIZE)):
            _VIEW_CACHE.pop(next(iter(_VIEW_CACHE)))
        # the older views are complete by now (the newest one fills its memo during its render)
        while (len(_VIEW_CACHE) > 1
               and sum(_held_bytes(p) for p in _VIEW_CACHE.values()) > VIEW_CACHE_MAX_MB * 2 ** 20):
            _VIEW_CACHE.pop(next(iter(_VIEW_CACHE)))
    return plan.for_render()


def _plan_in_worker(volume, view_args, band_rows):
    """The plan of a view (and band) in a kept worker, from its own view cache (see ``_portable_ref``)."""
    camera, region, step_mm, plane_offset, intermediate_scale = view_args
    plan = view_plan(volume, camera, region, step_mm, plane_offset=plane_offset,
                     intermediate_scale=intermediate_scale)
    return plan if band_rows is None else plan.band_plan(*band_rows)


def clear_view_cache() -> None:
    """Forget every cached view (benchmarks of a first render, tests); kept workers go too, so that
    they do not render from theirs."""
    with _VIEW_CACHE_LOCK:
        _VIEW_CACHE.clear()
    parallel.invalidate_workers()


class _Block:
    """Float32 slices of one slab, edge-replicated, covering every position the slab's planes need."""

    def __init__(self, data, k0, u0, v0, n_p):
        self.data = data
        self.k0 = k0
        self.u0 = u0
        self.v0 = v0
        self.n_p = n_p


def _lerp_slices(blk: _Block, P: float, nearest: bool, r0, r1, c0, c1):
    """The block's value field at principal coordinate P over local rows r0:r1, cols c0:c1."""
    n_p = blk.n_p
    if nearest:
        i = min(max(int(math.floor(P + 0.5)), 0), n_p - 1)
        return blk.data[i - blk.k0, r0:r1, c0:c1]
    Pc = min(max(P, 0.0), n_p - 1.0)
    i = int(math.floor(Pc))
    f = Pc - i
    j = min(i + 1, n_p - 1)
    x = blk.data[i - blk.k0, r0:r1, c0:c1]
    if f < 1e-7 or j == i:
        return x
    y = blk.data[j - blk.k0, r0:r1, c0:c1]
    out = y - x
    out *= np.float32(f)
    out += x
    return out


def _axis_plan(off, sc, lo, n, origin, size, nearest):
    """How one in-plane axis is sampled, block-relative.

    ("rat", p, q, [(dst_start, n_dst, src_start, frac), ...]) for scale p/q (q <= 4): residue class r
    of the outputs reads source elements src_start, src_start + p, ... with one weight; or
    ("take", idx, frac) otherwise (perspective).
    """
    frac = _as_fraction(sc, max_den=1)
    if frac is not None:
        p, q = frac
        res = []
        for r in range(min(q, n)):
            x = off + sc * (lo + r)
            cnt = (n - r + q - 1) // q
            if nearest:
                i = int(math.floor(x + 0.5)) - origin
                f = None
            else:
                i = int(math.floor(x))
                f = np.float32(x - i)
                i -= origin
                if f < 1e-7:
                    f = None
            last = i + (cnt - 1) * p + (0 if f is None else 1)
            if i < 0 or last > size - 1:
                # outside the block (never for valid samples): clamp by falling back to a gather
                return _axis_take(off, sc, lo, n, origin, size, nearest)
            res.append((r, cnt, i, f))
        return ("rat", p, q, res)
    return _axis_take(off, sc, lo, n, origin, size, nearest)


def _axis_take(off, sc, lo, n, origin, size, nearest):
    xs = off + sc * np.arange(lo, lo + n)
    if nearest:
        return ("take", np.clip(np.floor(xs + 0.5).astype(np.intp) - origin, 0, size - 1), None)
    fl = np.floor(xs)
    return ("take", np.clip(fl.astype(np.intp) - origin, 0, size - 2), (xs - fl).astype(np.float32))


def _axis_range(ap):
    if ap[0] == "rat":
        _, p, q, res = ap
        lo = min(r[2] for r in res)
        hi = max(r[2] + (r[1] - 1) * p + (0 if r[3] is None else 1) for r in res) + 1
        return lo, hi
    hi = int(ap[1].max()) + (1 if ap[2] is None else 2)
    return int(ap[1].min()), hi


def _lerp_into(dst, a, b, f):
    """dst = a + f (b - a) (dst may alias nothing)."""
    np.subtract(b, a, out=dst)
    dst *= f
    dst += a


def _resample(plan: ShearWarpPlan, blk: _Block, m: int, rect, nearest: bool):
    """Values of plane m over the intermediate rectangle ``rect`` = (a0, a1, b0, b1)."""
    a0, a1, b0, b1 = rect
    na, nb = a1 - a0, b1 - b0
    P = float(plan.P_of(m))
    ou, su, ov, sv = plan.plane_map(P)
    apu = _axis_plan(ou, su, a0, na, blk.u0, blk.data.shape[1], nearest)
    apv = _axis_plan(ov, sv, b0, nb, blk.v0, blk.data.shape[2], nearest)
    r0, r1 = _axis_range(apu)
    c0, c1 = _axis_range(apv)
    S = _lerp_slices(blk, P, nearest, r0, r1, c0, c1)
    tail = S.shape[2:]
    if apu[0] == "rat" and apv[0] == "rat":
        _, pu, qu, resu = apu
        _, pv, qv, resv = apv
        if qu == 1 and qv == 1:
            (_, _, iu, fu), = resu
            (_, _, iv, fv), = resv
            iu -= r0
            iv -= c0
            X = S[iu:iu + (na - 1) * pu + 1:pu]
            if fu is not None:
                Y = S[iu + 1:iu + 1 + (na - 1) * pu + 1:pu]
            if fv is None and fu is None:
                return X[:, iv:iv + (nb - 1) * pv + 1:pv]
            if fv is None:
                out = np.empty((na, nb) + tail, np.float32)
                _lerp_into(out, X[:, iv:iv + (nb - 1) * pv + 1:pv], Y[:, iv:iv + (nb - 1) * pv + 1:pv], fu)
                return out
            if fu is None:
                out = np.empty((na, nb) + tail, np.float32)
                _lerp_into(out, X[:, iv:iv + (nb - 1) * pv + 1:pv], X[:, iv + 1:iv + 1 + (nb - 1) * pv + 1:pv], fv)
                return out
            T = np.empty((na, S.shape[1] - iv) + tail, np.float32)
            _lerp_into(T, X[:, iv:], Y[:, iv:], fu)
            out = np.empty((na, nb) + tail, np.float32)
            _lerp_into(out, T[:, 0:(nb - 1) * pv + 1:pv], T[:, 1:1 + (nb - 1) * pv + 1:pv], fv)
            return out
        out = np.empty((na, nb) + tail, np.float32)
        for (ru, cu, iu, fu) in resu:
            iu -= r0
            X = S[iu:iu + (cu - 1) * pu + 1:pu]
            Y = None if fu is None else S[iu + 1:iu + 1 + (cu - 1) * pu + 1:pu]
            for (rv, cv, iv, fv) in resv:
                iv -= c0
                dst = out[ru::qu, rv::qv]
                x0 = X[:, iv:iv + (cv - 1) * pv + 1:pv]
                if fv is None:
                    if Y is None:
                        dst[...] = x0
                    else:
                        _lerp_into(dst, x0, Y[:, iv:iv + (cv - 1) * pv + 1:pv], fu)
                    continue
                x1 = X[:, iv + 1:iv + 1 + (cv - 1) * pv + 1:pv]
                if Y is None:
                    _lerp_into(dst, x0, x1, fv)
                    continue
                t0 = np.empty(dst.shape, np.float32)
                _lerp_into(t0, x0, x1, fv)
                t1 = np.empty(dst.shape, np.float32)
                _lerp_into(t1, Y[:, iv:iv + (cv - 1) * pv + 1:pv], Y[:, iv + 1:iv + 1 + (cv - 1) * pv + 1:pv], fv)
                _lerp_into(dst, t0, t1, fu)
        return out
    # general separable path (perspective): rows by take, columns by fancy indexing
    T = _apply_axis_general(S, apu, na, 0, r0)
    return _apply_axis_general(T, apv, nb, 1, c0)


def _csr_buffer(blk: _Block, n_rows: int, n_cols: int, per_row: int):
    """A CSR matrix with ``per_row`` entries in every row, kept on the block and refilled in place per plane.

    (Building a fresh scipy matrix per plane costs more Python time than the product itself.)
    """
    cache = blk.__dict__.setdefault("_csr", {})
    key = (n_rows, n_cols, per_row)
    mat = cache.get(key)
    if mat is None:
        n = n_rows * per_row
        mat = _sp.csr_matrix((np.zeros(n, np.float32), np.zeros(n, np.int32),
                              np.arange(0, n + 1, per_row, dtype=np.int32)), shape=(n_rows, n_cols))
        cache[key] = mat
    return mat


def _resample_sparse_t(blk: _Block, P: float, apu, apv):
    """Trilinear resampling of one plane as two sparse products, transposed: (nb, na) (None: not applicable).

    The rows step folds the lerp between the two slices around P and the lerp along u into one
    (na, 2 nu) matrix with four weights per row applied to the slice pair; the columns step is a
    (nb, nv) matrix with two weights per row.  scipy's sparse products run in C and release the GIL,
    so this makes one pass over the pair instead of a dozen numpy passes and gathers.
    Scalar blocks only (no channel axis).
    """
    data = blk.data
    if data.ndim != 3 or not data.flags.c_contiguous or data.dtype != np.float32:
        return None
    n_p = blk.n_p
    Pc = min(max(P, 0.0), n_p - 1.0)
    i = int(math.floor(Pc))
    f = Pc - i
    if i + 1 > n_p - 1:
        i, f = n_p - 2, 1.0
    k = i - blk.k0
    if k < 0 or k + 2 > data.shape[0] or i < 0:
        return None
    _, nu, nv = data.shape
    _, iu, fu = apu
    _, iv, fv = apv
    na, nb = iu.size, iv.size
    f = np.float32(f)
    g = np.float32(1.0) - f
    Wu = _csr_buffer(blk, na, 2 * nu, 4)
    wu = Wu.data.reshape(na, 4)
    gu = np.float32(1.0) - fu
    np.multiply(gu, g, out=wu[:, 0])
    np.multiply(fu, g, out=wu[:, 1])
    np.multiply(gu, f, out=wu[:, 2])
    np.multiply(fu, f, out=wu[:, 3])
    cu = Wu.indices.reshape(na, 4)
    cu[:, 0] = iu
    cu[:, 1] = iu + 1
    cu[:, 2] = iu + nu
    cu[:, 3] = iu + (nu + 1)
    # the columns step reads (and transposes) only the columns this plane needs
    c0 = int(iv.min())
    c1 = int(iv.max()) + 2
    Wv = _csr_buffer(blk, nb, c1 - c0, 2)
    wv = Wv.data.reshape(nb, 2)
    np.subtract(np.float32(1.0), fv, out=wv[:, 0])
    wv[:, 1] = fv
    cv = Wv.indices.reshape(nb, 2)
    np.subtract(iv, c0, out=cv[:, 0], casting="unsafe")
    np.add(cv[:, 0], 1, out=cv[:, 1])
    X = Wu @ data[k:k + 2].reshape(2 * nu, nv)  # (na, nv)
    return np.asarray(Wv @ X[:, c0:c1].T)  # (nb, na), C order


def _spmm_kernel():
    """scipy's C kernel behind ``csr_matrix @ dense`` (``csr_matvecs``), or None.

    Building a ``csr_matrix`` costs more Python time (format checks, index dtype choice) than a
    plane's product once the plane is small, and a band of the image pays it on every batch of
    planes.  The kernel is private scipy API, so it is used only after it reproduced the public
    product on a small case; otherwise (another scipy) the public product runs.
    """
    try:
        from scipy.sparse import _sparsetools

        fn = _sparsetools.csr_matvecs
        rng = np.random.default_rng(0)
        dense = rng.random((5, 3)).astype(np.float32)
        ip = np.arange(0, 9, 2, dtype=np.int32)
        ix = np.array([0, 1, 1, 2, 3, 4, 0, 4], np.int32)
        dt = rng.random(8).astype(np.float32)
        ref = _sp.csr_matrix((dt, ix, ip), shape=(4, 5)) @ dense
        out = np.zeros((4, 3), np.float32)
        fn(4, 5, 3, ip, ix, dt, dense.ravel(), out.ravel())
        if np.allclose(out, ref, rtol=1e-6, atol=0):
            return fn
    except (ImportError, AttributeError, TypeError, ValueError):  # another scipy: use the public product
        pass
    return None


_SPMM = _spmm_kernel()


def _csr_times(indptr, indices, data, n_cols: int, dense: np.ndarray, out=None) -> np.ndarray:
    """``csr_matrix((data, indices, indptr), (len(indptr) - 1, n_cols)) @ dense`` as float32 (rows, k),
    into ``out`` where given (C-contiguous float32 (rows, k), all zeros: the kernel adds to it)."""
    n_rows = indptr.size - 1
    if _SPMM is None:
        res = np.asarray(_sp.csr_matrix((data, indices, indptr), shape=(n_rows, n_cols)) @ dense)
        if out is None:
            return res
        out[...] = res
        return out
    dense = np.ascontiguousarray(dense, dtype=np.float32)
    if out is None:
        out = np.zeros((n_rows, dense.shape[1]), np.float32)
    _SPMM(n_rows, n_cols, dense.shape[1], indptr, indices, data, dense.ravel(), out.reshape(-1))
    return out


_INDPTR = {}


def _indptr(n_rows: int, per_row: int) -> np.ndarray:
    key = (n_rows, per_row)
    arr = _INDPTR.get(key)
    if arr is None:
        if len(_INDPTR) > 64:
            _INDPTR.clear()
        arr = np.arange(0, per_row * n_rows + 1, per_row, dtype=np.int32)
        _INDPTR[key] = arr
    return arr


class _PreparedPlanes:
    """The sparse-product weights of a run of parallel planes over ``rect`` = (a0, a1, b0, b1), computed once.

    Rows step: one (q na, nk nu) matrix over the whole block with four weights per row (the lerp
    between the slice pair around each plane and the lerp along u); columns step: a block-diagonal
    matrix with two weights per row.  :meth:`resample` applies them to any consecutive planes of
    the run, so a slab pays the per-plane parameter work (a few dozen small numpy calls) once, not
    once per batch: each row band of the image pays it again, so it is what bands cost on top.
    ``ok`` is False where a plane does not take the sparse path (perspective, float64 or channel
    blocks, a slice pair outside the block).  Pixels outside a plane's valid rectangle hold clamped
    values the caller must not use.
    """

    def __init__(self, plan: ShearWarpPlan, blk: _Block, ms, rect):
        self.ms = [int(m) for m in ms]
        self.rect = rect
        data = blk.data
        self.ok = (data.ndim == 3 and data.flags.c_contiguous and data.dtype == np.float32
                   and not plan.perspective and len(self.ms) > 0)
        if not self.ok:
            return
        a0, a1, b0, b1 = rect
        na, nb = a1 - a0, b1 - b0
        nk, nu, nv = data.shape
        n_p = blk.n_p
        # parallel projection: every plane has the same scales, offsets affine in the plane index
        P = plan.P_of(np.asarray(self.ms, dtype=np.float64))
        ou, su, ov, sv = plan.plane_map(P)
        # whole-voxel scales too: strided slicing per plane measured slower than the batched products
        # (AP chest MIP 0.73x, AP CT-Colon-Wall on the phantom 0.89x the time)
        Pc = np.clip(P, 0.0, n_p - 1.0)
        i = np.floor(Pc)
        ff = Pc - i
        last = i + 1 > n_p - 1
        i = np.where(last, n_p - 2, i).astype(np.intp)
        ff = np.where(last, 1.0, ff)
        kk = i - blk.k0
        if np.any(i < 0) or np.any(kk < 0) or np.any(kk + 2 > nk):
            self.ok = False
            return
        # the fraction is taken from the clamped index: a sample on the block's last element (whole-voxel
        # scales) is (size - 2, 1), exact; clamped samples outside (never used) stay finite
        xs = np.asarray(ou)[:, None] + su * np.arange(a0, a1, dtype=np.float64)[None, :] - blk.u0
        iu = np.clip(np.floor(xs), 0, nu - 2)
        fu = np.clip(xs - iu, 0.0, 1.0).astype(np.float32)
        iu = iu.astype(np.int32)
        xs = np.asarray(ov)[:, None] + sv * np.arange(b0, b1, dtype=np.float64)[None, :] - blk.v0
        iv = np.clip(np.floor(xs), 0, nv - 2)
        fv = np.clip(xs - iv, 0.0, 1.0).astype(np.float32)
        iv = iv.astype(np.int32)
        ff = ff.astype(np.float32)[:, None]
        g = np.float32(1.0) - ff
        gu = np.float32(1.0) - fu
        q = len(self.ms)
        w = np.empty((q, na, 4), np.float32)
        np.multiply(gu, g, out=w[..., 0])
        np.multiply(fu, g, out=w[..., 1])
        np.multiply(gu, ff, out=w[..., 2])
        np.multiply(fu, ff, out=w[..., 3])
        cols = np.empty((q, na, 4), np.int32)
        np.add(iu, (kk.astype(np.int32) * np.int32(nu))[:, None], out=cols[..., 0])
        np.add(cols[..., 0], 1, out=cols[..., 1])
        np.add(cols[..., 0], nu, out=cols[..., 2])
        np.add(cols[..., 0], nu + 1, out=cols[..., 3])
        wv = np.empty((q, nb, 2), np.float32)
        np.subtract(np.float32(1.0), fv, out=wv[..., 0])
        wv[..., 1] = fv
        self._w, self._cols, self._wv, self._iv = w, cols, wv, iv
        self._flat = data.reshape(nk * nu, nv)
        self._na, self._nb, self._nkuv = na, nb, (nk, nu, nv)

    def resample(self, n0: int, n1: int, sub=None, out=None) -> np.ndarray:
        """Planes ``ms[n0:n1]`` over ``rect``, transposed: C-order (n1 - n0, nb, na); or over the part
        ``sub`` = (a0, a1, b0, b1) of ``rect`` (offsets within it): (n1 - n0, b1 - b0, a1 - a0).
        ``out``: a C-contiguous float32 array of zeros of that shape to fill instead of a new one."""
        q = n1 - n0
        nk, nu, nv = self._nkuv
        if sub is None:
            sa, sb = slice(0, self._na), slice(0, self._nb)
        else:
            sa, sb = slice(sub[0], sub[1]), slice(sub[2], sub[3])
        na, nb = sa.stop - sa.start, sb.stop - sb.start
        cols, w, iv, wv = self._cols[n0:n1, sa], self._w[n0:n1, sa], self._iv[n0:n1, sb], self._wv[n0:n1, sb]
        X = _csr_times(_indptr(q * na, 4), cols.reshape(-1), w.reshape(-1), nk * nu, self._flat)
        c0 = int(iv.min())
        c1 = int(iv.max()) + 2
        nc = c1 - c0
        Xt = np.ascontiguousarray(X.reshape(q, na, nv)[:, :, c0:c1].transpose(0, 2, 1))  # (q, nc, na)
        cv = np.empty((q, nb, 2), np.int32)
        np.add(iv, (np.arange(q, dtype=np.int32) * np.int32(nc) - np.int32(c0))[:, None], out=cv[..., 0])
        np.add(cv[..., 0], 1, out=cv[..., 1])
        return _csr_times(_indptr(q * nb, 2), cv.reshape(-1), np.ascontiguousarray(wv).reshape(-1), q * nc,
                          Xt.reshape(q * nc, na), None if out is None else out.reshape(q * nb, na)).reshape(q, nb, na)


def _resample_t_batch(plan: ShearWarpPlan, blk: _Block, ms, rect):
    """Planes ``ms`` over ``rect`` = (a0, a1, b0, b1) at once, transposed: C-order (len(ms), nb, na).

    One :class:`_PreparedPlanes` for just these planes (None where they do not take the sparse path).
    """
    prep = _PreparedPlanes(plan, blk, ms, rect)
    return prep.resample(0, len(prep.ms)) if prep.ok else None


def _resample_t(plan: ShearWarpPlan, blk: _Block, m: int, rect):
    """Linear-interpolated values of plane m over ``rect`` = (a0, a1, b0, b1), transposed: C-order (nb, na)."""
    if not plan.perspective:
        # parallel rays: a batch of one, so single planes and batches share one code path and rounding
        Y = _resample_t_batch(plan, blk, [m], rect)
        if Y is not None:
            return Y[0]
    a0, a1, b0, b1 = rect
    P = float(plan.P_of(m))
    ou, su, ov, sv = plan.plane_map(P)
    apu = _axis_plan(ou, su, a0, a1 - a0, blk.u0, blk.data.shape[1], False)
    apv = _axis_plan(ov, sv, b0, b1 - b0, blk.v0, blk.data.shape[2], False)
    # perspective (or a slice pair outside the block): whole-voxel axes take the sparse products too
    apu_t = _with_fractions(_rat_to_take(apu, a1 - a0) if apu[0] == "rat" else apu, blk.data.shape[1])
    apv_t = _with_fractions(_rat_to_take(apv, b1 - b0) if apv[0] == "rat" else apv, blk.data.shape[2])
    out = _resample_sparse_t(blk, P, apu_t, apv_t)
    if out is not None:
        return out
    return np.ascontiguousarray(_resample(plan, blk, m, rect, False).T)


def _apply_axis_general(S, ap, n, axis, lo):
    if ap[0] == "rat" and ap[2] == 1:
        # whole-voxel spacing: strided slices, no gather
        _, p, _, ((_, cnt, i, f),) = ap
        i -= lo
        sl0 = [slice(None)] * S.ndim
        sl0[axis] = slice(i, i + (n - 1) * p + 1, p)
        x = S[tuple(sl0)]
        if f is None:
            return x
        sl1 = list(sl0)
        sl1[axis] = slice(i + 1, i + 1 + (n - 1) * p + 1, p)
        out = S[tuple(sl1)] - x
        out *= f
        out += x
        return out
    if ap[0] == "rat":
        ap = _rat_to_take(ap, n)
    _, idx, f = ap
    ii = idx - lo
    if axis == 0:
        x = S.take(ii, axis=0)
        if f is None:
            return x
        out = S.take(ii + 1, axis=0)
        out -= x
        out *= f.reshape((n,) + (1,) * (S.ndim - 1))
        out += x
        return out
    x = S[:, ii]
    if f is None:
        return x
    out = S[:, ii + 1]
    out -= x
    out *= f.reshape((1, n) + (1,) * (S.ndim - 2))
    out += x
    return out


def _with_fractions(ap, size: int):
    """A ("take", idx, frac) plan with explicit fractions and every idx + 1 inside ``size``.

    A whole-voxel sample on the last element (idx = size - 1, frac 0) becomes idx = size - 2 with
    frac 1: the same value, and the sparse products never address past the block.
    """
    idx = np.asarray(ap[1], dtype=np.intp)
    frac = np.zeros(idx.shape, np.float32) if ap[2] is None else np.asarray(ap[2], dtype=np.float32)
    last = idx > size - 2
    if np.any(last):
        idx = np.where(last, size - 2, idx)
        frac = np.where(last, np.float32(1.0), frac).astype(np.float32)
    return ("take", idx, frac)


def _rat_to_take(ap, n):
    _, p, q, res = ap
    idx = np.empty(n, np.intp)
    fr = np.zeros(n, np.float32)
    any_f = False
    for (r, cnt, i, f) in res:
        idx[r::q] = i + p * np.arange(cnt)
        if f is not None:
            fr[r::q] = f
            any_f = True
    return ("take", idx, fr if any_f else None)


# ----------------------------------------------------------------------------- sample contexts
class _PlaneContext(SampleContext):
    """Gradients from the resampled planes m-k, m, m+k (central differences on the sampling lattice).

    Samples are located either densely (a sub-rectangle of the resampled
    plane: ``dense=(w_s, r_off, c_off, a0, b0)``) or compactly (``rel``: flat
    indices into the plane, ``pix``: flat indices into the intermediate image).
    """

    def __init__(self, plan, G, Rp, R, Rn, scale_u, scale_v, depth_c, km=1, dense=None, rel=None, pix=None,
                 transposed: bool = False, state_transposed: bool = False, block_rows: int = 0):
        self.plan = plan
        self.transposed = bool(transposed)  # planes are (nb, na): a runs along the rows' contiguous axis
        # the samples themselves are laid out (b, a) like the planes: dense=(w_s, b offset, a offset, -, -)
        self.state_transposed = bool(state_transposed)
        self.G = G
        self.Rp, self.R, self.Rn = Rp, R, Rn
        self.su = np.float32(scale_u)
        self.sv = np.float32(scale_v)
        # central differences over about one voxel: +-ka, +-kb intermediate pixels, +-km planes
        self.ka = max(1, int(round(1.0 / scale_u))) if scale_u < 1 else 1
        self.kb = max(1, int(round(1.0 / scale_v))) if scale_v < 1 else 1
        self.km = km
        self._dense = dense
        self._block_rows = int(block_rows)  # rows of the dense sample block (0: not known)
        self._rel = rel
        self._pix = pix
        self._c = depth_c
        self.frame = plan.frame  # gradient() and view() components: g_LPS = frame @ g
        self._span = False  # sel numbers samples by their place in the memory span of the block

    def span_context(self):
        """This context with ``sel`` numbering the dense block's samples by their place in the
        memory span of the block (row step: the planes' row length); dense samples laid out like
        the planes only (``state_transposed``)."""
        if self._dense is None or not self.state_transposed:
            return None
        ctx = copy.copy(self)
        ctx._span = True
        return ctx

    def _r_index(self, sel):
        if self._dense is None:
            return self._rel[sel]
        w_s, r_off, c_off, _, _ = self._dense
        if self._span:
            return sel + (r_off * self.R.shape[1] + c_off)
        r, c = np.divmod(sel, w_s)
        if self.transposed and not self.state_transposed:
            return (c + c_off) * self.R.shape[1] + (r + r_off)
        return (r + r_off) * self.R.shape[1] + (c + c_off)

    def _p_index(self, sel):
        if self._dense is None:
            return self._pix[sel]
        if self.state_transposed:
            raise NotImplementedError("per-ray lookups need the (a, b) layout (parallel rays only here)")
        w_s, _, _, a0, b0 = self._dense
        r, c = np.divmod(sel, w_s)
        return (r + a0) * self.plan.NB + (c + b0)

    def _block_differences(self, sel):
        """(da, db, dm) at ``sel`` from whole-block differences, or None.

        For samples laid out like the planes (dense, transposed state) the neighbour differences of
        the whole sample block are three passes over contiguous rows; picking them at ``sel`` then
        costs three gathers, instead of six gathers at offsets computed per sample.  Worth it when
        the selection is not sparse (it is a third of the block for CT-Bone).
        """
        if self._dense is None or not self.state_transposed or self.Rp is None or self.Rn is None:
            return None
        R = self.R
        w_s, r_off, c_off, _, _ = self._dense
        h_s = self._block_rows
        if h_s == 0:
            return None
        ka, kb = self.ka, self.kb
        if r_off < kb or c_off < ka or r_off + h_s + kb > R.shape[0] or c_off + w_s + ka > R.shape[1]:
            return None
        if self._span:
            return self._span_differences(sel, R, h_s, w_s, r_off, c_off)
        if sel.size * _DENSE_GRADIENT_SHARE < h_s * w_s:
            return None
        rows = slice(r_off, r_off + h_s)
        cols = slice(c_off, c_off + w_s)
        da = np.subtract(R[rows, c_off + ka:c_off + ka + w_s], R[rows, c_off - ka:c_off - ka + w_s]).reshape(-1)
        db = np.subtract(R[r_off + kb:r_off + kb + h_s, cols], R[r_off - kb:r_off - kb + h_s, cols]).reshape(-1)
        dm = np.subtract(self.Rn[rows, cols], self.Rp[rows, cols]).reshape(-1)
        return da.take(sel), db.take(sel), dm.take(sel)

    def _span_differences(self, sel, R, h_s, w_s, r_off, c_off):
        """(da, db, dm) at span-numbered ``sel`` (neighbours inside the planes: checked by the caller).

        The span's rows are contiguous in the planes, so a whole-span difference is one pass over
        contiguous memory (no row-by-row iteration) and picking it at ``sel`` one gather; where the
        selection is sparse, two gathers from views shifted by the neighbour offset cost less."""
        nc = R.shape[1]
        base = r_off * nc + c_off
        n = (h_s - 1) * nc + w_s
        ka, kbn = self.ka, self.kb * nc
        Rf = R.reshape(-1)
        Pf = self.Rp.reshape(-1)
        Nf = self.Rn.reshape(-1)
        if sel.size * _SPAN_GRADIENT_SHARE >= n:
            da = np.subtract(Rf[base + ka:base + ka + n], Rf[base - ka:base - ka + n]).take(sel)
            db = np.subtract(Rf[base + kbn:base + kbn + n], Rf[base - kbn:base - kbn + n]).take(sel)
            dm = np.subtract(Nf[base:base + n], Pf[base:base + n]).take(sel)
            return da, db, dm
        return _shifted_differences(sel, ((Rf[base + ka:], Rf[base - ka:]), (Rf[base + kbn:], Rf[base - kbn:]),
                                          (Nf[base:], Pf[base:])))

    def _differences(self, sel):
        """(da, db, dm, dm_scale): the neighbour differences of the samples ``sel`` along a and b (over
        2 ka and 2 kb intermediate pixels) and m (over 2 km planes, or km where one side is missing),
        and the factor that makes dm a difference per plane."""
        diffs = self._block_differences(sel)
        if diffs is not None:
            return diffs + (np.float32(0.5) / np.float32(self.km),)
        ri = self._r_index(sel)
        R = self.R
        nc = R.shape[1]
        n = R.size - 1
        Rf = R.reshape(-1)
        oa, ob = (self.ka, self.kb * nc) if self.transposed else (self.ka * nc, self.kb)
        reach = max(oa, ob)
        if ri.size and int(ri.min()) >= reach and int(ri.max()) + reach <= n:
            # every neighbour inside the plane (the usual case): no clamping passes
            da = Rf.take(ri + oa)
            da -= Rf.take(ri - oa)
            db = Rf.take(ri + ob)
            db -= Rf.take(ri - ob)
        else:
            da = Rf.take(np.minimum(ri + oa, n))
            da -= Rf.take(np.maximum(ri - oa, 0))
            db = Rf.take(np.minimum(ri + ob, n))
            db -= Rf.take(np.maximum(ri - ob, 0))
        km = np.float32(self.km)
        if self.Rp is not None and self.Rn is not None:
            dm = self.Rn.reshape(-1).take(ri)
            dm -= self.Rp.reshape(-1).take(ri)
            return da, db, dm, np.float32(0.5) / km
        if self.Rn is not None:
            return da, db, self.Rn.reshape(-1).take(ri) - Rf.take(ri), np.float32(1.0) / km
        if self.Rp is not None:
            return da, db, Rf.take(ri) - self.Rp.reshape(-1).take(ri), np.float32(1.0) / km
        return da, db, np.zeros_like(da), np.float32(0.0)

    def gradient(self, sel):
        da, db, dm, cm = self._differences(sel)
        da *= np.float32(1.0 / (2 * self.ka)) / self.su
        db *= np.float32(1.0 / (2 * self.kb)) / self.sv
        dm *= cm
        return self._frame_gradient(sel, da, db, dm)

    def cos_view(self, sel):
        """``|n . v|`` for parallel rays straight from the differences: the frame's scales and the
        shear fold into five constants, so neither the (3, k) gradients nor their scaled copies are
        made (68 against 92 us for 11 k samples, the chest CT's median per plane)."""
        plan = self.plan
        if plan.perspective:
            return None
        da, db, dm, cm = self._differences(sel)
        gx, gy, zm, za, zb, va, vb, vm = plan.memo(("cos_view", self.ka, self.kb, float(self.su), float(self.sv),
                                                    float(cm)), lambda: self._cos_view_terms(cm))
        dot = da * va
        t = db * vb
        dot += t
        np.multiply(dm, vm, out=t)
        dot += t
        z = dm
        z *= zm
        np.multiply(da, za, out=t)
        z -= t
        np.multiply(db, zb, out=t)
        z -= t
        z *= z
        da *= gx
        da *= da
        db *= gy
        db *= db
        da += db
        da += z
        # |g . v| <= |g|, so where g = 0 the quotient over the floored norm is 0 as well
        np.maximum(da, np.float32(1e-20), out=da)
        np.sqrt(da, out=da)
        c = np.abs(dot, out=dot)
        c /= da
        np.minimum(c, np.float32(1.0), out=c)
        return c

    def _cos_view_terms(self, cm):
        """The float32 factors of :meth:`cos_view`: the same for every plane of a render (made once,
        they save a plane about 20 scalar conversions)."""
        plan = self.plan
        sc = np.asarray(plan.frame_scale, np.float64)
        v = np.asarray(plan.view_local, np.float64).reshape(3)
        ca = 1.0 / (2 * self.ka) / float(self.su)
        cb = 1.0 / (2 * self.kb) / float(self.sv)
        s2 = float(sc[2]) / float(np.float32(plan.sigma * plan.dp))
        # g = (ca sc0 da, cb sc1 db, s2 (cm dm - ca dudm da - cb dvdm db)), as _frame_gradient forms it
        gx, gy = np.float32(ca * sc[0]), np.float32(cb * sc[1])
        zm = np.float32(float(cm) * s2)
        za = np.float32(ca * float(plan.dudm) * s2)
        zb = np.float32(cb * float(plan.dvdm) * s2)
        return (gx, gy, zm, za, zb, np.float32(gx * v[0] - za * v[2]), np.float32(gy * v[1] - zb * v[2]),
                np.float32(zm * v[2]))

    def _frame_gradient(self, sel, da, db, dm):
        """(3, k) gradient in the local frame from the differences along a, b (per intermediate pixel) and m."""
        plan = self.plan
        sc = plan.frame_scale
        if plan.perspective:
            pi = self._p_index(sel)
            dudm = plan.dudm.reshape(-1).take(pi)
            dvdm = plan.dvdm.reshape(-1).take(pi)
        else:
            dudm, dvdm = np.float32(plan.dudm), np.float32(plan.dvdm)
        gp = dm - da * dudm
        gp -= db * dvdm
        out = np.empty((3, sel.size), np.float32)
        np.multiply(da, sc[0], out=out[0])
        np.multiply(db, sc[1], out=out[1])
        np.multiply(gp, sc[2] / np.float32(plan.sigma * plan.dp), out=out[2])
        return out

    def view(self, sel):
        if not self.plan.perspective:
            return self.plan.view_local
        pi = self._p_index(sel)
        return self.plan.view_local.reshape(-1, 3).take(pi, axis=0).T

    def depth(self, sel):
        pi = self._p_index(sel)
        plan = self.plan
        sc = plan.depth_scale if np.isscalar(plan.depth_scale) else plan.depth_scale.reshape(-1).take(pi)
        return plan.depth_base.reshape(-1).take(pi) + np.float32(self._c) * sc


# ----------------------------------------------------------------------------- the engine
def _tile_reduce(x, t, fn):
    """Reduce (NA, NB) over t x t tiles -> (NA/t, NB/t); rows first (long contiguous runs), then the short axis."""
    na, nb = x.shape[:2]
    rows = fn(x.reshape(na // t, t, nb), axis=1)
    return fn(rows.reshape(na // t, nb // t, t), axis=2)


def _brick_index(coord, lo, hi, B: int, n: int) -> np.ndarray:
    """Brick index (0..n - 1) of continuous index coordinates, clamped to the region [lo, hi] first."""
    return np.clip(np.floor(np.clip(coord, lo, hi) / B), 0, n - 1).astype(np.intp)


def _tile_count(mask, t):
    """True values of a bool (NA, NB) image per t x t tile -> (NA/t, NB/t) integers."""
    na, nb = mask.shape[:2]
    dt = np.uint8 if t * t < 256 else np.int32
    rows = np.add.reduce(mask.reshape(na // t, t, nb), axis=1, dtype=dt)
    return np.add.reduce(rows.reshape(na // t, nb // t, t), axis=2, dtype=dt)


def _tile_brick_ranges(plan, m0: int, m1: int, needs_prev: bool, B: int):
    """The bricks the tiles of the planes m0..m1 - 1 (and m0 - 1 for ``needs_prev``) can reach:
    ``(Pa, Pb, (bu_lo, bu_hi, bv_lo, bv_hi), (bp_a, bp_b))``, the first and last planes' positions,
    per tile row / column the inclusive brick index ranges along u and v, and along p."""
    T = plan.tile
    lo, hi = plan.lo_uvp, plan.hi_uvp
    nbu, nbv, n_bp = (int(math.ceil(n / B)) for n in plan.n_uvp)
    a_tile0 = np.arange(plan.NA // T) * T
    b_tile0 = np.arange(plan.NB // T) * T
    Pa = float(plan.P_of(m0 - 1 if needs_prev else m0))
    Pb = float(plan.P_of(m1 - 1))
    maps = [plan.plane_map(Pa), plan.plane_map(Pb)]
    u_lo = np.min([mp[0] + mp[1] * a_tile0 for mp in maps], axis=0)
    u_hi = np.max([mp[0] + mp[1] * (a_tile0 + T - 1) for mp in maps], axis=0)
    v_lo = np.min([mp[2] + mp[3] * b_tile0 for mp in maps], axis=0)
    v_hi = np.max([mp[2] + mp[3] * (b_tile0 + T - 1) for mp in maps], axis=0)
    uv = (_brick_index(u_lo, lo[0], hi[0], B, nbu), _brick_index(u_hi, lo[0], hi[0], B, nbu),
          _brick_index(v_lo, lo[1], hi[1], B, nbv), _brick_index(v_hi, lo[1], hi[1], B, nbv))
    bp_a = int(np.clip(math.floor(min(max(min(Pa, Pb), lo[2]), hi[2]) / B), 0, n_bp - 1))
    bp_b = int(np.clip(math.floor(min(max(max(Pa, Pb), lo[2]), hi[2]) / B), 0, n_bp - 1))
    for arr in uv:
        arr.flags.writeable = False  # kept with the view (geometry only)
    return Pa, Pb, uv, (bp_a, bp_b)


def _range_max(S2, lo_u, hi_u, lo_v, hi_v):
    """max of S2[bu, bv] over bu in [lo_u[i], hi_u[i]], bv in [lo_v[j], hi_v[j]] -> (len(lo_u), len(lo_v))."""
    ku = int((hi_u - lo_u).max()) + 1 if lo_u.size else 1
    kv = int((hi_v - lo_v).max()) + 1 if lo_v.size else 1
    M1 = S2[lo_u]
    for k in range(1, ku):
        M1 = np.maximum(M1, S2[np.minimum(lo_u + k, hi_u)])
    M2 = M1[:, lo_v]
    for k in range(1, kv):
        M2 = np.maximum(M2, M1[:, np.minimum(lo_v + k, hi_v)])
    return M2


def _mixed_tiles_needed(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes=None):
    """For tiles with some terminated rays: does any *live* ray of the tile meet a non-empty brick?

    ``planes`` = (m0, m1): count only rays that sample some plane m0 <= m < m1.  Only the live
    rays of the mixed tiles are looked at.  A ray's bricks span a range along u set by its row and
    one along v set by its column, so the maxima over the u ranges are taken once per row of the
    intermediate image (a few passes over a (rows, bricks along v) array) and each live ray then
    looks up its v range in its row's maxima (chest CT, CT-Bone shaded: 0.5 instead of 0.7 ms
    per slab, the brick maxima gathered per ray and brick pair before).
    """
    NB = plan.NB
    tiles = np.flatnonzero(mixed.reshape(-1))
    pix_t = tile_pix[tiles]  # (n, T*T)
    live = alive.reshape(-1)[pix_t]
    if planes is not None:
        m0, m1 = planes
        live &= np.minimum(plan.me.reshape(-1)[pix_t], m1) > np.maximum(plan.mf.reshape(-1)[pix_t], m0)
    owner = np.nonzero(live)[0]  # the tile (row of pix_t) of every live ray
    pix = pix_t[live]
    if pix.size == 0:
        return np.zeros(mixed.shape, bool)
    a = pix // NB
    b = pix - a * NB
    lo, hi = plan.lo_uvp, plan.hi_uvp
    maps = [plan.plane_map(Pa), plan.plane_map(Pb)]
    # brick ranges are separable: per intermediate row along u, per column along v
    ar = np.arange(plan.NA, dtype=np.float64)
    br = np.arange(NB, dtype=np.float64)
    ua = [mp[0] + mp[1] * ar for mp in maps]
    vb = [mp[2] + mp[3] * br for mp in maps]
    bu0 = _brick_index(np.minimum(*ua), lo[0], hi[0], B, nbu)
    bu1 = _brick_index(np.maximum(*ua), lo[0], hi[0], B, nbu)
    row_max = S2[bu0]  # (NA, nbv): per row, the brick maxima over its u range
    for du in range(1, int((bu1 - bu0).max()) + 1):
        np.maximum(row_max, S2[np.minimum(bu0 + du, bu1)], out=row_max)
    bv0 = _brick_index(np.minimum(*vb), lo[1], hi[1], B, nbv)[b]
    bv1 = _brick_index(np.maximum(*vb), lo[1], hi[1], B, nbv)[b]
    flat = row_max.reshape(-1)
    at = a * row_max.shape[1]
    val = flat.take(at + bv0)
    for dv in range(1, int((bv1 - bv0).max()) + 1):
        np.maximum(val, flat.take(at + np.minimum(bv0 + dv, bv1)), out=val)
    need = np.zeros(tiles.size, bool)
    need[owner[val > 0.5]] = True
    out = np.zeros(mixed.shape, bool)
    out.reshape(-1)[tiles] = need
    return out


def _aligned_reduction(plan: ShearWarpPlan, vox, mode, nearest: bool):
    """Axis-aligned parallel views through voxel centres: reduce voxel slabs directly."""
    if plan.perspective or plan.need_mask or plan.region.planes.shape[0]:
        return False
    if not isinstance(mode, (MIP, MinIP, XRay, Average)):
        return False
    if abs(plan.d_uvp[0]) > 1e-12 or abs(plan.d_uvp[1]) > 1e-12 or plan.hu != 1.0 or plan.hv != 1.0:
        return False
    if isinstance(mode, (XRay, Average)):
        if abs(plan.dp - 1.0) > 1e-9:
            return False
    elif plan.dp > 1.0 + 1e-9:
        return False
    # planes sit on slice centres?  (region box must start on a voxel edge)
    if abs((plan.p_front + plan.sigma * plan.off * plan.dp) - round(plan.p_front + plan.sigma * plan.off * plan.dp)) > 1e-6 \
            and isinstance(mode, (XRay, Average)):
        return False
    return True


def _run_aligned(plan, vox, mode, st, stats, threads: int = 1):
    lo, hi = plan.lo_uvp, plan.hi_uvp
    n = plan.n_uvp
    # voxel centres inside the region
    k0 = max(0, int(math.ceil(lo[2] - 1e-9)))
    k1 = min(n[2] - 1, int(math.floor(hi[2] + 1e-9)))
    u0 = max(0, int(math.ceil(lo[0] - 1e-9)))
    u1 = min(n[0] - 1, int(math.floor(hi[0] + 1e-9)))
    v0 = max(0, int(math.ceil(lo[1] - 1e-9)))
    v1 = min(n[1] - 1, int(math.floor(hi[1] + 1e-9)))
    if k1 < k0 or u1 < u0 or v1 < v0:
        return
    a0 = int(round(u0 - plan.U0))
    b0 = int(round(v0 - plan.V0))
    p, u, v = plan.p, plan.u, plan.v
    sl = [slice(None)] * 3
    sl[p] = slice(k0, k1 + 1)
    sl[u] = slice(u0, u1 + 1)
    sl[v] = slice(v0, v1 + 1)
    sub = vox[tuple(sl)]
    nvox = sub.size
    region_len = (hi[2] - lo[2]) / plan.dp * plan.delta  # mm along the ray
    if isinstance(mode, (MIP, MinIP)):
        red = np.min if isinstance(mode, MinIP) else np.max
        # chunk along an in-plane axis so no temporary is large
        out = np.empty((u1 - u0 + 1, v1 - v0 + 1), np.float32)
        chunk = max(1, (8 << 20) // max(1, sub.shape[v] * sub.shape[p] * sub.itemsize))

        def one(c):
            sl2 = [slice(None)] * 3
            sl2[u] = slice(c, c + chunk)
            part = red(sub[tuple(sl2)], axis=p)
            if u > v:  # reduced array axes are (v, u)
                part = part.T
            out[c:c + part.shape[0]] = part

        starts = list(range(0, u1 - u0 + 1, chunk))
        if threads > 1 and len(starts) > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=threads) as pool:
                list(pool.map(one, starts))
        else:
            for c in starts:
                one(c)
        st["acc"][a0:a0 + out.shape[0], b0:b0 + out.shape[1]] = out
    else:
        acc = np.zeros((u1 - u0 + 1, v1 - v0 + 1), np.float32)
        step = 16
        for kk in range(k0, k1 + 1, step):
            sl2 = list(sl)
            sl2[p] = slice(kk, min(kk + step, k1 + 1))
            blk = np.moveaxis(vox[tuple(sl2)], [u, v, p], [0, 1, 2]).astype(np.float32)
            if isinstance(mode, XRay):
                blk = mode.mu(blk)
            acc += blk.sum(axis=2)
        acc *= np.float32(plan.delta)
        key = "acc" if isinstance(mode, XRay) else "sum"
        st[key][a0:a0 + acc.shape[0], b0:b0 + acc.shape[1]] = acc
        st["len"][a0:a0 + acc.shape[0], b0:b0 + acc.shape[1]] = np.float32(region_len)
    stats["samples"] += int(nvox)
    stats["samples_brute_force"] += int(nvox)
    stats["aligned_reduction"] = True


class _Warp:
    """Bilinear lookup of intermediate images at the final pixels' (a, b), indices computed once."""

    def __init__(self, na, nb, a, b):
        self.na, self.nb = na, nb
        self.shape = a.shape
        # One sparse product: each final pixel a row holding the bilinear weights of its
        # (up to) four intermediate pixels.  Beyond the image's edge, within one pixel, a neighbour
        # reads the fill value: its weight goes to ``pad_weight`` (times the fill, added after the
        # product), and pixels outside are the fill.  Against the four 16-byte gathers and lerps
        # of every final pixel it replaces, for the chest CT's 512^2 oblique RGBA: 1.9 instead of
        # 7.7 ms warm, 4-6 instead of 15-24 ms inside a render (after the workers, on the wall
        # time); 1.1 instead of 1.9 ms for a scalar image; and less memory for the view cache
        # (int32 columns and float32 weights of the neighbours that exist only).  Axis-aligned views
        # take it too: their two 1D lerps (gathers of columns, then of rows, each weighted through a
        # broadcast over the 4 channels) took 10.5 ms against 2.1 ms for a 528^2 RGBA image (a
        # scalar image 1.3 against 1.4 ms); the images differ by float32 rounding (2e-7).
        # (NaN compares false, so non-finite positions fall outside as well)
        inside = ((a >= -1) & (a <= na) & (b >= -1) & (b <= nb)).reshape(-1)
        a = np.where(inside, a.reshape(-1), 0.0)
        b = np.where(inside, b.reshape(-1), 0.0)
        a0 = np.floor(a)
        b0 = np.floor(b)
        fa = a - a0
        fb = b - b0
        ia0 = a0.astype(np.int64)
        ib0 = b0.astype(np.int64)
        cols = np.empty((a.size, 4), np.int64)
        wts = np.empty((a.size, 4), np.float64)
        ok = np.empty((a.size, 4), bool)
        pad_weight = np.zeros(a.size, np.float64)
        for n, (da, db, w) in enumerate(((0, 0, (1 - fa) * (1 - fb)), (0, 1, (1 - fa) * fb),
                                        (1, 0, fa * (1 - fb)), (1, 1, fa * fb))):
            ia, ib = ia0 + da, ib0 + db
            in_img = (ia >= 0) & (ia < na) & (ib >= 0) & (ib < nb)
            ok[:, n] = inside & in_img & (w > 0)
            pad_weight += np.where(inside & ~in_img, w, 0.0)
            cols[:, n] = ia * nb + ib
            wts[:, n] = w
        self.indptr = np.concatenate([[0], np.cumsum(np.count_nonzero(ok, axis=1))]).astype(np.int32)
        self.indices = cols[ok].astype(np.int32)
        self.weights = wts[ok].astype(np.float32)
        self.pad_weight = pad_weight.astype(np.float32)
        self.inside = inside

    def __call__(self, img, fill):
        na, nb = self.na, self.nb
        tail = img.shape[2:]
        fill = np.float32(fill)
        src = np.asarray(img, dtype=np.float32).reshape(na * nb, -1)
        out = _csr_times(self.indptr, self.indices, self.weights, na * nb, src)
        if fill != 0:
            out += (self.pad_weight * fill)[:, None]
            out[~self.inside] = fill
        return out.reshape(self.shape + tail)


def shear_warp(volume, camera, mode: Mode, *, step_mm: float, region: ClipRegion, interpolation: str = "linear",
               skipping: bool = True, bricks=None, beta: int | None = None, importance=None, labels=None,
               focus_labels=None, intermediate_scale: float | None = None, dense_fraction: float | None = None,
               threads: int = 1, processes: int | None = 1, band_split: int = 1, progress=None):
    """Render in slice order.  Returns ``(out, stats)`` like :func:`~.raycast.raycast`.

    Parameters
    ----------
    beta : max step multiplier of beta-acceleration (power of two), None: off
    importance : an object with ``focus_bricks(bricks) -> bool array`` and ``context_level`` (int), or None
    dense_fraction : composite densely when at least this share of the active tiles' bounding box is
        active (None: decide by an operation-count model of the mode)
    threads : split the intermediate image into this many row bands rendered concurrently (numpy
        releases the GIL inside its array loops)
    processes : render with this many forked processes instead (see :mod:`.parallel`; overrides
        ``threads``; None: :func:`.parallel.choose_processes` decides): they take slabs from a shared
        queue in order-free modes (:func:`_run_depth_split`), runs of consecutive slabs in
        compositing where that pays (:func:`_depth_runs_pay`, :func:`_run_depth_chunks`), one row
        band each otherwise
    """
    t_start = time.perf_counter()
    nearest = interpolation == "nearest"
    plan = view_plan(volume, camera, region, step_mm, plane_offset=mode.plane_offset,
                     intermediate_scale=intermediate_scale)
    vox = volume.voxels
    NA, NB, T = plan.NA, plan.NB, plan.tile
    NTa, NTb = NA // T, NB // T
    st = mode.init_state((NA, NB))
    stats = {"samples": 0, "samples_skipped": 0, "samples_terminated": 0, "samples_coarsened": 0,
             "rays_terminated_early": 0, "samples_brute_force": 0, "samples_interpolated": 0,
             "rays": int(np.count_nonzero(plan.me > 0)), "slabs": 0, "slabs_skipped": 0, "dense_slabs": 0,
             "compact_slabs": 0, "samples_compact": 0}
    stats.update(plan.describe())
    if _aligned_reduction(plan, vox, mode, nearest) and labels is None and importance is None:
        _run_aligned(plan, vox, mode, st, stats, threads=threads)
        stats["processes"] = 1
    else:
        kw = dict(interpolation=interpolation, skipping=skipping, bricks=bricks, beta=beta, importance=importance,
                  labels=labels, focus_labels=focus_labels, dense_fraction=dense_fraction)
        if mode.value_source == "scalar":
            # the kept slab-order copy, asked for here so that forked workers find it made
            slab_order_volume(vox, plan.p, (plan.u, plan.v))
        processes = parallel.choose_processes(processes, plan.brute_force_samples)
        if processes > 1 and getattr(mode, "order_free", False) and plan.m_hi > plan.m_lo:
            _run_depth_split(plan, volume, mode, st, stats, kw, progress=progress, processes=processes)
            stats["threads"] = 1
        elif (processes > 1 and mode.depth_ordered and not beta and plan.m_hi > plan.m_lo
              and _depth_runs_pay(plan, mode, bricks)):
            _run_depth_chunks(plan, volume, mode, st, stats, kw, progress=progress, processes=processes)
            stats["threads"] = 1
        else:
            n_bands = processes if processes > 1 else threads * band_split
            balance = _BandBalance(plan, mode, kw, n_bands)
            bands = balance.bands()
            if len(bands) == 1:
                _run_slabs(plan, volume, mode, st, stats, progress=progress, **kw)
            else:
                _run_bands(plan, volume, mode, st, stats, bands, kw, progress=progress,
                           processes=processes > 1, threads=threads, balance=balance)
            stats["threads"] = 1 if processes > 1 else len(bands)
        stats.setdefault("processes", 1)  # _run_bands records how many processes really rendered
    res = mode.finish(st)
    warp = plan.warp()
    out = {}
    for key, arr in res.items():
        if key == "image" and isinstance(mode, (MIP, MinIP, Average)):
            fill = np.float32(mode.background)
        elif key == "depth_mm":
            arr = np.where(np.isfinite(arr), arr, np.float32(0.0))
            fill = np.float32(0.0)
        else:
            fill = np.float32(0.0)
        out[key] = warp(np.asarray(arr, dtype=np.float32), fill)
    if "depth_mm" in out and "coverage" in out:
        out["depth_mm"] = np.where(out["coverage"] > 0.5, out["depth_mm"], np.inf).astype(np.float32)
    if "transmission" in out:
        out["transmission"] = np.exp(-out["image"].astype(np.float64)).astype(np.float32)
    if importance is not None and "focus_mask_int" in stats:
        out["focus_mask"] = warp(stats.pop("focus_mask_int").astype(np.float32), np.float32(0))
    stats["seconds"] = time.perf_counter() - t_start
    stats["engine"] = "shearwarp"
    stats["step_mm"] = float(plan.step_mm) if plan.step_mm is not None else float(step_mm)
    return out, stats


_BAND_STATS = ("samples", "samples_skipped", "samples_terminated", "rays_terminated_early", "samples_brute_force",
               "samples_interpolated", "slabs", "slabs_skipped", "dense_slabs", "compact_slabs", "samples_compact")


def _run_bands(plan, volume, mode, st, stats, bands, kw, *, progress, processes: bool, threads: int,
               balance: "_BandBalance | None" = None):
    """Render row bands of the intermediate image concurrently: threads, or forked processes.

    ``st`` is the mode's initial state.  Each band carries one halo tile on each inner side (no
    samples, resampling margins only).  Thread bands write straight into ``st``; a process band
    starts from ``mode.init_state`` of its rows and writes its own rows into shared buffers, which
    are copied into ``st`` after every band is done (the first band runs in this process).  Each
    band's work goes to ``balance`` (:class:`_BandBalance`), which cuts the next render's bands.
    """
    T_ = plan.tile
    jobs = []
    for n, (a_lo, a_hi) in enumerate(bands):
        h_lo = T_ if a_lo > 0 else 0
        h_hi = T_ if a_hi < plan.NA else 0
        sub_plan = plan.band_plan(a_lo, a_hi, h_lo, h_hi)
        out = None
        if processes and n > 0:
            out = {k: parallel.shared_empty((a_hi - a_lo,) + v.shape[1:], v.dtype) for k, v in st.items()}
        jobs.append(dict(plan=sub_plan, rows=(a_lo, a_hi), halo=(h_lo, h_hi), out=out))

    def rows_of_st(job):
        """The band's rows of ``st`` with its halos (a view: the band writes straight into ``st``)."""
        (a_lo, a_hi), (h_lo, h_hi) = job["rows"], job["halo"]
        return {k: v[a_lo - h_lo:a_hi + h_hi] for k, v in st.items()}

    if processes:
        tasks = []
        for n, job in enumerate(jobs):
            if n == 0:  # here, straight into the rows of st
                tasks.append((_band_task, (job["plan"], volume, mode, rows_of_st(job), None, 0, kw, progress)))
            else:
                tasks.append((_band_task, (job["plan"], volume, mode, None, job["out"], job["halo"][0], kw, None)))
        info = {}
        results = parallel.run_tasks(tasks, info=info, **_worker_context(volume))
        _note_workers(stats, info)
        for job, res in zip(jobs, results):
            job["stats"] = res
            if job["out"] is not None:
                a_lo, a_hi = job["rows"]
                for k, arr in job["out"].items():
                    st[k][a_lo:a_hi] = arr
    else:
        from concurrent.futures import ThreadPoolExecutor

        def call(n, job):
            return _band_task(job["plan"], volume, mode, rows_of_st(job), None, 0, kw, progress if n == 0 else None)

        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            futs = [pool.submit(call, n, j) for n, j in enumerate(jobs)]
            for job, fut in zip(jobs, futs):
                job["stats"] = fut.result()
    stats["bands"] = [list(job["rows"]) for job in jobs]
    if balance is not None:
        balance.measured([job["rows"] for job in jobs],
                         [_band_job_work(job["stats"]) for job in jobs])
    parts = []
    for job in jobs:
        a_lo, a_hi = job["rows"]
        h_lo, h_hi = job["halo"]
        parts.append((job["stats"], (a_lo - h_lo, a_hi + h_hi)))
    _merge_worker_stats(stats, parts, (plan.NA, plan.NB))


def _band_task(plan, volume, mode, st, out, halo: int, kw, progress=None):
    """One row band of :func:`_run_bands` (here, in a forked child or in a kept worker): composite its
    slabs into ``st`` (the band's rows with their halos; None: a fresh ``mode.init_state``, which is
    what a band's rows of a fresh state hold) and copy its own rows, below ``halo`` halo rows, into
    the shared buffers ``out`` (None: leave them in ``st``).  Returns the band's counters."""
    sub_stats = {k: 0 for k in _BAND_STATS}
    if st is None:
        st = mode.init_state((plan.NA, plan.NB))
    _run_slabs(plan, volume, mode, st, sub_stats, progress=progress, **kw)
    if out is not None:
        for k, arr in out.items():
            arr[...] = st[k][halo:halo + arr.shape[0]]
    return sub_stats


def _worker_context(volume) -> dict:
    """What kept workers must hold as it is now to render for ``volume`` (see :func:`.parallel.run_tasks`):
    the volume object, its geometry and its voxels array, and the sum of a sparse lattice of its
    voxels (about 4 k of them, some microseconds), which changes where the voxels were changed in
    place as a whole (a small edit in place can still slip through: assign a new array instead)."""
    vox = volume.voxels
    step = [max(1, int(round(n / 16))) for n in vox.shape]
    lattice = float(np.sum(vox[::step[0], ::step[1], ::step[2]], dtype=np.float64))
    key = (tuple(volume.spacing_mm), np.asarray(volume.origin_mm, np.float64).tobytes(),
           np.asarray(volume.direction, np.float64).tobytes(), lattice)
    return dict(context=volume, context_key=key, context_arrays=(vox,))


def _note_workers(stats, info) -> None:
    """Record in ``stats`` how the workers of a split ran: ``processes`` (including this one),
    ``kept_workers`` (of them, kept from an earlier render or forked to be kept),
    ``worker_cpu_seconds`` (the CPU time the other processes spent on their tasks) and, where the
    tasks could not go to kept workers, ``workers_not_kept`` (why)."""
    stats["processes"] = 1 + info["forked"]
    stats["kept_workers"] = int(info.get("kept", 0))
    stats["worker_cpu_seconds"] = stats.get("worker_cpu_seconds", 0.0) + float(info.get("worker_cpu_s", 0.0))
    if "not_portable" in info:
        stats["workers_not_kept"] = info["not_portable"]


def _merge_worker_stats(stats, parts, shape) -> None:
    """Add the workers' counters into ``stats`` and OR their importance focus masks.

    ``parts``: (worker stats, rows) pairs, rows = (lo, hi) of the image the worker's mask covers, or
    None for a mask of the whole (``shape``) image.
    """
    fm = None
    for sub, rows in parts:
        for k, val in sub.items():
            if k == "focus_mask_int":
                if fm is None:
                    fm = np.zeros(shape, bool)
                if rows is None:
                    fm |= val
                else:
                    fm[rows[0]:rows[1]] |= val
            elif isinstance(val, (int, np.integer)):
                stats[k] = stats.get(k, 0) + int(val)
    if fm is not None:
        stats["focus_mask_int"] = fm
    stats["samples_coarsened"] = max(0, stats["samples_brute_force"] - stats["samples"]
                                     - stats["samples_skipped"] - stats["samples_terminated"])


def _split_setup(plan, mode, stats, kw):
    """What the parent of a slab split needs before forking: (brick, ms, starts, ends, brick scores
    in (u, v, p) order); it also counts the brute-force samples once (the workers do not)."""
    bricks = kw.get("bricks")
    brick = bricks.brick if bricks is not None else 8
    ms, starts, ends = _slab_ranges(plan, mode, brick)
    S_uvp = _brick_scores_uvp(plan, mode, bricks, kw.get("skipping"))
    stats["samples_brute_force"] += plan.brute_force_samples
    return brick, ms, starts, ends, S_uvp


def _run_depth_split(plan, volume, mode, st, stats, kw, *, progress, processes: int):
    """Order-free modes (MIP, MinIP, X-ray, average): forked workers take whole slabs from a shared queue.

    Each worker keeps its own partial state over the whole intermediate image and the partial
    states are combined at the end (``mode.combine``: maximum, minimum or sums).  Unlike row bands, no plane is
    resampled by two workers, so the per-plane work is not repeated, and a worker that runs faster
    (the two cores of a shared machine often do not run alike) simply takes more slabs.  Skipping
    stays exact: a worker skips a brick only when its own partial maximum already reaches the
    brick's largest value, and the combined maximum is at least that.
    """
    brick, ms, starts, ends, S_uvp = _split_setup(plan, mode, stats, kw)
    order = _slab_order(plan, mode, S_uvp, ms, starts, ends, brick)
    # every worker's state is shared, so that each can skip by the others' partial maxima as well
    states, _ = _shared_states(st, processes)
    with parallel.WorkQueue(order) as queue:
        info = {}
        tasks = [(_split_task, (plan, volume, mode, states, n, queue, kw, progress if n == 0 else None))
                 for n in range(processes)]
        results = parallel.run_tasks(tasks, info=info, **_worker_context(volume))
    _note_workers(stats, info)
    for k in st:  # the first worker's state becomes the render's (no copy)
        st[k] = states[0][k]
    for w_st in states[1:]:
        mode.combine(st, w_st)
    _merge_worker_stats(stats, [(res, None) for res in results], (plan.NA, plan.NB))


def _shared_states(st, n: int, *, extra=()):
    """``(states, extras)``: ``n`` copies of the mode state ``st`` and, beside them, zeroed arrays of
    the ``(shape, dtype)`` pairs ``extra``, all in one memory file (:func:`.parallel.shared_empties`).
    Fresh pages read as zeros and take no memory until written, so ``st`` is copied only where it is
    not all zeros."""
    keys = list(st)
    flat = iter(parallel.shared_empties([(st[k].shape, st[k].dtype) for _ in range(n) for k in keys] + list(extra)))
    states = [{k: next(flat) for k in keys} for _ in range(n)]
    for k in keys:
        if np.any(st[k]):
            for s_k in states:
                s_k[k][...] = st[k]
    return states, list(flat)


def _split_task(plan, volume, mode, states, n: int, queue, kw, progress=None):
    """Worker ``n`` of :func:`_run_depth_split`: the slabs it takes from ``queue`` into ``states[n]``,
    skipping by the other workers' partial states as well.  Returns its counters."""
    sub_stats = {k: 0 for k in _BAND_STATS}
    peers = [w_st for i, w_st in enumerate(states) if i != n]
    _run_slabs(plan, volume, mode, states[n], sub_stats, progress=progress, slab_ids=queue,
               count_brute_force=False, peer_states=peers, **kw)
    return sub_stats


def _depth_chunks(plan, S_uvp, ms, starts, ends, brick: int, n_chunks: int) -> list:
    """Runs of consecutive slabs (front to back) with about equal work each, at most ``n_chunks``.

    A slab's work is estimated as its samples times the share of its brick layers that the mode
    does not skip (no pass over the rays beyond the per-slab tile counts; termination is unknown
    here, and work stealing evens out what the estimate misses).
    """
    n = int(starts.size)
    bounds = np.concatenate([ms[starts], [int(ms[ends[-1] - 1]) + 1]])
    samples = _slab_counts(plan, bounds).reshape(n, -1).sum(axis=1).astype(np.float64)
    if S_uvp is not None:
        samples *= _slab_layer_means(plan, S_uvp, ms, starts, ends, brick, above=0.5)
    n_chunks = max(1, min(int(n_chunks), n))
    total = float(samples.sum())
    if total <= 0 or n_chunks == 1:
        return [list(range(n))]
    cum = np.cumsum(samples)
    cuts = [0]
    for k in range(1, n_chunks):
        c = int(np.searchsorted(cum, total * k / n_chunks, side="left")) + 1
        if cuts[-1] < c < n:
            cuts.append(c)
    cuts.append(n)
    return [list(range(cuts[i], cuts[i + 1])) for i in range(len(cuts) - 1)]


#: depth runs instead of row bands while at most this share of the bricks that matter lies behind
#: an opacity lower bound that stops the rays (the runs behind cannot know where the rays in front
#: stop: with CT-Colon-Wall, 0.7-0.9 of them, they measured 1.13-1.25x the time of row bands;
#: with CT-Bone, 0.00-0.12, 0.87-0.97x shaded).  Since a shaded plane costs less (span numbering,
#: batches of planes): CT-Bone 0.93x on the chest CT (share 0.00), 1.05x on the phantom (0.04), but
#: CT-Coronary-Arteries on the phantom (0.24) 1.12x and CT-Muscle on the chest CT (0.19) 1.51-1.67x
DEPTH_RUNS_MAX_OCCLUDED = 0.1
#: ... and without gradients, where row bands repeat less (no halo samples): with kept workers, depth
#: runs measured 0.78-1.00x the time of row bands for CT-Bone on the chest CT (share 0.00), 0.95-1.04x on
#: the phantom (0.04), 0.90x for CT-Lung (0.00), 1.02x for CT-AAA (0.00), but 1.16x for CT-Muscle (0.19)
DEPTH_RUNS_MAX_OCCLUDED_UNSHADED = 0.05


def _depth_runs_pay(plan, mode, bricks) -> bool:
    """Depth runs or row bands for a depth-ordered mode.

    Row bands repeat the per-plane work and resample a halo tile of rows on each inner side, which
    costs most where gradients are taken (shading, gradient modulation, contours): there depth runs
    measured 0.87-0.97x the time of row bands with CT-Bone (0.93x once shaded planes were batched).
    Unshaded, the halos carry no samples,
    but each band still pays the per-plane set-up (about 60 ms of a one-process chest CT render):
    with kept workers depth runs measured 0.78-1.04x for CT-Bone.  And depth runs lose where the
    rays stop early (see :data:`DEPTH_RUNS_MAX_OCCLUDED` and :data:`DEPTH_RUNS_MAX_OCCLUDED_UNSHADED`).
    """
    if bricks is None:
        return mode.needs_gradient and mode.termination is None
    limit = DEPTH_RUNS_MAX_OCCLUDED if mode.needs_gradient else DEPTH_RUNS_MAX_OCCLUDED_UNSHADED
    return _occluded_share(plan, mode, bricks) <= limit


def _occluded_share(plan, mode, bricks) -> float:
    """``mode.occluded_share`` along the view's principal axis, remembered with the brick grid.

    The grid is kept per voxel array and every render makes its classifier afresh, so the share is
    found again by the tables' content (5.6 ms of a two-process shaded chest CT render before its
    workers start).
    """
    axis = plan.perm[2]
    brick_mm = bricks.brick * float(np.linalg.norm(plan.A[:, axis]))
    fingerprint = getattr(getattr(mode, "cls", None), "fingerprint", None)
    if fingerprint is None:
        return mode.occluded_share(bricks, axis, plan.sigma, brick_mm)
    key = (fingerprint, mode.termination, axis, plan.sigma > 0, round(brick_mm, 9))
    return _kept_with_grid(bricks, "_occluded_shares", key,
                           lambda: mode.occluded_share(bricks, axis, plan.sigma, brick_mm))


def _kept_with_grid(bricks, name: str, key, make):
    """``make()``, kept with the brick grid ``bricks`` under ``name`` and ``key`` (content, not
    identity: what depends on a transfer function is found again by its tables), at most 33 entries
    a name.  Two threads at once may make it twice: the same value."""
    known = bricks.__dict__.setdefault(name, {})
    hit = known.get(key)
    if hit is None:
        hit = make()
        if len(known) > 32:
            known.clear()
        known[key] = hit
    return hit


def _run_depth_chunks(plan, volume, mode, st, stats, kw, *, progress, processes: int):
    """Depth-ordered modes (composite DVR): forked workers composite runs of consecutive slabs.

    The slabs are cut front to back into one run per worker, of about equal estimated work; a
    worker whose run is done takes the back part (the larger half) of the largest run left
    (:class:`.parallel.StealingRanges`), so misjudged work and unequal cores even out.  Each run
    composites into its own shared partial state, and the states are merged front to back at the
    end (``mode.merge_behind``: the *over* operator of premultiplied RGBA, which is associative).
    A run's rays stop by the opacity of the runs in front as well, read from their shared states
    before every :data:`FRONT_READ_EVERY_SLABS` slabs (they only gain opacity, so a stale read costs
    samples, never stops a ray too early).  Unlike row bands, no plane is resampled twice and no
    per-plane work is repeated.
    Compared with one process a ray may take samples behind the point where one process stops it,
    so the images differ by less than the early-termination bound ``1 - termination`` (and the
    importance focus mask, which marks the rays that sampled the focus, may hold such rays too).
    """
    brick, ms, starts, ends, S_uvp = _split_setup(plan, mode, stats, kw)
    runs = _depth_chunks(plan, S_uvp, ms, starts, ends, brick, processes)
    n_slabs = int(starts.size)
    max_runs = len(runs) + processes * max(1, int(math.ceil(math.log2(n_slabs + 1))))
    # every run's state, and every worker's ray mask (all False to start with)
    states, dead = _shared_states(st, max_runs, extra=[((plan.NA, plan.NB), np.bool_)] * processes)
    with parallel.StealingRanges([(r[0], r[-1] + 1) for r in runs], max_ranges=max_runs) as ranges:
        info = {}
        tasks = [(_chunks_task, (plan, volume, mode, n, len(runs), ranges, states, dead[n], kw,
                                 progress if n == 0 else None))
                 for n in range(processes)]
        results = parallel.run_tasks(tasks, info=info, **_worker_context(volume))
        order = sorted(range(ranges.n_ranges), key=ranges.start)
    _note_workers(stats, info)
    stats["depth_runs"] = len(order)
    for k in st:  # the front run's state becomes the render's (no copy: 1.7 ms of the chest CT's RGBA)
        st[k] = states[order[0]][k]
    for r in order[1:]:
        mode.merge_behind(st, states[r], consume=True)  # the runs' states are dropped right after
    _merge_worker_stats(stats, [(res, None) for res in results], (plan.NA, plan.NB))
    stats["rays_terminated_early"] += int(np.count_nonzero(np.logical_or.reduce(dead)))


def _chunk_runs(ranges, states, n_runs: int, n: int):
    """The runs worker ``n`` of :func:`_run_depth_chunks` composites, as ``(state, slab ids, front
    states)``: its own run first (where there is one for it), then whatever it steals."""

    def slabs_of(r):
        while True:
            si = ranges.take(r)
            if si is None:
                return
            yield si

    r = n if n < n_runs else ranges.steal()
    while r is not None:
        start = ranges.start(r)
        fronts = [states[q] for q in range(ranges.n_ranges) if q != r and ranges.start(q) < start]
        yield states[r], slabs_of(r), fronts
        r = ranges.steal()


def _chunks_task(plan, volume, mode, n: int, n_runs: int, ranges, states, dead, kw, progress=None):
    """Worker ``n`` of :func:`_run_depth_chunks`: its runs of slabs, each into its own state; the rays
    it finds stopped go into ``dead``.  Returns its counters."""
    sub_stats = {k: 0 for k in _BAND_STATS}
    _run_slabs(plan, volume, mode, None, sub_stats, progress=progress, chunks=_chunk_runs(ranges, states, n_runs, n),
               count_brute_force=False, dead_rays=dead, **kw)
    return sub_stats


def _band_work(plan) -> np.ndarray:
    """Samples of every ray between its first and last plane, per row of tiles of the intermediate image."""
    T = plan.tile
    return plan.view_memo("band_work", lambda: np.maximum(plan.me - plan.mf, 0).astype(np.float64)
                          .reshape(plan.NA // T, T, plan.NB).sum(axis=(1, 2)))


def _bands(plan, threads: int, *, rates=None):
    """Row bands of the intermediate image with about equal work each: the samples of their rays
    (no skipping, no termination), times ``rates`` (per row of tiles, from :class:`_BandBalance`)."""
    threads = max(1, int(threads))
    T = plan.tile
    nta = plan.NA // T
    if threads == 1 or nta < 2 * threads:
        return [(0, plan.NA)]
    work = _band_work(plan)
    if rates is not None:
        work = work * rates
    total = work.sum()
    if total <= 0:
        return [(0, plan.NA)]
    cum = np.cumsum(work)
    cuts = [0]
    for k in range(1, threads):
        target = total * k / threads
        c = int(np.searchsorted(cum, target))  # the row of tiles where the work crosses the target
        # cut after that row or before it, whichever lies nearer the target
        if c < nta and cum[c] - target <= target - (cum[c - 1] if c > 0 else 0.0):
            c += 1
        c = min(max(c, cuts[-1] + 1), nta - (threads - k))
        cuts.append(c)
    cuts.append(nta)
    return [(cuts[i] * T, cuts[i + 1] * T) for i in range(threads) if cuts[i + 1] > cuts[i]]


def _band_job_work(stats) -> float:
    """The work a band did, counted (:class:`_BandBalance`): samples composited and resampled, and
    those composited in compact slabs once more (gathered and scattered by ray groups)."""
    return float(stats["samples"] + stats["samples_interpolated"] + stats["samples_compact"])


#: row bands are cut again where, on the previous render of the view with the same mode, the
#: bands' work (:meth:`_BandBalance.measured`) lay further than this share from its mean
BAND_REBALANCE_MIN_SHARE = 0.05


class _BandBalance:
    """Row bands of about equal work for the renders of one view with one mode, learned from the
    work its earlier renders' bands did.

    The samples of a ray are a poor measure of its work: skipping, early termination and the
    planes resampled leave some rows with a fraction of their samples' work.  Chest CT, CT-Bone,
    two bands cut by samples, run one after the other in one process: 23.3 M samples composited
    and 27.4 M resampled in one band, 20.3 M and 21.8 M in the other, and 0.28-0.38 s of CPU time
    against 0.20-0.34 s; the first band composited 7.4 M samples in compact slabs, the other 3.3 M.

    The work counted (:func:`_band_job_work`) is what a band composited and resampled, its compact
    samples twice, not its time: this machine's processes run the same work at speeds a third
    apart from one render to the next, while the counts are the same every time.  After a render
    whose bands' work lies further apart than :data:`BAND_REBALANCE_MIN_SHARE`, each band's rows get
    their rate (work per sample) scaled by the square root of the band's work over its estimate,
    and the next render cuts by the rates (:func:`_bands`).  A row's work also changes with the cut
    (the region boxes of a slab), so the cuts could cycle: every cut tried is remembered with its
    spread, and when the rates lead back to one of them, the best cut tried is kept for good.  So
    the cut settles after a few renders, and the images stay the same from then on.  What is
    learned stays with the view's plan in the view cache, per mode and number of bands.

    Cutting bands elsewhere changes which pixels share a region of a slab, and dense and compact
    regions stop terminated rays at different planes, so pixels that early termination stopped
    may change, within its bound ``1 - termination``.
    """

    def __init__(self, plan, mode, kw, n_bands: int):
        self.plan = plan
        self.n_bands = int(n_bands)
        self.store = plan.__dict__.get("_band_rates")
        self.key = (type(mode).__name__, repr(sorted(mode.describe().items())), bool(kw.get("skipping")),
                    kw.get("beta"), kw.get("importance") is not None, kw.get("labels") is not None,
                    kw.get("dense_fraction"), self.n_bands)
        entry = None if self.store is None else self.store.get(self.key)
        self.rates = None if entry is None else entry["rates"]
        self.kept = None if entry is None else entry["kept"]
        self.tried = {} if entry is None else entry["tried"]

    def bands(self):
        """The row bands for this render: the cut kept, else cut by the rates learned so far."""
        if self.kept is not None:
            return [tuple(b) for b in self.kept]
        return _bands(self.plan, self.n_bands, rates=self.rates)

    def measured(self, rows, work) -> None:
        """Learn from the bands ``rows`` ((lo, hi) pixel rows) of a render and the ``work`` each did."""
        if self.store is None or self.kept is not None or len(rows) < 2:
            return
        done = np.asarray(work, np.float64)
        if not np.all(np.isfinite(done)) or done.min() <= 0:
            return
        cut = tuple(tuple(int(x) for x in r) for r in rows)
        spread = float(np.abs(done - done.mean()).max() / done.mean())
        tried = dict(self.tried)
        tried[cut] = spread
        if spread <= BAND_REBALANCE_MIN_SHARE:
            self.store[self.key] = {"rates": self.rates, "kept": cut, "tried": tried}
            return
        T = self.plan.tile
        base = _band_work(self.plan)
        rates = np.ones_like(base) if self.rates is None else self.rates.copy()
        weighted = base * rates
        est = np.array([float(weighted[lo // T:hi // T].sum()) for lo, hi in rows])
        if est.min() <= 0:
            return
        # half the correction (in logarithm): the work of a row also changes with the cut
        scale = np.sqrt((done / est) / (done.sum() / est.sum()))
        for (lo, hi), f in zip(rows, np.clip(scale, 0.5, 2.0)):
            rates[lo // T:hi // T] *= f
        rates /= rates.mean()
        proposed = tuple(tuple(int(x) for x in r) for r in _bands(self.plan, self.n_bands, rates=rates))
        kept = min(tried, key=tried.get) if proposed in tried else None
        self.store[self.key] = {"rates": rates, "kept": kept, "tried": tried}


def _slab_ranges(plan, mode, brick: int):
    """(ms, starts, ends): the planes m_lo..m_hi - 1 and, per slab, the index range of its planes in ``ms``."""
    ms = np.arange(plan.m_lo, plan.m_hi)
    n_bp = int(math.ceil(plan.n_uvp[2] / brick))
    Ps = plan.P_of(ms)
    # a slab spans `layers` brick layers: fewer, thicker slabs cost less per-slab work (tile queries,
    # blocks, batches) but skip and terminate more coarsely along the rays
    layers = _slab_layers(mode, n_bp)
    layer = np.clip(np.floor(Ps / (brick * layers)), 0, (n_bp - 1) // layers).astype(np.int64)
    cuts = np.flatnonzero(np.diff(layer)) + 1
    starts = np.concatenate([[0], cuts]).astype(np.int64)
    ends = np.concatenate([cuts, [ms.size]]).astype(np.int64)
    return ms, starts, ends


def _brick_scores_uvp(plan, mode, bricks, skipping):
    """The mode's brick scores in (u, v, p) order, or None where nothing is skipped (once per plan).

    Where the mode says what its scores depend on (:meth:`.Mode.brick_score_key`: a composite's
    opacity table), they are kept with the brick grid for the next renders, as the occluded share
    is (a composite's scores took 1.2 ms of every render, in the parent and again in each worker).
    """

    def make():
        score = mode.brick_score(bricks) if (skipping and bricks is not None) else None
        return None if score is None else np.ascontiguousarray(np.transpose(score, plan.perm))

    key = mode.brick_score_key() if (skipping and bricks is not None) else None
    if key is None:
        return plan.memo(("brick_scores_uvp", id(mode), id(bricks), bool(skipping)), make)

    def make_kept():
        score = make()
        score.setflags(write=False)  # shared by the renders that follow
        return score

    return _kept_with_grid(bricks, "_brick_scores_uvp", (key, tuple(int(x) for x in plan.perm)), make_kept)


def _slab_counts(plan, bounds) -> np.ndarray:
    """:func:`_slab_tile_counts` of the plan's rays for slab boundaries ``bounds`` (once per plan)."""
    bounds = np.asarray(bounds, np.int64)
    def make():
        cnt = _slab_tile_counts(plan.mf, plan.me, bounds, plan.tile)
        cnt.setflags(write=False)  # shared by every render of the view
        return cnt

    return plan.view_memo(("slab_counts", bounds.tobytes()), make)


def _slab_order(plan, mode, S_uvp, ms, starts, ends, brick: int) -> list:
    """The order to render the slabs in: front to back, except for order-free modes that skip by a
    running value (MIP, MinIP), which take the slabs with the highest brick scores first.

    A ray's maximum is then mostly found early, and the bricks it passes later, in front of and
    behind the body, fall below it and are skipped (front to back, the air in front of the body
    is sampled before any maximum exists).  The image does not depend on the order.
    """
    n = int(starts.size)
    # modes that skip by a running value override skip_measure (X-ray's skipping does not depend on it)
    if S_uvp is None or not getattr(mode, "order_free", False) or type(mode).skip_measure is Mode.skip_measure:
        return list(range(n))
    score = _slab_layer_means(plan, S_uvp, ms, starts, ends, brick)
    return [int(i) for i in np.argsort(-score, kind="stable")]


def _slab_layer_means(plan, S_uvp, ms, starts, ends, brick: int, *, above=None) -> np.ndarray:
    """Per slab, the mean brick score over the brick layers (along p) that its planes lie in; with
    ``above``, the share of those bricks whose score exceeds it.  One sum per layer and prefix sums
    (a mean over every slab's block of the grid took 1.5 ms of a render before its workers start)."""
    n_bp = S_uvp.shape[2]
    lo_p, hi_p = plan.lo_uvp[2], plan.hi_uvp[2]
    first = _brick_index(plan.P_of(ms[starts].astype(np.float64)), lo_p, hi_p, brick, n_bp)
    last = _brick_index(plan.P_of(ms[ends - 1].astype(np.float64)), lo_p, hi_p, brick, n_bp)
    b0, b1 = np.minimum(first, last), np.maximum(first, last)
    vals = S_uvp if above is None else (S_uvp > above)
    per_layer = vals.sum(axis=(0, 1), dtype=np.float64)
    cum = np.concatenate([[0.0], np.cumsum(per_layer)])
    return (cum[b1 + 1] - cum[b0]) / (float(S_uvp.shape[0] * S_uvp.shape[1]) * (b1 - b0 + 1))


def _plan_tiles(plan):
    """Per tile of the intermediate image: the first and last planes of its rays (min and max of
    each), whether any ray crosses the region, and the flat pixel indices of its rays."""
    T, mf, me = plan.tile, plan.mf, plan.me
    NTa, NTb = plan.NA // T, plan.NB // T
    t_mf_min = _tile_reduce(np.where(me > 0, mf, np.iinfo(np.int32).max), T, np.min)
    t_mf_max = _tile_reduce(np.where(me > 0, mf, 0), T, np.max)
    t_me_min = _tile_reduce(np.where(me > 0, me, 0), T, np.min)
    t_me_max = _tile_reduce(me, T, np.max)
    tile_pix = (np.arange(plan.NA * plan.NB, dtype=np.int64).reshape(NTa, T, NTb, T).transpose(0, 2, 1, 3)
                .reshape(NTa * NTb, T * T))
    out = (t_mf_min, t_mf_max, t_me_min, t_me_max, t_me_max > 0, tile_pix)
    for arr in out:
        arr.setflags(write=False)  # shared by every render of the view
    return out


def _run_slabs(plan, volume, mode, st, stats, *, interpolation, skipping, bricks, beta, importance, labels,
               focus_labels, dense_fraction, progress, slab_ids=None, count_brute_force: bool = True,
               peer_states=(), chunks=None, dead_rays=None):
    """Composite the slabs of ``plan`` into ``st`` front to back (``slab_ids``: only these, in this order;
    ``peer_states``: the states other workers fill with other slabs of the same rays; order-free modes
    only, see :func:`_run_depth_split`).

    ``chunks``: instead of ``st`` and ``slab_ids``, an iterable of ``(state, slab ids, front states)``:
    each run of consecutive slabs goes into its own state, and its rays stop by the opacity of the
    front states too (depth-ordered modes, see :func:`_run_depth_chunks`).  ``dead_rays``: a bool
    image that collects the rays found terminated with samples left, instead of counting them
    (chunks of the same rays would count a ray more than once).
    """
    vox = volume.voxels
    nearest = interpolation == "nearest"
    NA, NB, T = plan.NA, plan.NB, plan.tile
    NTa, NTb = NA // T, NB // T
    G = plan.grad_matrix()
    mf, me = plan.mf, plan.me
    n_planes_total = plan.n_planes
    m_lo, m_hi = plan.m_lo, plan.m_hi
    if count_brute_force:
        stats["samples_brute_force"] += plan.brute_force_samples
    if m_hi <= m_lo:
        return
    # tiles
    t_mf_min, t_mf_max, t_me_min, t_me_max, tile_any, tile_pix = plan.view_memo("tiles", lambda: _plan_tiles(plan))
    B = bricks.brick if bricks is not None else 8
    S_uvp = _brick_scores_uvp(plan, mode, bricks, skipping)
    focus_uvp = None
    if importance is not None and bricks is not None:
        fb = importance.focus_bricks(bricks, volume, focus_labels)
        focus_uvp = np.ascontiguousarray(np.transpose(fb.astype(np.float32), plan.perm))
        focus_seen = np.zeros((NTa, NTb), bool)
    nbu = int(math.ceil(plan.n_uvp[0] / B))
    nbv = int(math.ceil(plan.n_uvp[1] / B))
    needs_grad = mode.needs_gradient
    needs_prev = mode.needs_prev
    lab_vox = labels
    pre = mode.value_source == "tau_rgb"
    # slabs: consecutive planes in the same brick layers along p
    ms, starts, ends = _slab_ranges(plan, mode, B)
    n_slabs = starts.size
    is_parallel = not plan.perspective
    km = max(1, int(round(1.0 / plan.dp))) if plan.dp < 1 else 1
    sc0 = plan.plane_map(float(plan.P_of(m_lo)))
    sc1 = plan.plane_map(float(plan.P_of(m_hi - 1)))
    smin = min(sc0[1], sc0[3], sc1[1], sc1[3])
    grad_margin = max(1, int(round(1.0 / smin))) if smin < 1 else 1
    bounds = np.concatenate([ms[starts], [int(ms[ends[-1] - 1]) + 1]])
    cnt_slabs = _slab_counts(plan, bounds)
    if chunks is None:
        if slab_ids is None:
            slab_ids = _slab_order(plan, mode, S_uvp, ms, starts, ends, B)
        chunks = [(st, slab_ids, ())]
    # rays that stop by themselves (STOP_EACH_RAY): the regions leave out their samples, and they are
    # counted one by one, when a slab finds them stopped with samples left; else by the tiles that
    # stop whole
    per_ray = STOP_EACH_RAY and getattr(mode, "stops_each_ray", False)
    me_flat = me.reshape(-1)

    def terminated(rays):
        """Count (or mark, in ``dead_rays``) the rays ``rays`` (flat pixel numbers) as stopped early."""
        if dead_rays is None:
            stats["rays_terminated_early"] += int(rays.size)
        else:
            dead_rays.reshape(-1)[rays] = True

    for st, slab_ids, fronts in chunks:
        st_flat = {k: a.reshape((NA * NB,) + a.shape[2:]) for k, a in st.items()}
        counted_dead = np.zeros((NTa, NTb), bool)
        was_alive = None  # per ray: the rays going on at the start of the previous slab composited
        # (alive, live rays per tile) of st, kept from slab to slab and found again only over the tile
        # boxes a slab composited (the state changes nowhere else); behind runs in front, by what
        # Mode.front_limit found of those, read every FRONT_READ_EVERY_SLABS slabs (they are being
        # filled meanwhile: a stale read only lets rays go on that they have stopped)
        kept_alive = None
        front_limit = None
        slabs_since_front = 0
        for si in slab_ids:
            if not 0 <= si < n_slabs:
                raise ValueError(f"slab {si} of a plan with {n_slabs} slabs")
            m0 = int(ms[starts[si]])
            m1 = int(ms[ends[si] - 1]) + 1
            stats["slabs"] += 1
            # ---- which tiles take part
            in_slab = tile_any & (t_me_max > m0) & (t_mf_min < m1)
            if not np.any(in_slab):
                stats["slabs_skipped"] += 1
                continue
            cnt_tile = cnt_slabs[si]
            if fronts and (front_limit is None or slabs_since_front >= FRONT_READ_EVERY_SLABS):
                front_limit = mode.front_limit(fronts)
                slabs_since_front = 0
                kept_alive = None
            slabs_since_front += 1
            if kept_alive is not None:
                alive, n_alive = kept_alive
            else:
                alive = mode.alive(st) if front_limit is None else mode.alive_behind(st, front_limit)
                # live rays per tile, one pass: any (the tile goes on) and all (no per-ray look needed)
                n_alive = None if alive is None else _tile_count(alive, T)
                if alive is not None and KEEP_ALIVE_BETWEEN_SLABS:
                    kept_alive = (alive, n_alive)
            if alive is not None:
                t_alive = n_alive > 0
            else:
                t_alive = np.ones((NTa, NTb), bool)
            dead = in_slab & ~t_alive
            if per_ray and alive is not None:
                # the rays stopped since the last slab (or, behind runs in front, stopped by them) that
                # still had samples from here on
                gone = np.flatnonzero(~alive if was_alive is None else was_alive & ~alive)
                gone = gone[me_flat[gone] > m0]
                if gone.size:
                    terminated(gone)
                was_alive = alive.copy()
            else:
                newly = dead & ~counted_dead
                if np.any(newly):
                    # the rays of the newly dead tiles that still had samples from here on
                    pix = tile_pix[np.flatnonzero(newly.reshape(-1))].reshape(-1)
                    terminated(pix[(me_flat[pix] > np.maximum(mf.reshape(-1)[pix], m0)) & ~alive.reshape(-1)[pix]])
                    counted_dead |= newly
            active = in_slab & t_alive
            Pa, Pb, (bu_lo, bu_hi, bv_lo, bv_hi), (bp_a, bp_b) = plan.view_memo(
                ("tile_brick_ranges", m0, m1, needs_prev, B), lambda: _tile_brick_ranges(plan, m0, m1, needs_prev, B))
            if S_uvp is not None and np.any(active):
                S2 = S_uvp[:, :, bp_a:bp_b + 1].max(axis=2)
                tmax = _range_max(S2, bu_lo, bu_hi, bv_lo, bv_hi)
                meas = mode.skip_measure(st)
                if meas is not None and peer_states:
                    # other workers' partial states of the same rays bound the final value too (MIP: their
                    # maxima are maxima of samples of these rays); they only grow, so a stale read is safe
                    meas = meas.copy()
                    for peer in peer_states:
                        np.maximum(meas, mode.skip_measure(peer), out=meas)
                if meas is None:
                    needs = tmax > 0.5
                else:
                    # only rays that sample this slab can gain from its bricks (rays that miss the box, or
                    # have not reached it yet, keep a -inf maximum and must not hold their tile back)
                    in_pix = np.minimum(me, m1) > np.maximum(mf, m0)
                    needs = tmax > _tile_reduce(np.where(in_pix, meas, np.float32(np.inf)), T, np.min)
                if alive is not None and meas is None:
                    # tiles mixing terminated rays with rays that only see empty bricks: look per ray
                    mixed = active & needs & (n_alive < T * T)
                    if np.any(mixed):
                        needs &= ~mixed | _mixed_tiles_needed(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv,
                                                                planes=(m0, m1))
                empty = active & ~needs
                active &= needs
                if hasattr(mode, "interrupt") and np.any(empty):
                    mode.interrupt(st_flat, tile_pix[np.flatnonzero(empty.reshape(-1))].reshape(-1))
                    kept_alive = None  # the interrupted rays' states changed outside the boxes
            else:
                empty = np.zeros_like(active)
            if not np.any(active):
                stats["samples_skipped"] += int(cnt_tile[empty].sum())
                stats["samples_terminated"] += int(cnt_tile[dead].sum())
                stats["slabs_skipped"] += 1
                continue
            # step levels (beta-acceleration, importance)
            level = np.zeros((NTa, NTb), np.int64)
            if beta and mode.rgba:
                amin = _tile_reduce(st["rgba"][..., 3], T, np.min)
                lev = np.floor(np.log2(1.0 / np.maximum(1.0 - amin, 1e-6))).astype(np.int64)
                level = np.maximum(level, np.clip(lev, 0, int(math.log2(beta))))
            if focus_uvp is not None:
                F2 = focus_uvp[:, :, bp_a:bp_b + 1].max(axis=2)
                tf_ = _range_max(F2, bu_lo, bu_hi, bv_lo, bv_hi) > 0.5
                focus_seen |= tf_ & active
                level = np.where(tf_, level, np.maximum(level, int(importance.context_level)))
            interior = (t_mf_max <= m0) & (t_me_min >= m1)
            rects_m = plan.valid_rects(m0 - 1, m1)[1:]  # the plane in front too: previous-sample modes ask for it
            rects_m = [r for r in rects_m if r[1] > r[0]]
            if not rects_m:
                continue
            done = np.zeros((NTa, NTb), bool)
            boxes = _cover_boxes(active, REGION_OVERHEAD_TILES)
            for (ta0, ta1, tb0, tb1) in boxes:
                act_r = np.zeros_like(active)
                act_r[ta0:ta1, tb0:tb1] = active[ta0:ta1, tb0:tb1]
                _process_region(plan, mode, vox, st, st_flat, stats, act_r, interior, level, rects_m, m0, m1, G,
                                tile_pix, cnt_tile, lab_vox, nearest, km, grad_margin, pre, dense_fraction, done,
                                alive=alive if per_ray else None)
            if kept_alive is not None:
                for (ta0, ta1, tb0, tb1) in boxes:
                    pix = (slice(ta0 * T, ta1 * T), slice(tb0 * T, tb1 * T))
                    box_st = {k: v[pix] for k, v in st.items()}
                    box_alive = (mode.alive(box_st) if front_limit is None
                                 else mode.alive_behind(box_st, front_limit[pix]))
                    alive[pix] = box_alive
                    n_alive[ta0:ta1, tb0:tb1] = _tile_count(box_alive, T)
            stats["samples_skipped"] += int(cnt_tile[empty & ~done].sum())
            stats["samples_terminated"] += int(cnt_tile[dead & ~done].sum())
            if progress:
                progress((si + 1) / n_slabs, "compositing slabs")
    if focus_uvp is not None:
        fm = np.repeat(np.repeat(focus_seen, T, axis=0), T, axis=1)
        stats["focus_mask_int"] = fm
    stats["samples_coarsened"] = max(0, stats["samples_brute_force"] - stats["samples"] - stats["samples_skipped"]
                                     - stats["samples_terminated"])


#: a slab takes no samples of the rays that have stopped before it, in the modes that allow that
#: (``Mode.stops_each_ray``); else every ray of a tile goes on until all of them have stopped (chest CT,
#: CT-Bone: 39 % of the samples composited were of rays already past the threshold)
STOP_EACH_RAY = True

#: which rays are still alive is kept from slab to slab and found again over the boxes a slab
#: composited only (False: over the whole image for every slab, as a check: the same images)
KEEP_ALIVE_BETWEEN_SLABS = True
#: a depth run behind others reads their states (where they stop rays) before every this many of its
#: slabs (1: every slab)
FRONT_READ_EVERY_SLABS = 4

#: brick layers per slab: modes that never terminate (and rarely skip) take thicker slabs
SLAB_LAYERS = {"terminating": 2, "other": 4}
#: ... but every ray keeps at least this many slabs along the principal axis (small volumes: one layer each)
MIN_SLABS = 16


def _slab_layers(mode, n_layers: int) -> int:
    want = SLAB_LAYERS["terminating" if mode.termination is not None else "other"]
    return int(max(1, min(want, n_layers // MIN_SLABS)))


def _slab_tile_counts(mf, me, bounds, t: int) -> np.ndarray:
    """Samples of every t x t tile in every slab: ``out[s, i, j]`` = sum over the tile's rays of
    ``max(0, min(me, bounds[s+1]) - max(mf, bounds[s]))`` (rays sample planes ``mf <= m < me``).

    One pass over the rays for all slabs: per ray, ``clip(b, mf, me)`` is ``mf`` below its first
    plane, ``b`` inside and ``me`` beyond.  So its tile sums at the boundaries are cumulative sums
    of per-boundary steps: a constant part (``+mf`` from the start, ``-mf`` where the ray starts,
    ``+me`` where it ends: one weighted histogram) and a part in ``b`` (``+1`` where it starts,
    ``-1`` where it ends: two counts).
    """
    na, nb = mf.shape
    nta, ntb = na // t, nb // t
    bounds = np.asarray(bounds, np.int64)
    nbd = bounds.size
    ok = me > mf
    f = np.where(ok, mf, 0).astype(np.int64).reshape(-1)
    e = np.where(ok, me, 0).astype(np.int64).reshape(-1)
    width = nbd + 1
    n_t = nta * ntb
    base = ((np.arange(na, dtype=np.int64)[:, None] // t) * (ntb * width)
            + (np.arange(nb, dtype=np.int64)[None, :] // t) * width).reshape(-1)
    at_f = base + np.searchsorted(bounds, f, side="left")
    at_e = base + np.searchsorted(bounds, e, side="right")
    size = n_t * width
    const = np.bincount(np.concatenate([at_f, at_e]), weights=np.concatenate([-f, e]).astype(np.float64),
                        minlength=size).reshape(n_t, width)
    const[:, 0] += f.reshape(nta, t, ntb, t).sum(axis=(1, 3)).reshape(-1)
    inside = (np.bincount(at_f, minlength=size) - np.bincount(at_e, minlength=size)).reshape(n_t, width)
    G = np.cumsum(const, axis=1)[:, :nbd] + np.cumsum(inside, axis=1)[:, :nbd] * bounds[None, :]
    cnt = np.rint(np.diff(G, axis=1)).astype(np.int64)  # (n_t, slabs)
    return cnt.T.reshape(nbd - 1, nta, ntb)


#: one more region of a slab costs about as much as compositing this many more tiles (its own block,
#: per-plane calls); per-region and per-tile costs grow alike with a mode's work per sample, so one
#: number serves every mode (measured best between 100 and 300 for MIP, CT-Bone and CT-Colon-Wall)
REGION_OVERHEAD_TILES = 120.0


def _cover_boxes(active, overhead_tiles: float):
    """Disjoint tile boxes (ta0, ta1, tb0, tb1) covering the active tiles, for dense compositing.

    Start from the boxes of :func:`_split_regions` (runs without a gap) and cut a box in two at the
    row or column that leaves the least area in the two bounding boxes, while that saves more
    tiles than ``overhead_tiles`` (what one more region costs).  Terminated rays and empty bricks
    inside a box are otherwise composited for nothing (a sixth of the samples with CT-Bone).
    """
    out = []
    stack = list(_split_regions(active))
    while stack:
        a0, a1, b0, b1 = stack.pop()
        sub = active[a0:a1, b0:b1]
        h, w = sub.shape
        area = h * w
        if area - int(np.count_nonzero(sub)) <= overhead_tiles:
            # the parts' boxes hold every active tile, so no cut saves more than the inactive ones
            out.append((a0, a1, b0, b1))
            continue
        best = None
        for axis in (0, 1):
            m = sub if axis == 0 else sub.T
            n_cut = m.shape[0]
            if n_cut < 2:
                continue
            fwd = np.logical_or.accumulate(m, axis=0)  # lines 0..r have an active tile in this column
            bwd = np.logical_or.accumulate(m[::-1], axis=0)[::-1]  # lines r..end
            line_any = m.any(axis=1)
            rows = np.flatnonzero(line_any)
            r = np.arange(1, n_cut)
            # lines of each part: from its first to its last line with an active tile
            idx = np.arange(n_cut)
            last_before = np.maximum.accumulate(np.where(line_any, idx, -1))[r - 1]
            first_after = np.minimum.accumulate(np.where(line_any, idx, n_cut)[::-1])[::-1][r]
            top_len = np.where(last_before >= 0, last_before - int(rows[0]) + 1, 0)
            bot_len = np.where(first_after < n_cut, int(rows[-1]) - first_after + 1, 0)
            top_w = _span(fwd[r - 1])
            bot_w = _span(bwd[r])
            save = area - top_len * top_w - bot_len * bot_w
            k = int(np.argmax(save))
            if best is None or save[k] > best[0]:
                best = (int(save[k]), axis, int(r[k]))
        if best is None or best[0] <= overhead_tiles:
            out.append((a0, a1, b0, b1))
            continue
        _, axis, r = best
        parts = [(a0, a0 + r, b0, b1), (a0 + r, a1, b0, b1)] if axis == 0 else \
            [(a0, a1, b0, b0 + r), (a0, a1, b0 + r, b1)]
        for (p0, p1, q0, q1) in parts:
            part = active[p0:p1, q0:q1]
            ra = np.flatnonzero(part.any(axis=1))
            rb = np.flatnonzero(part.any(axis=0))
            if ra.size:
                stack.append((p0 + int(ra[0]), p0 + int(ra[-1]) + 1, q0 + int(rb[0]), q0 + int(rb[-1]) + 1))
    return out


def _span(flags) -> np.ndarray:
    """Per row of ``flags`` (k, n): last - first + 1 over its True entries (0 where none)."""
    anyf = flags.any(axis=1)
    first = np.argmax(flags, axis=1)
    last = flags.shape[1] - 1 - np.argmax(flags[:, ::-1], axis=1)
    return np.where(anyf, last - first + 1, 0)


def _split_regions(active, gap: int = 1):
    """Tile boxes (ta0, ta1, tb0, tb1) covering the active tiles: runs of tile rows, then of tile columns."""
    def runs(flags):
        idx = np.flatnonzero(flags)
        if idx.size == 0:
            return []
        out = []
        start = prev = int(idx[0])
        for i in idx[1:]:
            i = int(i)
            if i - prev > gap + 1:
                out.append((start, prev + 1))
                start = i
            prev = i
        out.append((start, prev + 1))
        return out

    boxes = []
    for (a0, a1) in runs(active.any(axis=1)):
        for (b0, b1) in runs(active[a0:a1].any(axis=0)):
            sub = active[a0:a1, b0:b1]
            ra = np.flatnonzero(sub.any(axis=1))
            boxes.append((a0 + int(ra[0]), a0 + int(ra[-1]) + 1, b0, b1))
    return boxes


#: what gathering a ray into a compact group and scattering it back costs per sample, in the units
#: of ``Mode.cost``: a region is composited densely, its inactive tiles included, where its active
#: tiles fill at least cost / (cost + this) of their bounding box (a third for compositing).  Since
#: dense planes are numbered by span and batched, 20 instead of 5 measured 0.87-0.89x the time of a
#: one-process chest CT composite with CT-Bone, 0.71x with CT-AAA, 0.96x shaded, 0.93x on the
#: phantom, 0.99-1.02x for the AP view and CT-Muscle, 1.00x with two processes (depth runs rarely
#: go compact).  Since dense regions leave out the samples of stopped rays (STOP_EACH_RAY), where
#: those made their inactive tiles cost as much as active ones, 50 (a sixth of the box for
#: compositing) instead of 20 measured 0.89x the time of the chest CT's AP CT-Colon-Wall in one
#: process, 0.91x in two, its oblique CT-Colon-Wall 0.83x (35: 1.01x), oblique CT-Bone and MIP
#: 0.98-1.00x (their regions, and the phantom's CT-Colon-Wall, were dense already); dense
#: everywhere: 1.05x on the chest CT's AP CT-Colon-Wall.  The samples counted grow (the chest CT's
#: AP CT-Colon-Wall 24.0 M instead of 15.7 M): a dense region counts its inactive tiles'.
COMPACT_EXTRA_COST = 50.0


def _process_region(plan, mode, vox, st, st_flat, stats, active, interior, level, rects_m, m0, m1, G, tile_pix,
                    cnt_tile, lab_vox, nearest, km, grad_margin, pre, dense_fraction, done, alive=None):
    """Resample and composite one slab over one box of active tiles (``alive``: where given, a bool
    image of the rays still going on; every path leaves out the samples of the others)."""
    NA, NB, T = plan.NA, plan.NB, plan.tile
    needs_grad = mode.needs_gradient
    needs_prev = mode.needs_prev
    n_act = int(np.count_nonzero(active))
    ta = np.flatnonzero(active.any(axis=1))
    tb = np.flatnonzero(active.any(axis=0))
    n_box = (int(ta[-1]) - int(ta[0]) + 1) * (int(tb[-1]) - int(tb[0]) + 1)
    cost = float(getattr(mode, "cost", 10.0))
    if dense_fraction is not None:
        use_dense = n_act >= dense_fraction * n_box
    else:
        use_dense = n_act * (cost + COMPACT_EXTRA_COST) >= n_box * cost
    use_dense = use_dense and not np.any(level[active] > 0)
    ra0 = max(min(r[0] for r in rects_m), int(ta[0]) * T)
    ra1 = min(max(r[1] for r in rects_m), int(ta[-1] + 1) * T)
    rb0 = max(min(r[2] for r in rects_m), int(tb[0]) * T)
    rb1 = min(max(r[3] for r in rects_m), int(tb[-1] + 1) * T)
    crect = (ra0, ra1, rb0, rb1)  # composited; the resampled rect adds gradient margins
    if needs_grad:
        mg = grad_margin
        ra0, ra1, rb0, rb1 = max(ra0 - mg, 0), min(ra1 + mg, NA), max(rb0 - mg, 0), min(rb1 + mg, NB)
    if ra1 <= ra0 or rb1 <= rb0:
        return
    rect = (ra0, ra1, rb0, rb1)
    if use_dense:
        done[int(ta[0]):int(ta[-1]) + 1, int(tb[0]):int(tb[-1]) + 1] = True
    else:
        done |= active
    # ---- the block of slices this region needs
    m_first_needed = m0 - (km if needs_grad else 1 if needs_prev else 0)
    m_last_needed = m1 - 1 + (km if needs_grad else 0)
    Pn = [float(plan.P_of(m_first_needed)), float(plan.P_of(m_last_needed))]
    k_lo = int(math.floor(min(Pn))) - (1 if pre else 0)
    k_hi = int(math.floor(max(Pn))) + 1 + (1 if pre else 0)
    k_lo = max(k_lo, 0 if not pre else -1)
    k_hi = min(k_hi, plan.n_uvp[2] - 1 if not pre else plan.n_uvp[2])
    us, vs = [], []
    for Pq in Pn:
        ou, su, ov, sv = plan.plane_map(Pq)
        us += [ou + su * ra0, ou + su * (ra1 - 1)]
        vs += [ov + sv * rb0, ov + sv * (rb1 - 1)]
    bu0 = int(math.floor(min(us))) - 2
    bu1 = int(math.floor(max(us))) + 3
    bv0 = int(math.floor(min(vs))) - 2
    bv1 = int(math.floor(max(vs))) + 3
    in_plane = None if pre else _slab_view(plan, vox, bv0, bv1)
    if in_plane is not None:
        # a view of the volume's kept float32 copy in slab order, whole in-plane (k_lo, k_hi lie inside)
        data = in_plane[k_lo:k_hi + 1]
        bu0, bu1, bv0, bv1 = 0, in_plane.shape[1] - 1, 0, in_plane.shape[2] - 1
    else:
        if not pre:
            # In-plane, the block stops at the volume's edge: every resampling path clamps its indices
            # to the block, so a sample beyond the last voxel centre reads that voxel, as the ray
            # caster does, instead of a lerp of two replicated copies of it (the same value within a
            # rounding).  Replicating the edge columns, on the fastest axis of the block, was half of
            # the block's cost, and the wider block made the products wider too: oblique MIP and
            # MinIP 0.87-0.90x the time in one process.  (Pre-classified blocks keep their margins:
            # their voxel gradients are taken on the block; so does an axis one voxel thick: lerps
            # need two elements.)
            bu0, bu1 = _within_volume(bu0, bu1, int(plan.n_uvp[0]))
            bv0, bv1 = _within_volume(bv0, bv1, int(plan.n_uvp[1]))
        data = extract_block(vox, plan.p, (k_lo, k_hi), (bu0, bu1), (bv0, bv1), axes=(plan.u, plan.v))
    if pre:
        data = _preclassify_block(plan, mode, data, G)
        k_lo += 1
    blk = _Block(data, k_lo, bu0, bv0, int(plan.n_uvp[2]))
    lblk = None
    if lab_vox is not None:
        lblk = _Block(extract_block(lab_vox, plan.p, (max(k_lo, 0), min(k_hi, plan.n_uvp[2] - 1)), (bu0, bu1),
                                    (bv0, bv1), dtype=lab_vox.dtype, axes=(plan.u, plan.v)),
                      max(k_lo, 0), bu0, bv0, int(plan.n_uvp[2]))
    cache = {}
    flat_needed = needs_grad or not use_dense  # gradient neighbours and compact gathers index planes flat

    def plane(m):
        hit = cache.get(m)
        if hit is None:
            hit = _resample(plan, blk, m, rect, nearest)
            if flat_needed:
                hit = np.ascontiguousarray(hit)
            stats["samples_interpolated"] += (rect[1] - rect[0]) * (rect[3] - rect[2])
            cache[m] = hit
            for old in [k for k in cache if k < m - 2 * km - 1]:
                del cache[old]
        return hit

    simple = _transposed_ok(plan, mode, lblk, nearest)
    if not simple and _sparse_planes_ok(plan, mode, lblk, nearest):
        # gradient / previous-sample modes: the same batched sparse planes, kept for the -+km neighbours
        plane = _TransposedPlanes(plan, blk, rect, stats, keep=2 * km + 1)
        plane.want(range(m_first_needed, m_last_needed + 1))
    if use_dense and simple:
        stats["dense_slabs"] += 1
        _dense_transposed_slab(plan, mode, st, stats, blk, m0, m1, crect, alive=alive)
    elif use_dense:
        stats["dense_slabs"] += 1
        _dense_slab(plan, mode, st, stats, plane, rect, m0, m1, G, lblk, nearest, km, crect, alive=alive)
    else:
        stats["compact_slabs"] += 1
        if simple:
            plane = _TransposedPlanes(plan, blk, rect, stats)
        _compact_slab(plan, mode, st_flat, stats, plane, rect, m0, m1, G, active, interior, level, tile_pix,
                      cnt_tile, lblk, nearest, km, transposed=isinstance(plane, _TransposedPlanes), alive=alive)


#: a region takes a view of the kept slab-order volume (:func:`.sampling.slab_order_volume`) when its
#: columns (the block's fastest axis) span at least this share of the volume's
SLAB_VIEW_MIN_SHARE = 0.75


def _slab_view(plan, vox, bv0: int, bv1: int):
    """The kept slab-order copy of ``vox`` (made, or not, by :func:`shear_warp`) where a region whose
    block columns are bv0..bv1 may take a view of it, else None: not for a narrow region (the sparse
    products would run over every column), nor where an in-plane axis is one voxel thick (lerps need
    two elements: a block's edge copies give them)."""
    kept = kept_slab_volume(vox, plan.p, (plan.u, plan.v))
    if kept is None or min(kept.shape[1:]) < 2:
        return None
    c0, c1 = _within_volume(bv0, bv1, int(plan.n_uvp[1]))
    return kept if c1 - c0 + 1 >= SLAB_VIEW_MIN_SHARE * kept.shape[2] else None


def _within_volume(lo: int, hi: int, n: int):
    """The index range lo..hi (inclusive) cut to the volume's 0..n - 1, where that keeps two elements
    at least (a lerp reads two); else as it was (edge copies fill the rest)."""
    c0, c1 = max(lo, 0), min(hi, n - 1)
    return (c0, c1) if c1 - c0 >= 1 else (lo, hi)


def _preclassify_block(plan, mode, data, G):
    """Classify (and pre-shade) a block of voxels into (q_r, q_g, q_b, tau) channels; drops the halo slices."""
    vals = data[1:-1]

    nk, nu, nv = data.shape
    flat = data.reshape(-1)
    sk, su_, sv_ = nu * nv, nv, 1

    def grad_fn(sel):
        k, rem = np.divmod(sel, nu * nv)
        r, c = np.divmod(rem, nv)
        base = (k + 1) * sk + r * su_ + c
        up = flat.take(base + sk) - flat.take(base - sk)
        rp = np.minimum(r + 1, nu - 1)
        rm = np.maximum(r - 1, 0)
        cp = np.minimum(c + 1, nv - 1)
        cm = np.maximum(c - 1, 0)
        du = (flat.take((k + 1) * sk + rp * su_ + c) - flat.take((k + 1) * sk + rm * su_ + c)) / (rp - rm)
        dv = (flat.take((k + 1) * sk + r * su_ + cp) - flat.take((k + 1) * sk + r * su_ + cm)) / (cp - cm)
        g = np.stack([du, dv, up * 0.5]).astype(np.float32)
        return g * plan.frame_scale[:, None]

    view = plan.view_local if not plan.perspective else (plan.frame.T @ -plan.camera.forward).astype(np.float32)
    return mode.voxel_channels(vals, grad_fn, view)


def _dense_slab(plan, mode, st, stats, plane, rect, m0, m1, G, lblk, nearest, km, crect, alive=None):
    ra0, ra1, rb0, rb1 = rect
    ca0, ca1, cb0, cb1 = crect
    needs_grad = mode.needs_gradient
    needs_prev = mode.needs_prev
    mf, me = plan.mf, plan.me
    is_par = not plan.perspective
    tr = getattr(plane, "transposed", False)  # planes (nb, na): samples are views of their transpose
    if tr and is_par and needs_grad and not needs_prev and lblk is None and not plan.need_mask:
        _dense_gradient_slab_t(plan, mode, st, stats, plane, rect, m0, m1, G, km, crect, alive=alive)
        return
    alive_blk = _stopped_some(alive, crect)
    prev_rect = plan.valid_rect(m0 - 1)
    for m in range(m0, m1):
        vr = plan.valid_rect(m)
        a0, a1 = max(vr[0], ca0), min(vr[1], ca1)
        b0, b1 = max(vr[2], cb0), min(vr[3], cb1)
        if a1 <= a0 or b1 <= b0:
            prev_rect = vr
            continue
        R = plane(m)
        sub = (slice(a0 - ra0, a1 - ra0), slice(b0 - rb0, b1 - rb0))
        v = R[sub[::-1]].T if tr else R[sub]
        view = (slice(a0, a1), slice(b0, b1))
        s_loc = {k: arr[view] for k, arr in st.items()}
        ctx = None
        Rprev = plane(m - 1) if needs_prev else None
        Rp = plane(m - km) if needs_grad else None
        Rn = plane(m + km) if needs_grad else None
        P = float(plan.P_of(m))
        ou, su, ov, sv = plan.plane_map(P)

        ctx = _PlaneContext(plan, G, Rp, R, Rn, su, sv, m + plan.off, km,
                            dense=(b1 - b0, a0 - ra0, b0 - rb0, a0, b0), transposed=tr)
        if plan.need_mask:
            ctx.valid = (mf[view] <= m) & (me[view] > m)
            n_valid = int(np.count_nonzero(ctx.valid))
        else:
            n_valid = (a1 - a0) * (b1 - b0)
        if alive_blk is not None:
            ctx.valid = alive_blk[a0 - ca0:a1 - ca0, b0 - cb0:b1 - cb0] if ctx.valid is None \
                else ctx.valid & alive_blk[a0 - ca0:a1 - ca0, b0 - cb0:b1 - cb0]
        if needs_prev:
            ctx.prev = Rprev[sub[::-1]].T if tr else Rprev[sub]
            if plan.need_mask:
                ctx.prev_valid = (mf[view] <= m - 1) & (me[view] > m - 1)
            else:
                pv = np.zeros((a1 - a0, b1 - b0), bool)
                pa0, pa1 = max(prev_rect[0], a0), min(prev_rect[1], a1)
                pb0, pb1 = max(prev_rect[2], b0), min(prev_rect[3], b1)
                if pa1 > pa0 and pb1 > pb0:
                    pv[pa0 - a0:pa1 - a0, pb0 - b0:pb1 - b0] = True
                ctx.prev_valid = pv
        if lblk is not None:
            ctx.labels = _resample(plan, lblk, m, (a0, a1, b0, b1), True)
        length = np.float32(plan.delta) if is_par else plan.delta[view]
        mode.sample(s_loc, v, length, ctx)
        stats["samples"] += n_valid
        prev_rect = vr


def _stopped_some(alive, crect):
    """The block ``crect`` of the bool image ``alive`` (the rays still going on) where some of them
    have stopped, else None (no rays to leave out)."""
    if alive is None:
        return None
    ca0, ca1, cb0, cb1 = crect
    blk = alive[ca0:ca1, cb0:cb1]
    return None if blk.all() else blk


def _going_transposed(alive, crect, shape, oa: int, ob: int):
    """The rays still going on of the block ``crect`` of the bool image ``alive``, in the layout of a
    transposed copy of the state of ``shape`` whose item (r, c) is ray (oa + c, ob + r), False
    outside ``crect``; None where all of them go on (:func:`_stopped_some`)."""
    going = _stopped_some(alive, crect)
    if going is None:
        return None
    ca0, ca1, cb0, cb1 = crect
    if tuple(shape) == (cb1 - cb0, ca1 - ca0) and (oa, ob) == (ca0, cb0):
        return _swapped(going)
    out = np.zeros(shape, bool)
    out[cb0 - ob:cb1 - ob, ca0 - oa:ca1 - oa] = going.T
    return out


_PIXEL16 = np.dtype((np.void, 16))


def _pixels16(x):
    """``x`` (h, w, k) with k items making one contiguous 16-byte pixel (RGBA float32) as an (h, w)
    array of 16-byte items (a view), or None where its pixels are not such."""
    if x.ndim != 3 or x.shape[2] * x.itemsize != 16 or x.strides[2] != x.itemsize:
        return None
    return x.view(_PIXEL16)[..., 0]


def _put_swapped(dst, src) -> None:
    """``dst[...] = np.swapaxes(src, 0, 1)``.  Pixels of 16 bytes are moved as single items: numpy
    copies an (h, w, 4) float32 transpose through an inner loop of 4 (chest CT state block of 650^2
    pixels: 2.4 ms), a transpose of 16-byte items in one strided loop (0.6 ms); the same bytes."""
    d16, s16 = _pixels16(dst), _pixels16(src)
    if d16 is None or s16 is None:
        dst[...] = np.swapaxes(src, 0, 1)
    else:
        d16[...] = s16.T


def _swapped(src):
    """``np.ascontiguousarray(np.swapaxes(src, 0, 1))`` by :func:`_put_swapped`."""
    out = np.empty((src.shape[1], src.shape[0]) + src.shape[2:], src.dtype)
    _put_swapped(out, src)
    return out


def _dense_gradient_slab_t(plan, mode, st, stats, plane, rect, m0, m1, G, km, crect, alive=None):
    """:func:`_dense_slab` for gradient modes on transposed planes, in a transposed copy of the state.

    The samples of a plane are then a row block of the (nb, na) plane and the state rows match them,
    so classification, gradients (indexed in the same layout) and compositing run on contiguous rows
    instead of transposed views; the state is copied back once per slab.
    """
    ra0, ra1, rb0, rb1 = rect
    ca0, ca1, cb0, cb1 = crect
    if ra0 <= ca0 and ca1 <= ra1 and rb0 <= cb0 and cb1 <= rb1:
        # the state in the planes' layout (rows as long as theirs): a block of samples and its block
        # of state then share one row step, so they can share one span numbering of their memory
        # (_PlaneContext.span_context); the margins outside crect stay untouched
        oa, ob = ra0, rb0
        acc_t = {}
        for k, arr in st.items():
            full = np.zeros((rb1 - rb0, ra1 - ra0) + arr.shape[2:], arr.dtype)
            _put_swapped(full[cb0 - rb0:cb1 - rb0, ca0 - ra0:ca1 - ra0], arr[ca0:ca1, cb0:cb1])
            acc_t[k] = full
    else:
        oa, ob = ca0, cb0
        acc_t = {k: _swapped(arr[ca0:ca1, cb0:cb1]) for k, arr in st.items()}
    alive_t = _going_transposed(alive, crect, next(iter(acc_t.values())).shape[:2], oa, ob)
    length = np.float32(plan.delta)
    todo = []
    for m in range(m0, m1):
        vr = plan.valid_rect(m)
        a0, a1 = max(vr[0], ca0), min(vr[1], ca1)
        b0, b1 = max(vr[2], cb0), min(vr[3], cb1)
        if a1 > a0 and b1 > b0:
            todo.append((m, a0, a1, b0, b1))

    def one_plane(m, a0, a1, b0, b1, R, Rp, Rn):
        v = R[b0 - rb0:b1 - rb0, a0 - ra0:a1 - ra0]
        s_loc = {k: arr[b0 - ob:b1 - ob, a0 - oa:a1 - oa] for k, arr in acc_t.items()}
        ou, su, ov, sv = plan.plane_map(float(plan.P_of(m)))
        ctx = _PlaneContext(plan, G, Rp, R, Rn, su, sv, m + plan.off, km,
                            dense=(a1 - a0, b0 - rb0, a0 - ra0, a0, b0), transposed=True, state_transposed=True,
                            block_rows=b1 - b0)
        if alive_t is not None:
            ctx.valid = alive_t[b0 - ob:b1 - ob, a0 - oa:a1 - oa]
        mode.sample(s_loc, v, length, ctx)
        stats["samples"] += (a1 - a0) * (b1 - b0)

    batched = (todo and oa == ra0 and ob == rb0 and _SHADE_BATCH_PLANES > 1 and hasattr(plane, "slab")
               and hasattr(mode, "sample_planes"))
    if not batched:
        for m, a0, a1, b0, b1 in todo:
            one_plane(m, a0, a1, b0, b1, plane(m), plane(m - km), plane(m + km))
    else:
        state_rows = {k: arr.reshape((-1,) + arr.shape[2:]) for k, arr in acc_t.items()}
        alive_rows = None if alive_t is None else alive_t.reshape(-1)
        # windows of planes small enough to hold at once (each resamples its own -+km neighbours)
        per_plane = 4 * (rb1 - rb0) * (ra1 - ra0)
        span = max(_SHADE_BATCH_PLANES, int(SLAB_PLANES_MAX_BYTES // per_plane) - 2 * km)
        w0 = 0
        while w0 < len(todo):
            w1 = w0 + 1
            while w1 < len(todo) and todo[w1][0] < todo[w0][0] + span:
                w1 += 1
            window = todo[w0:w1]
            m_base = window[0][0] - km
            Y = plane.slab(m_base, window[-1][0] + km)
            i = 0
            while i < len(window):
                j = i + 1
                while j < len(window) and window[j][0] < window[i][0] + _SHADE_BATCH_PLANES:
                    j += 1
                batch = None if Y is None else _gradient_batch(plan, G, Y, m_base, window[i:j], rect, km)
                if batch is not None and mode.sample_planes(state_rows, batch, length, alive_rows=alive_rows):
                    stats["samples"] += batch.n_valid
                else:
                    for m, a0, a1, b0, b1 in window[i:j]:
                        if Y is None:
                            one_plane(m, a0, a1, b0, b1, plane(m), plane(m - km), plane(m + km))
                        else:
                            one_plane(m, a0, a1, b0, b1, Y[m - m_base], Y[m - km - m_base], Y[m + km - m_base])
                i = j
            w0 = w1
    for k, arr in st.items():
        _put_swapped(arr[ca0:ca1, cb0:cb1], acc_t[k][cb0 - ob:cb1 - ob, ca0 - oa:ca1 - oa])


#: planes whose samples :meth:`.Composite.sample_planes` selects, looks up and shades at once
#: (then composites plane by plane); 1: plane by plane throughout (chest CT, CT-Bone shaded: 4 planes
#: 0.91x the time of 1, 8 planes 0.98x)
_SHADE_BATCH_PLANES = 4

#: unshaded compositing of a resampled batch of planes (``_BATCH_PLANES``) at once as well (chest CT,
#: CT-Bone: 0.96x the time, the phantom 0.99x; a 32² render of the same planes 0.75x)
UNSHADED_PLANE_BATCHES = True

#: the most memory the planes of a slab held at once for batches take (:meth:`_TransposedPlanes.slab`):
#: a slab's planes go in windows of at most this many bytes, each with its own -+km neighbours
SLAB_PLANES_MAX_BYTES = 64 << 20


class _PlaneBatch:
    """Consecutive planes of one C-order array (n, nb, na), for a mode to select, look up (and
    shade) their samples at once (:meth:`.Composite.sample_planes`), then composite plane by plane.

    ``values``: the planes' memory as one 1D span, a sample of plane i at row r, column c at
    ``starts[i] + r * na + c``; the state's rows are as long as the planes', so that sample's pixel
    is row ``position - starts[i] + state_shift`` of the state; ``clear(mask)`` sets False every
    position outside the planes' sample ``blocks`` ({plane: (r0, r1, c0, c1)}); ``ctx`` takes
    gradients of span-numbered samples (None: the mode must need none); ``n_valid``: the samples of
    the blocks.
    """

    def __init__(self, planes, blocks, *, ctx=None, state_shift: int = 0):
        n, nb, na = planes.shape
        self.values = planes.reshape(-1)
        self.starts = np.arange(n + 1, dtype=np.intp) * (nb * na)
        self.state_shift = int(state_shift)
        self.ctx = ctx
        self.n_valid = sum((r1 - r0) * (c1 - c0) for r0, r1, c0, c1 in blocks.values())
        self._blocks = blocks
        self._shape = (n, nb, na)

    def keep_rays(self, mask, rays) -> None:
        """``mask &= rays`` plane by plane, in place: ``rays`` a bool (n,) per row of the state."""
        n, nb, na = self._shape
        ps = nb * na
        r = rays[self.state_shift:self.state_shift + ps]
        for i in range(n):
            seg = mask[i * ps:(i + 1) * ps]
            seg &= r

    def clear(self, mask) -> None:
        """False, in place, at the positions of the span ``mask`` outside every plane's block."""
        n, nb, na = self._shape
        planes = mask.reshape(n, nb, na)
        for i in range(n):
            blk = self._blocks.get(i)
            P = planes[i]
            if blk is None:
                P[...] = False
                continue
            r0, r1, c0, c1 = blk
            P[:r0] = False
            P[r1:] = False
            if c0 > 0:
                P[r0:r1, :c0] = False
            if c1 < na:
                P[r0:r1, c1:] = False


def _gradient_batch(plan, G, Y, m_base: int, items, rect, km: int):
    """A :class:`_PlaneBatch` of the planes from the first to the last of ``items`` ((m, a0, a1, b0,
    b1), m ascending; a plane between them without an item has no block) in the slab-order array
    ``Y`` (plane m at ``Y[m - m_base]``, its -+km neighbours inside), with a gradient context; None
    where a block reaches the planes' edge (its neighbours would wrap)."""
    ra0, ra1, rb0, rb1 = rect
    nb, na = Y.shape[1:]
    ps = nb * na
    m_first, m_last = items[0][0], items[-1][0]
    ou, su, ov, sv = plan.plane_map(float(plan.P_of(m_first)))
    ctx = _SlabSpanContext(plan, G, su, sv, km, Y, (m_first - m_base) * ps, na)
    ka, kb = ctx.ka, ctx.kb
    if not all(b0 - rb0 >= kb and a0 - ra0 >= ka and b1 - rb0 + kb <= nb and a1 - ra0 + ka <= na
               for _, a0, a1, b0, b1 in items):
        return None
    blocks = {m - m_first: (b0 - rb0, b1 - rb0, a0 - ra0, a1 - ra0) for m, a0, a1, b0, b1 in items}
    return _PlaneBatch(Y[m_first - m_base:m_last - m_base + 1], blocks, ctx=ctx)


def _shifted_differences(sel, pairs):
    """``plus.take(sel) - minus.take(sel)`` for each ``(plus, minus)`` pair of 1D views shifted by a
    neighbour offset (the differences of span-numbered samples ``sel``)."""
    out = []
    for plus, minus in pairs:
        d = plus.take(sel)
        d -= minus.take(sel)
        out.append(d)
    return tuple(out)


class _SlabSpanContext(_PlaneContext):
    """Gradients of span-numbered samples of consecutive planes of one array ``Y``: ``sel`` counts
    from ``base`` in its memory, and the neighbours along a, b and m lie ka, kb rows and km planes
    away (parallel rays: every plane has the same scales)."""

    def __init__(self, plan, G, su, sv, km, Y, base: int, na: int):
        super().__init__(plan, G, None, None, None, su, sv, None, km)
        self._Yf = Y.reshape(-1)
        self._base = int(base)
        self._offsets = (self.ka, self.kb * int(na), int(km) * int(Y.shape[1]) * int(Y.shape[2]))

    def span_context(self):
        return self

    def _differences(self, sel):
        Yf, b = self._Yf, self._base
        da, db, dm = _shifted_differences(sel, [(Yf[b + o:], Yf[b - o:]) for o in self._offsets])
        return da, db, dm, np.float32(0.5) / np.float32(self.km)

    def _p_index(self, sel):
        raise NotImplementedError("span-numbered samples of parallel rays only")


#: whole-block gradient differences when at least 1 / this of the block's samples are shaded
_DENSE_GRADIENT_SHARE = 10

#: whole-span gradient differences (else shifted gathers) when at least 1 / this of a span is shaded
_SPAN_GRADIENT_SHARE = 4

#: planes resampled per call by :func:`_dense_transposed_slab` (1: one at a time)
_BATCH_PLANES = 4


def _transposed_ok(plan, mode, lblk, nearest) -> bool:
    """Whether :func:`_dense_transposed_slab` can take this slab: MIP, MinIP or post-classified
    composite without gradients or previous samples, parallel rays, no masks or labels."""
    simple = type(mode) in (MIP, MinIP) or (type(mode) is Composite and not mode.needs_gradient
                                            and not mode.needs_prev and mode.value_source == "scalar")
    return simple and lblk is None and not nearest and not plan.perspective and not plan.need_mask


def _sparse_planes_ok(plan, mode, lblk, nearest) -> bool:
    """Whether a slab's planes can come from :class:`_TransposedPlanes` (scalar values, linear
    interpolation, parallel rays, no labels); gradients and previous samples index them transposed."""
    return mode.value_source == "scalar" and lblk is None and not nearest and not plan.perspective


#: MIP and MinIP fold each resampled batch of planes into one plane before it meets the state
#: (:meth:`.Mode.reduce_planes`): one pass over the state per batch instead of one per plane (bit for
#: bit the same image; one process: oblique MIP 0.90x the time on the chest CT, 0.96x on the phantom,
#: MinIP 0.94x on the chest CT)
STACK_PLANES = True


def _stack_planes(mode, acc_t, Y, chunk, u_origin, c_origin, length, ctx) -> int:
    """The batch ``Y`` ((q, nb, na) over the union of the planes' valid rectangles, whose corner is
    ``u_origin`` = (ua0, ub0)) into the transposed state ``acc_t`` (corner ``c_origin`` = (ca0, cb0))
    through one :meth:`.Mode.reduce_planes`.  Outside its own valid rectangle a plane is set to
    :attr:`.Mode.stack_fill` first, so it leaves those rays as they are (``Y`` is changed).  Returns
    the number of samples (the planes' valid rectangles)."""
    ua0, ub0 = u_origin
    ca0, cb0 = c_origin
    fill = np.float32(mode.stack_fill)
    n_samples = 0
    nb, na = Y.shape[1:]
    for n, (_m, a0, a1, b0, b1) in enumerate(chunk):
        y = Y[n]
        b0, b1, a0, a1 = b0 - ub0, b1 - ub0, a0 - ua0, a1 - ua0
        if b0 > 0:
            y[:b0] = fill
        if b1 < nb:
            y[b1:] = fill
        if a0 > 0:
            y[b0:b1, :a0] = fill
        if a1 < na:
            y[b0:b1, a1:] = fill
        n_samples += (a1 - a0) * (b1 - b0)
    s_loc = {k: arr[ub0 - cb0:ub0 - cb0 + nb, ua0 - ca0:ua0 - ca0 + na] for k, arr in acc_t.items()}
    ctx.valid = None
    mode.sample(s_loc, mode.reduce_planes(Y), length, ctx)
    return n_samples


def _dense_transposed_slab(plan, mode, st, stats, blk, m0, m1, crect, alive=None):
    """One slab over ``crect`` for the modes of :func:`_transposed_ok`, in a transposed copy of the state.

    Planes are resampled ``_BATCH_PLANES`` at a time over ``crect`` by :func:`_resample_t_batch`
    (else one by one over their valid rectangles by :func:`_resample_t`), in C order (nb, na), so the
    per-sample work is aligned in-place ufuncs; each plane composites only its valid rectangle (MIP
    and MinIP fold a batch into one plane first, :func:`_stack_planes`), and the state is copied
    back once.
    """
    ca0, ca1, cb0, cb1 = crect
    acc_t = {k: _swapped(arr[ca0:ca1, cb0:cb1]) for k, arr in st.items()}
    ctx = SampleContext()
    length = np.float32(plan.delta)
    todo = []
    for m in range(m0, m1):
        vr = plan.valid_rect(m)
        a0, a1 = max(vr[0], ca0), min(vr[1], ca1)
        b0, b1 = max(vr[2], cb0), min(vr[3], cb1)
        if a1 > a0 and b1 > b0:
            todo.append((m, a0, a1, b0, b1))
    prep = _PreparedPlanes(plan, blk, [t[0] for t in todo], crect) if _BATCH_PLANES > 1 else None
    batched = UNSHADED_PLANE_BATCHES and hasattr(mode, "sample_planes")
    state_rows = {k: arr.reshape((-1,) + arr.shape[2:]) for k, arr in acc_t.items()} if batched else None
    alive_t = _going_transposed(alive, crect, (cb1 - cb0, ca1 - ca0), ca0, cb0)
    alive_rows = None if alive_t is None else alive_t.reshape(-1)
    for c in range(0, len(todo), _BATCH_PLANES):
        chunk = todo[c:c + _BATCH_PLANES]
        Y = None
        if prep is not None and prep.ok:
            # only the union of the batch's valid rectangles (the planes' rectangles drift along a slab)
            # (oblique MIP: 7 % fewer samples resampled, bit-identical); for a batch, whole rows of the
            # state (0.2 % more samples resampled), so a sample's place gives its pixel's by one offset
            ua0, ua1 = (ca0, ca1) if batched else (min(t[1] for t in chunk), max(t[2] for t in chunk))
            ub0, ub1 = min(t[3] for t in chunk), max(t[4] for t in chunk)
            Y = prep.resample(c, c + len(chunk), (ua0 - ca0, ua1 - ca0, ub0 - cb0, ub1 - cb0))
            stats["samples_interpolated"] += Y.size
            if batched:
                blocks = {n: (b0 - ub0, b1 - ub0, a0 - ca0, a1 - ca0) for n, (m, a0, a1, b0, b1) in enumerate(chunk)}
                batch = _PlaneBatch(Y, blocks, state_shift=(ub0 - cb0) * (ca1 - ca0))
                if mode.sample_planes(state_rows, batch, length, alive_rows=alive_rows):
                    stats["samples"] += batch.n_valid
                    continue
            elif STACK_PLANES and mode.stack_fill is not None and alive_t is None and len(chunk) > 1:
                stats["samples"] += _stack_planes(mode, acc_t, Y, chunk, (ua0, ub0), (ca0, cb0), length, ctx)
                continue
        for n, (m, a0, a1, b0, b1) in enumerate(chunk):
            if Y is None:
                R = _resample_t(plan, blk, m, (a0, a1, b0, b1))
                stats["samples_interpolated"] += R.size
            else:
                R = Y[n, b0 - ub0:b1 - ub0, a0 - ua0:a1 - ua0]
            s_loc = {k: arr[b0 - cb0:b1 - cb0, a0 - ca0:a1 - ca0] for k, arr in acc_t.items()}
            ctx.valid = None if alive_t is None else alive_t[b0 - cb0:b1 - cb0, a0 - ca0:a1 - ca0]
            mode.sample(s_loc, R, length, ctx)
            stats["samples"] += (a1 - a0) * (b1 - b0)
    for k, arr in st.items():
        _put_swapped(arr[ca0:ca1, cb0:cb1], acc_t[k])


class _TransposedPlanes:
    """Planes of one slab over ``rect`` in C order (nb, na), resampled ``_BATCH_PLANES`` at a time on demand.

    For the compact path of the modes of :func:`_transposed_ok`: the batched sparse products of
    :func:`_resample_t_batch` (else one plane at a time by :func:`_resample_t`); samples are then
    gathered from the flat plane at transposed offsets.
    """

    transposed = True

    def __init__(self, plan, blk, rect, stats, keep: int = 0):
        self.plan, self.blk, self.rect, self.stats = plan, blk, rect, stats
        self.keep = int(keep)  # planes below m - keep are dropped (gradients reuse m -+ km)
        self.cache = {}
        self.wanted = None

    def slab(self, m_first: int, m_last: int):
        """Planes ``m_first .. m_last`` in one C-order array (n, nb, na), resampled
        ``_BATCH_PLANES`` at a time straight into it (the same products, so the same values as
        one by one), or None where they do not take the batched sparse path.  One span of memory
        then holds a run of planes and their neighbours: a sample's neighbours along a, b and m lie
        at fixed offsets from it."""
        ms = list(range(int(m_first), int(m_last) + 1))
        if not ms:
            return None
        prep = _PreparedPlanes(self.plan, self.blk, ms, self.rect)
        if not prep.ok:
            return None
        a0, a1, b0, b1 = self.rect
        Y = np.zeros((len(ms), b1 - b0, a1 - a0), np.float32)
        for i in range(0, len(ms), _BATCH_PLANES):
            j = min(i + _BATCH_PLANES, len(ms))
            prep.resample(i, j, out=Y[i:j])
        self.stats["samples_interpolated"] += Y.size
        return Y

    def want(self, ms):
        """The planes the slab will ask for, in order (batches are cut from this list)."""
        self.wanted = sorted(set(ms))
        self._pos = {m: n for n, m in enumerate(self.wanted)}
        self._prep = None

    def __call__(self, m):
        hit = self.cache.get(m)
        if hit is not None:
            if self.keep == 0:
                del self.cache[m]
            return hit
        Y = None
        ms = [m]
        i = self._pos.get(m) if self.wanted is not None else None
        if i is not None:
            # the next planes of the list that are not resampled yet, consecutive
            j = i + 1
            while j < min(i + _BATCH_PLANES, len(self.wanted)) and self.wanted[j] not in self.cache:
                j += 1
            ms = self.wanted[i:j]
            if len(ms) > 1:
                if self._prep is None:
                    self._prep = _PreparedPlanes(self.plan, self.blk, self.wanted, self.rect)
                if self._prep.ok:
                    Y = self._prep.resample(i, j)
        if Y is None:
            R = _resample_t(self.plan, self.blk, m, self.rect)
            self.stats["samples_interpolated"] += R.size
            out = {m: R}
        else:
            self.stats["samples_interpolated"] += Y.size
            out = {mm: Y[n] for n, mm in enumerate(ms)}
        if self.keep:
            for old in [k for k in self.cache if k < m - self.keep]:
                del self.cache[old]
            self.cache.update(out)
        else:
            self.cache.update({k: v for k, v in out.items() if k != m})
        return out[m]


def _compact_slab(plan, mode, st_flat, stats, plane, rect, m0, m1, G, active, interior, level, tile_pix, cnt_tile,
                  lblk, nearest, km, transposed: bool = False, alive=None):
    """Gather the active tiles' rays into compact groups and composite them plane by plane
    (``alive``: where given, only the rays it marks True; the others' samples count as terminated).

    ``transposed``: ``plane(m)`` returns (nb, na) C-order planes (:class:`_TransposedPlanes`), for the
    modes of :func:`_transposed_ok` only (no gradients, previous samples or labels).
    """
    ra0, ra1, rb0, rb1 = rect
    rw = rb1 - rb0
    rh = ra1 - ra0
    NA, NB = plan.NA, plan.NB
    needs_grad = mode.needs_gradient
    needs_prev = mode.needs_prev
    is_par = not plan.perspective
    groups = []
    act_flat = active.reshape(-1)
    int_flat = interior.reshape(-1)
    lev_flat = level.reshape(-1)
    for lev in np.unique(lev_flat[act_flat]):
        for inner in (True, False):
            sel = np.flatnonzero(act_flat & (int_flat == inner) & (lev_flat == lev))
            if sel.size == 0:
                continue
            pix = tile_pix[sel].reshape(-1)
            if alive is not None:
                going = alive.reshape(-1)[pix]
                if not going.all():
                    gone = pix[~going]
                    left = np.minimum(plan.me.reshape(-1)[gone], m1) - np.maximum(plan.mf.reshape(-1)[gone], m0)
                    stats["samples_terminated"] += int(np.maximum(left, 0).sum()) // (1 << int(lev))
                    pix = pix[going]
                    if pix.size == 0:
                        continue
            pa = pix // NB
            pb = pix % NB
            if transposed:
                rel = (np.clip(pb, rb0, rb1 - 1) - rb0) * rh + (np.clip(pa, ra0, ra1 - 1) - ra0)
            else:
                rel = (np.clip(pa, ra0, ra1 - 1) - ra0) * rw + (np.clip(pb, rb0, rb1 - 1) - rb0)
            g = {"pix": pix, "pa": pa, "pb": pb, "rel": rel, "level": int(lev), "interior": inner,
                 "st": {k: a[pix] for k, a in st_flat.items()}}
            if not inner or lev > 0 or needs_prev:
                g["mf"] = plan.mf.reshape(-1)[pix]
                g["me"] = plan.me.reshape(-1)[pix]
            if not is_par:
                g["delta"] = plan.delta.reshape(-1)[pix]
            groups.append(g)
    delta = np.float32(plan.delta) if is_par else None
    if transposed and plane.wanted is None:
        plane.want([m for m in range(m0, m1) if any((m - m0) % (1 << g["level"]) == 0 for g in groups)])
    for m in range(m0, m1):
        todo = [g for g in groups if (m - m0) % (1 << g["level"]) == 0]
        if not todo:
            continue
        R = plane(m)
        Rf = R.reshape(R.shape[0] * R.shape[1], *R.shape[2:])
        Rprev = plane(m - 1) if needs_prev else None
        Rp = plane(m - km) if needs_grad else None
        Rn = plane(m + km) if needs_grad else None
        P = float(plan.P_of(m))
        ou, su, ov, sv = plan.plane_map(P)
        lab_plane = None
        if lblk is not None:
            lab_plane = _resample(plan, lblk, m, rect, True)
        for g in todo:
            rel = g["rel"]
            v = Rf.take(rel, axis=0)
            k = 1 << g["level"]

            ctx = _PlaneContext(plan, G, Rp, R, Rn, su, sv, m + plan.off, km, rel=rel, pix=g["pix"],
                                transposed=transposed)
            base = delta if is_par else g["delta"]
            if g["interior"] and g["level"] == 0:
                length = base
                n_valid = rel.size
            else:
                cnt = np.minimum(np.minimum(m + k, m1), g["me"]) - np.maximum(m, g["mf"])
                ok = cnt > 0
                if g["interior"]:
                    length = base * np.float32(min(k, m1 - m))
                    n_valid = rel.size
                else:
                    ctx.valid = ok
                    if g["level"] == 0:
                        length = base
                    else:
                        length = base * np.maximum(cnt, 0).astype(np.float32)
                    n_valid = int(np.count_nonzero(ok))
            if needs_prev:
                ctx.prev = Rprev.reshape(Rf.shape).take(rel, axis=0)
                ctx.prev_valid = (g["mf"] <= m - 1) & (g["me"] > m - 1)
            if lab_plane is not None:
                ctx.labels = lab_plane.reshape(-1).take(rel)
            mode.sample(g["st"], v, length, ctx)
            stats["samples"] += n_valid
            stats["samples_compact"] += n_valid
    for g in groups:
        for key, a in st_flat.items():
            a[g["pix"]] = g["st"][key]
