"""The reference ray caster: one ray per pixel, trilinear samples at a fixed step in mm.

Vectorised over rays (chunks of a few thousand, compacted as rays finish),
never over samples of one ray.  It is the accuracy reference for the
slice-order engine (:mod:`.shearwarp`) and supports every mode and every
effort control:

* exact path coverage: samples at the midpoints of cells of ``step_mm``
  from the ray's entry, the last cell shortened to end exactly at the exit
  (pre-integration: samples at cell boundaries, segments between them);
* early ray termination (the mode's threshold);
* empty-space skipping: a sample whose min-max brick the mode ignores jumps
  to the first sample after the ray leaves that brick (exact: the skipped
  samples all lie in the brick);
* beta-acceleration (Danskin & Hanrahan 1992): the step is multiplied by
  ``2**floor(log2(1 / (1 - A)))`` (capped) as the accumulated opacity A grows.
"""

from __future__ import annotations

import time

import numpy as np

from ..small_linalg import inv3, rows_times
from .geometry import ClipRegion, ray_intervals
from .modes import Mode, SampleContext
from .sampling import gradient_points, sample_points

__all__ = ["raycast"]


class _RayContext(SampleContext):
    def __init__(self, vox, pos, minv_t, view, t, interpolation, labels=None):
        self._vox = vox
        self._pos = pos
        self._minv_t = minv_t
        self._view = view
        self._t = t
        self._interp = interpolation
        self.labels = labels

    def gradient(self, sel):
        return gradient_points(self._vox, self._pos[sel], self._minv_t, interpolation=self._interp).T.copy()

    def view(self, sel):
        return self._view[sel].T.copy()

    def depth(self, sel):
        return self._t[sel]


def _preclassified_points(vox, ijk, mode: Mode, minv_t, view):
    """Trilinear interpolation of classified (and pre-shaded) voxel channels at points."""
    n = np.asarray(vox.shape)
    p = np.asarray(ijk)
    out = np.zeros((p.shape[0], 4), np.float32)
    lo, fr = [], []
    for a in range(3):
        c = np.clip(p[:, a], 0.0, n[a] - 1.0)
        f = np.floor(c)
        lo.append(f.astype(np.intp))
        fr.append((c - f).astype(np.float32))
    for da in (0, 1):
        for db in (0, 1):
            for dc in (0, 1):
                ii = np.minimum(lo[0] + da, n[0] - 1)
                jj = np.minimum(lo[1] + db, n[1] - 1)
                kk = np.minimum(lo[2] + dc, n[2] - 1)
                w = ((fr[0] if da else 1 - fr[0]) * (fr[1] if db else 1 - fr[1]) * (fr[2] if dc else 1 - fr[2]))
                vals = vox[ii, jj, kk].astype(np.float32)
                centres = np.stack([ii, jj, kk], axis=1).astype(np.float64)

                def grad_fn(sel, centres=centres):
                    return gradient_points(vox, centres[sel], minv_t, interpolation="nearest").T.copy()

                vsub = view if np.ndim(view) == 1 else np.ascontiguousarray(np.asarray(view).T)
                ch = mode.voxel_channels(vals, grad_fn, vsub)
                out += w[:, None] * ch
    return out


def _beta_multiplier(alpha, beta_max: int):
    t = np.maximum(1.0 - alpha, 1e-6)
    lev = np.floor(np.log2(1.0 / t)).astype(np.int64)
    return np.minimum(np.left_shift(1, np.clip(lev, 0, 30)), beta_max)


