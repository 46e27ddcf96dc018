"""One-dimensional transfer functions, their JSON presets and the preset library.

Optical model (see ``docs/optical-model.md``)
----------------------------------------------
Emission-absorption.  A transfer function maps a value ``v`` (HU for CT) to a
colour ``c(v)`` (RGB in [0, 1]) and an opacity ``alpha(v)`` *per reference
length* ``REFERENCE_LENGTH_MM`` (1 mm, VTK's default scalar-opacity unit
distance, which is what 3D Slicer's presets use).  The extinction coefficient
is ``tau(v) = -ln(1 - alpha(v)) / REFERENCE_LENGTH_MM`` per mm, with alpha
clamped to :data:`ALPHA_MAX` so that ``alpha = 1`` stays finite
(``tau <= TAU_MAX_PER_MM``, about 13.8 per mm).  Emission is opacity
weighted, ``q(v) = tau(v) * c(v)``, so colours coming out of compositing or
out of a pre-integration table are *premultiplied* by their opacity.

A plain (not pre-integrated) sample taken at step ``step_mm`` uses the opacity
correction ``alpha' = 1 - (1 - alpha)**(step_mm / REFERENCE_LENGTH_MM)``
(:func:`opacity_correction`).

Curves
------
Colour, opacity and gradient-opacity curves are piecewise linear between
control points and constant beyond the first and last point (VTK's clamping).
Points must be sorted by value; two points at the same value make a jump, and
the curve takes the value of the *last* point there (right-continuous).
Gradient opacity multiplies the scalar opacity:
``alpha_eff = alpha(v) * gradient_factor(|grad v|)`` with ``|grad v|`` in
value units per mm (HU/mm).

Presets live as JSON data files in ``presets/`` (see :func:`list_presets`,
:func:`load_preset`); loading validates every field and never evaluates code.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import ValidationError

__all__ = [
    "REFERENCE_LENGTH_MM",
    "ALPHA_MAX",
    "TAU_MAX_PER_MM",
    "RENDER_MODES",
    "PRESET_FORMAT",
    "PRESET_VERSION",
    "PRESET_DIR",
    "Shading",
    "TransferFunction1D",
    "PresetInfo",
    "opacity_correction",
    "extinction_from_alpha",
    "list_presets",
    "load_preset",
    "save_preset",
    "preset_names",
]

#: Length (mm) the opacities of a transfer function refer to.
REFERENCE_LENGTH_MM = 1.0
#: Opacities are clamped to this before taking a logarithm (alpha = 1 stays finite).
ALPHA_MAX = 1.0 - 1e-6
#: The largest extinction coefficient, ``-ln(1 - ALPHA_MAX) / REFERENCE_LENGTH_MM`` (about 13.8 per mm).
TAU_MAX_PER_MM = -math.log1p(-ALPHA_MAX) / REFERENCE_LENGTH_MM
#: Render modes a preset may ask for (string enums used by every renderer).
RENDER_MODES = ("dvr", "iso", "mip", "minip", "xray", "average")
#: ``format`` and ``version`` written into every preset file.
PRESET_FORMAT = "voxel-voyage-transfer-function"
PRESET_VERSION = 1
#: Folder of the bundled presets.
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"

#: Values (HU or scanner units) a control point may have.
_VALUE_LIMIT = 1.0e6
#: A control point closer than this (value units) to the one before it takes that one's value: a jump.
#: (Points a subnormal number apart overflowed the slopes of their piece: NaN pre-integrated colours.)
VALUE_RESOLUTION = 1.0e-9
_MAX_TEXT = 2000


# --------------------------------------------------------------------------- helpers
def opacity_correction(alpha, *, step_mm: float, reference_mm: float = REFERENCE_LENGTH_MM) -> np.ndarray:
    """Opacity of a sample of length ``step_mm`` from an opacity per ``reference_mm``.

    ``alpha' = 1 - (1 - alpha) ** (step_mm / reference_mm)``, computed as
    ``-expm1(ratio * log1p(-alpha))`` so that small opacities keep their
    precision.  ``alpha = 1`` stays 1.
    """
    step_mm = float(step_mm)
    if not np.isfinite(step_mm) or step_mm < 0:
        raise ValidationError(f"step must be a finite length >= 0 mm, got {step_mm}")
    a = np.clip(np.asarray(alpha, dtype=np.float64), 0.0, 1.0)
    ratio = step_mm / float(reference_mm)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = -np.expm1(ratio * np.log1p(-a))
    return np.where(a >= 1.0, 1.0 if ratio > 0 else 0.0, out)


def extinction_from_alpha(alpha, *, reference_mm: float = REFERENCE_LENGTH_MM) -> np.ndarray:
    """Extinction coefficient per mm, ``-ln(1 - min(alpha, ALPHA_MAX)) / reference_mm``."""
    a = np.clip(np.asarray(alpha, dtype=np.float64), 0.0, ALPHA_MAX)
    return -np.log1p(-a) / float(reference_mm)


def _piecewise_linear(x, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Right-continuous piecewise-linear interpolation, constant outside ``xp``.

    ``xp`` is non-decreasing (ties allowed: a jump); ``fp`` is (n,) or (n, m).
    """
    x = np.asarray(x, dtype=np.float64)
    n = xp.shape[0]
    if n == 1:
        return np.broadcast_to(fp[0], x.shape + fp.shape[1:]).astype(np.float64)
    if fp.ndim == 1 and np.all(np.diff(xp) > 0):
        return np.interp(x, xp, fp)
    if fp.ndim == 2 and np.all(np.diff(xp) > 0):
        return np.stack([np.interp(x, xp, fp[:, c]) for c in range(fp.shape[1])], axis=-1)
    idx = np.searchsorted(xp, x, side="right") - 1
    idx = np.clip(idx, 0, n - 2)
    x0 = xp[idx]
    x1 = xp[idx + 1]
    width = x1 - x0
    # a segment a subnormal number wide overflows the division beyond it: inf, clipped to 1 below
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = np.where(width > 0, (x - x0) / np.where(width > 0, width, 1.0), 1.0)
    t = np.clip(t, 0.0, 1.0)
    below = x < xp[0]  # constant before the first point, even when a jump sits there
    t = np.where(below, 0.0, t)
    idx = np.where(below, 0, idx)
    f0 = fp[idx]
    f1 = fp[idx + 1]
    if fp.ndim == 2:
        t = t[..., None]
    return f0 + (f1 - f0) * t


