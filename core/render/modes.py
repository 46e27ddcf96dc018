"""What happens at each sample: the render modes, independent of traversal order.

Both engines (the reference ray caster and the slice-order shear-warp)
visit samples in front-to-back order along every ray and hand them, many
rays at a time, to a :class:`Mode`.  A mode keeps its per-ray state in a
dict of arrays; the engines pass *views or compact copies* of that state
(``st``) together with the samples:

``mode.sample(st, v, length, ctx)``
    ``v``: interpolated values (same shape as the state's ray axis; for
    pre-classified modes ``(..., 4)`` channels), ``length``: sample length
    in mm (a scalar or an array), ``ctx``: a :class:`SampleContext` giving
    gradients, view directions, previous values, labels and the validity
    mask on demand.

Modes
-----
``XRay``     line integral of attenuation, mu = mu_water * max(0, 1 + HU/1000) per mm.
``Average``  mean value along the ray (path-length weighted).
``MIP``/``MinIP``  maximum / minimum intensity.
``Composite``  emission-absorption front to back with opacity correction,
    post- or pre-classified, unshaded, post- or pre-shaded Blinn-Phong,
    gradient-magnitude modulation, contour weighting (1 - |n.v|)**k,
    pre-integrated tables.
``Isosurface``  first hit of a threshold, shaded.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import as_strided

from ..errors import ValidationError
from .classify import Classifier, ShadingParams

__all__ = ["SampleContext", "Mode", "XRay", "Average", "MIP", "MinIP", "Composite", "Isosurface",
           "shade_blinn_phong", "MU_WATER_PER_MM"]

#: Linear attenuation of water per mm (effective energy of a 120 kVp beam, as the CT-X-Ray preset).
MU_WATER_PER_MM = 0.0193


class SampleContext:
    """What a mode may ask about the current samples (engines fill it in).

    Attributes
    ----------
    valid : bool array like ``v`` or None (all valid)
    prev, prev_valid : previous sample values along each ray and whether they exist (or None)
    labels : label of each sample (nearest neighbour) or None
    """

    valid = None
    prev = None
    prev_valid = None
    labels = None
    #: orthonormal frame of gradient()/view(): LPS vector = frame @ components
    frame = np.eye(3, dtype=np.float32)

    def gradient(self, sel) -> np.ndarray:
        """(3, k) float32 gradients (value per mm) of the samples ``sel`` (flat indices into ``v``).

        Components are in an orthonormal frame of the engine's choosing (LPS
        for the ray caster, the volume's own axes for slice order); :meth:`view`
        uses the same frame, so dot products and lengths are what they are in LPS.
        """
        raise NotImplementedError

    def view(self, sel) -> np.ndarray:
        """Unit vectors from the samples ``sel`` towards the eye, (3,) for all or (3, k), in the gradient's frame."""
        raise NotImplementedError

    def cos_view(self, sel):
        """``|n . v|`` at the samples ``sel`` ((k,) float32, 0 where the gradient is 0), computed
        without forming the gradients, or None where the engine offers no such shortcut (then
        :func:`_cos_view` of :meth:`gradient` and :meth:`view` gives it)."""
        return None

    def depth(self, sel) -> np.ndarray:
        """(k,) distance in mm from the ray origin of the samples ``sel``."""
        raise NotImplementedError

    def span_context(self):
        """A context for the same samples numbered by their place in the memory span of ``v``
        instead: ``v`` a 2D block of a C-order plane, its sample (r, c) at ``r * step + c`` (``step``
        the plane's row length), or None where the engine offers no such numbering.

        A mode whose state block has the same row step may then select, look up and composite with
        one set of indices (no block-to-memory index arithmetic per sample)."""
        return None


def _ipow(x, p: float):
    """x ** p for x in [0, 1]; repeated squaring when p is a small whole number."""
    if p == int(p) and 0 <= p <= 256:
        n = int(p)
        if n == 0:
            return np.ones_like(x)
        out = None
        base = x
        while n:
            if n & 1:
                if out is None:
                    out = base.copy() if base is x else base  # a square made here is ours already
                else:
                    out *= base
            n >>= 1
            if n:
                base = base * base
        return out
    return np.power(x, np.float32(p))


def _cos_view(g, view, *, need_mag: bool = True):
    """|n . v| with n = g / |g| (0 where g = 0), and |g| (None unless ``need_mag``); g (3, k), view (3,) or (3, k)."""
    gx, gy, gz = g[0], g[1], g[2]
    mag2 = gx * gx
    mag2 += gy * gy
    mag2 += gz * gz
    if np.ndim(view) == 1:
        dot = gx * np.float32(view[0])
        dot += gy * np.float32(view[1])
        dot += gz * np.float32(view[2])
    else:
        dot = gx * view[0]
        dot += gy * view[1]
        dot += gz * view[2]
    if not need_mag:
        # |g . v| <= |g|, so where g = 0 the quotient over the floored norm is 0 as well
        np.maximum(mag2, np.float32(1e-20), out=mag2)
        np.sqrt(mag2, out=mag2)
        c = np.abs(dot, out=dot)
        c /= mag2
        np.minimum(c, np.float32(1.0), out=c)
        return c, None
    mag = np.sqrt(mag2)
    ok = mag2 > np.float32(1e-20)
    inv = np.divide(np.float32(1.0), mag, out=np.zeros_like(mag), where=ok)
    c = np.abs(dot)
    c *= inv
    np.minimum(c, np.float32(1.0), out=c)
    return c, mag


def _scale_channels(x, w, channels: int | None = None):
    """``x[..., :channels] *= w[..., None]`` in place, one channel at a time.

    numpy broadcasts over a short trailing axis through an inner loop of that length, which
    costs several times more than one strided pass per channel.
    """
    for c in range(x.shape[-1] if channels is None else channels):
        ch = x[..., c]
        ch *= w


_ROW16 = np.dtype((np.void, 16))


