"""Two-dimensional transfer functions over (value, gradient magnitude), after Kniss et al.

A boundary between two materials shows up in the (value, |grad|) histogram
as an arch: values between the two materials, with the highest gradient
half way (Kindlmann & Durkin 1998).  Kniss, Kindlmann & Hansen (2002) place
opacity with simple widgets on that plane; two are here:

* :class:`BoxPrimitive` -- constant opacity over a value range and a
  gradient range (optionally with soft value edges): classifies a material.
* :class:`TrianglePrimitive` (alias ``ArchPrimitive``) -- apex at
  ``(center_hu, 0)``, widening linearly with gradient magnitude to
  ``width_hu`` at ``grad_top``; opacity falls off linearly from the centre
  line ("tent").  It catches the top of a boundary's arch and ignores the
  homogeneous, low-gradient material on either side.

Overlapping primitives add their extinctions (``tau = sum tau_i``) and their
emissions (``q = sum tau_i c_i``), the emission-absorption model of
``docs/optical-model.md``, so opacities combine as ``1 - prod(1 - alpha_i)``
and colours as a tau-weighted mean.  Opacities are per mm, like the 1D
transfer function; gradient magnitudes are in value units per mm (HU/mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ValidationError
from .transfer import ALPHA_MAX, _check_number, _check_text

__all__ = [
    "BoxPrimitive",
    "TrianglePrimitive",
    "ArchPrimitive",
    "TransferFunction2D",
    "LookupTable2D",
]

_LIMIT = 1.0e6


def _rgb(value, what: str) -> tuple:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 3:
        raise ValidationError(f"{what} must be [r, g, b], got {value!r}")
    return tuple(_check_number(c, f"{what} component", lo=0.0, hi=1.0) for c in value)


def _interval(value, what: str, *, lo: float) -> tuple:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 2:
        raise ValidationError(f"{what} must be [low, high], got {value!r}")
    a = _check_number(value[0], f"{what} low", lo=lo, hi=_LIMIT)
    b = _check_number(value[1], f"{what} high", lo=lo, hi=_LIMIT)
    if not b > a:
        raise ValidationError(f"{what} must have high > low, got [{a:g}, {b:g}]")
    return a, b


@dataclass(frozen=True)
class BoxPrimitive:
    """Constant opacity over ``hu_range`` x ``grad_range``; ``soft_hu`` ramps the value edges linearly."""

    hu_range: tuple
    grad_range: tuple
    color: tuple
    alpha: float
    soft_hu: float = 0.0

    kind = "box"

    def __post_init__(self):
        object.__setattr__(self, "hu_range", _interval(self.hu_range, "box hu_range", lo=-_LIMIT))
        object.__setattr__(self, "grad_range", _interval(self.grad_range, "box grad_range", lo=0.0))
        object.__setattr__(self, "color", _rgb(self.color, "box color"))
        object.__setattr__(self, "alpha", _check_number(self.alpha, "box alpha", lo=0.0, hi=1.0))
        soft = _check_number(self.soft_hu, "box soft_hu", lo=0.0, hi=_LIMIT)
        if 2 * soft > self.hu_range[1] - self.hu_range[0]:
            raise ValidationError(f"box soft_hu {soft:g} is more than half the value range")
        object.__setattr__(self, "soft_hu", soft)

    def opacity(self, hu, grad) -> np.ndarray:
        hu = np.asarray(hu, dtype=np.float64)
        grad = np.asarray(grad, dtype=np.float64)
        lo, hi = self.hu_range
        if self.soft_hu > 0:
            w = np.clip(np.minimum(hu - lo, hi - hu) / self.soft_hu, 0.0, 1.0)
        else:
            w = ((hu >= lo) & (hu <= hi)).astype(np.float64)
        w = w * ((grad >= self.grad_range[0]) & (grad <= self.grad_range[1]))
        return self.alpha * w

    def to_dict(self) -> dict:
        return {"kind": "box", "hu_range": list(self.hu_range), "grad_range": list(self.grad_range),
                "color": list(self.color), "alpha": self.alpha, "soft_hu": self.soft_hu}


@dataclass(frozen=True)
class TrianglePrimitive:
    """Kniss's triangle widget: apex at (center_hu, 0), full width ``width_hu`` at ``grad_top``.

    Opacity at (v, g) for ``grad_min <= g <= grad_top`` is
    ``alpha * max(0, 1 - |v - center_hu| / half(g))`` with
    ``half(g) = width_hu / 2 * g / grad_top``; 0 elsewhere.
    """

    center_hu: float
    width_hu: float
    grad_top: float
    color: tuple
    alpha: float
    grad_min: float = 0.0

    kind = "triangle"

    def __post_init__(self):
        object.__setattr__(self, "center_hu", _check_number(self.center_hu, "triangle center_hu", lo=-_LIMIT, hi=_LIMIT))
        width = _check_number(self.width_hu, "triangle width_hu", lo=0.0, hi=_LIMIT)
        top = _check_number(self.grad_top, "triangle grad_top", lo=0.0, hi=_LIMIT)
        if width <= 0 or top <= 0:
            raise ValidationError(f"triangle width_hu and grad_top must be positive, got {width:g}, {top:g}")
        gmin = _check_number(self.grad_min, "triangle grad_min", lo=0.0, hi=_LIMIT)
        if gmin >= top:
            raise ValidationError(f"triangle grad_min {gmin:g} must be below grad_top {top:g}")
        object.__setattr__(self, "width_hu", width)
        object.__setattr__(self, "grad_top", top)
        object.__setattr__(self, "grad_min", gmin)
        object.__setattr__(self, "color", _rgb(self.color, "triangle color"))
        object.__setattr__(self, "alpha", _check_number(self.alpha, "triangle alpha", lo=0.0, hi=1.0))

    def opacity(self, hu, grad) -> np.ndarray:
        hu = np.asarray(hu, dtype=np.float64)
        grad = np.asarray(grad, dtype=np.float64)
        half = 0.5 * self.width_hu * np.clip(grad, 0.0, None) / self.grad_top
        # a subnormal half-width (a gradient next to zero) overflows the division: -inf, clipped to 0 below
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tent = np.where(half > 0, 1.0 - np.abs(hu - self.center_hu) / np.where(half > 0, half, 1.0), 0.0)
        inside = (grad >= self.grad_min) & (grad <= self.grad_top)
        return self.alpha * np.clip(tent, 0.0, 1.0) * inside

    def to_dict(self) -> dict:
        return {"kind": "triangle", "center_hu": self.center_hu, "width_hu": self.width_hu,
                "grad_top": self.grad_top, "grad_min": self.grad_min, "color": list(self.color),
                "alpha": self.alpha}


#: The triangle is the widget for boundary "arches".
ArchPrimitive = TrianglePrimitive

_KINDS = {"box": BoxPrimitive, "triangle": TrianglePrimitive}


@dataclass(frozen=True, eq=False)
class LookupTable2D:
    """A rasterised 2D transfer function.

    ``rgb[i, j]`` and ``alpha[i, j]`` (per mm) are for value
    ``hu_min + i * (hu_max - hu_min) / (nv - 1)`` and gradient magnitude
    ``grad_min + j * (grad_max - grad_min) / (ng - 1)``.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    hu_min: float
    hu_max: float
    grad_max: float
    name: str = "2D transfer function"
    grad_min: float = 0.0

    def __post_init__(self):
        rgb = np.asarray(self.rgb, dtype=np.float32)
        alpha = np.asarray(self.alpha, dtype=np.float32)
        if alpha.ndim != 2 or rgb.shape != alpha.shape + (3,) or min(alpha.shape) < 2:
            raise ValidationError(f"2D LUT shapes {rgb.shape} / {alpha.shape} are not (nv, ng, 3) / (nv, ng), nv, ng >= 2")
        if not (np.all(np.isfinite(rgb)) and np.all(np.isfinite(alpha))):
            raise ValidationError("2D LUT holds NaN or infinite entries")
        if not (self.hu_max > self.hu_min and self.grad_max > self.grad_min >= 0):
            raise ValidationError(f"2D LUT needs hu_max > hu_min and grad_max > grad_min >= 0, got "
                                  f"{self.hu_min}, {self.hu_max}, {self.grad_min}, {self.grad_max}")
        object.__setattr__(self, "rgb", np.clip(rgb, 0.0, 1.0))
        object.__setattr__(self, "alpha", np.clip(alpha, 0.0, 1.0))

    @property
    def shape(self) -> tuple:
        return tuple(self.alpha.shape)

    def sample(self, hu, grad, *, interpolation: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
        """rgb (..., 3) and alpha per mm (...) at (value, gradient magnitude), clamped to the table."""
        if interpolation not in ("bilinear", "nearest"):
            raise ValidationError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
        nv, ng = self.alpha.shape
        u = np.clip((np.asarray(hu, dtype=np.float64) - self.hu_min) / (self.hu_max - self.hu_min) * (nv - 1), 0, nv - 1)
        w = np.clip((np.asarray(grad, dtype=np.float64) - self.grad_min) / (self.grad_max - self.grad_min) * (ng - 1),
                    0, ng - 1)
        u, w = np.broadcast_arrays(u, w)
        if interpolation == "nearest":
            i, j = np.rint(u).astype(np.intp), np.rint(w).astype(np.intp)
            return self.rgb[i, j], self.alpha[i, j]
        i0 = np.minimum(np.floor(u).astype(np.intp), nv - 2)
        j0 = np.minimum(np.floor(w).astype(np.intp), ng - 2)
        fu = (u - i0)[..., None]
        fw = (w - j0)[..., None]
        # Interpolate premultiplied colour, then divide (so transparent texels do not darken).
        prem = self.rgb * self.alpha[..., None]
        stack = np.concatenate([prem, self.alpha[..., None]], axis=-1)
        v = ((1 - fu) * (1 - fw) * stack[i0, j0] + (1 - fu) * fw * stack[i0, j0 + 1]
             + fu * (1 - fw) * stack[i0 + 1, j0] + fu * fw * stack[i0 + 1, j0 + 1])
        a = v[..., 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            rgb = np.where(a[..., None] > 0, v[..., :3] / np.where(a > 0, a, 1.0)[..., None], 0.0)
        return np.clip(rgb, 0, 1).astype(np.float32), a.astype(np.float32)


@dataclass(frozen=True, eq=False)
class TransferFunction2D:
    """A list of primitives over (value, gradient magnitude)."""

    primitives: tuple = field(default_factory=tuple)
    name: str = "untitled 2D"
    description: str = ""
    modality: str = "CT"
    units: str = "HU"

    def __post_init__(self):
        prims = tuple(self.primitives)
        for n, p in enumerate(prims):
            if not isinstance(p, (BoxPrimitive, TrianglePrimitive)):
                raise ValidationError(f"primitive {n} must be a BoxPrimitive or TrianglePrimitive, got {type(p).__name__}")
        object.__setattr__(self, "primitives", prims)
        object.__setattr__(self, "name", _check_text(self.name, "name", allow_empty=False))
        for a in ("description", "modality", "units"):
            object.__setattr__(self, a, _check_text(getattr(self, a), a))

    def sample(self, hu, grad) -> tuple[np.ndarray, np.ndarray]:
        """rgb (..., 3) float32 and alpha per mm (...) float32 at (value, gradient magnitude)."""
        hu = np.asarray(hu, dtype=np.float64)
        grad = np.asarray(grad, dtype=np.float64)
        shape = np.broadcast_shapes(hu.shape, grad.shape)
        tau = np.zeros(shape)
        q = np.zeros(shape + (3,))
        for p in self.primitives:
            a = np.clip(p.opacity(hu, grad), 0.0, ALPHA_MAX)
            t = -np.log1p(-a)
            tau += t
            q += t[..., None] * np.asarray(p.color)
        alpha = -np.expm1(-tau)
        with np.errstate(divide="ignore", invalid="ignore"):
            rgb = np.where(tau[..., None] > 0, q / np.where(tau > 0, tau, 1.0)[..., None], 0.0)
        return np.clip(rgb, 0, 1).astype(np.float32), alpha.astype(np.float32)

    def lut(self, *, hu_min: float, hu_max: float, grad_max: float, size_hu: int = 256,
            size_grad: int = 128) -> LookupTable2D:
        """Rasterise to a :class:`LookupTable2D` (samples at the table's nodes)."""
        lo = _check_number(hu_min, "hu_min", lo=-_LIMIT, hi=_LIMIT)
        hi = _check_number(hu_max, "hu_max", lo=-_LIMIT, hi=_LIMIT)
        gm = _check_number(grad_max, "grad_max", lo=0.0, hi=_LIMIT)
        for what, n in (("size_hu", size_hu), ("size_grad", size_grad)):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 2 <= n <= 8192:
                raise ValidationError(f"{what} must be an integer from 2 to 8192, got {n!r}")
        if not (hi > lo and gm > 0):
            raise ValidationError(f"need hu_max > hu_min and grad_max > 0, got {lo:g}, {hi:g}, {gm:g}")
        v = np.linspace(lo, hi, int(size_hu))[:, None]
        g = np.linspace(0.0, gm, int(size_grad))[None, :]
        rgb, alpha = self.sample(v, g)
        return LookupTable2D(rgb, alpha, lo, hi, gm, name=self.name)

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description, "modality": self.modality,
                "units": self.units, "primitives": [p.to_dict() for p in self.primitives]}

    @classmethod
    def from_dict(cls, d) -> "TransferFunction2D":
        if not isinstance(d, dict):
            raise ValidationError(f"a 2D transfer function must be an object, got {type(d).__name__}")
        allowed = {"name", "description", "modality", "units", "primitives"}
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValidationError(f"unknown 2D transfer function field(s) {unknown}")
        prims = []
        raw = d.get("primitives", [])
        if not isinstance(raw, list):
            raise ValidationError("primitives must be a list")
        for n, p in enumerate(raw):
            if not isinstance(p, dict) or p.get("kind") not in _KINDS:
                raise ValidationError(f"primitive {n} must be an object with kind 'box' or 'triangle'")
            kw = {k: v for k, v in p.items() if k != "kind"}
            cls_ = _KINDS[p["kind"]]
            fields = set(cls_.__dataclass_fields__)
            bad = sorted(set(kw) - fields)
            if bad:
                raise ValidationError(f"primitive {n} ({p['kind']}) has unknown field(s) {bad}")
            try:
                prims.append(cls_(**kw))
            except TypeError as exc:
                raise ValidationError(f"primitive {n} ({p['kind']}): {exc}") from None
        return cls(primitives=tuple(prims), name=d.get("name", "untitled 2D"),
                   description=d.get("description", ""), modality=d.get("modality", "CT"),
                   units=d.get("units", "HU"))