def _check_text(value, what: str, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise ValidationError(f"{what} must be a string, got {type(value).__name__}")
    if len(value) > _MAX_TEXT:
        raise ValidationError(f"{what} is longer than {_MAX_TEXT} characters")
    if not allow_empty and not value.strip():
        raise ValidationError(f"{what} must not be empty")
    return value


def _check_number(value, what: str, *, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValidationError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValidationError(f"{what} must be finite, got {v}")
    if lo is not None and v < lo:
        raise ValidationError(f"{what} must be >= {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise ValidationError(f"{what} must be <= {hi:g}, got {v:g}")
    return v


def _validate_points(points, *, kind: str, columns: Sequence[str], ranges: Sequence[tuple],
                     min_points: int, allow_empty: bool = False) -> np.ndarray:
    """Validate a list of control points; return a read-only (n, len(columns)) float64 array.

    Every problem names the point (index and values).  At most five problems
    are reported, in one line.
    """
    ncol = len(columns)
    if isinstance(points, np.ndarray):
        rows = points.tolist() if points.size else []
    elif isinstance(points, (list, tuple)):
        rows = list(points)
    else:
        raise ValidationError(f"{kind} points must be a list of [{', '.join(columns)}] rows, got {type(points).__name__}")
    if not rows and allow_empty:
        arr = np.zeros((0, ncol))
        arr.flags.writeable = False
        return arr
    if len(rows) < min_points:
        raise ValidationError(f"{kind} needs at least {min_points} points, got {len(rows)}")
    problems: list[str] = []
    out = np.zeros((len(rows), ncol))
    for i, row in enumerate(rows):
        if isinstance(row, np.ndarray):
            row = row.tolist()
        if not isinstance(row, (list, tuple)) or len(row) != ncol:
            problems.append(f"{kind} point {i} must be [{', '.join(columns)}], got {row!r}")
            continue
        for c, (name, (lo, hi), val) in enumerate(zip(columns, ranges, row)):
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
                problems.append(f"{kind} point {i}: {name} must be a number, got {val!r}")
                continue
            v = float(val)
            if not math.isfinite(v):
                problems.append(f"{kind} point {i}: {name} is not finite ({v})")
            elif v < lo or v > hi:
                problems.append(f"{kind} point {i} ({name}={v:g}): {name} must be in [{lo:g}, {hi:g}]")
            out[i, c] = v
    if not problems:
        x = out[:, 0]
        for i in range(1, len(rows)):
            if x[i] < x[i - 1]:
                problems.append(f"{kind} point {i} ({columns[0]}={x[i]:g}) comes before point {i - 1} "
                                f"({columns[0]}={x[i - 1]:g}): points must be sorted by {columns[0]}")
    if problems:
        more = f" (and {len(problems) - 5} more)" if len(problems) > 5 else ""
        raise ValidationError("; ".join(problems[:5]) + more)
    for i in range(1, len(rows)):
        if out[i, 0] - out[i - 1, 0] < VALUE_RESOLUTION:
            out[i, 0] = out[i - 1, 0]
    out.flags.writeable = False
    return out


_COLOR_COLS = ("value", "r", "g", "b")
_COLOR_RANGES = ((-_VALUE_LIMIT, _VALUE_LIMIT), (0.0, 1.0), (0.0, 1.0), (0.0, 1.0))
_OPACITY_COLS = ("value", "alpha")
_OPACITY_RANGES = ((-_VALUE_LIMIT, _VALUE_LIMIT), (0.0, 1.0))
_GRADIENT_COLS = ("gradient", "factor")
_GRADIENT_RANGES = ((0.0, _VALUE_LIMIT), (0.0, 1.0))


# --------------------------------------------------------------------------- data classes
@dataclass(frozen=True)
class Shading:
    """Phong lighting terms of a preset (as in VTK's vtkVolumeProperty)."""

    ambient: float = 0.1
    diffuse: float = 0.9
    specular: float = 0.2
    specular_power: float = 10.0
    enabled: bool = True

    def __post_init__(self):
        for name in ("ambient", "diffuse", "specular"):
            object.__setattr__(self, name, _check_number(getattr(self, name), f"shading {name}", lo=0.0, hi=10.0))
        object.__setattr__(self, "specular_power",
                           _check_number(self.specular_power, "shading specular_power", lo=0.0, hi=1000.0))
        if not isinstance(self.enabled, (bool, np.bool_)):
            raise ValidationError(f"shading enabled must be true or false, got {self.enabled!r}")
        object.__setattr__(self, "enabled", bool(self.enabled))

    def to_dict(self) -> dict:
        return {"enabled": self.enabled, "ambient": _num(self.ambient), "diffuse": _num(self.diffuse),
                "specular": _num(self.specular), "specular_power": _num(self.specular_power)}

    @classmethod
    def from_dict(cls, d) -> "Shading":
        if not isinstance(d, dict):
            raise ValidationError(f"shading must be an object, got {type(d).__name__}")
        keys = {"enabled", "ambient", "diffuse", "specular", "specular_power"}
        unknown = sorted(set(d) - keys)
        if unknown:
            raise ValidationError(f"shading has unknown field(s) {unknown}; allowed: {sorted(keys)}")
        missing = sorted(keys - set(d))
        if missing:
            raise ValidationError(f"shading is missing field(s) {missing}")
        return cls(**d)


@dataclass(frozen=True, eq=False)
class TransferFunction1D:
    """A 1D transfer function: piecewise-linear colour, opacity and gradient opacity.

    Parameters
    ----------
    color_points : (n, 4) rows ``[value, r, g, b]``, n >= 2, colours in [0, 1].
    opacity_points : (n, 2) rows ``[value, alpha_per_mm]``, n >= 2, alpha in [0, 1]
        per :data:`REFERENCE_LENGTH_MM`.  (In every list of points, a value closer than
        :data:`VALUE_RESOLUTION` to the one before takes that one: a jump.)
    gradient_opacity_points : (n, 2) rows ``[gradient_magnitude, factor]``
        (value units per mm, factor in [0, 1]); empty means no modulation.
    shading : :class:`Shading`
    name, modality, description, source, units : str
        ``units`` of the value axis ("HU" for CT).
    default_mode : one of :data:`RENDER_MODES`
    default_window : (level, width) or None
        The window the curves were designed for; :meth:`remap_window` maps it
        onto another one.  Also the natural window for 2D display.

    All point arrays are read-only float64; the object is immutable.
    """

    color_points: np.ndarray
    opacity_points: np.ndarray
    gradient_opacity_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    shading: Shading = field(default_factory=Shading)
    name: str = "untitled"
    modality: str = "CT"
    description: str = ""
    source: str = ""
    units: str = "HU"
    default_mode: str = "dvr"
    default_window: tuple | None = None

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "color_points", _validate_points(self.color_points, kind="colour", columns=_COLOR_COLS,
                                                    ranges=_COLOR_RANGES, min_points=2))
        set_(self, "opacity_points", _validate_points(self.opacity_points, kind="opacity", columns=_OPACITY_COLS,
                                                      ranges=_OPACITY_RANGES, min_points=2))
        set_(self, "gradient_opacity_points", _validate_points(
            self.gradient_opacity_points, kind="gradient-opacity", columns=_GRADIENT_COLS,
            ranges=_GRADIENT_RANGES, min_points=2, allow_empty=True))
        if isinstance(self.shading, dict):
            set_(self, "shading", Shading.from_dict(self.shading))
        if not isinstance(self.shading, Shading):
            raise ValidationError(f"shading must be a Shading, got {type(self.shading).__name__}")
        set_(self, "name", _check_text(self.name, "name", allow_empty=False))
        for attr in ("modality", "description", "source", "units"):
            set_(self, attr, _check_text(getattr(self, attr), attr))
        if self.default_mode not in RENDER_MODES:
            raise ValidationError(f"default_mode must be one of {list(RENDER_MODES)}, got {self.default_mode!r}")
        if self.default_window is not None:
            w = self.default_window
            if isinstance(w, dict):
                w = (w.get("level"), w.get("width"))
            if not isinstance(w, (tuple, list)) or len(w) != 2:
                raise ValidationError(f"default_window must be (level, width), got {self.default_window!r}")
            level = _check_number(w[0], "default_window level", lo=-_VALUE_LIMIT, hi=_VALUE_LIMIT)
            width = _check_number(w[1], "default_window width", lo=0.0, hi=2 * _VALUE_LIMIT)
            if width <= 0:
                raise ValidationError(f"default_window width must be positive, got {width:g}")
            set_(self, "default_window", (level, width))

    # ------------------------------------------------------------------ sampling
    def sample(self, hu) -> tuple[np.ndarray, np.ndarray]:
        """Colour and opacity at values ``hu`` (any shape).

        Returns
        -------
        rgb : float32 array, shape ``hu.shape + (3,)``, in [0, 1]
        alpha_per_mm : float32 array, shape ``hu.shape``, opacity per
            :data:`REFERENCE_LENGTH_MM` (not yet corrected for a step size).
        """
        rgb = self.color(hu)
        alpha = self.opacity(hu)
        return rgb.astype(np.float32), alpha.astype(np.float32)

    def color(self, hu) -> np.ndarray:
        """Colour (float64, ``shape + (3,)``) at ``hu``."""
        cp = self.color_points
        return np.clip(_piecewise_linear(hu, cp[:, 0], cp[:, 1:4]), 0.0, 1.0)

    def opacity(self, hu) -> np.ndarray:
        """Opacity per mm (float64) at ``hu``."""
        op = self.opacity_points
        return np.clip(_piecewise_linear(hu, op[:, 0], op[:, 1]), 0.0, 1.0)

    def extinction(self, hu) -> np.ndarray:
        """Extinction coefficient tau per mm (float64), clamped to :data:`TAU_MAX_PER_MM`."""
        return extinction_from_alpha(self.opacity(hu))

    @staticmethod
    def _grid(hu_min, hu_max, size) -> np.ndarray:
        lo = _check_number(hu_min, "hu_min", lo=-_VALUE_LIMIT, hi=_VALUE_LIMIT)
        hi = _check_number(hu_max, "hu_max", lo=-_VALUE_LIMIT, hi=_VALUE_LIMIT)
        if not hi > lo:
            raise ValidationError(f"hu_max must be above hu_min, got {lo:g}..{hi:g}")
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 2:
            raise ValidationError(f"LUT size must be an integer >= 2, got {size!r}")
        return np.linspace(lo, hi, int(size))

    def lut(self, *, hu_min: float, hu_max: float, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Colour and opacity tables at ``size`` evenly spaced values from hu_min to hu_max (both included).

        Returns ``rgb`` (size, 3) float32 and ``alpha_per_mm`` (size,) float32.
        """
        return self.sample(self._grid(hu_min, hu_max, size))

    def extinction_lut(self, *, hu_min: float, hu_max: float, size: int) -> np.ndarray:
        """tau per mm (size,) float32 at evenly spaced values, clamped to :data:`TAU_MAX_PER_MM`."""
        return self.extinction(self._grid(hu_min, hu_max, size)).astype(np.float32)

    def gradient_factor(self, grad_mag) -> np.ndarray:
        """Gradient-opacity factor (float32, same shape) at gradient magnitudes (value units per mm).

        1 everywhere when the preset has no gradient-opacity points.
        """
        g = np.asarray(grad_mag, dtype=np.float64)
        gp = self.gradient_opacity_points
        if gp.shape[0] == 0:
            return np.ones(g.shape, dtype=np.float32)
        return np.clip(_piecewise_linear(g, gp[:, 0], gp[:, 1]), 0.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ empty space
    def value_range_nonzero(self) -> tuple[float, float] | None:
        """The smallest value interval outside which opacity is 0, or None if it is 0 everywhere.

        Ends are ``-inf``/``+inf`` when the first/last opacity point is
        non-zero (the curve is constant beyond its points).
        """
        x = self.opacity_points[:, 0]
        a = self.opacity_points[:, 1]
        pos = np.nonzero(a > 0)[0]
        if pos.size == 0:
            return None
        i, j = int(pos[0]), int(pos[-1])
        lo = -math.inf if i == 0 else float(x[i - 1])
        hi = math.inf if j == len(x) - 1 else float(x[j + 1])
        return lo, hi

    def is_zero_on(self, hu_lo: float, hu_hi: float) -> bool:
        """True when opacity is exactly 0 for every value in ``[hu_lo, hu_hi]`` (for min-max bricks).

        Conservative: a jump exactly at an end counts as non-zero.
        """
        lo, hi = float(hu_lo), float(hu_hi)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValidationError(f"is_zero_on needs a finite interval, got {hu_lo}..{hu_hi}")
        if hi < lo:
            lo, hi = hi, lo
        x = self.opacity_points[:, 0]
        a = self.opacity_points[:, 1]
        inside = (x >= lo) & (x <= hi)
        if np.any(a[inside] > 0):
            return False
        # Values at the ends (and just left of a jump at lo).
        if self.opacity(lo) > 0 or self.opacity(hi) > 0:
            return False
        return True

    # ------------------------------------------------------------------ derived functions
    def breakpoints(self) -> np.ndarray:
        """Sorted unique values of all colour and opacity control points (where the curves may kink)."""
        return np.unique(np.concatenate([self.color_points[:, 0], self.opacity_points[:, 0]]))

    def replace(self, **changes) -> "TransferFunction1D":
        """A copy with some fields changed (validated again)."""
        kw = {f: getattr(self, f) for f in self.__dataclass_fields__}
        kw.update(changes)
        return TransferFunction1D(**kw)

    def remap_window(self, level: float, width: float) -> "TransferFunction1D":
        """Move and stretch the curves from ``default_window`` onto the window (level, width).

        Every value ``v`` becomes ``level + (v - level0) * width / width0``,
        and gradient magnitudes scale by ``width / width0``, where
        ``(level0, width0)`` is :attr:`default_window` (or, when the preset
        has none, the span of its interior opacity points).  Colours and
        opacities are unchanged; the result's ``default_window`` is the new one.
        """
        level = _check_number(level, "window level", lo=-_VALUE_LIMIT, hi=_VALUE_LIMIT)
        width = _check_number(width, "window width", lo=0.0, hi=2 * _VALUE_LIMIT)
        if width <= 0:
            raise ValidationError(f"window width must be positive, got {width:g}")
        level0, width0 = self.default_window or _design_window(self.opacity_points)
        scale = width / width0

        def move(points):
            p = np.array(points, dtype=np.float64)
            if p.size:
                p[:, 0] = np.clip(level + (p[:, 0] - level0) * scale, -_VALUE_LIMIT, _VALUE_LIMIT)
            return p

        g = np.array(self.gradient_opacity_points, dtype=np.float64)
        if g.size:
            g[:, 0] = np.clip(g[:, 0] * scale, 0.0, _VALUE_LIMIT)
        return self.replace(color_points=move(self.color_points), opacity_points=move(self.opacity_points),
                            gradient_opacity_points=g, default_window=(level, width))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain-data form (the JSON preset schema)."""
        d = {
            "format": PRESET_FORMAT,
            "version": PRESET_VERSION,
            "name": self.name,
            "modality": self.modality,
            "description": self.description,
            "source": self.source,
            "units": self.units,
            "default_mode": self.default_mode,
            "default_window": None if self.default_window is None else
            {"level": _num(self.default_window[0]), "width": _num(self.default_window[1])},
            "shading": self.shading.to_dict(),
            "color_points": [[_num(v) for v in row] for row in self.color_points.tolist()],
            "opacity_points": [[_num(v) for v in row] for row in self.opacity_points.tolist()],
            "gradient_opacity_points": [[_num(v) for v in row] for row in self.gradient_opacity_points.tolist()],
        }
        return d

    def to_json(self, *, indent: int | None = 1) -> str:
        """JSON text of :meth:`to_dict` (one control point per line when indented)."""
        d = self.to_dict()
        if indent is None:
            return json.dumps(d, allow_nan=False)
        # One row per line keeps files readable and diffs small.
        lines = ["{"]
        items = list(d.items())
        for n, (k, v) in enumerate(items):
            comma = "," if n < len(items) - 1 else ""
            if k.endswith("_points"):
                if not v:
                    lines.append(f'  "{k}": []{comma}')
                else:
                    rows = ",\n".join("    " + json.dumps(r, allow_nan=False) for r in v)
                    lines.append(f'  "{k}": [\n{rows}\n  ]{comma}')
            else:
                lines.append(f"  {json.dumps(k)}: {json.dumps(v, allow_nan=False, ensure_ascii=False)}{comma}")
        lines.append("}")
        return "\n".join(lines) + "\n"

    @classmethod
    def from_dict(cls, d, *, path=None) -> "TransferFunction1D":
        """Build from the JSON preset schema, validating every field (errors name ``path``)."""
        try:
            return _from_dict(cls, d)
        except ValidationError as exc:
            if path is None:
                raise
            raise ValidationError(exc.problem, path=path) from None

    @classmethod
    def from_json(cls, text: str, *, path=None) -> "TransferFunction1D":
        """Parse JSON text (data only: no NaN/Infinity, no code) and validate it."""
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        if not isinstance(text, str):
            raise ValidationError(f"preset JSON must be text, got {type(text).__name__}", path=path)

        def no_constants(name):
            raise ValidationError(f"{name} is not allowed in a preset", path=path)

        try:
            data = json.loads(text, parse_constant=no_constants)
        except json.JSONDecodeError as exc:
            raise ValidationError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}",
                                  path=path) from None
        return cls.from_dict(data, path=path)

    def __repr__(self) -> str:
        return (f"TransferFunction1D(name={self.name!r}, modality={self.modality!r}, "
                f"{len(self.color_points)} colour / {len(self.opacity_points)} opacity / "
                f"{len(self.gradient_opacity_points)} gradient points, mode={self.default_mode!r})")


def _num(v: float):
    """Write integral floats as ints so files stay close to their sources."""
    f = float(v)
    return int(f) if f.is_integer() and abs(f) < 2**53 else f


def _design_window(opacity_points: np.ndarray) -> tuple[float, float]:
    """(level, width) spanned by the interior opacity points (the ramps), for presets without a window."""
    x = opacity_points[:, 0]
    inner = x[1:-1] if len(x) > 2 else x
    lo, hi = float(inner.min()), float(inner.max())
    if hi - lo <= 0:
        lo, hi = float(x.min()), float(x.max())
    if hi - lo <= 0:
        return lo, 1.0
    return 0.5 * (lo + hi), hi - lo


_REQUIRED = ("name", "modality", "description", "source", "units", "color_points", "opacity_points",
             "gradient_opacity_points", "shading", "default_mode", "default_window")
_ALLOWED = set(_REQUIRED) | {"format", "version"}


def _from_dict(cls, d) -> TransferFunction1D:
    if not isinstance(d, dict):
        raise ValidationError(f"a preset must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - _ALLOWED)
    if unknown:
        raise ValidationError(f"unknown preset field(s) {unknown}; allowed: {sorted(_ALLOWED)}")
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise ValidationError(f"preset is missing field(s) {missing}")
    if "format" in d and d["format"] != PRESET_FORMAT:
        raise ValidationError(f"format must be {PRESET_FORMAT!r}, got {d['format']!r}")
    if "version" in d and (isinstance(d["version"], bool) or d["version"] != PRESET_VERSION):
        raise ValidationError(f"version must be {PRESET_VERSION}, got {d['version']!r}")
    win = d["default_window"]
    if win is not None:
        if not isinstance(win, dict) or set(win) != {"level", "width"}:
            raise ValidationError(f"default_window must be null or {{\"level\": L, \"width\": W}}, got {win!r}")
        win = (win["level"], win["width"])
    for k in ("color_points", "opacity_points", "gradient_opacity_points"):
        if not isinstance(d[k], list):
            raise ValidationError(f"{k} must be a list, got {type(d[k]).__name__}")
    if not isinstance(d["default_mode"], str):
        raise ValidationError(f"default_mode must be a string, got {d['default_mode']!r}")
    return cls(
        color_points=d["color_points"],
        opacity_points=d["opacity_points"],
        gradient_opacity_points=d["gradient_opacity_points"],
        shading=Shading.from_dict(d["shading"]),
        name=d["name"],
        modality=d["modality"],
        description=d["description"],
        source=d["source"],
        units=d["units"],
        default_mode=d["default_mode"],
        default_window=win,
    )


# --------------------------------------------------------------------------- preset library
@dataclass(frozen=True)
class PresetInfo:
    """One line about a bundled preset."""

    name: str
    modality: str
    description: str
    default_mode: str
    source: str
    path: str

    def to_dict(self) -> dict:
        return {"name": self.name, "modality": self.modality, "description": self.description,
                "default_mode": self.default_mode, "source": self.source, "path": self.path}


def _preset_files(directory: Path) -> list[Path]:
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if p.suffix == ".json" and p.is_file())


def _read_preset_file(path: Path) -> TransferFunction1D:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValidationError(f"cannot read preset: {exc.strerror or exc}", path=path) from None
    except UnicodeDecodeError:
        raise ValidationError("preset is not UTF-8 text", path=path) from None
    return TransferFunction1D.from_json(text, path=path)


@lru_cache(maxsize=None)
def _library(directory: str) -> dict:
    out = {}
    for p in _preset_files(Path(directory)):
        tf = _read_preset_file(p)
        key = tf.name.lower()
        if key in out:
            raise ValidationError(f"preset name {tf.name!r} is used by two files", path=p)
        out[key] = (tf, p)
    return out


def _lib(directory) -> dict:
    return _library(str(Path(directory or PRESET_DIR).resolve()))


def list_presets(*, directory: str | os.PathLike | None = None) -> list[PresetInfo]:
    """The bundled presets (or those in ``directory``), sorted by name."""
    items = sorted(_lib(directory).values(), key=lambda tp: tp[0].name.lower())
    return [PresetInfo(tf.name, tf.modality, tf.description, tf.default_mode, tf.source, str(p)) for tf, p in items]


def preset_names(*, directory: str | os.PathLike | None = None) -> list[str]:
    return [i.name for i in list_presets(directory=directory)]


def load_preset(name: str, *, directory: str | os.PathLike | None = None) -> TransferFunction1D:
    """A preset by name (case-insensitive), or from a ``.json`` file path.

    Raises :class:`ValidationError` naming close matches when there is no such preset.
    """
    if isinstance(name, os.PathLike) or (isinstance(name, str) and name.lower().endswith(".json")):
        path = Path(name)
        if not path.is_file():
            raise ValidationError("preset file does not exist", path=path)
        return _read_preset_file(path)
    if not isinstance(name, str) or not name:
        raise ValidationError(f"a preset name must be a non-empty string, got {name!r}")
    lib = _lib(directory)
    hit = lib.get(name.lower())
    if hit is None:
        names = [tf.name for tf, _ in lib.values()]
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(sorted(names))}"
        raise ValidationError(f"no preset named {name!r}{hint}")
    return hit[0]


def save_preset(tf: TransferFunction1D, path: str | os.PathLike) -> Path:
    """Write ``tf`` as a JSON preset, atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    text = tf.to_json()
    TransferFunction1D.from_json(text)  # never write something we could not read back
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _library.cache_clear()
    return path


# --------------------------------------------------------------------------- related modules
_LAZY = {
    "TransferFunction2D": "transfer2d", "BoxPrimitive": "transfer2d", "TrianglePrimitive": "transfer2d",
    "ArchPrimitive": "transfer2d", "LookupTable2D": "transfer2d",
    "semi_automatic_tf": "semiauto", "SemiAutomaticTF": "semiauto", "histogram_volume": "semiauto",
    "HistogramVolume": "semiauto",
}


def __getattr__(name):
    """2D transfer functions (``transfer2d``) and Kindlmann's semi-automatic TF (``semiauto``), on first use."""
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{mod}", __package__), name)