def _put_rows(flat, sel, rows):
    """``flat[sel] = rows`` for (n, 4) float32 rows: as 16-byte items when both are C-contiguous
    (row-wise fancy assignment is several times slower)."""
    if (flat.dtype == np.float32 and rows.dtype == np.float32 and flat.ndim == 2 and flat.shape[1] == 4
            and flat.flags.c_contiguous and rows.flags.c_contiguous):
        flat.view(_ROW16).reshape(-1)[sel] = rows.view(_ROW16).reshape(-1)
    else:
        flat[sel] = rows


def _take_rows(flat, sel, mode: str = "raise"):
    """``flat.take(sel, axis=0, mode=mode)`` for (n, 4) float32 rows, as 16-byte items when ``flat`` is
    C-contiguous."""
    if flat.dtype == np.float32 and flat.ndim == 2 and flat.shape[1] == 4 and flat.flags.c_contiguous:
        return flat.view(_ROW16).reshape(-1).take(sel, mode=mode).view(np.float32).reshape(-1, 4)
    return flat.take(sel, axis=0, mode=mode)


def _block_index(sel, w: int, step: int):
    """Positions in the memory of a 2D block ``w`` items wide at a row stride of ``step`` items of its
    items ``sel`` (flat C-order numbers within the block)."""
    idx = sel // w
    idx *= step - w
    idx += sel
    return idx


def _pixel_rows(acc, sel):
    """(rows, index): a (m, 4) view of the memory of ``acc`` (..., 4) and the rows of its pixels ``sel``
    (flat C-order pixel numbers), for :func:`_take_rows` / :func:`_put_rows`; None where ``acc`` is
    neither C-contiguous nor a 2D block of 16-byte pixels at a regular row stride."""
    if acc.flags.c_contiguous:
        return acc.reshape(-1, acc.shape[-1]), sel
    span = _pixel_span(acc)
    if span is None:
        return None
    rows, step = span
    return rows, _block_index(sel, acc.shape[1], step)


def _value_span(x):
    """(flat, step): the memory of a 2D block ``x`` of a C-order plane as one 1D view, the block's
    item (r, c) at ``r * step + c``; None where ``x`` is no such block."""
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0 or x.strides[1] != x.itemsize \
            or x.strides[0] % x.itemsize:
        return None
    h, w = x.shape
    step = x.strides[0] // x.itemsize
    if step < w:
        return None
    return as_strided(x, shape=((h - 1) * step + w,), strides=(x.itemsize,)), step


def _pixel_span(acc):
    """(rows, step): the memory of a 2D block ``acc`` (h, w, 4) float32 of 16-byte pixels of a C-order
    image as (n, 4) rows, pixel (r, c) in row ``r * step + c``; None where ``acc`` is no such block."""
    if (acc.ndim != 3 or acc.dtype != np.float32 or acc.shape[-1] != 4 or acc.strides[2] != 4
            or acc.strides[1] != 16 or acc.strides[0] % 16 or acc.shape[0] == 0 or acc.shape[1] == 0):
        return None
    h, w = acc.shape[:2]
    step = acc.strides[0] // 16
    if step < w:
        return None
    return as_strided(acc, shape=((h - 1) * step + w, 4), strides=(16, 4)), step


def _clear_row_gaps(mask, h: int, w: int, step: int) -> None:
    """False, in place, at the items of a span ``mask`` ((h - 1) * step + w,) that lie between the
    block's rows (columns w .. step - 1 of rows 0 .. h - 2)."""
    if step > w and h > 1:
        gaps = as_strided(mask[w:], shape=(h - 1, step - w), strides=(step * mask.itemsize, mask.itemsize))
        gaps[...] = False


def _values_at(x, sel):
    """``x.reshape(-1)[sel]``, without copying ``x`` where it is a 2D block of a larger C-order plane."""
    if x.flags.c_contiguous:
        return x.reshape(-1).take(sel)
    if x.ndim == 2 and x.shape[0] > 0 and x.shape[1] > 0 and x.strides[1] == x.itemsize \
            and x.strides[0] % x.itemsize == 0 and x.strides[0] // x.itemsize >= x.shape[1]:
        h, w = x.shape
        step = x.strides[0] // x.itemsize
        flat = as_strided(x, shape=((h - 1) * step + w,), strides=(x.itemsize,))
        return flat.take(_block_index(sel, w, step))
    return x.reshape(-1).take(sel)


def _hull_mask(values, lo, hi):
    """``lo <= values <= hi`` as a new bool array, one comparison per finite bound (NaN counts as
    within where ``lo`` is -inf: it takes the table's first entry, which is opaque then)."""
    if lo == -np.inf:
        return np.logical_not(values > hi)
    m = values >= lo
    if hi != np.inf:
        m &= values <= hi
    return m


def _composite_rows(acc, sel, rows, weigh=None) -> None:
    """Front-to-back *over* of premultiplied ``rows`` (k, 4) into the pixels ``sel`` of ``acc``, in place:
    ``acc[p] += rows * (1 - acc[p].alpha)`` (``rows`` is scaled in place).  ``weigh(rows, trans)``,
    where given, scales the rows by the transmittance ``trans`` itself (and may change them otherwise
    on the way: shading folds its factors into the same passes)."""
    hit = _pixel_rows(acc, sel)
    if hit is not None:
        _composite_into_rows(hit[0], hit[1], rows, weigh)
        return
    at = np.unravel_index(sel, acc.shape[:-1])
    cur = acc[at]
    trans = np.subtract(np.float32(1.0), cur[:, 3])
    if weigh is None:
        _scale_channels(rows, trans)
    else:
        weigh(rows, trans)
    cur += rows
    acc[at] = cur


def _composite_into_rows(flat, idx, rows, weigh=None) -> None:
    """:func:`_composite_rows` into the rows ``idx`` of an (n, 4) float32 view ``flat`` of the state."""
    cur = _take_rows(flat, idx)
    trans = np.subtract(np.float32(1.0), cur[:, 3])
    if weigh is None:
        _scale_channels(rows, trans)
    else:
        weigh(rows, trans)
    cur += rows
    _put_rows(flat, idx, cur)


