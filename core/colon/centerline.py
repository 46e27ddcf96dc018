"""Centerline: a minimal-cost path penalised by closeness to the wall.

After Bitter et al. 2000 (penalised-distance Dijkstra) with a scale-free
penalty: a voxel costs ``(Ds_max / Ds)^q`` per mm travelled, so the cheapest
path from start to end follows the ridge of the wall distance ``Ds`` in wide
and narrow parts alike.  The voxel path is then smoothed (Gaussian along
the arc length), pulled back onto the ridge of ``Ds`` in the plane normal to
the path ("centering", a few projected gradient steps), then moved towards
the area centroids of its normal cross-sections (so that a polyp or fold on
one side does not pull it off the tube's axis, as it does the ridge),
checked to stay inside the lumen, and resampled at a fixed step in mm.

The default start and end are the two geodesically extremal points of the
segment, as found by :func:`~.segment.segment_lumen` (oriented along the
colon); user points (LPS mm) override them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from ..errors import ValidationError
from ._grid import as_point3, as_points3, index_to_mm, nearest_true, node_index, positive, report, trilinear, voxel_graph
from .potential import DEFAULT_MAX_NODES, working_grid

__all__ = [
    "Centerline",
    "extract_centerline",
    "extract_centerlines",
    "resample_polyline",
    "polyline_distance",
]

Progress = Callable[[float, str], None]


# ---------------------------------------------------------------------- polylines
def _arclength(p: np.ndarray) -> np.ndarray:
    if p.shape[0] == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def resample_polyline(points, *, step_mm: float) -> np.ndarray:
    """Points at equal arc-length steps (<= ``step_mm``) from the first to the last point."""
    p = as_points3(points, "points")
    step = positive(step_mm, "step_mm")
    s = _arclength(p)
    if p.shape[0] < 2 or s[-1] == 0:
        return p.copy()
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    keep = np.concatenate([[True], np.diff(s) > 0])
    out = np.stack([np.interp(t, s[keep], p[keep, a]) for a in range(3)], axis=1)
    # a last segment shorter than the arc length's rounding is dropped with the repeated lengths:
    # the last sample is the last point all the same (it moves by less than that rounding)
    out[-1] = p[-1]
    return out


def polyline_distance(points, polyline) -> np.ndarray:
    """Distance from each point (N, 3) to the nearest point of a polyline (M, 3), exact per segment."""
    p = as_points3(points, "points")
    q = as_points3(polyline, "polyline")
    if q.shape[0] == 1:
        return np.linalg.norm(p - q[0], axis=1)
    a = q[:-1]
    b = q[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    out = np.full(p.shape[0], np.inf)
    chunk = max(1, 4_000_000 // max(a.shape[0], 1))
    for i in range(0, p.shape[0], chunk):
        pp = p[i:i + chunk, None, :]
        t = np.clip(np.sum((pp - a[None]) * ab[None], axis=2) / L2[None], 0.0, 1.0)
        d = np.linalg.norm(pp - (a[None] + t[..., None] * ab[None]), axis=2)
        out[i:i + chunk] = d.min(axis=1)
    return out


def _smooth_polyline(p: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing of coordinates along the samples, ends held in place."""
    if sigma_samples <= 0 or p.shape[0] < 3:
        return p.copy()
    # reflect-odd padding keeps the ends fixed and straight-line extrapolated
    pad = int(np.ceil(4 * sigma_samples))
    pad = min(pad, p.shape[0] - 1)
    head = 2 * p[0] - p[pad:0:-1]
    tail = 2 * p[-1] - p[-2:-pad - 2:-1]
    ext = np.concatenate([head, p, tail])
    sm = ndimage.gaussian_filter1d(ext, sigma_samples, axis=0, mode="nearest")
    out = sm[pad:pad + p.shape[0]]
    out[0], out[-1] = p[0], p[-1]
    return out


