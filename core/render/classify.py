"""Classification by lookup tables: value -> colour, opacity, extinction.

The renderer never calls a transfer function per sample.  It works on a
:class:`Classifier`: colour and opacity tables sampled at ``size`` evenly
spaced values from ``hu_min`` to ``hu_max`` (any object with a
``lut(*, hu_min, hu_max, size)`` method provides them, or pass the arrays).
A value ``v`` uses entry ``round((v - hu_min) * (size - 1) / (hu_max - hu_min))``
(clamped), the same entry everywhere: in the renderer, in empty-space
classification of bricks and in the tests.

Optical model (as :mod:`voxel_voyage.core.transfer`): the tables hold
opacity per 1 mm; a sample of length ``l`` mm has opacity
``1 - (1 - alpha) ** l`` (opacity correction) and premultiplied colour
``rgb * alpha_l``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ValidationError

__all__ = ["Classifier", "ShadingParams", "make_classifier", "lut_domain"]

#: Opacities are clamped below 1 before taking logarithms (as core.transfer does).
_ALPHA_MAX = 1.0 - 1e-6


@dataclass(frozen=True)
class ShadingParams:
    """Blinn-Phong terms (VTK's vtkVolumeProperty meaning)."""

    ambient: float = 0.1
    diffuse: float = 0.9
    specular: float = 0.2
    specular_power: float = 10.0
    enabled: bool = True

    @classmethod
    def from_any(cls, obj) -> "ShadingParams":
        if obj is None:
            return cls()
        if isinstance(obj, ShadingParams):
            return obj
        if isinstance(obj, dict):
            return cls(**{k: obj[k] for k in ("ambient", "diffuse", "specular", "specular_power", "enabled") if k in obj})
        return cls(ambient=float(obj.ambient), diffuse=float(obj.diffuse), specular=float(obj.specular),
                   specular_power=float(obj.specular_power), enabled=bool(obj.enabled))


def lut_domain(voxels: np.ndarray, *, size: int | None = None) -> tuple[float, float, int]:
    """A LUT value range and size covering every value of ``voxels``.

    Integer volumes get one entry per integer value when the range spans at
    most 8192 values (no quantisation at voxels), else 8192 entries.
    """
    vmin = float(voxels.min())
    vmax = float(voxels.max())
    if vmax <= vmin:
        vmax = vmin + 1.0
    if size is None:
        if voxels.dtype.kind in "iub" and vmax - vmin + 1 <= 8192:
            size = int(vmax - vmin) + 1
        else:
            size = 8192
    return vmin, vmax, max(int(size), 2)


@dataclass(eq=False)
class Classifier:
    """Lookup tables for one transfer function over one value range.

    Parameters
    ----------
    rgb : (size, 3) float32 in [0, 1]
    alpha_per_mm : (size,) float32 in [0, 1], opacity per 1 mm
    hu_min, hu_max : value of the first and last entry
    shading : :class:`ShadingParams`
    gradient_factor : callable |grad| (value/mm) -> factor in [0, 1], or None
    name : label for reports
    """

    rgb: np.ndarray
    alpha_per_mm: np.ndarray
    hu_min: float
    hu_max: float
    shading: ShadingParams = field(default_factory=ShadingParams)
    gradient_factor: object = None
    name: str = "lut"

    def __post_init__(self):
        rgb = np.ascontiguousarray(self.rgb, dtype=np.float32)
        a = np.ascontiguousarray(self.alpha_per_mm, dtype=np.float32).reshape(-1)
        if rgb.ndim != 2 or rgb.shape[1] != 3 or rgb.shape[0] != a.shape[0] or a.shape[0] < 2:
            raise ValidationError(f"colour LUT must be (n, 3) and opacity LUT (n,), n >= 2; got {rgb.shape} and {a.shape}")
        if not (np.all(np.isfinite(rgb)) and np.all(np.isfinite(a))):
            raise ValidationError("transfer-function tables must be finite")
        if not (math.isfinite(self.hu_min) and math.isfinite(self.hu_max)) or self.hu_max <= self.hu_min:
            raise ValidationError(f"LUT range must be finite with hu_max > hu_min, got {self.hu_min}..{self.hu_max}")
        self.rgb = np.clip(rgb, 0.0, 1.0)
        self.alpha_per_mm = np.clip(a, 0.0, 1.0)
        self.hu_min = float(self.hu_min)
        self.hu_max = float(self.hu_max)
        self.shading = ShadingParams.from_any(self.shading)
        n = self.size
        self.scale = (n - 1) / (self.hu_max - self.hu_min)
        self.offset = 0.5 - self.hu_min * self.scale
        a64 = np.minimum(self.alpha_per_mm.astype(np.float64), _ALPHA_MAX)
        self._log_t = np.log1p(-a64)  # ln(1 - alpha) per mm (<= 0)
        self.tau = (-self._log_t).astype(np.float32)  # extinction per mm
        self.opaque = self.alpha_per_mm >= 1.0
        self.any_opaque = bool(self.opaque.any())
        nz = (self.alpha_per_mm > 0).astype(np.int64)
        self._nz_prefix = np.concatenate([[0], np.cumsum(nz)])
        self._cache: dict = {}

    @property
    def size(self) -> int:
        return int(self.alpha_per_mm.shape[0])

    @property
    def fingerprint(self) -> bytes:
        """A digest of the opacity table and its value range: equal for classifiers made afresh from
        the same transfer function (what depends on opacity alone can be remembered by it)."""
        hit = self._cache.get("fingerprint")
        if hit is None:
            h = hashlib.blake2b(digest_size=16)
            h.update(np.asarray([self.hu_min, self.hu_max], np.float64).tobytes())
            h.update(self.alpha_per_mm.tobytes())
            hit = self._cache["fingerprint"] = h.digest()
        return hit

    # ------------------------------------------------------------------ indexing
    def index(self, values) -> np.ndarray:
        """Table entries of ``values`` (int32 array, clamped to the table)."""
        v = np.asarray(values)
        t = v * np.float32(self.scale) if v.dtype == np.float32 else v.astype(np.float32) * np.float32(self.scale)
        t += np.float32(self.offset)
        np.clip(t, 0.0, self.size - 1, out=t)
        return t.astype(np.int32)

    def index_of_scalar(self, value: float) -> int:
        return int(min(max(math.floor(value * self.scale + self.offset), 0), self.size - 1))

    # ------------------------------------------------------------------ tables at a step
    def alpha_at(self, step_mm: float) -> np.ndarray:
        """Opacity of a sample of length ``step_mm`` per entry (float32)."""
        key = ("a", round(float(step_mm), 12))
        hit = self._cache.get(key)
        if hit is None:
            s = float(step_mm)
            a = -np.expm1(s * self._log_t)
            a = np.where(self.opaque, 1.0 if s > 0 else 0.0, a)
            hit = a.astype(np.float32)
            self._cache[key] = hit
        return hit

    def rgba_at(self, step_mm: float) -> np.ndarray:
        """(size, 4) float32: premultiplied colour and opacity of a sample of length ``step_mm``."""
        key = ("rgba", round(float(step_mm), 12))
        hit = self._cache.get(key)
        if hit is None:
            a = self.alpha_at(step_mm)
            hit = np.empty((self.size, 4), np.float32)
            hit[:, :3] = self.rgb * a[:, None]
            hit[:, 3] = a
            self._cache[key] = hit
        return hit

    def tau_rgb(self) -> np.ndarray:
        """(size, 4) float32: emission ``tau * rgb`` and extinction ``tau`` per mm (pre-classification)."""
        hit = self._cache.get("taurgb")
        if hit is None:
            hit = np.empty((self.size, 4), np.float32)
            hit[:, :3] = self.rgb * self.tau[:, None]
            hit[:, 3] = self.tau
            self._cache["taurgb"] = hit
        return hit

    # ------------------------------------------------------------------ empty space
    def zero_between(self, lo_values, hi_values) -> np.ndarray:
        """True where every table entry used by values in ``[lo, hi]`` has opacity 0 (vectorised)."""
        i0, i1 = self._entries_between(lo_values, hi_values)
        return (self._nz_prefix[i1 + 1] - self._nz_prefix[i0]) == 0

    def _entries_between(self, lo_values, hi_values):
        """First and last table entries (int64, clamped) used by values ``lo`` and ``hi``."""
        i0 = np.clip(np.floor(np.asarray(lo_values, dtype=np.float64) * self.scale + self.offset), 0, self.size - 1)
        i1 = np.clip(np.floor(np.asarray(hi_values, dtype=np.float64) * self.scale + self.offset), 0, self.size - 1)
        return i0.astype(np.int64), i1.astype(np.int64)

    def min_tau_between(self, lo_values, hi_values) -> np.ndarray:
        """The smallest extinction per mm of the table entries used by values in ``[lo, hi]`` (vectorised).

        A range-minimum query over a sparse table of the extinction column (built once per table).
        """
        levels = self._cache.get("tau_min_levels")
        if levels is None:
            levels = [np.asarray(self.tau, dtype=np.float32)]
            while 2 * (1 << (len(levels) - 1)) <= levels[0].size:
                prev, h = levels[-1], 1 << (len(levels) - 1)
                levels.append(np.minimum(prev[:-h], prev[h:]))
            self._cache["tau_min_levels"] = levels
        i0, i1 = self._entries_between(lo_values, hi_values)
        i1 = np.maximum(i1, i0)
        lev = np.floor(np.log2(i1 - i0 + 1)).astype(np.int64)
        out = np.empty(i0.shape, np.float32)
        for k in np.unique(lev):
            m = lev == k
            t = levels[int(k)]
            out[m] = np.minimum(t[i0[m]], t[i1[m] - (1 << int(k)) + 1])
        return out

    def nonzero_range(self) -> tuple[float, float] | None:
        """Smallest value interval holding every entry with opacity > 0 (None if all zero)."""
        nz = np.nonzero(self.alpha_per_mm > 0)[0]
        if nz.size == 0:
            return None
        step = (self.hu_max - self.hu_min) / (self.size - 1)
        return self.hu_min + (nz[0] - 0.5) * step, self.hu_min + (nz[-1] + 0.5) * step

    def opaque_bounds(self) -> tuple[np.float32, np.float32] | None:
        """``(lo, hi)``, float32 values such that every value whose entry has opacity > 0 lies in
        ``[lo, hi]`` (None: no entry has any): :meth:`nonzero_range` widened by 0.01 of an entry (far
        beyond float32 rounding of ``value * scale + offset``), infinite on a side where the table's
        end entry is opaque (values beyond the table take it)."""
        hit = self._cache.get("opaque_bounds", False)
        if hit is not False:
            return hit
        hull = self.nonzero_range()
        hit = None
        if hull is not None:
            margin = (0.01 + 1e-5 * self.size) * (self.hu_max - self.hu_min) / (self.size - 1)
            lo = -np.inf if self.alpha_per_mm[0] > 0 else hull[0] - margin
            hi = np.inf if self.alpha_per_mm[-1] > 0 else hull[1] + margin
            hit = (np.nextafter(np.float32(lo), np.float32(-np.inf)), np.nextafter(np.float32(hi), np.float32(np.inf)))
        self._cache["opaque_bounds"] = hit
        return hit

    def hull_gapless(self) -> bool:
        """Whether every entry from the first to the last with opacity > 0 has opacity: the values
        within :meth:`opaque_bounds` then look up clear entries only at its two edges, so a caller
        may composite them (premultiplied zeros) rather than filter every candidate."""
        hit = self._cache.get("hull_gapless")
        if hit is None:
            nz = np.nonzero(self.alpha_per_mm > 0)[0]
            hit = bool(nz.size == 0 or np.all(self.alpha_per_mm[nz[0]:nz[-1] + 1] > 0))
            self._cache["hull_gapless"] = hit
        return hit

    def gradient_factor_lut(self, max_grad: float, size: int = 1024):
        """(scale, table) so that ``table[min(int(g * scale), size-1)]`` approximates the gradient factor."""
        if self.gradient_factor is None:
            return None
        key = ("g", size, round(max_grad, 6))
        hit = self._cache.get(key)
        if hit is None:
            g = np.linspace(0.0, max_grad, size)
            tab = np.asarray(self.gradient_factor(g), dtype=np.float32).reshape(-1)
            hit = ((size - 1) / max_grad, tab)
            self._cache[key] = hit
        return hit


def make_classifier(tf=None, *, hu_min: float, hu_max: float, size: int = 4096, rgb=None, alpha_per_mm=None,
                    shading=None, gradient_factor=None, name: str | None = None) -> Classifier:
    """A :class:`Classifier` from a transfer-function object or from raw tables.

    ``tf`` may be anything with ``lut(*, hu_min, hu_max, size)``; its
    ``shading`` (ambient, diffuse, specular, specular_power, enabled) and
    ``gradient_factor`` are used when present and meaningful (a gradient
    opacity that is 1 everywhere counts as none).  Raw ``rgb``/``alpha_per_mm``
    tables must then span ``hu_min..hu_max``.
    """
    if isinstance(tf, Classifier):
        return tf
    if tf is not None:
        if not hasattr(tf, "lut"):
            raise ValidationError(f"a transfer function needs a lut() method, got {type(tf).__name__}")
        rgb, alpha = tf.lut(hu_min=hu_min, hu_max=hu_max, size=int(size))
        if shading is None:
            shading = getattr(tf, "shading", None)
        if gradient_factor is None and hasattr(tf, "gradient_factor"):
            pts = getattr(tf, "gradient_opacity_points", None)
            trivial = pts is not None and (len(pts) == 0 or np.all(np.asarray(pts)[:, 1] >= 1.0))
            if not trivial:
                gradient_factor = tf.gradient_factor
        name = name or getattr(tf, "name", "tf")
    else:
        if rgb is None or alpha_per_mm is None:
            raise ValidationError("give a transfer function or both rgb and alpha_per_mm tables")
    return Classifier(rgb=rgb, alpha_per_mm=alpha, hu_min=hu_min, hu_max=hu_max,
                      shading=ShadingParams.from_any(shading), gradient_factor=gradient_factor,
                      name=name or "lut") if tf is not None else \
        Classifier(rgb=rgb, alpha_per_mm=alpha_per_mm, hu_min=hu_min, hu_max=hu_max,
                   shading=ShadingParams.from_any(shading), gradient_factor=gradient_factor, name=name or "lut")