def shade_blinn_phong(rgb, grad, view, params: ShadingParams):
    """Shaded colour ``rgb * (ka + kd |n.l|) + ks |n.h|**p`` with a headlight (l = h = view).

    Two-sided; where the gradient is zero only the ambient term remains
    (VTK's convention).  ``rgb`` (k, 3), ``grad`` (3, k), ``view`` (3,) or (3, k).
    Returns the shaded colour (k, 3) float32 (not premultiplied).
    """
    ndl, _ = _cos_view(np.asarray(grad, dtype=np.float32), view, need_mag=False)
    diff = ndl * np.float32(params.diffuse)
    diff += np.float32(params.ambient)
    out = np.array(rgb, dtype=np.float32, copy=True, order="C")
    _scale_channels(out, diff)
    if params.specular > 0:
        spec = _ipow(ndl, params.specular_power)
        spec *= np.float32(params.specular)
        for c in range(out.shape[-1]):
            ch = out[..., c]
            ch += spec
    return out


class Mode:
    """Base class; see the module docstring."""

    name = "mode"
    needs_gradient = False
    needs_prev = False
    needs_labels = False
    #: "scalar": the engine interpolates values; "tau_rgb": pre-classified (q_r, q_g, q_b, tau) channels
    value_source = "scalar"
    #: samples at cell midpoints (0.5) or at cell boundaries (0.0, pre-integration: segments between samples)
    plane_offset = 0.5
    #: True when the result is premultiplied RGBA
    rgba = False
    #: opacity at which a ray may stop (None: never)
    termination = None
    #: rough cost of one sample in whole-array operations (chooses dense or gathered compositing)
    cost = 10.0
    #: the samples of a ray may be taken in any order: partial states of disjoint slabs of the same
    #: rays merge with :meth:`combine` (MIP, MinIP, X-ray, average; not front-to-back compositing)
    order_free = False
    #: a value that leaves a ray's state as it is, so that :meth:`reduce_planes` may fold a stack of
    #: planes of the same rays into one, with this value where a plane has no sample (None: the mode
    #: takes its planes one by one)
    stack_fill = None

    def init_state(self, shape) -> dict:
        raise NotImplementedError

    def sample(self, st, v, length, ctx: SampleContext):
        raise NotImplementedError

    def alive(self, st):
        """Bool array: rays that may still change (None: all, no early termination)."""
        return None

    def reduce_planes(self, planes):
        """One plane whose :meth:`sample` does to the state what :meth:`sample` of each of ``planes``
        ((q, ...) samples of the same rays) does in turn; only where :attr:`stack_fill` is set."""
        raise NotImplementedError(f"{type(self).__name__} takes its planes one by one")

    def brick_score(self, grid):
        """Per-brick number; a brick matters to a ray only if its score exceeds the ray's
        :meth:`skip_measure` (or 0.5 when that is None).  None: never skip."""
        return None

    def brick_score_key(self):
        """What :meth:`brick_score` depends on besides the grid, as a hashable key under which the
        engine may keep the scores for the next renders, or None (found again for every render)."""
        return None

    def skip_measure(self, st):
        """Per-ray threshold for :meth:`brick_score` (None: the constant 0.5)."""
        return None

    def combine(self, st, other) -> None:
        """Merge ``other`` (the state of other slabs of the same rays) into ``st``; order-free modes only."""
        raise NotImplementedError(f"{type(self).__name__} composites in order: its partial states do not merge")

    #: front-to-back compositing whose partial states of consecutive depth ranges of the same rays
    #: merge with :meth:`merge_behind` (composite DVR; see ``shearwarp._run_depth_chunks``)
    depth_ordered = False

    def merge_behind(self, st, back, *, consume: bool = False) -> None:
        """Composite ``back`` (the state of the depth range right behind ``st``'s) under ``st``, in place
        (``consume``: ``back`` is not needed afterwards and may be changed on the way)."""
        raise NotImplementedError(f"{type(self).__name__} has no partial states by depth")

    def occluded_share(self, grid, axis: int, sigma: float, brick_mm: float) -> float:
        """Share of the bricks that matter lying behind what surely stops the rays, looking along index
        ``axis`` (``sigma`` +1: increasing indices first), bricks ``brick_mm`` deep (0: nothing is)."""
        return 0.0

    def front_limit(self, fronts):
        """Per ray, what :meth:`alive_behind` needs to know of the partial states ``fronts`` (the depth
        ranges in front), or None (nothing)."""
        return None

    def alive_behind(self, st, limit):
        """:meth:`alive` of the rays of ``st`` behind depth ranges of which :meth:`front_limit` gave ``limit``."""
        return self.alive(st)

    def finish(self, st) -> dict:
        raise NotImplementedError

    def voxel_channels(self, values, grad_fn, view):
        """Pre-classified modes: classify (and pre-shade) voxels into 4 channels."""
        raise NotImplementedError

    def describe(self) -> dict:
        return {"mode": self.name}


def _apply_valid(x, ctx, fill):
    if ctx.valid is None:
        return x
    return np.where(ctx.valid, x, fill)


class XRay(Mode):
    """Digitally reconstructed radiograph: ``image = integral of mu dl`` (dimensionless optical depth).

    ``mu = mu_water * max(0, 1 + HU / 1000)`` per mm.  The Beer-Lambert
    transmission ``exp(-image)`` comes back as ``extras["transmission"]``.
    """

    name = "xray"
    cost = 4.0
    #: a sum along the ray: partial sums of disjoint slabs add up (float rounding aside), see :meth:`combine`
    order_free = True

    def __init__(self, *, mu_water_per_mm: float = MU_WATER_PER_MM, units: str = "HU"):
        if not (np.isfinite(mu_water_per_mm) and mu_water_per_mm > 0):
            raise ValidationError(f"mu_water must be positive, got {mu_water_per_mm}")
        self.mu_water = float(mu_water_per_mm)
        self._a = np.float32(self.mu_water / 1000.0)
        self._b = np.float32(self.mu_water)

    def mu(self, v):
        m = v * self._a
        m += self._b
        np.maximum(m, 0.0, out=m)
        return m

    def init_state(self, shape):
        return {"acc": np.zeros(shape, np.float32), "len": np.zeros(shape, np.float32)}

    def sample(self, st, v, length, ctx):
        m = self.mu(v)
        if ctx.valid is not None:
            m *= ctx.valid
            st["len"] += ctx.valid * np.float32(1.0) * length
        else:
            st["len"] += length
        m *= length
        st["acc"] += m

    def brick_score(self, grid):
        # mu = 0 for every value <= -1000 HU: such bricks add nothing
        return (grid.vmax > -1000.0).astype(np.float32)

    def combine(self, st, other):
        """Add ``other``, the partial sums of other slabs of the same rays, into ``st``."""
        for key, arr in st.items():
            arr += other[key]

    def finish(self, st):
        acc = st["acc"]
        return {"image": acc, "transmission": np.exp(-acc.astype(np.float64)).astype(np.float32),
                "coverage": (st["len"] > 0).astype(np.float32)}