def raycast(volume, camera, mode: Mode, *, step_mm: float, region: ClipRegion, interpolation: str = "linear",
            skipping: bool = True, bricks=None, beta: int | None = None, labels=None, chunk_rays: int = 16384,
            progress=None):
    """Render with one ray per pixel.

    Returns ``(out, stats)``: ``out`` is the mode's result dict with images
    shaped (H, W[, C]); ``stats`` counts samples, skipped samples, rays
    terminated early and seconds.
    """
    t_start = time.perf_counter()
    vox = volume.voxels
    w, h = camera.image_size
    o, d = camera.pixel_rays()
    o = o.reshape(-1, 3)
    d = d.reshape(-1, 3)
    a = volume.affine
    minv = inv3(a[:3, :3])
    o_idx = rows_times(o - a[:3, 3], minv.T)
    d_idx = rows_times(d, minv.T)
    t_in, t_out = ray_intervals(o_idx, d_idx, region, t_min=0.0)
    n_rays = o.shape[0]
    hit = np.flatnonzero(t_out > t_in + 1e-9)
    st_full = mode.init_state((n_rays,))
    step = float(step_mm)
    boundary = mode.plane_offset == 0.0
    stats = {"samples": 0, "samples_skipped": 0, "samples_terminated": 0, "rays_terminated_early": 0,
             "samples_brute_force": 0, "rays": int(hit.size)}
    score = None
    thr_fixed = 0.5
    if skipping and bricks is not None:
        score = mode.brick_score(bricks)
    per_ray_thr = score is not None and mode.skip_measure(mode.init_state((1,))) is not None
    nb = None if bricks is None else np.asarray(bricks.grid_shape)
    B = None if bricks is None else bricks.brick
    alive_fn = mode.alive
    minv_t = minv.T
    lab = labels
    for c0 in range(0, hit.size, chunk_rays):
        ids = hit[c0:c0 + chunk_rays]
        k = ids.size
        st = {key: arr[ids].copy() for key, arr in st_full.items()}
        ti = t_in[ids]
        to = t_out[ids]
        length = to - ti
        n_full = np.floor(length / step + 1e-9).astype(np.int64)
        rem = length - n_full * step
        has_rem = rem > 1e-6 * step
        if boundary:
            end = n_full + has_rem  # index of the last point (t_out)
        else:
            end = n_full + has_rem  # number of cells
        stats["samples_brute_force"] += int((end + (1 if boundary else 0)).sum())
        cur = np.full(k, -1 if boundary else 0, np.int64)
        prev = np.zeros(k, np.float32) if (mode.needs_prev or boundary) else None
        prev_ok = np.zeros(k, bool)
        oi = o_idx[ids]
        di = d_idx[ids]
        view_all = -d[ids]
        act = np.arange(k)
        while act.size:
            ca = cur[act]
            ea = end[act]
            if beta and mode.rgba:
                kk = _beta_multiplier(st["rgba"][act, 3], beta)
            else:
                kk = np.ones(act.size, np.int64)
            if boundary:
                m2 = np.where(ca < 0, 0, np.minimum(ca + kk, ea))
            else:
                m2 = np.minimum(ca + kk, ea)
            tia = ti[act]
            toa = to[act]
            t0 = np.minimum(tia + np.maximum(ca, 0) * step, toa)
            t1 = np.minimum(tia + m2 * step, toa)
            x_t = t1 if boundary else 0.5 * (t0 + t1)
            seg = t1 - t0
            pos = oi[act] + x_t[:, None] * di[act]
            jumped = act[:0]
            if score is not None:
                bidx = [np.clip(np.floor(pos[:, ax] / B), 0, nb[ax] - 1).astype(np.int64) for ax in range(3)]
                sc = score[bidx[0], bidx[1], bidx[2]]
                if per_ray_thr:
                    empty = sc <= mode.skip_measure({key: arr[act] for key, arr in st.items()})
                else:
                    empty = sc <= thr_fixed
                if np.any(empty):
                    e_idx = np.flatnonzero(empty)
                    p = pos[e_idx]
                    dd = di[act[e_idx]]
                    texit = np.full(e_idx.size, np.inf)
                    for ax in range(3):
                        b = bidx[ax][e_idx].astype(np.float64)
                        hi_b = np.where(b >= nb[ax] - 1, np.inf, (b + 1) * B)
                        lo_b = np.where(b <= 0, -np.inf, b * B)
                        dax = dd[:, ax]
                        safe = np.where(np.abs(dax) > 1e-15, dax, 1.0)
                        tp = np.where(dax > 1e-15, (hi_b - p[:, ax]) / safe,
                                      np.where(dax < -1e-15, (lo_b - p[:, ax]) / safe, np.inf))
                        texit = np.minimum(texit, tp)
                    rel = (x_t[e_idx] + texit - tia[e_idx]) / step
                    rel = np.minimum(rel, ea[e_idx].astype(np.float64) + 2.0)  # leaves the volume
                    if boundary:
                        j_last = np.minimum(np.ceil(rel - 1e-9).astype(np.int64) - 1, ea[e_idx])
                        jump = j_last > m2[e_idx]
                        newcur = j_last - 1
                    else:
                        j = np.minimum(np.ceil(rel - 0.5 - 1e-9).astype(np.int64), ea[e_idx])
                        jump = j > ca[e_idx]
                        newcur = j
                    if np.any(jump):
                        jj = e_idx[jump]
                        nc = newcur[jump]
                        old = np.maximum(ca[jj], -1) if boundary else ca[jj]
                        stats["samples_skipped"] += int(np.maximum(nc - old, 0).sum())
                        jumped = act[jj]
                        cur[jumped] = nc
                        if hasattr(mode, "interrupt"):
                            mode.interrupt(st, jumped)
                        if prev is not None:
                            prev_ok[jumped] = False
                        keep = np.ones(act.size, bool)
                        keep[jj] = False
                        keep = np.flatnonzero(keep)
                        act = act[keep]
                        m2, x_t, seg, pos = m2[keep], x_t[keep], seg[keep], pos[keep]
            if act.size:
                if mode.value_source == "tau_rgb":
                    v = _preclassified_points(vox, pos, mode, minv_t, view_all[act])
                else:
                    v = sample_points(vox, pos, interpolation=interpolation)
                sub = {key: arr[act] for key, arr in st.items()}
                ctx = _RayContext(vox, pos, minv_t, view_all[act], x_t, interpolation)
                if lab is not None:
                    ctx.labels = sample_points(lab, pos, interpolation="nearest").astype(np.int64)
                if prev is not None:
                    ctx.prev = prev[act]
                    ctx.prev_valid = prev_ok[act]
                mode.sample(sub, v, seg.astype(np.float32), ctx)
                for key in st:
                    st[key][act] = sub[key]
                stats["samples"] += int(act.size)
                if prev is not None:
                    if v.ndim == 1:
                        prev[act] = v
                    prev_ok[act] = True
                cur[act] = m2
                go = cur[act] < end[act]
                if alive_fn is not None:
                    al = alive_fn(sub)
                    if al is not None:
                        dead = go & ~al
                        if np.any(dead):
                            di_ = act[dead]
                            stats["rays_terminated_early"] += int(di_.size)
                            stats["samples_terminated"] += int((end[di_] - cur[di_]).sum())
                        go &= al
                act = act[go]
            if jumped.size:
                jumped = jumped[cur[jumped] < end[jumped]]
                act = np.sort(np.concatenate([act, jumped]))
        for key, arr in st_full.items():
            arr[ids] = st[key]
        if progress:
            progress(min(1.0, (c0 + k) / max(hit.size, 1)), "ray casting")
    out = mode.finish(st_full)
    shaped = {}
    for key, arr in out.items():
        shaped[key] = arr.reshape((h, w) + arr.shape[1:])
    stats["seconds"] = time.perf_counter() - t_start
    stats["engine"] = "raycast"
    stats["step_mm"] = step
    return shaped, stats
