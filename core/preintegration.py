"""Pre-integrated transfer-function tables C(d_f, d_b) and alpha(d_f, d_b).

For a ray segment of length ``step_mm`` along which the value varies
linearly from ``d_f`` (front) to ``d_b`` (back), with ``v(s) = (1-s) d_f +
s d_b``::

    alpha(d_f, d_b) = 1 - exp(-step * int_0^1 tau(v(s)) ds)
    C(d_f, d_b)     = step * int_0^1 q(v(s)) exp(-step * int_0^s tau(v(t)) dt) ds

with ``tau = -ln(1 - min(alpha_tf, ALPHA_MAX))`` per mm and ``q = tau * c``
(see :mod:`voxel_voyage.core.transfer` and ``docs/optical-model.md``).  ``C``
is *premultiplied* (opacity-weighted) colour: composite front to back with
``C_acc += (1 - A_acc) * C``, ``A_acc += (1 - A_acc) * alpha``.  Every entry
satisfies ``0 <= C <= alpha * max(colour)``.

Table layout: entry ``[i, j]`` is for ``d_f = hu_min + i * h`` and ``d_b =
hu_min + j * h`` with ``h = (hu_max - hu_min) / (N - 1)``.

Methods
-------
``"diagonal"`` (default)
    Exact exponentials, O(N^2).  All entries on one diagonal ``j - i = k``
    share the ray length per HU, ``r_k = step / (k h)``, so they are windows
    of one sequence of sub-cells.  For each k the sub-cells are composited by
    the stable recurrence ``F(m) = C_m + beta_m F(m+1)`` (``F`` is the colour
    of a ray from there to the end of the range, bounded by the brightest
    colour) and an entry is ``F(i) - t_ij F(j)``: no exponential of a large
    number is ever formed.  Optical depths come from the analytic integral of
    tau for piecewise-linear opacity.  Sub-cells end at every control point
    (so colour and opacity are linear inside), and inside one the colour is
    taken linear in optical depth, which keeps self-attenuation; sub-cells
    where that model's error estimate is large (opacity and colour both
    changing fast) are split adaptively.  Bulk arithmetic in float32.
``"lum"``
    The incremental scheme of Lum, Wilson & Ma (2004): entry (i, i+k) is the
    cell (i, i+1) composited in front of entry (i+1, i+k), whose stored value
    (for the longer ray of diagonal k-1) is shortened to its share
    (k-1)/k of the segment by opacity correction, keeping its colour ratio
    C / alpha.  Opacity stays exact; colour is approximate.
``"engel"``
    Integral functions of Engel, Kraus & Ertl (2001): with prefix integrals
    ``T = int tau`` and ``K = int tau c``, ``alpha = 1 - exp(-step (T_b -
    T_f) / (d_b - d_f))`` (exact) and ``C = step (K_b - K_f) / (d_b - d_f)``,
    which neglects self-attenuation and so overestimates colour in dense
    segments; C is clipped to ``alpha * max(colour)``.
``"exact"``
    The reference: float64, cells cut into >= 64 parts of <= 1/16 HU, split
    at control points, optical depth by 8-point Gauss-Legendre quadrature of
    tau (independent of the analytic integral), composited per diagonal.
    Checked against nested adaptive quadrature (scipy) in the tests.

Hard cases (tested): ``d_f == d_b`` uses the limit ``alpha = 1 - exp(-step
tau(d))``, ``C = c(d) alpha``; opacity 1 (tau clamped to about 13.8/mm) and
long steps give alpha = 1 without overflow; zero opacity gives exactly 0;
jumps in the curves (two points at one value) are integrated exactly as
breakpoints.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import FileFormatError, ValidationError
from .transfer import ALPHA_MAX, TransferFunction1D, _piecewise_linear

__all__ = [
    "METHODS",
    "DEFAULT_METHOD",
    "MAX_SIZE",
    "PreintegrationTable",
    "preintegrate",
    "OpticalDepth",
]

Progress = Callable[[float, str], None]

#: Methods :func:`preintegrate` knows, fastest first.
METHODS = ("engel", "diagonal", "lum", "exact")
DEFAULT_METHOD = "diagonal"
#: Largest table side (4096^2 entries of RGB + alpha in float32 is 256 MiB).
MAX_SIZE = 4096
#: Sub-cell width (value units) of the exact reference, at most ...
EXACT_SUBCELL_HU = 1.0 / 16.0
#: ... and at least this many sub-cells per table cell.
EXACT_MIN_SUBCELLS = 64
#: Elements per working array chunk (bounds memory for large tables).
_CHUNK_ELEMENTS = 1 << 22

_B_MIN = 1.0 - ALPHA_MAX  # smallest transmittance per mm


# --------------------------------------------------------------------------- optical depth
class OpticalDepth:
    """Analytic prefix integral ``T(v) = int_{v0}^{v} tau(u) du`` of a transfer function's extinction.

    Opacity is piecewise linear, so ``b = 1 - alpha`` is linear on each
    piece (clamped below at ``1 - ALPHA_MAX``, with the crossing inserted as
    a node) and ``int -ln b`` has a closed form.  Beyond the first and last
    points tau is constant.  ``T`` is in HU/mm (value units times 1/mm).
    """

    def __init__(self, tf: TransferFunction1D):
        x = np.asarray(tf.opacity_points[:, 0], dtype=np.float64)
        a = np.asarray(tf.opacity_points[:, 1], dtype=np.float64)
        b = 1.0 - a
        xs, bs = [x[0]], [max(b[0], _B_MIN)]
        for n in range(len(x) - 1):
            x0, x1, b0, b1 = x[n], x[n + 1], b[n], b[n + 1]
            if x1 > x0 and (b0 - _B_MIN) * (b1 - _B_MIN) < 0:  # crosses the clamp inside the piece
                xc = x0 + (x1 - x0) * (b0 - _B_MIN) / (b0 - b1)
                if x0 < xc < x1:
                    xs.append(xc)
                    bs.append(_B_MIN)
            xs.append(x1)
            bs.append(max(b1, _B_MIN))
        self.nodes = np.asarray(xs)
        self.b = np.asarray(bs)
        width = np.diff(self.nodes)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.slope = np.where(width > 0, np.diff(self.b) / np.where(width > 0, width, 1.0), 0.0)
        piece = width * _mean_neg_log(self.b[:-1], self.b[1:])
        self.prefix = np.concatenate([[0.0], np.cumsum(piece)])
        self.tau_first = -math.log(self.b[0])
        self.tau_last = -math.log(self.b[-1])

    def refine_points(self, *, ratio: float = 4.0) -> np.ndarray:
        """Extra split values where opacity approaches 1 on a piece.

        On a piece where ``b = 1 - alpha`` falls (or rises) by more than
        ``ratio``, tau grows like ``-ln b`` and is far from linear; splitting
        where ``b`` crosses ``b_hi * ratio**-j`` keeps every sub-cell's tau
        within a factor of about 2 of linear, which the "colour linear in
        optical depth" cell model needs.
        """
        out = []
        for n in range(len(self.nodes) - 1):
            x0, x1, b0, b1 = self.nodes[n], self.nodes[n + 1], self.b[n], self.b[n + 1]
            if x1 <= x0:
                continue
            hi, lo = max(b0, b1), min(b0, b1)
            if hi / lo <= ratio:
                continue
            levels = hi * ratio ** -np.arange(1, int(math.floor(math.log(hi / lo) / math.log(ratio))) + 1)
            levels = levels[(levels > lo) & (levels < hi)]
            out.append(x0 + (x1 - x0) * (levels - b0) / (b1 - b0))
        return np.concatenate(out) if out else np.zeros(0)

    def tau(self, v) -> np.ndarray:
        """Extinction per mm at ``v`` (right-continuous at jumps)."""
        bv = _piecewise_linear(v, self.nodes, self.b)
        return -np.log(np.maximum(bv, _B_MIN))

    def __call__(self, v) -> np.ndarray:
        """``T(v)`` (float64, same shape as ``v``), with ``T(nodes[0]) = 0``."""
        v = np.asarray(v, dtype=np.float64)
        xs = self.nodes
        n = len(xs)
        idx = np.clip(np.searchsorted(xs, v, side="right") - 1, 0, n - 2)
        x0 = xs[idx]
        dv = np.clip(v, xs[0], xs[-1]) - x0
        b0 = self.b[idx]
        b1 = np.maximum(b0 + self.slope[idx] * dv, _B_MIN)
        out = self.prefix[idx] + dv * _mean_neg_log(b0, b1)
        out = np.where(v < xs[0], (v - xs[0]) * self.tau_first, out)
        out = np.where(v > xs[-1], self.prefix[-1] + (v - xs[-1]) * self.tau_last, out)
        return out


def _mean_neg_log(b0, b1) -> np.ndarray:
    """Mean of ``-ln b`` over a linear ramp from b0 to b1 (both > 0), stable when b1 ~ b0."""
    b0 = np.asarray(b0, dtype=np.float64)
    b1 = np.asarray(b1, dtype=np.float64)
    u = (b1 - b0) / b0
    small = np.abs(u) < 1e-3
    us = np.where(small, u, 0.0)
    series = us * (0.5 + us * (-1.0 / 6.0 + us * (1.0 / 12.0 + us * (-1.0 / 20.0))))
    ul = np.where(small, 1.0, u)
    direct = ((1.0 + ul) * np.log1p(ul) - ul) / ul
    return -np.log(b0) - np.where(small, series, direct)


# --------------------------------------------------------------------------- the table
@dataclass(frozen=True, eq=False)
class PreintegrationTable:
    """A pre-integration table.

    Attributes
    ----------
    color : (N, N, 3) array
        Premultiplied colour ``C(d_f, d_b)`` of a segment of ``step_mm``.
    alpha : (N, N) array
        Opacity of the segment.
    hu_min, hu_max : float
        Values of index 0 and N-1 on both axes (axis 0 = front, 1 = back).
    step_mm : float
        Segment length the table was built for.
    method : str
    """

    color: np.ndarray
    alpha: np.ndarray
    hu_min: float
    hu_max: float
    step_mm: float
    method: str = DEFAULT_METHOD

    @property
    def size(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def hu_step(self) -> float:
        return (self.hu_max - self.hu_min) / (self.size - 1)

    def hu_values(self) -> np.ndarray:
        """The N values of the table axes."""
        return np.linspace(self.hu_min, self.hu_max, self.size)

    def rgba(self) -> np.ndarray:
        """(N, N, 4) premultiplied RGBA (colour, alpha) for an image/texture; axis 0 = front value."""
        return np.concatenate([self.color, self.alpha[..., None]], axis=-1)

    def lookup(self, d_f, d_b, *, interpolation: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
        """Colour (..., 3) and alpha (...) for front/back values (clamped to the table range).

        ``interpolation`` is "bilinear" (premultiplied colour and alpha
        interpolate correctly) or "nearest".
        """
        if interpolation not in ("bilinear", "nearest"):
            raise ValidationError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
        n = self.size
        scale = (n - 1) / (self.hu_max - self.hu_min)
        u = np.clip((np.asarray(d_f, dtype=np.float64) - self.hu_min) * scale, 0.0, n - 1)
        w = np.clip((np.asarray(d_b, dtype=np.float64) - self.hu_min) * scale, 0.0, n - 1)
        u, w = np.broadcast_arrays(u, w)
        if interpolation == "nearest":
            i = np.rint(u).astype(np.intp)
            j = np.rint(w).astype(np.intp)
            return self.color[i, j], self.alpha[i, j]
        i0 = np.minimum(np.floor(u).astype(np.intp), n - 2)
        j0 = np.minimum(np.floor(w).astype(np.intp), n - 2)
        fu = (u - i0).astype(np.float32)
        fw = (w - j0).astype(np.float32)
        a = self.alpha
        c = self.color
        w00 = (1 - fu) * (1 - fw)
        w01 = (1 - fu) * fw
        w10 = fu * (1 - fw)
        w11 = fu * fw
        alpha = w00 * a[i0, j0] + w01 * a[i0, j0 + 1] + w10 * a[i0 + 1, j0] + w11 * a[i0 + 1, j0 + 1]
        color = (w00[..., None] * c[i0, j0] + w01[..., None] * c[i0, j0 + 1]
                 + w10[..., None] * c[i0 + 1, j0] + w11[..., None] * c[i0 + 1, j0 + 1])
        return color.astype(self.color.dtype, copy=False), alpha.astype(self.alpha.dtype, copy=False)

    def save_npz(self, path: str | os.PathLike) -> Path:
        """Write ``color``, ``alpha``, ``hu_min``, ``hu_max``, ``step_mm``, ``method`` (atomically)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.npz", dir=path.parent)
        os.close(fd)
        try:
            np.savez(tmp, color=self.color, alpha=self.alpha, hu_min=np.float64(self.hu_min),
                     hu_max=np.float64(self.hu_max), step_mm=np.float64(self.step_mm),
                     method=np.str_(self.method))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> "PreintegrationTable":
        """Read a table written by :meth:`save_npz` (no pickle)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("color", "alpha", "hu_min", "hu_max", "step_mm") if k not in z.files]
                if missing:
                    raise FileFormatError(f"not a pre-integration table: missing {missing}", path=path)
                color, alpha = z["color"], z["alpha"]
                hu_min, hu_max, step = float(z["hu_min"]), float(z["hu_max"]), float(z["step_mm"])
                method = str(z["method"]) if "method" in z.files else "unknown"
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"cannot read pre-integration table: {exc}", path=path) from None
        n = alpha.shape[0] if alpha.ndim == 2 else -1
        if alpha.ndim != 2 or alpha.shape != (n, n) or color.shape != (n, n, 3) or n < 2:
            raise FileFormatError(f"table shapes {color.shape} / {alpha.shape} are not (N,N,3) / (N,N)", path=path)
        return cls(color, alpha, hu_min, hu_max, step, method)


# --------------------------------------------------------------------------- entry point
def preintegrate(tf: TransferFunction1D, *, hu_min: float, hu_max: float, size: int, step_mm: float,
                 method: str = DEFAULT_METHOD, dtype=np.float32,
                 progress: Progress | None = None) -> PreintegrationTable:
    """Build the pre-integration table of ``tf`` for segments of ``step_mm``.

    Parameters
    ----------
    tf : TransferFunction1D
    hu_min, hu_max : float
        Value range of the table axes (``hu_max > hu_min``).
    size : int
        N, from 2 to :data:`MAX_SIZE`.
    step_mm : float
        Segment (sampling step) length in mm, > 0.
    method : str
        One of :data:`METHODS` (see the module docstring).
    dtype : float32 or float64
        Output type (and working precision of the fast methods).

    Returns
    -------
    PreintegrationTable
    """
    if not isinstance(tf, TransferFunction1D):
        raise ValidationError(f"preintegrate needs a TransferFunction1D, got {type(tf).__name__}")
    lo, hi, n, step = _check_args(hu_min, hu_max, size, step_mm)
    if method not in METHODS:
        raise ValidationError(f"unknown pre-integration method {method!r}; choose one of {list(METHODS)}")
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValidationError(f"dtype must be float32 or float64, got {dt}")
    if progress:
        progress(0.0, f"pre-integrating {tf.name} ({method}, {n}x{n})")
    grid = np.linspace(lo, hi, n)
    if method == "engel":
        color, alpha = _engel(tf, grid, step, dt)
    elif method == "exact":
        color, alpha = _exact(tf, grid, step, progress=progress)
    elif method == "lum":
        color, alpha = _lum(tf, grid, step, dt, progress=progress)
    else:
        color, alpha = _diagonal(tf, grid, step, dt, progress=progress)
    if progress:
        progress(1.0, "pre-integrated")
    color = np.ascontiguousarray(color, dtype=dt)
    alpha = np.ascontiguousarray(alpha, dtype=dt)
    return PreintegrationTable(color, alpha, lo, hi, step, method)


def _check_args(hu_min, hu_max, size, step_mm):
    for name, v in (("hu_min", hu_min), ("hu_max", hu_max), ("step_mm", step_mm)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValidationError(f"{name} must be a finite number, got {v!r}")
    lo, hi, step = float(hu_min), float(hu_max), float(step_mm)
    if not hi > lo:
        raise ValidationError(f"hu_max must be above hu_min, got {lo:g}..{hi:g}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 2 <= int(size) <= MAX_SIZE:
        raise ValidationError(f"table size must be an integer from 2 to {MAX_SIZE}, got {size!r}")
    if not 0 < step <= 1e4:
        raise ValidationError(f"step must be a length in (0, 10000] mm, got {step:g}")
    return lo, hi, int(size), step


# --------------------------------------------------------------------------- shared pieces
def _colour_max(tf: TransferFunction1D, grid: np.ndarray) -> np.ndarray:
    """Brightest colour per channel over the table range."""
    xs = tf.color_points[:, 0]
    inside = xs[(xs > grid[0]) & (xs < grid[-1])]
    pts = np.concatenate([[grid[0], grid[-1]], inside])
    return np.maximum(tf.color(pts).max(axis=0), _left_colour(tf, pts).max(axis=0))


def _left_colour(tf: TransferFunction1D, v) -> np.ndarray:
    """Colour just left of ``v`` (left limit at a jump)."""
    cp = tf.color_points
    xp = cp[:, 0]
    v = np.asarray(v, dtype=np.float64)
    if np.all(np.diff(xp) > 0):
        return tf.color(v)
    idx = np.clip(np.searchsorted(xp, v, side="left") - 1, 0, len(xp) - 2)
    x0, x1 = xp[idx], xp[idx + 1]
    width = x1 - x0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # overflow: inf, clipped to 1
        t = np.where(width > 0, (v - x0) / np.where(width > 0, width, 1.0), 1.0)
    t = np.clip(t, 0.0, 1.0)[..., None]
    out = cp[idx, 1:4] + (cp[idx + 1, 1:4] - cp[idx, 1:4]) * t
    out = np.where((v <= xp[0])[..., None], cp[0, 1:4], out)
    return np.clip(out, 0.0, 1.0)


def _breakpoints(tf: TransferFunction1D, od: OpticalDepth) -> np.ndarray:
    """Values where a sub-cell must end: colour and opacity kinks, plus splits near alpha = 1."""
    return np.unique(np.concatenate([tf.color_points[:, 0], od.nodes, od.refine_points()]))


def _subcell_edges(grid: np.ndarray, breakpoints: np.ndarray, s: int) -> np.ndarray:
    """Edges (N-1, S+1) of the sub-cells of each table cell: ``s`` equal parts plus splits at breakpoints.

    Cells with fewer breakpoints are padded with zero-width sub-cells at their end.
    """
    n = grid.shape[0]
    frac = np.arange(s + 1) / s
    base = grid[:-1, None] + (grid[1:] - grid[:-1])[:, None] * frac[None, :]
    base[:, -1] = grid[1:]
    bp = breakpoints[(breakpoints > grid[0]) & (breakpoints < grid[-1])]
    if bp.size:
        cell = np.clip(np.searchsorted(grid, bp, side="right") - 1, 0, n - 2)
        keep = bp > grid[cell]
        bp, cell = bp[keep], cell[keep]
    if bp.size == 0:
        return base
    counts = np.bincount(cell, minlength=n - 1)
    pmax = int(counts.max())
    extra = np.repeat(grid[1:, None], pmax, axis=1)
    order = np.argsort(cell, kind="stable")
    cell_sorted = cell[order]
    start = np.concatenate([[0], np.cumsum(counts)])[cell_sorted]
    extra[cell_sorted, np.arange(cell_sorted.size) - start] = bp[order]
    return np.sort(np.concatenate([base, extra], axis=1), axis=1)


# Gauss-Legendre nodes/weights on [0, 1] for the reference.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def _subcell_depths_exact(od: OpticalDepth, edges: np.ndarray) -> np.ndarray:
    """int tau over each sub-cell by 8-point Gauss-Legendre (sub-cells never straddle a kink)."""
    left = edges[:, :-1]
    width = edges[:, 1:] - edges[:, :-1]
    out = np.zeros(left.shape)
    for x, w in zip(_GL_X, _GL_W):
        out += w * od.tau(left + x * width)
    return out * width


def _phi(delta: np.ndarray, one_minus_beta: np.ndarray | None = None) -> np.ndarray:
    """``(1 - e^-d (1 + d)) / d``: weight of the far-end colour of a cell of optical depth d.

    For colour linear in optical depth from c0 to c1, the cell's premultiplied
    colour is ``c0 (1 - e^-d - phi) + c1 phi``.  Computed as
    ``((1 - e^-d) - d e^-d) / d`` with ``1 - e^-d = -expm1(-d)``: the
    difference loses relative precision as d -> 0 (phi ~ d / 2), but its
    *absolute* error stays about 2 eps for every d, which is what the sums
    need; d = 0 gives 0.  ``one_minus_beta`` may be passed when known.
    """
    if one_minus_beta is None:
        one_minus_beta = -np.expm1(-delta)
    num = one_minus_beta - delta * (1 - one_minus_beta)
    pos = delta > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.divide(num, delta, out=np.zeros_like(num), where=pos)
    return out


def _segment_alpha(od: OpticalDepth, tgrid: np.ndarray, grid: np.ndarray, step: float,
                   dt: np.dtype, tau_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (N, N), transmittance 1 - alpha (N, N)) in ``dt`` from prefix optical depths at the grid.

    ``depth[i, j] = step * (T_j - T_i) / (d_j - d_i)`` (T differences in float64), the limit
    ``step * tau(d_i)`` on the diagonal.
    """
    n = grid.shape[0]
    h = (grid[-1] - grid[0]) / (n - 1)
    k = np.arange(n, dtype=np.float64)
    inv = np.subtract.outer(k, k)  # i - j
    inv[np.diag_indices(n)] = 1.0
    np.divide(-step / h, inv, out=inv)  # step / ((j - i) h)
    depth = np.subtract.outer(tgrid, tgrid)  # T_i - T_j
    np.multiply(depth, inv, out=depth)
    depth = np.negative(depth, out=depth)
    depth[np.diag_indices(n)] = step * tau_diag
    np.maximum(depth, 0.0, out=depth)
    depth = depth.astype(dt)
    trans = np.exp(-depth)
    alpha = -np.expm1(-depth)
    return alpha, trans