class Average(Mode):
    """Path-length weighted mean value along the ray (rays that miss: ``background``)."""

    name = "average"
    cost = 3.0
    #: weighted sums along the ray, merged like X-ray's
    order_free = True
    combine = XRay.combine

    def __init__(self, *, background: float = 0.0):
        self.background = float(background)

    def init_state(self, shape):
        return {"sum": np.zeros(shape, np.float32), "len": np.zeros(shape, np.float32)}

    def sample(self, st, v, length, ctx):
        if ctx.valid is not None:
            w = ctx.valid.astype(np.float32) * np.float32(length) if np.isscalar(length) else ctx.valid * length
            st["sum"] += v * w
            st["len"] += w
        else:
            st["sum"] += v * np.float32(length) if np.isscalar(length) else v * length
            st["len"] += length

    def finish(self, st):
        ln = st["len"]
        with np.errstate(invalid="ignore", divide="ignore"):
            img = np.where(ln > 0, st["sum"] / np.maximum(ln, 1e-30), self.background).astype(np.float32)
        return {"image": img, "coverage": (ln > 0).astype(np.float32)}


class MIP(Mode):
    """Maximum intensity projection (rays that miss: ``background``)."""

    name = "mip"
    cost = 1.0
    #: samples may be combined in any order: partial states of disjoint slabs merge with :meth:`combine`
    order_free = True
    _fill = -np.inf
    _op = staticmethod(np.maximum)

    def __init__(self, *, background: float = 0.0):
        self.background = float(background)

    def init_state(self, shape):
        return {"acc": np.full(shape, self._fill, np.float32)}

    def sample(self, st, v, length, ctx):
        self._op(st["acc"], _apply_valid(v, ctx, np.float32(self._fill)), out=st["acc"])

    @property
    def stack_fill(self):
        # a stack of planes folds into its elementwise maximum (minimum), exact in any order; the
        # value a ray's state starts from leaves it as it is
        return self._fill

    def reduce_planes(self, planes):
        if len(planes) == 1:
            return planes[0]
        out = self._op(planes[0], planes[1])
        for plane in planes[2:]:
            self._op(out, plane, out=out)
        return out

    def brick_score(self, grid):
        return grid.vmax

    def skip_measure(self, st):
        # a brick can only raise the maximum if its largest value exceeds it
        return st["acc"]

    def combine(self, st, other):
        """Merge ``other``, the state of other samples of the same rays, into ``st`` (exact: max is order-free)."""
        self._op(st["acc"], other["acc"], out=st["acc"])

    def finish(self, st):
        acc = st["acc"]
        hit = np.isfinite(acc)
        return {"image": np.where(hit, acc, self.background).astype(np.float32), "coverage": hit.astype(np.float32)}


class MinIP(MIP):
    """Minimum intensity projection (airways, colon)."""

    name = "minip"
    _fill = np.inf
    _op = staticmethod(np.minimum)

    def brick_score(self, grid):
        return -grid.vmin

    def skip_measure(self, st):
        return -st["acc"]


#: composite only the samples inside the transfer function's opaque hull while at most this share of
#: a plane's samples lie there (gathering them costs more than the clear ones beyond; measured per
#: sample: 0.55x the time of the whole plane at 24 %, 0.7x at 36 %, about 1.0x at 60 %)
OPAQUE_GATHER_MAX_SHARE = 0.5