# ---------------------------------------------------------------------- the path
@dataclass
class Centerline:
    """A centerline polyline in LPS millimetres.

    Attributes
    ----------
    points_mm : (M, 3) float, LPS, equally spaced by about ``step_mm``
    radius_mm : (M,) float, wall distance Ds at each point
    segment : int, the lumen segment it runs in (1-based)
    step_mm : float, resampling step
    start_mm, end_mm : (3,), the requested ends (snapped into the lumen)
    """

    points_mm: np.ndarray
    radius_mm: np.ndarray
    segment: int = 1
    step_mm: float = 1.0
    start_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    end_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.points_mm = as_points3(self.points_mm, "centerline points")
        self.radius_mm = np.asarray(self.radius_mm, dtype=np.float64).reshape(-1)
        if self.radius_mm.shape[0] != self.points_mm.shape[0]:
            raise ValidationError("centerline radius_mm must have one value per point")

    @property
    def arclength_mm(self) -> np.ndarray:
        return _arclength(self.points_mm)

    @property
    def length_mm(self) -> float:
        s = self.arclength_mm
        return float(s[-1]) if s.size else 0.0

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])

    def tangents(self) -> np.ndarray:
        """Unit tangents (M, 3) by central differences."""
        p = self.points_mm
        if p.shape[0] < 2:
            return np.tile([0.0, 0.0, 1.0], (p.shape[0], 1))
        t = np.gradient(p, axis=0)
        n = np.linalg.norm(t, axis=1, keepdims=True)
        return t / np.maximum(n, 1e-12)

    def point_at(self, s_mm) -> np.ndarray:
        """Points at arc lengths ``s_mm`` (clipped to the path), (K, 3)."""
        s = np.atleast_1d(np.asarray(s_mm, dtype=np.float64))
        a = self.arclength_mm
        s = np.clip(s, 0.0, a[-1])
        return np.stack([np.interp(s, a, self.points_mm[:, k]) for k in range(3)], axis=1)

    def radius_at(self, s_mm) -> np.ndarray:
        s = np.atleast_1d(np.asarray(s_mm, dtype=np.float64))
        return np.interp(np.clip(s, 0, self.length_mm), self.arclength_mm, self.radius_mm)

    def nearest(self, points_mm):
        """``(arc_length_mm, distance_mm)`` of the nearest path point to each query point."""
        from scipy.spatial import cKDTree

        p = as_points3(points_mm, "points_mm")
        dense = resample_polyline(self.points_mm, step_mm=max(self.step_mm / 4, 1e-3))
        tree = cKDTree(dense)
        d, k = tree.query(p)
        return _arclength(dense)[k], d

    def reversed(self) -> "Centerline":
        return Centerline(self.points_mm[::-1].copy(), self.radius_mm[::-1].copy(), self.segment, self.step_mm,
                          self.end_mm.copy(), self.start_mm.copy())

    def to_dict(self) -> dict:
        return {
            "coordinates": "LPS",
            "units": "mm",
            "segment": int(self.segment),
            "step_mm": float(self.step_mm),
            "length_mm": round(self.length_mm, 3),
            "start_mm": [round(float(x), 4) for x in self.start_mm],
            "end_mm": [round(float(x), 4) for x in self.end_mm],
            "points_mm": [[round(float(x), 4) for x in p] for p in self.points_mm],
            "radius_mm": [round(float(r), 4) for r in self.radius_mm],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Centerline":
        try:
            if d.get("coordinates", "LPS") != "LPS" or d.get("units", "mm") != "mm":
                raise ValidationError("centerline JSON must be in LPS millimetres")
            return cls(np.asarray(d["points_mm"], float), np.asarray(d["radius_mm"], float), int(d.get("segment", 1)),
                       float(d.get("step_mm", 1.0)), np.asarray(d.get("start_mm", d["points_mm"][0]), float),
                       np.asarray(d.get("end_mm", d["points_mm"][-1]), float))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValidationError(f"not a centerline record: {exc}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def _ds_gradient(ds: np.ndarray, p_idx: np.ndarray, sp: np.ndarray) -> np.ndarray:
    """Gradient of trilinear Ds in index-mm space at continuous indices (N, 3) -> (N, 3) per mm."""
    g = np.zeros_like(p_idx)
    for ax in range(3):
        e = np.zeros(3)
        e[ax] = 0.5
        g[:, ax] = (trilinear(ds, p_idx + e) - trilinear(ds, p_idx - e)) / sp[ax]
    return g


def _center(points_imm: np.ndarray, ds: np.ndarray, sp: np.ndarray, *, iterations: int, step_mm: float) -> np.ndarray:
    """Move points (index*spacing coordinates) up the Ds ridge within their normal planes."""
    p = points_imm.copy()
    if p.shape[0] < 3 or iterations <= 0:
        return p
    h0 = 0.5 * float(sp.min())
    for it in range(iterations):
        t = np.gradient(p, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        g = _ds_gradient(ds, p / sp, sp)
        g -= np.sum(g * t, axis=1, keepdims=True) * t
        n = np.linalg.norm(g, axis=1, keepdims=True)
        eta = h0 * (1.0 - it / iterations) + 0.05 * h0
        move = np.where(n > 1e-6, g / np.maximum(n, 1e-12), 0.0) * eta * np.minimum(n, 1.0)
        move[0] = move[-1] = 0.0
        p += move
        p = _smooth_polyline(p, 1.0)
    return p


def _normal_frames(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) spanning the plane normal to each unit tangent."""
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(t, ref)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    return u, np.cross(t, u)


def _section_offsets(p: np.ndarray, t: np.ndarray, inside: np.ndarray, ds: np.ndarray, sp: np.ndarray, *,
                     n_rays: int = 48, chunk: int = 256) -> np.ndarray:
    """In-plane vector (N, 3) from each point to the centroid of its lumen cross-section.

    The cross-section is the part of the plane normal to ``t`` that the
    point sees (rays cast until they leave the lumen, boundary found at
    sub-voxel precision on the trilinear mask), each ray capped at twice
    the point's wall distance so that a plane cutting a neighbouring
    branch or loop does not count it.  The area centroid of that
    star-shaped region moves much less than the ridge of the wall distance
    when a polyp or a fold bulges in from one side.
    """
    dr = 0.5 * float(sp.min())
    th = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    cs, sn = np.cos(th), np.sin(th)
    u, v = _normal_frames(t)
    r0 = trilinear(ds, p / sp)
    out = np.zeros_like(p)
    r_all = np.maximum(2.0 * r0, 2 * dr)
    for a in range(0, p.shape[0], chunk):
        b = min(a + chunk, p.shape[0])
        rmax = float(r_all[a:b].max())
        rho = np.arange(0.0, rmax + dr, dr)
        d = cs[None, :, None] * u[a:b, None, :] + sn[None, :, None] * v[a:b, None, :]  # (n, rays, 3)
        q = p[a:b, None, None, :] + rho[None, None, :, None] * d[:, :, None, :]  # (n, rays, samples, 3)
        val = trilinear(inside, (q / sp).reshape(-1, 3)).reshape(q.shape[:3])
        val[:, :, 0] = np.maximum(val[:, :, 0], 1.0)
        below = val < 0.5
        below |= rho[None, None, :] > r_all[a:b, None, None]
        below[:, :, -1] = True
        k = np.argmax(below, axis=2)  # first sample outside (>= 1)
        v1 = np.take_along_axis(val, k[..., None], axis=2)[..., 0]
        v0 = np.take_along_axis(val, (k - 1)[..., None], axis=2)[..., 0]
        frac = np.clip((v0 - 0.5) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
        edge = np.minimum((k - 1 + frac) * dr, r_all[a:b, None])
        w2 = np.sum(edge ** 2, axis=1)
        cu = (2.0 / 3.0) * np.sum(edge ** 3 * cs[None], axis=1) / np.maximum(w2, 1e-12)
        cv = (2.0 / 3.0) * np.sum(edge ** 3 * sn[None], axis=1) / np.maximum(w2, 1e-12)
        out[a:b] = cu[:, None] * u[a:b] + cv[:, None] * v[a:b]
    return out


def _center_sections(points_imm: np.ndarray, inside: np.ndarray, ds: np.ndarray, sp: np.ndarray, *,
                     iterations: int, step_mm: float, max_shift: float = 0.3) -> np.ndarray:
    """Move points (index*spacing coordinates) towards the centroids of their normal cross-sections.

    Tangents and centroid offsets are both averaged along the path over a
    window of about half the lumen radius, so that the thin folds (which a
    slightly tilted plane cuts on one side only) cannot start a wiggle.
    """
    p = points_imm.copy()
    if p.shape[0] < 3 or iterations <= 0:
        return p
    ridge = points_imm
    reach = max_shift * trilinear(ds, ridge / sp)
    for _ in range(iterations):
        r = trilinear(ds, p / sp)
        win = max(0.5 * float(np.median(r)), 2.0 * float(sp.max())) / step_mm
        t = np.gradient(_smooth_polyline(p, win), axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        move = _section_offsets(p, t, inside, ds, sp)
        move = _smooth_polyline(move, win)
        move -= np.sum(move * t, axis=1, keepdims=True) * t
        move[0] = move[-1] = 0.0
        # stay within a fraction of the local radius of the ridge: the
        # correction is for a bulge from one side, not for leaving the tube
        shift = p + move - ridge
        length = np.linalg.norm(shift, axis=1)
        p = ridge + shift * np.minimum(1.0, reach / np.maximum(length, 1e-12))[:, None]
    return p


def extract_centerline(
    lumen,
    *,
    segment: int | None = None,
    start_mm=None,
    end_mm=None,
    step_mm: float = 1.0,
    smoothing_mm: float | None = None,
    wall_exponent: float = 3.0,
    centering_iterations: int = 20,
    section_iterations: int = 6,
    trim_ends: bool = True,
    ds_mm: np.ndarray | None = None,
    edt: str = "auto",
    max_nodes: int = DEFAULT_MAX_NODES,
    progress: Progress | None = None,
) -> Centerline:
    """The centerline of one lumen segment from start to end.

    Parameters
    ----------
    lumen : LumenSegmentation
    segment : int, optional
        Segment (1-based).  Default: the one containing ``start_mm``, else 1.
    start_mm, end_mm : 3 floats, LPS, optional
        Path ends (snapped to the nearest lumen voxel of the segment).
        Default: the segment's extremal ends, in colon order.
    step_mm : float
        Spacing of the output points.
    smoothing_mm : float, optional
        Gaussian sigma along the path; default 2 voxels (largest spacing).
    wall_exponent : float
        ``q`` of the node cost ``(Ds_max / Ds)^q``; larger hugs the ridge harder.
    centering_iterations : int
        Projected gradient steps up the Ds ridge after smoothing (0: none).
    section_iterations : int
        Then steps towards the area centroids of the normal cross-sections
        (averaged along the path over about half the lumen radius, each
        point kept within 0.3 of its radius of the ridge; 0: none).  A
        polyp or fold bulging in from one side pushes the Ds ridge away by
        about half its height; the centroid moves far less, so the path
        stays near the tube's axis.
    trim_ends : bool
        At an automatic end inside a blind end (cecum, capped tube), walk
        in until the inscribed radius stops growing: the path starts at the
        end of the medial axis, not near the wall.
    ds_mm : array, optional
        Precomputed wall distance of ``lumen.mask``.
    max_nodes : int
        Above this many lumen voxels the Dijkstra runs on a sub-sampled grid
        (the smoothing and centering then work at full resolution).

    Returns
    -------
    Centerline
    """
    step_mm = positive(step_mm, "step_mm")
    q = float(wall_exponent)
    if not np.isfinite(q) or q < 0:
        raise ValidationError(f"wall_exponent must be >= 0, got {wall_exponent!r}")
    sp = np.asarray(lumen.spacing_mm, dtype=np.float64)
    smoothing = 2.0 * float(sp.max()) if smoothing_mm is None else float(smoothing_mm)
    if not np.isfinite(smoothing) or smoothing < 0:
        raise ValidationError(f"smoothing_mm must be >= 0, got {smoothing_mm!r}")
    if segment is None:
        if start_mm is not None:
            k = nearest_true(lumen.mask, lumen.patient_to_index(as_point3(start_mm, "start_mm")), spacing_mm=sp)[0]
            segment = int(lumen.labels[tuple(k)])
        else:
            segment = 1
    mask = lumen.segment_mask(segment)
    seg = lumen.segments[int(segment) - 1]
    start = seg.ends_mm[0] if start_mm is None else as_point3(start_mm, "start_mm")
    end = seg.ends_mm[1] if end_mm is None else as_point3(end_mm, "end_mm")

    report(progress, 0.0, "distance from the wall")
    if ds_mm is None:
        ds_mm = lumen.wall_distance(backend=edt)
    ds = np.where(mask, ds_mm, 0).astype(np.float32)

    report(progress, 0.2, "penalised shortest path")
    f, o = working_grid(mask, max_nodes=max_nodes)
    mw = mask[o::f, o::f, o::f] if f > 1 else mask
    dsw = ds[o::f, o::f, o::f] if f > 1 else ds
    index_map, coords = node_index(mw)
    d_nodes = dsw[tuple(coords.T)].astype(np.float64)
    d_min = 0.5 * float(sp.min())
    cost = (float(d_nodes.max()) / np.maximum(d_nodes, d_min)) ** q
    graph = voxel_graph(mw, spacing_mm=sp * f, node_cost=cost, index_map=index_map)
    a_idx = lumen.patient_to_index(start)
    b_idx = lumen.patient_to_index(end)
    a = nearest_true(mw, (a_idx - o) / f, spacing_mm=sp)[0]
    b = nearest_true(mw, (b_idx - o) / f, spacing_mm=sp)[0]
    na, nb = int(index_map[tuple(a)]), int(index_map[tuple(b)])
    dist, pred = dijkstra(graph, directed=True, indices=na, return_predecessors=True)
    if not np.isfinite(dist[nb]):
        raise ValidationError("start and end are not connected inside the lumen segment")
    chain = [nb]
    while chain[-1] != na:
        chain.append(int(pred[chain[-1]]))
    chain = chain[::-1]
    path_idx = coords[np.array(chain)] * f + o  # crop indices
    del graph, dist, pred
    # exact ends, snapped into the full-resolution segment
    a_full = nearest_true(mask, a_idx, spacing_mm=sp)[0]
    b_full = nearest_true(mask, b_idx, spacing_mm=sp)[0]
    path_idx = np.vstack([a_full, path_idx, b_full]).astype(np.float64)

    report(progress, 0.6, "smoothing and centering")
    pm = path_idx * sp  # index-mm space (axis-aligned, spacing applied)
    h = 0.5 * float(sp.min())
    dense = resample_polyline(pm, step_mm=h)
    raw = dense.copy()
    dense = _smooth_polyline(dense, smoothing / h)
    dense = resample_polyline(dense, step_mm=min(step_mm, 2 * h))
    dense = _center(dense, ds, sp, iterations=int(centering_iterations), step_mm=step_mm)
    dense = _center_sections(dense, mask.astype(np.float32), ds, sp, iterations=int(section_iterations),
                             step_mm=min(step_mm, 2 * h))
    out = resample_polyline(dense, step_mm=step_mm)
    # stay inside: any point with no clearance is replaced by the nearest raw path point
    r = trilinear(ds, out / sp)
    bad = r <= 0
    if bad.any():
        from scipy.spatial import cKDTree

        _, k = cKDTree(raw).query(out[bad])
        out[bad] = raw[k]
        r = trilinear(ds, out / sp)
    if trim_ends:
        tol = 0.25 * float(sp.min())
        lo = _trim_index(out, r, tol=tol) if start_mm is None else 0
        hi = out.shape[0] - _trim_index(out[::-1], r[::-1], tol=tol) if end_mm is None else out.shape[0]
        if hi - lo >= 2:
            out = resample_polyline(out[lo:hi], step_mm=step_mm)
            r = trilinear(ds, out / sp)
    pts_mm = index_to_mm(lumen.crop_affine, out / sp)
    report(progress, 1.0, "centerline ready")
    return Centerline(points_mm=pts_mm, radius_mm=r.astype(np.float64), segment=int(segment), step_mm=step_mm,
                      start_mm=pts_mm[0].copy(), end_mm=pts_mm[-1].copy())


def _trim_index(p: np.ndarray, r: np.ndarray, *, tol: float) -> int:
    """Where the inscribed radius reaches its plateau, walking in from the first point.

    Among the points within two local radii of the end (arc length
    ``s <= 2 r``), the first whose radius is within 5 % of their largest.
    At a blind end (cecum, a capped tube) that is the centre of the end's
    largest ball, the end of the medial axis; at an open end (the lumen
    leaves the grid) the radius is already at its plateau: nothing is cut.
    """
    n = p.shape[0]
    if n < 3:
        return 0
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    near = s <= np.minimum(2.0 * r, 0.25 * s[-1])
    if not near[1:].any():
        return 0
    k = int(np.argmin(near)) if not near.all() else n  # contiguous prefix
    m = float(r[:k].max())
    return int(np.argmax(r[:k] >= 0.95 * m - tol))


def extract_centerlines(lumen, *, ds_mm: np.ndarray | None = None, edt: str = "auto",
                        progress: Progress | None = None, **kw) -> list:
    """One :class:`Centerline` per segment, in colon order (keyword options as :func:`extract_centerline`)."""
    if ds_mm is None:
        ds_mm = lumen.wall_distance(backend=edt)
    out = []
    n = len(lumen.segments)
    for s in lumen.segments:
        sub = None if progress is None else (lambda f, m, i=s.index: progress(((i - 1) + f) / n, m))
        out.append(extract_centerline(lumen, segment=s.index, ds_mm=ds_mm, progress=sub, **kw))
    return out