# --------------------------------------------------------------------------- Engel 2001
def _engel(tf: TransferFunction1D, grid: np.ndarray, step: float, dt: np.dtype):
    """Engel, Kraus & Ertl 2001: colour from the prefix integral of q = tau c, no self-attenuation."""
    od = OpticalDepth(tf)
    n = grid.shape[0]
    h = (grid[-1] - grid[0]) / (n - 1)
    tgrid = od(grid)
    tau_diag = od.tau(grid)
    alpha, _ = _segment_alpha(od, tgrid, grid, step, dt, tau_diag)
    # K(v) = int tau c dv at the grid by 4-point Gauss-Legendre on sub-cells split at kinks.
    edges = _subcell_edges(grid, _breakpoints(tf, od), 2)
    left = edges[:, :-1]
    width = edges[:, 1:] - edges[:, :-1]
    gx, gw = np.polynomial.legendre.leggauss(4)
    gx, gw = 0.5 * (gx + 1.0), 0.5 * gw
    kc = np.zeros(left.shape + (3,))
    for x, w in zip(gx, gw):
        v = left + x * width
        kc += (w * od.tau(v))[..., None] * tf.color(v)
    kcell = (kc * width[..., None]).sum(axis=1)
    kgrid = np.concatenate([np.zeros((1, 3)), np.cumsum(kcell, axis=0)])
    color = np.empty((n, n, 3), dtype=dt)
    rows = max(1, _CHUNK_ELEMENTS // (3 * n))
    cols = np.arange(n)
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        k = (cols[None, :] - np.arange(r0, r1)[:, None]).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            block = step * (kgrid[None, :, :] - kgrid[r0:r1, None, :]) / (k * h)[..., None]
        color[r0:r1] = block
    diag = np.diag_indices(n)
    color[diag] = (step * tau_diag[:, None] * tf.color(grid)).astype(dt)
    # C <= alpha * max colour: without self-attenuation the formula can exceed what is reachable.
    return _finish_bound(tf, grid, color, alpha)


# --------------------------------------------------------------------------- fast methods: one flat list of sub-cells
class _SubCells:
    """Sub-cells of the value axis for the fast methods ("diagonal", "lum").

    Edges are the table points, every colour/opacity kink, geometric splits
    where opacity approaches 1, and adaptive splits: inside a sub-cell colour
    and opacity are linear in value, and the cell model takes colour linear in
    *optical depth*; its error is about ``alpha * |c1 - c0| * nu`` with ``nu =
    |tau1 - tau0| / (4 (tau0 + tau1))`` the non-linearity of depth against
    value.  Sub-cells whose estimate (for the shortest diagonal, the worst
    case) exceeds ``tol`` are split into ``p ~ sqrt(estimate / tol)`` parts,
    since the error falls like 1/p^2.
    """

    def __init__(self, tf: TransferFunction1D, grid: np.ndarray, step: float, work, *,
                 tol: float = 2e-5, max_split: int = 64):
        od = OpticalDepth(tf)
        self.od = od
        self.n = n = grid.shape[0]
        self.h = h = (grid[-1] - grid[0]) / (n - 1)
        self.step = step
        bp = _breakpoints(tf, od)
        bp = bp[(bp > grid[0]) & (bp < grid[-1])]
        edges = np.unique(np.concatenate([grid, bp]))
        edges = _adaptive_split(tf, od, edges, step / h, tol, max_split)
        pos = np.searchsorted(edges, grid)
        tedge = od(edges)
        self.edges = edges
        self.pos = pos
        self.tgrid = tedge[pos]
        self.dsub = np.maximum(np.diff(tedge), 0.0).astype(work)  # (M,) HU/mm
        self.c0 = tf.color(edges[:-1]).astype(work)  # (M, 3) colour at the lower end of each sub-cell
        self.c1 = _left_colour(tf, edges[1:]).astype(work)  # ... at its upper end
        self.tcell = np.diff(self.tgrid)  # optical depth (HU/mm) of each table cell
        self.m = self.dsub.shape[0]
        self.work = work

    def chunks(self):
        per = max(1, _CHUNK_ELEMENTS // max(1, 3 * self.m))
        for k0 in range(1, self.n, per):
            yield k0, min(self.n, k0 + per)

    def composites(self, k0: int, k1: int, *, stacked: bool = False):
        """Per sub-cell transmittance and premultiplied colour for rays of diagonals k0..k1-1.

        Returns ``beta`` (M, 1, kc), ``c_up`` and ``c_dn`` (M, 3, kc).  With
        ``stacked``, returns ``beta`` (M, 2, 1, kc) and ``c`` (M, 2, 3, kc)
        laid out for one fused loop: slot 0 holds the upward ray's sub-cells
        in reverse order (it is summed from the top), slot 1 the downward
        ray's in order.
        """
        work = self.work
        kk = np.arange(k0, k1)
        r = (self.step / (kk * self.h)).astype(work)  # ray length per HU on diagonal k
        delta = self.dsub[:, None] * r[None, :]  # (M, kc)
        one_minus_beta = -np.expm1(-delta)
        phi = _phi(delta, one_minus_beta)
        # c_up = a c0 + phi c1 and c_dn = a c1 + phi c0 with a = (1 - beta) - phi,
        # written as half-sum and half-difference: two outer products instead of four.
        half = work(0.5)
        s_half = (half * one_minus_beta)[:, None, :]
        d_half = (half * one_minus_beta - phi)[:, None, :]
        x = s_half * (self.c0 + self.c1)[:, :, None]
        y = d_half * (self.c0 - self.c1)[:, :, None]
        if not stacked:
            return (1 - one_minus_beta)[:, None, :], x + y, x - y
        m, kc = delta.shape
        beta = np.empty((m, 2, 1, kc), dtype=work)
        np.subtract(1, one_minus_beta[::-1], out=beta[:, 0, 0])
        np.subtract(1, one_minus_beta, out=beta[:, 1, 0])
        c = np.empty((m, 2, 3, kc), dtype=work)
        np.add(x[::-1], y[::-1], out=c[:, 0])
        np.subtract(x, y, out=c[:, 1])
        return beta, c


def _adaptive_split(tf, od: OpticalDepth, edges: np.ndarray, r_max: float, tol: float, max_split: int) -> np.ndarray:
    left, right = edges[:-1], edges[1:]
    w = right - left
    ok = w > 0
    t0 = od.tau(left + 1e-6 * w)
    t1 = od.tau(right - 1e-6 * w)
    depth = np.maximum(od(right) - od(left), 0.0) * r_max
    a = -np.expm1(-depth)
    dc = np.abs(_left_colour(tf, right) - tf.color(left)).max(axis=1)
    nu = np.abs(t1 - t0) / (4.0 * (t0 + t1) + 1e-300)
    est = np.where(ok, a * dc * nu, 0.0)
    # Budget: at most about 2 N + 1024 extra sub-cells (the recurrence loops over sub-cells);
    # past it the tolerance rises so that the splits still go where the error is largest.
    budget = 2 * len(edges) + 1024
    want = np.sqrt(est / tol)
    if want.sum() > budget:
        want *= budget / want.sum()
    p = np.where(ok, np.clip(np.ceil(want), 1, max_split), 1).astype(np.intp)
    if np.all(p == 1):
        return edges
    cells = np.nonzero(p > 1)[0]
    extra = [left[c] + w[c] * np.arange(1, p[c]) / p[c] for c in cells]
    return np.unique(np.concatenate([edges] + extra))


def _diagonal(tf: TransferFunction1D, grid: np.ndarray, step: float, dt: np.dtype, *,
              progress: Progress | None):
    """Exact-exponential diagonal recurrence over one flat list of sub-cells (see the module docstring)."""
    work = np.float32 if dt == np.float32 else np.float64
    sc = _SubCells(tf, grid, step, work)
    n, m_sub = sc.n, sc.m
    alpha, trans = _segment_alpha(sc.od, sc.tgrid, grid, step, dt, sc.od.tau(grid))
    # One loop serves both rays: at iteration q the upward sum takes sub-cell m_sub-1-q (it runs
    # from the top), the downward sum sub-cell q.  Table point i sits at edge pos[i]: the upward
    # sum from it is complete after sub-cell pos[i], the downward one after sub-cell pos[i] - 1.
    store_up = [-1] * m_sub
    for i, q in enumerate(sc.pos[:-1].tolist()):
        store_up[m_sub - 1 - q] = i
    store_dn = [-1] * m_sub
    for i, q in enumerate(sc.pos[1:].tolist(), start=1):
        store_dn[q - 1] = i
    trans_flat = trans.ravel()
    planar = np.zeros((3, n * n), dtype=dt)
    mul, add = np.multiply, np.add
    for k0, k1 in sc.chunks():
        kc = k1 - k0
        beta, cols = sc.composites(k0, k1, stacked=True)
        fg = np.zeros((2, 3, n, kc), dtype=work)  # [0]: F (up), [1]: G (down), at the table points
        acc = np.zeros((2, 3, kc), dtype=work)
        tmp = np.empty_like(acc)
        for q, (b, c) in enumerate(zip(beta, cols)):
            mul(b, acc, out=tmp)
            add(tmp, c, out=acc)
            iu, idn = store_up[q], store_dn[q]
            if iu >= 0:
                fg[0, :, iu] = acc[0]
            if idn >= 0:
                fg[1, :, idn] = acc[1]
        i, k = _diag_indices(n, k0, k1)
        j = i + k
        row = k - k0
        t = np.take(trans_flat, i * n + j).astype(work)
        fi, fj = i * kc + row, j * kc + row
        f = fg[0].reshape(3, -1)
        g = fg[1].reshape(3, -1)
        planar[:, i * n + j] = np.take(f, fi, axis=1) - t * np.take(f, fj, axis=1)
        planar[:, j * n + i] = np.take(g, fj, axis=1) - t * np.take(g, fi, axis=1)  # front j above back i: ray goes down
        if progress:
            progress(0.95 * (k1 - 1) / max(1, n - 1), "diagonals")
    # Diagonal entries (the limit c(d) alpha) and 0 <= C <= alpha * max colour, on contiguous planes.
    diag = np.arange(n) * (n + 1)
    a_flat = alpha.reshape(-1)
    planar[:, diag] = (tf.color(grid).T * a_flat[diag].astype(np.float64)).astype(dt)
    cmax = _colour_max(tf, grid).astype(dt)
    for c in range(3):
        np.maximum(planar[c], 0, out=planar[c])
        np.minimum(planar[c], a_flat * cmax[c], out=planar[c])
    color = np.ascontiguousarray(planar.reshape(3, n, n).transpose(1, 2, 0))
    return color, alpha


def _lum(tf: TransferFunction1D, grid: np.ndarray, step: float, dt: np.dtype, *,
         progress: Progress | None):
    """Lum, Wilson & Ma (2004) incremental scheme on the same cells as "diagonal"."""
    work = np.float32 if dt == np.float32 else np.float64
    sc = _SubCells(tf, grid, step, work)
    n, m_sub = sc.n, sc.m
    alpha, _ = _segment_alpha(sc.od, sc.tgrid, grid, step, dt, sc.od.tau(grid))
    color = np.zeros((n, n, 3), dtype=dt)
    cell_end_up = [-1] * m_sub  # going up, sub-cell q ends table cell i when q + 1 == pos[i + 1]
    for i, q in enumerate(sc.pos[1:].tolist()):
        cell_end_up[q - 1] = i
    cell_end_dn = [-1] * m_sub  # going down, sub-cell q ends table cell i when q == pos[i]
    for i, q in enumerate(sc.pos[:-1].tolist()):
        cell_end_dn[q] = i
    cell_start_up = set(sc.pos[:-1].tolist())
    cell_start_dn = set((sc.pos[1:] - 1).tolist())
    carry = None
    for k0, k1 in sc.chunks():
        kc = k1 - k0
        beta, c_up, c_dn = sc.composites(k0, k1)
        up = np.zeros((n - 1, 3, kc))
        down = np.zeros((n - 1, 3, kc))
        # Per table cell, front to back: going up the cell's first sub-cell is pos[i].
        for out, cols, order, ends, starts in ((up, c_up, range(m_sub), cell_end_up, cell_start_up),
                                               (down, c_dn, range(m_sub - 1, -1, -1), cell_end_dn, cell_start_dn)):
            acc = np.zeros((3, kc))
            tr = np.ones((1, kc))
            for q in order:
                if q in starts:
                    acc[:] = 0.0
                    tr[:] = 1.0
                acc += tr * cols[q]
                tr *= beta[q]
                if ends[q] >= 0:
                    out[ends[q]] = acc
        carry = _lum_fill(color, up.transpose(2, 0, 1), down.transpose(2, 0, 1), sc, k0, k1, carry)
        if progress:
            progress(0.95 * (k1 - 1) / max(1, n - 1), "diagonals")
    return _finish(tf, grid, color, alpha)


def _finish(tf, grid, color, alpha):
    """Diagonal entries (the limit c(d) alpha), and 0 <= C <= alpha * max colour."""
    n = grid.shape[0]
    diag = np.diag_indices(n)
    color[diag] = (tf.color(grid) * alpha[diag].astype(np.float64)[:, None]).astype(color.dtype)
    return _finish_bound(tf, grid, color, alpha)


def _finish_bound(tf, grid, color, alpha):
    """Clip to ``0 <= C <= alpha * max colour`` in place (removes rounding overshoot)."""
    np.clip(color, 0.0, None, out=color)
    cmax = _colour_max(tf, grid).astype(color.dtype)
    for c in range(3):
        np.minimum(color[..., c], alpha * cmax[c], out=color[..., c])
    return color, alpha


# --------------------------------------------------------------------------- the exact reference
class _Cells:
    """Reference sub-cells: every table cell cut into equal parts of at most EXACT_SUBCELL_HU and at kinks.

    Optical depths by 8-point Gauss-Legendre quadrature of tau (not the
    analytic integral the fast methods use); float64 throughout.
    """

    def __init__(self, tf: TransferFunction1D, grid: np.ndarray, step: float):
        od = OpticalDepth(tf)
        self.od = od
        self.n = n = grid.shape[0]
        self.h = (grid[-1] - grid[0]) / (n - 1)
        self.step = step
        s = max(EXACT_MIN_SUBCELLS, int(math.ceil(self.h / EXACT_SUBCELL_HU)))
        edges = _subcell_edges(grid, _breakpoints(tf, od), s)
        dsub = _subcell_depths_exact(od, edges)  # (N-1, S)
        self.tgrid = np.concatenate([[0.0], np.cumsum(dsub.sum(axis=1))])
        self.tcell = np.diff(self.tgrid)
        self.dsub = dsub
        self.c0 = tf.color(edges[:, :-1])  # (N-1, S, 3): colour at the lower end of each sub-cell
        self.c1 = _left_colour(tf, edges[:, 1:])  # ... at its upper end
        self.nsub = dsub.shape[1]

    def chunks(self):
        """Diagonal ranges [k0, k1) bounding the working memory."""
        n = self.n
        per = max(1, _CHUNK_ELEMENTS // max(1, (n - 1) * self.nsub))
        for k0 in range(1, n, per):
            yield k0, min(n, k0 + per)

    def composites(self, k0: int, k1: int):
        """Premultiplied colour of every table cell for rays of diagonals k0..k1-1.

        Returns ``up`` and ``down`` (k1-k0, N-1, 3): the ray crosses the cell
        towards higher / lower values, sub-cells composited in ray order.
        """
        kk = np.arange(k0, k1)
        r = self.step / (kk * self.h)
        delta = r[:, None, None] * self.dsub[None, :, :]  # (kc, N-1, S)
        one_minus_beta = -np.expm1(-delta)
        beta = 1.0 - one_minus_beta
        phi = _phi(delta)
        a_near = one_minus_beta - phi
        shape = (len(kk), self.n - 1)
        cu = np.zeros(shape + (3,))
        cd = np.zeros(shape + (3,))
        tr = np.ones(shape)
        for l in range(self.nsub):
            cu += tr[..., None] * (a_near[:, :, l, None] * self.c0[None, :, l] + phi[:, :, l, None] * self.c1[None, :, l])
            tr *= beta[:, :, l]
        tr = np.ones(shape)
        for l in range(self.nsub - 1, -1, -1):
            cd += tr[..., None] * (a_near[:, :, l, None] * self.c1[None, :, l] + phi[:, :, l, None] * self.c0[None, :, l])
            tr *= beta[:, :, l]
        return cu, cd


def _exact(tf: TransferFunction1D, grid: np.ndarray, step: float, *, progress: Progress | None):
    """The float64 reference (fine sub-cells, Gauss-Legendre depths, per-diagonal recurrences)."""
    cells = _Cells(tf, grid, step)
    n = cells.n
    alpha, _ = _segment_alpha(cells.od, cells.tgrid, grid, step, np.dtype(np.float64), cells.od.tau(grid))
    color = np.zeros((n, n, 3))
    for k0, k1 in cells.chunks():
        up, down = cells.composites(k0, k1)
        _diagonal_fill(color, up, down, cells, k0, k1)
        if progress:
            progress(0.95 * (k1 - 1) / max(1, n - 1), "diagonals")
    return _finish(tf, grid, color, alpha)


def _diag_indices(n: int, k0: int, k1: int):
    """Flattened (i, k) of the entries (i, i+k) of diagonals k0..k1-1."""
    counts = n - np.arange(k0, k1)
    k = np.repeat(np.arange(k0, k1), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    i = np.arange(k.size) - np.repeat(first, counts)
    return i, k


def _diagonal_fill(color, up, down, cells: _Cells, k0: int, k1: int):
    """Entries of diagonals k0..k1-1 from cell composites via bounded recurrences.

    ``F[k, i]`` is the colour of a ray (rate r_k) from grid[i] up to the end of
    the range: ``F[i] = up[i] + beta[i] F[i+1]``; an entry is ``F[i] - t F[j]``
    with ``t`` the transmittance between i and j.  Every term is bounded by
    the brightest colour, so there is no overflow and no catastrophic growth.
    """
    n = cells.n
    kk = np.arange(k0, k1)
    r = cells.step / (kk * cells.h)
    beta = np.exp(-r[:, None] * cells.tcell[None, :])  # (kc, N-1)
    up = up.astype(np.float64)
    down = down.astype(np.float64)
    f = np.zeros((len(kk), n, 3))
    g = np.zeros((len(kk), n, 3))
    acc = np.zeros((len(kk), 3))
    for i in range(n - 2, -1, -1):
        acc = up[:, i] + beta[:, i, None] * acc
        f[:, i] = acc
    acc = np.zeros((len(kk), 3))
    for i in range(1, n):
        acc = down[:, i - 1] + beta[:, i - 1, None] * acc
        g[:, i] = acc
    i, k = _diag_indices(n, k0, k1)
    j = i + k
    row = k - k0
    t = np.exp(-cells.step * (cells.tgrid[j] - cells.tgrid[i]) / (k * cells.h))
    color[i, j] = f[row, i] - t[:, None] * f[row, j]
    # Below the diagonal: front value j above back value i, the ray goes down.
    color[j, i] = g[row, j] - t[:, None] * g[row, i]


def _lum_fill(color, up, down, cells: "_SubCells", k0: int, k1: int, carry):
    """Lum, Wilson & Ma 2004: entry (i, i+k) = cell (i, i+1) in front of entry (i+1, i+k).

    The sub-entry was stored for diagonal k-1, i.e. for a ray of
    ``r_{k-1} = step / ((k-1) h)`` per HU; here it covers only (k-1)/k of
    the segment, so its opacity is corrected to that length and its colour
    scaled by the same factor (colour ratio C / alpha kept).  Opacity of the
    entry stays exact; the colour is approximate.
    """
    n, h, step, tg, tc = cells.n, cells.h, cells.step, cells.tgrid, cells.tcell
    up = up.astype(np.float64)
    down = down.astype(np.float64)
    for k in range(k0, k1):
        row = k - k0
        m = n - k
        i = np.arange(m)
        if k == 1:
            cur_up = up[row, i]
            cur_dn = down[row, i]
        else:
            prev_up, prev_dn = carry
            r_k = step / (k * h)
            r_prev = step / ((k - 1) * h)
            # Up: sub-entry (i+1, i+k) is prev_up[i+1].
            ratio = _shorten_ratio(r_prev * (tg[i + k] - tg[i + 1]), (k - 1) / k)
            cur_up = up[row, i] + np.exp(-r_k * tc[i])[:, None] * prev_up[1:m + 1] * ratio[:, None]
            # Down: entry (i+k, i) = cell (i+k -> i+k-1) in front of sub-entry (i+k-1, i) = prev_dn[i].
            ratio_d = _shorten_ratio(r_prev * (tg[i + k - 1] - tg[i]), (k - 1) / k)
            cur_dn = down[row, i + k - 1] + np.exp(-r_k * tc[i + k - 1])[:, None] * prev_dn[:m] * ratio_d[:, None]
        color[i, i + k] = cur_up
        color[i + k, i] = cur_dn
        carry = (cur_up, cur_dn)
    return carry


def _shorten_ratio(depth, fraction: float) -> np.ndarray:
    """``alpha(depth * fraction) / alpha(depth)`` with the limit ``fraction`` at depth 0."""
    a_old = -np.expm1(-depth)
    a_new = -np.expm1(-depth * fraction)
    safe = a_old > 1e-300
    return np.where(safe, a_new / np.where(safe, a_old, 1.0), fraction)