class Composite(Mode):
    """Emission-absorption compositing, front to back, with opacity correction.

    Parameters
    ----------
    classifier : :class:`Classifier`
    classification : "post" (classify interpolated values) or "pre" (classify voxels, interpolate
        emission ``tau * rgb`` and extinction ``tau``)
    shading : None, "post" (Blinn-Phong at samples, gradients only where opacity > 0) or "pre"
        (at voxels, then interpolated)
    gradient_modulation : multiply opacity by the classifier's gradient factor of |grad|
        (``True`` with a classifier that has none: by ``min(1, |grad| / gradient_scale)``)
    contour_exponent : k > 0 weights opacity by ``(1 - |n . v|) ** k`` (silhouettes)
    preintegration : a table with ``color (N, N, 3)``, ``alpha (N, N)``, ``hu_min``, ``hu_max``,
        ``step_mm``: segments between consecutive samples use entry [front, back]
    termination : early ray termination threshold (None: off)
    """

    name = "dvr"
    rgba = True
    cost = 12.0

    def __init__(self, classifier: Classifier, *, classification: str = "post", shading: str | None = None,
                 gradient_modulation: bool = False, gradient_scale: float = 100.0,
                 contour_exponent: float | None = None, preintegration=None, termination: float | None = 0.99):
        if classification not in ("post", "pre"):
            raise ValidationError(f"classification must be 'post' or 'pre', got {classification!r}")
        if shading not in (None, "post", "pre"):
            raise ValidationError(f"shading must be None, 'post' or 'pre', got {shading!r}")
        if shading == "pre" and classification != "pre":
            raise ValidationError("pre-shading needs pre-classification (shade voxels before interpolating)")
        if classification == "pre" and (shading == "post" or gradient_modulation or contour_exponent is not None):
            raise ValidationError("with pre-classification use pre-shading; post-shading, gradient modulation "
                                  "and contours need interpolated values (post-classification)")
        if preintegration is not None and classification != "post":
            raise ValidationError("pre-integration works on interpolated values (post-classification)")
        if termination is not None and not (0.0 < termination <= 1.0):
            raise ValidationError(f"early-termination threshold must be in (0, 1], got {termination}")
        if contour_exponent is not None and not (contour_exponent > 0):
            raise ValidationError(f"contour exponent must be positive, got {contour_exponent}")
        self.cls = classifier
        self.classification = classification
        self.shading = shading
        self.shading_params = classifier.shading
        self.gradient_modulation = bool(gradient_modulation)
        self.gradient_scale = float(gradient_scale)
        self.contour_exponent = contour_exponent
        self.termination = termination
        self.pre = preintegration
        if preintegration is not None:
            self._setup_preintegration(preintegration)
            self.needs_prev = True
            self.plane_offset = 0.0
        if classification == "pre":
            self.value_source = "tau_rgb"
        self.needs_gradient = (shading == "post") or self.gradient_modulation or contour_exponent is not None
        if self.gradient_modulation and classifier.gradient_factor is not None:
            self._gfac = classifier.gradient_factor
        elif self.gradient_modulation:
            s = np.float32(1.0 / self.gradient_scale)
            self._gfac = lambda g: np.minimum(np.asarray(g, np.float32) * s, np.float32(1.0))
        else:
            self._gfac = None
        if contour_exponent is not None:
            self.name = "contour"

    def describe(self):
        return {"mode": self.name, "classification": self.classification, "shading": self.shading,
                "gradient_modulation": self.gradient_modulation, "contour_exponent": self.contour_exponent,
                "preintegrated": self.pre is not None, "termination": self.termination, "tf": self.cls.name}

    # ------------------------------------------------------------------ pre-integration
    def _setup_preintegration(self, tab):
        color = np.asarray(tab.color, dtype=np.float32)
        alpha = np.asarray(tab.alpha, dtype=np.float32)
        n = alpha.shape[0]
        if alpha.shape != (n, n) or color.shape != (n, n, 3):
            raise ValidationError(f"pre-integration table must be (N, N) and (N, N, 3), got {alpha.shape}, {color.shape}")
        self._pre_rgba = np.empty((n * n, 4), np.float32)
        self._pre_rgba[:, :3] = color.reshape(-1, 3)
        self._pre_rgba[:, 3] = alpha.reshape(-1)
        self._pre_n = n
        self._pre_scale = np.float32((n - 1) / (float(tab.hu_max) - float(tab.hu_min)))
        self._pre_offset = np.float32(0.5 - float(tab.hu_min) * (n - 1) / (float(tab.hu_max) - float(tab.hu_min)))
        self._pre_step = float(tab.step_mm)
        with np.errstate(divide="ignore"):
            self._pre_logt = np.log1p(-np.minimum(self._pre_rgba[:, 3].astype(np.float64), 1 - 1e-7)).astype(np.float32)

    def _pre_index(self, v):
        t = v * self._pre_scale
        t += self._pre_offset
        np.clip(t, 0, self._pre_n - 1, out=t)
        return t.astype(np.int32)

    # ------------------------------------------------------------------ state
    def init_state(self, shape):
        return {"rgba": np.zeros(tuple(shape) + (4,), np.float32)}

    def alive(self, st):
        if self.termination is None:
            return None
        return st["rgba"][..., 3] < np.float32(self.termination)

    #: the engine may leave out the samples of rays that :meth:`alive` reports stopped
    stops_each_ray = True

    depth_ordered = True

    def merge_behind(self, st, back, *, consume: bool = False):
        acc = st["rgba"]
        add = back["rgba"]
        if not (consume and add.dtype == np.float32 and add.flags.writeable):
            add = np.array(add, dtype=np.float32, copy=True)
        _scale_channels(add, np.subtract(np.float32(1.0), acc[..., 3]))
        acc += add

    def occluded_share(self, grid, axis, sigma, brick_mm):
        """Each brick's least extinction (over the values in its range) gives a lower bound of the
        optical depth in front of every brick of a column along ``axis``: bricks behind a bound
        beyond ``-ln(1 - termination)`` are never reached by a ray that keeps going."""
        if self.termination is None:
            return 0.0
        matter = np.moveaxis(~self.cls.zero_between(grid.vmin, grid.vmax), axis, -1)
        n = int(np.count_nonzero(matter))
        if n == 0:
            return 0.0
        depth = np.moveaxis(self.cls.min_tau_between(grid.vmin, grid.vmax), axis, -1).astype(np.float64)
        depth *= float(brick_mm)
        if sigma < 0:
            depth = depth[..., ::-1]
            matter = matter[..., ::-1]
        before = np.cumsum(depth, axis=-1) - depth
        stop = -math.log(max(1e-12, 1.0 - float(self.termination)))
        return float(np.count_nonzero(matter & (before > stop))) / n

    def front_limit(self, fronts):
        """Per ray, the opacity of its own range at which it stops: a ray stops once the transmittance
        of all the ranges up to its own, ``T_front (1 - alpha)``, falls to ``1 - termination``, that
        is at ``alpha >= 1 - (1 - termination) / T_front`` (-inf where the fronts let no light
        through, NaN there with the threshold 1: both stop every ray).  Found once per read of the
        fronts, so that :meth:`alive_behind`, asked more often, takes one pass.  The front states
        only gain opacity: a stale read of one still being filled stops no ray too early."""
        if self.termination is None or not fronts:
            return None
        trans = np.subtract(np.float32(1.0), fronts[0]["rgba"][..., 3])
        for f in fronts[1:]:
            trans *= np.float32(1.0) - f["rgba"][..., 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(np.float32(1.0 - self.termination), trans, out=trans)
        np.subtract(np.float32(1.0), trans, out=trans)
        return trans

    def alive_behind(self, st, limit):
        """The rays whose opacity is below ``limit`` (:meth:`front_limit`)."""
        if self.termination is None or limit is None:
            return self.alive(st)
        return st["rgba"][..., 3] < limit

    def brick_score(self, grid):
        return (~self.cls.zero_between(grid.vmin, grid.vmax)).astype(np.float32)

    def brick_score_key(self):
        # where the opacity table is zero depends on the table and its value range alone
        return ("composite", self.cls.fingerprint)

    def finish(self, st):
        rgba = st["rgba"]
        return {"image": rgba, "coverage": (rgba[..., 3] > 0).astype(np.float32)}

    # ------------------------------------------------------------------ classification
    def _post_index(self, v):
        """Table entries of the values ``v`` (not clipped: every lookup clips)."""
        cls = self.cls
        return (v * np.float32(cls.scale) + np.float32(cls.offset)).astype(np.int32)

    def _classify_post(self, v, length):
        cls = self.cls
        idx = self._post_index(v)
        if np.isscalar(length):
            return cls.rgba_at(length).take(idx, axis=0, mode="clip")
        tau = cls.tau.take(idx, mode="clip")
        a = -np.expm1(-tau * length)
        if cls.any_opaque:
            a[cls.opaque.take(idx, mode="clip") & (np.asarray(length) > 0)] = 1.0
        out = np.empty(v.shape + (4,), np.float32)
        out[..., :3] = cls.rgb.take(idx, axis=0, mode="clip")
        _scale_channels(out, a, 3)
        out[..., 3] = a
        return out

    def _classify_preintegrated(self, v, length, ctx):
        if ctx.prev is None:
            return np.zeros(v.shape + (4,), np.float32)
        i_b = self._pre_index(v)
        i_f = self._pre_index(ctx.prev)
        flat = i_f * np.int32(self._pre_n)
        flat += i_b
        s = self._pre_rgba.take(flat, axis=0)
        ratio = None
        if not np.isscalar(length) or abs(float(length) - self._pre_step) > 1e-9 * max(1.0, self._pre_step):
            # opacity correction of the table to this segment length
            r = np.asarray(length, np.float32) / np.float32(self._pre_step)
            logt = self._pre_logt.take(flat)
            a_new = -np.expm1(logt * r)
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = np.where(s[..., 3] > 1e-12, a_new / np.maximum(s[..., 3], 1e-30), r).astype(np.float32)
            _scale_channels(s, ratio, 3)
            s[..., 3] = a_new
        if ctx.prev_valid is not None:
            _scale_channels(s, ctx.prev_valid)
        return s

    def _classify_pre(self, v, length):
        """v: (..., 4) interpolated (tau*r, tau*g, tau*b, tau)."""
        tau = v[..., 3]
        a = -np.expm1(-tau * np.float32(length)) if np.isscalar(length) else -np.expm1(-tau * length)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(tau > 1e-12, a / np.maximum(tau, 1e-30), np.float32(length) * np.ones_like(tau))
        out = np.empty(v.shape, np.float32)
        out[..., :3] = v[..., :3]
        _scale_channels(out, ratio, 3)
        out[..., 3] = a
        return out

    def voxel_channels(self, values, grad_fn, view):
        """(q_r, q_g, q_b, tau) per voxel; pre-shaded when shading == "pre"."""
        cls = self.cls
        idx = cls.index(values)
        ch = cls.tau_rgb().take(idx, axis=0)
        if self.shading == "pre":
            flat = ch.reshape(-1, 4)
            sel = np.flatnonzero(flat[:, 3] > 0)
            if sel.size:
                g = grad_fn(sel)
                rgb = cls.rgb.take(idx.reshape(-1)[sel], axis=0)
                vw = view if np.ndim(view) == 1 else np.asarray(view)[:, sel]
                col = shade_blinn_phong(rgb, g, vw, self.shading_params)
                col *= flat[sel, 3:4]
                flat[sel, :3] = col
        return ch

    # ------------------------------------------------------------------ compositing
    def sample(self, st, v, length, ctx):
        if self.value_source == "tau_rgb":
            s = self._classify_pre(v, length)
        elif self.pre is not None:
            s = self._classify_preintegrated(v, length, ctx)
        elif self.needs_gradient and np.isscalar(length):
            self._sample_opaque_only(st["rgba"], v, length, ctx)
            return
        else:
            if np.isscalar(length):
                cand = self._opaque_candidates(v, ctx)
                if cand is not None:
                    # only the samples that may have opacity: the others add premultiplied zeros
                    if cand.size:
                        rows = _take_rows(self.cls.rgba_at(length), self._post_index(_values_at(v, cand)), "clip")
                        _composite_rows(st["rgba"], cand, rows)
                    return
            s = self._classify_post(v, length)
        acc = st["rgba"]
        # transmittance so far, zero for invalid samples (the mask is folded in once per ray, not per channel)
        w = np.subtract(np.float32(1.0), acc[..., 3])
        if ctx.valid is not None:
            w *= ctx.valid
        if self.needs_gradient:
            s = self._gradient_effects(s, v, length, ctx)
        _scale_channels(s, w)
        acc += s

    def _sample_opaque_only(self, acc, v, length, ctx):
        """Post-classified samples of one length with gradient effects: only the valid samples with
        opacity > 0 are looked up, shaded and composited (the others add premultiplied zeros), so
        the colour rows, weights and sums cost nothing where the transfer function is clear."""
        cls = self.cls
        if ctx.valid is None and self._sample_opaque_span(acc, v, length, ctx):
            return
        cand = self._opaque_candidates(v, ctx)
        if cand is None:
            idx = self._post_index(v)
            ok = cls.alpha_at(length).take(idx, mode="clip") > 0
            if ctx.valid is not None:
                ok &= np.asarray(ctx.valid, dtype=bool)
            sel = np.flatnonzero(ok)
            idx = idx.reshape(-1).take(sel)
        else:
            idx = self._post_index(_values_at(v, cand))
            ok = cls.alpha_at(length).take(idx, mode="clip") > 0
            sel = cand[ok]
            idx = idx[ok]
        if sel.size == 0:
            return
        sub = _take_rows(cls.rgba_at(length), idx, "clip")
        if self.shading == "post" and self._gfac is None and self.contour_exponent is None:
            # the shading factors and the transmittance scale each channel in one pass
            _composite_rows(acc, sel, sub, lambda rows, trans: self._shade_rows(rows, sel, ctx, trans))
            return
        self._shade_rows(sub, sel, ctx)
        _composite_rows(acc, sel, sub)

    def _span_candidates(self, acc, v):
        """``(cand, values, rows)`` for a block ``v`` and a state block ``acc`` with the same row step:
        the samples whose values lie within the table's opaque hull, numbered by their place in the
        memory span of ``v`` (which is their pixel's place in the span ``rows`` of ``acc``, (n, 4)),
        and the span of ``v`` (1D); ``cand`` empty where no entry has opacity.  None where the
        blocks do not share a step, the hull covers every value or the candidates are more than
        :data:`OPAQUE_GATHER_MAX_SHARE` of the block (the block-numbered paths take those).

        Every pass over the block then runs over one contiguous span (a row-by-row pass over a
        block of a plane pays the iteration per row), and lookups and compositing share one index
        array (no block-to-memory index arithmetic per sample)."""
        vs = _value_span(v)
        ps = _pixel_span(acc) if vs is not None else None
        if ps is None or vs[1] != ps[1]:
            return None
        flat, step = vs
        bounds = self.cls.opaque_bounds()
        if bounds is None:
            return np.empty(0, np.intp), flat, ps[0]  # no entry has opacity
        lo, hi = bounds
        if lo == -np.inf and hi == np.inf:
            return None
        h, w = v.shape
        m = _hull_mask(flat, lo, hi)
        _clear_row_gaps(m, h, w, step)
        cand = np.flatnonzero(m)
        if cand.size > OPAQUE_GATHER_MAX_SHARE * (h * w):
            return None
        return cand, flat, ps[0]

    def _candidate_rows(self, flat, cand, length):
        """``(sel, rows)``: the candidates ``cand`` (indices into ``flat``) that may have opacity and
        their premultiplied table rows (k, 4) at a sample length ``length``.  Zero-opacity entries
        are dropped only where the table has some inside its opaque hull (:meth:`Classifier.hull_gapless`);
        elsewhere the candidates on the hull's two edge entries stay and add premultiplied zeros."""
        cls = self.cls
        idx = self._post_index(flat.take(cand))
        sel = cand
        if not cls.hull_gapless():
            ok = cls.alpha_at(length).take(idx, mode="clip") > 0
            sel = cand[ok]
            idx = idx[ok]
        return sel, _take_rows(cls.rgba_at(length), idx, "clip")

    def _sample_opaque_span(self, acc, v, length, ctx) -> bool:
        """:meth:`_sample_opaque_only` on span-numbered samples (:meth:`_span_candidates`) where the
        engine offers that numbering (:meth:`SampleContext.span_context`); False (nothing done)
        where it does not apply."""
        sctx = ctx.span_context()
        if sctx is None:
            return False
        hit = self._span_candidates(acc, v)
        if hit is None:
            return False
        cand, flat, rows = hit
        if cand.size == 0:
            return True
        sel, sub = self._candidate_rows(flat, cand, length)
        if sel.size == 0:
            return True
        if self.shading == "post" and self._gfac is None and self.contour_exponent is None:
            _composite_into_rows(rows, sel, sub, lambda r, trans: self._shade_rows(r, sel, sctx, trans))
            return True
        self._shade_rows(sub, sel, sctx)
        _composite_into_rows(rows, sel, sub)
        return True

    def sample_planes(self, state_rows, batch, length, *, alive_rows=None) -> bool:
        """Post-classified samples of one length on several consecutive planes at once (``batch``:
        the engine's planes, see ``shearwarp._PlaneBatch``): the samples within the opaque hull are
        selected, looked up and (with gradient effects) shaded for all the planes in one set of
        passes, then composited plane by plane, front to back, into ``state_rows["rgba"]`` ((n, 4)
        rows of the state).  A shaded plane's work then costs a dozen numpy calls instead of some
        seventy.  False, with nothing done, where this does not apply (gradient effects without a
        gradient context, pre-classified or pre-integrated values, per-sample lengths, or a table
        opaque for every value: the plane-by-plane paths take those).

        ``alive_rows``: where given, a bool (n,) per row of the state, True for the rays still going
        on (as at the slab's start): only their samples are taken.  (When tiles stopped only once
        all their rays had, 39 % of the samples composited in the chest CT's CT-Bone render were of
        rays already past the threshold.  Marking the rays that reach it here, batch by batch, cost
        more than it saved: 1.01-1.05x the time unshaded, 0.98-1.015x shaded.)"""
        if not (self.value_source == "scalar" and self.pre is None and np.isscalar(length)
                and (batch.ctx is not None or not self.needs_gradient)):
            return False
        bounds = self.cls.opaque_bounds()
        if bounds is None:
            return True  # no entry has opacity
        lo, hi = bounds
        if lo == -np.inf and hi == np.inf:
            return False
        flat = batch.values
        m = _hull_mask(flat, lo, hi)
        batch.clear(m)
        if alive_rows is not None and self.termination is not None:
            batch.keep_rays(m, alive_rows)
        cand = np.flatnonzero(m)  # however many: the mask is paid for, and the lookups are per candidate
        if cand.size == 0:
            return True
        sel, sub = self._candidate_rows(flat, cand, length)
        if sel.size == 0:
            return True
        if self.needs_gradient:
            self._shade_rows(sub, sel, batch.ctx)
        rows = state_rows["rgba"]
        starts = batch.starts
        cuts = np.searchsorted(sel, starts)
        for n in range(starts.size - 1):
            i0, i1 = int(cuts[n]), int(cuts[n + 1])
            if i1 > i0:
                _composite_into_rows(rows, sel[i0:i1] - (int(starts[n]) - batch.state_shift), sub[i0:i1])
        return True

    def _opaque_candidates(self, v, ctx):
        """Flat indices (C order of ``v``) of the valid samples whose values lie within the table's
        opaque hull (:meth:`Classifier.opaque_bounds`), or None where that leaves more than
        :data:`OPAQUE_GATHER_MAX_SHARE` of them (looking up every sample in place costs less then)
        or the hull covers every value."""
        bounds = self.cls.opaque_bounds()
        if bounds is None:
            return np.empty(0, np.intp)  # no entry has opacity
        lo, hi = bounds
        if lo == -np.inf and hi == np.inf:
            return None
        m = _hull_mask(v, lo, hi)
        if ctx.valid is not None:
            m &= np.asarray(ctx.valid, dtype=bool)
        if np.count_nonzero(m) > OPAQUE_GATHER_MAX_SHARE * m.size:
            return None
        return np.flatnonzero(m)

    def _gradient_effects(self, s, v, length, ctx):
        """Gradient modulation, contour weighting and post-shading of the valid samples with opacity > 0.

        Returns ``s`` (changed in place when it is C-contiguous, else a contiguous copy).
        """
        s = np.ascontiguousarray(s)
        flat = s.reshape(-1, 4)
        ok = flat[:, 3] > 0
        if ctx.valid is not None:
            ok &= np.asarray(ctx.valid, dtype=bool).reshape(-1)
        sel = np.flatnonzero(ok)
        if sel.size == 0:
            return s
        sub = flat.take(sel, axis=0)
        self._shade_rows(sub, sel, ctx)
        _put_rows(flat, sel, sub)
        return s

    def _shade_rows(self, sub, sel, ctx, trans=None):
        """Gradient effects on the premultiplied rows ``sub`` (k, 4) of the samples ``sel``, in place;
        with ``trans`` (k,) the rows are scaled by it as well (post-shading only: 7 passes over the
        rows' channels instead of 10)."""
        g = None
        if self._gfac is not None or self.contour_exponent is not None:
            g = ctx.gradient(sel)
            view = ctx.view(sel)
            c, mag = _cos_view(g, view)
            factor = np.ones(sel.size, np.float32)
            if self._gfac is not None:
                factor *= np.asarray(self._gfac(mag), dtype=np.float32)
            if self.contour_exponent is not None:
                w = np.float32(1.0) - c
                w[mag <= np.float32(1e-10)] = 0.0
                factor *= _ipow(w, float(self.contour_exponent))
            _scale_channels(sub, factor)
        if self.shading == "post":
            # premultiplied: (a c)(ka + kd |n.l|) + a ks |n.h|**p
            ka, kd, ks, power = self._shading_terms()
            ndl = ctx.cos_view(sel) if g is None else None
            if ndl is None:
                if g is None:
                    g = ctx.gradient(sel)
                ndl, _ = _cos_view(g, ctx.view(sel), need_mag=False)
            diff = ndl * kd
            diff += ka
            if trans is not None:
                diff *= trans
            _scale_channels(sub, diff, 3)
            if ks > 0:
                spec = _ipow(ndl, power)
                spec *= ks
                spec *= sub[:, 3]
                if trans is not None:
                    spec *= trans
                for c in range(3):
                    ch = sub[:, c]
                    ch += spec
            if trans is not None:
                ch = sub[:, 3]
                ch *= trans

    def _shading_terms(self):
        """(ambient, diffuse, specular) as float32 and the specular power, made once per mode (a
        plane's shading makes a dozen calls: small ones cost their set-up, about 1 us each)."""
        sp = self.shading_params
        key = (sp.ambient, sp.diffuse, sp.specular, sp.specular_power)
        hit = self.__dict__.get("_shading_terms_f32")
        if hit is None or hit[0] != key:
            hit = self._shading_terms_f32 = (key, (np.float32(sp.ambient), np.float32(sp.diffuse),
                                                   np.float32(sp.specular), float(sp.specular_power)))
        return hit[1]


class Isosurface(Mode):
    """First hit of ``value >= threshold`` along each ray, Blinn-Phong shaded (premultiplied RGBA, opaque).

    The colour is ``color`` (default: the classifier's colour at the
    threshold, or bone white).  ``extras["depth_mm"]`` holds the hit distance
    from the ray origin (refined linearly between the two samples around
    the crossing; ``inf`` where the ray misses).
    """

    name = "iso"
    rgba = True
    cost = 4.0
    needs_gradient = True
    needs_prev = True
    termination = 1.0

    def __init__(self, threshold: float, *, color=None, shading: ShadingParams | None = None, classifier=None):
        if not np.isfinite(threshold):
            raise ValidationError(f"isosurface threshold must be finite, got {threshold}")
        self.threshold = np.float32(threshold)
        if color is None and classifier is not None:
            color = classifier.rgb[classifier.index_of_scalar(float(threshold))]
        if color is None:
            color = (0.93, 0.88, 0.78)
        self.color = np.asarray(color, dtype=np.float32).reshape(3)
        self.shading_params = ShadingParams.from_any(shading if shading is not None else
                                                     (classifier.shading if classifier is not None else None))

    def describe(self):
        return {"mode": "iso", "threshold": float(self.threshold)}

    def init_state(self, shape):
        return {"rgba": np.zeros(tuple(shape) + (4,), np.float32), "depth": np.full(shape, np.inf, np.float32)}

    def alive(self, st):
        return st["rgba"][..., 3] < 0.5

    def brick_score(self, grid):
        return (grid.vmax >= self.threshold).astype(np.float32)

    def sample(self, st, v, length, ctx):
        hit = (v >= self.threshold) & (st["rgba"][..., 3] < 0.5)
        if ctx.valid is not None:
            hit &= ctx.valid
        sel = np.flatnonzero(hit)
        if sel.size == 0:
            return
        g = ctx.gradient(sel)
        rgb = np.broadcast_to(self.color, (sel.size, 3))
        col = shade_blinn_phong(rgb, g, ctx.view(sel), self.shading_params)
        out = np.empty((sel.size, 4), np.float32)
        out[:, :3] = np.clip(col, 0.0, None)
        out[:, 3] = 1.0
        st["rgba"][hit] = out
        try:
            d = ctx.depth(sel)
        except NotImplementedError:
            d = None
        if d is not None:
            if ctx.prev is not None:
                pv = ctx.prev[hit]
                cv = v[hit]
                okp = np.ones(pv.shape, bool) if ctx.prev_valid is None else ctx.prev_valid[hit]
                with np.errstate(invalid="ignore", divide="ignore"):
                    frac = np.where(okp & (pv < self.threshold) & (cv > pv),
                                    (self.threshold - pv) / np.maximum(cv - pv, 1e-30), 1.0)
                ln = length if np.isscalar(length) else np.asarray(length)[hit]
                d = d - (1.0 - np.clip(frac, 0.0, 1.0)) * ln
            st["depth"][hit] = d

    def finish(self, st):
        return {"image": st["rgba"], "depth_mm": st["depth"], "coverage": st["rgba"][..., 3].copy()}
