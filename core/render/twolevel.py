"""Two-level volume rendering (Hauser, Mroz, Bischi & Groeller 2001).

A label map splits the volume into objects, each rendered with its own
*local* mode; along every ray the object segments are combined by a
*global* front-to-back compositing:

* ``"dvr"``: emission-absorption with the object's transfer function
  (shaded or not, optionally gradient-modulated) -- vessels, organs;
* ``"contour"``: dvr with opacity weighted by ``(1 - |n.v|)**k`` -- the
  skull as a contour;
* ``"mip"``: each contiguous run of samples of the object along the ray
  (a segment) contributes its maximum, mapped through the object's TF (or a
  window ramp) to one colour and opacity -- skin, teeth;
* ``"xray"``: a segment contributes opacity ``1 - exp(-intensity * integral
  mu dl)`` in the object's colour;
* ``"none"``: invisible (labels missing from the mapping are invisible too).

DVR-type samples are composited straight into the global image (the over
operator is associative, so local compositing then global compositing is
the same); MIP/X-ray segments are composited when the ray leaves them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ValidationError
from .bricks import label_masks
from .classify import Classifier, make_classifier
from .modes import MU_WATER_PER_MM, Composite, Mode, SampleContext

__all__ = ["LabelObject", "TwoLevel", "OBJECT_MODES"]

OBJECT_MODES = ("dvr", "contour", "mip", "xray", "none")


@dataclass(frozen=True)
class LabelObject:
    """How one label is rendered.

    Parameters
    ----------
    mode : one of :data:`OBJECT_MODES`
    tf : transfer function, preset name or :class:`~.classify.Classifier` (dvr/contour: required;
        mip: optional, maps the segment maximum to colour and opacity)
    shading : "post", None or "auto" (the TF's flag)
    contour_exponent : k for "contour"
    gradient_modulation : multiply opacity by the TF's gradient factor
    window : (level, width) ramp of a MIP object without a TF (opacity 0 at level - width/2, 1 at level + width/2)
    color : RGB of MIP (without TF) and X-ray objects
    intensity : scales MIP/X-ray segment opacity
    """

    mode: str = "dvr"
    tf: object = None
    shading: object = "auto"
    contour_exponent: float = 4.0
    gradient_modulation: bool = False
    window: tuple | None = None
    color: tuple = (1.0, 1.0, 1.0)
    intensity: float = 1.0

    def __post_init__(self):
        if self.mode not in OBJECT_MODES:
            raise ValidationError(f"object mode must be one of {OBJECT_MODES}, got {self.mode!r}")
        if self.mode in ("dvr", "contour") and self.tf is None:
            raise ValidationError(f"a {self.mode} object needs a transfer function")
        if self.mode == "mip" and self.tf is None and self.window is None:
            raise ValidationError("a MIP object needs a transfer function or a window")
        if not (np.isfinite(self.intensity) and self.intensity >= 0):
            raise ValidationError(f"intensity must be >= 0, got {self.intensity}")


class _SubContext(SampleContext):
    def __init__(self, parent: SampleContext, mask):
        self.p = parent
        self.mask = mask
        self.where = np.flatnonzero(mask)
        self.frame = parent.frame
        self.valid = None
        self.prev = None if parent.prev is None else parent.prev[mask]
        self.prev_valid = None if parent.prev_valid is None else parent.prev_valid[mask]

    def _full(self, sub):
        return self.where[sub]

    def gradient(self, sub):
        return self.p.gradient(self._full(sub))

    def view(self, sub):
        v = self.p.view(self._full(sub))
        return v

    def cos_view(self, sub):
        return self.p.cos_view(self._full(sub))

    def depth(self, sub):
        return self.p.depth(self._full(sub))


class TwoLevel(Mode):
    """Per-label local modes combined front to back (see the module docstring)."""

    name = "twolevel"
    rgba = True
    cost = 25.0
    needs_labels = True

    def __init__(self, objects: dict, *, labels, termination: float | None = 0.99):
        if not isinstance(objects, dict) or not objects:
            raise ValidationError("objects must be a non-empty {label: LabelObject} mapping")
        self.objects = {}
        for lab, obj in objects.items():
            if isinstance(obj, dict):
                obj = LabelObject(**obj)
            if not isinstance(obj, LabelObject):
                raise ValidationError(f"object for label {lab} must be a LabelObject or dict, got {type(obj).__name__}")
            lab = int(lab)
            if not 0 <= lab <= 63:
                raise ValidationError(f"labels must be 0..63, got {lab}")
            self.objects[lab] = obj
        self.labels = labels
        self.termination = termination
        self._prepared = False

    def prepare(self, *, vmin: float, vmax: float, lut_size: int, bricks):
        from ..transfer import load_preset

        self.cls = {}
        self.sub = {}
        need_grad = False
        for lab, obj in self.objects.items():
            tf = obj.tf
            if isinstance(tf, str):
                tf = load_preset(tf)
            c = None
            if tf is not None:
                c = tf if isinstance(tf, Classifier) else make_classifier(tf, hu_min=vmin, hu_max=vmax, size=lut_size)
            self.cls[lab] = c
            if obj.mode in ("dvr", "contour"):
                sh = obj.shading
                if sh == "auto":
                    sh = "post" if c.shading.enabled else None
                m = Composite(c, shading=sh, gradient_modulation=obj.gradient_modulation,
                              contour_exponent=obj.contour_exponent if obj.mode == "contour" else None,
                              termination=None)
                self.sub[lab] = m
                need_grad |= m.needs_gradient
        self.needs_gradient = need_grad
        self._mu_a = np.float32(MU_WATER_PER_MM / 1000.0)
        self._mu_b = np.float32(MU_WATER_PER_MM)
        self._bricks = bricks
        self._prepared = True

    def describe(self):
        return {"mode": "twolevel", "objects": {int(k): v.mode for k, v in self.objects.items()}}

    def init_state(self, shape):
        return {"rgba": np.zeros(tuple(shape) + (4,), np.float32), "seg_label": np.full(shape, -1, np.int16),
                "seg_val": np.zeros(shape, np.float32)}

    def alive(self, st):
        if self.termination is None:
            return None
        return st["rgba"][..., 3] < np.float32(self.termination)

    def brick_score(self, grid):
        masks = label_masks(self.labels, brick=grid.brick)
        score = np.zeros(masks.shape, bool)
        for lab, obj in self.objects.items():
            present = (masks & (np.uint64(1) << np.uint64(lab))) != 0
            if obj.mode in ("mip", "xray"):
                score |= present
            elif obj.mode in ("dvr", "contour"):
                score |= present & ~self.cls[lab].zero_between(grid.vmin, grid.vmax)
        return score.astype(np.float32)

    # ------------------------------------------------------------------ segments
    def _segment_rgba(self, lab, val):
        obj = self.objects[lab]
        n = val.shape[0]
        out = np.zeros((n, 4), np.float32)
        if obj.mode == "mip":
            c = self.cls[lab]
            if c is not None:
                idx = c.index(val)
                rgb = c.rgb[idx]
                a = c.alpha_per_mm[idx] * np.float32(obj.intensity)
            else:
                lvl, wid = obj.window
                a = np.clip((val - (lvl - wid / 2.0)) / wid, 0.0, 1.0).astype(np.float32) * np.float32(obj.intensity)
                rgb = np.broadcast_to(np.asarray(obj.color, np.float32), (n, 3))
        else:  # xray
            a = (-np.expm1(-val * np.float32(obj.intensity))).astype(np.float32)
            rgb = np.broadcast_to(np.asarray(obj.color, np.float32), (n, 3))
        a = np.clip(a, 0.0, 1.0)
        out[:, :3] = rgb * a[:, None]
        out[:, 3] = a
        return out

    def _close(self, st, mask):
        """Composite the open MIP/X-ray segments of the rays in ``mask`` and close them."""
        seg = st["seg_label"]
        for lab, obj in self.objects.items():
            if obj.mode not in ("mip", "xray"):
                continue
            sel = mask & (seg == lab)
            if not np.any(sel):
                continue
            s = self._segment_rgba(lab, st["seg_val"][sel])
            acc = st["rgba"][sel]
            acc += s * (1.0 - acc[:, 3:4])
            st["rgba"][sel] = acc
        seg[mask] = -1

    def interrupt(self, st, idx):
        """The engine skips these rays for a while: their segments end here."""
        sub = {k: v[idx] for k, v in st.items()}
        self._close(sub, np.ones(sub["seg_label"].shape, bool))
        for k, v in st.items():
            v[idx] = sub[k]

    def sample(self, st, v, length, ctx):
        lab = ctx.labels
        if lab is None:
            raise ValidationError("two-level rendering needs labels at the samples")
        lab = np.asarray(lab).astype(np.int16)
        if ctx.valid is not None:
            lab = np.where(ctx.valid, lab, np.int16(-1))
        seg = st["seg_label"]
        changed = seg != lab
        if np.any(changed):
            self._close(st, changed & (seg >= 0))
            starting = changed & (lab >= 0)
            seg[changed] = lab[changed]
            if np.any(starting):
                st["seg_val"][starting] = 0.0
                for l2, obj in self.objects.items():
                    if obj.mode == "mip":
                        st["seg_val"][starting & (lab == l2)] = -np.inf
        for l2, obj in self.objects.items():
            if obj.mode == "none":
                continue
            mask = lab == l2
            if not np.any(mask):
                continue
            if obj.mode == "mip":
                sv = st["seg_val"]
                sv[mask] = np.maximum(sv[mask], v[mask])
            elif obj.mode == "xray":
                mu = np.maximum(v[mask] * self._mu_a + self._mu_b, 0.0)
                ln = length if np.isscalar(length) else np.asarray(length)[mask]
                st["seg_val"][mask] += mu * ln
            else:
                sub_st = {"rgba": st["rgba"][mask]}
                ln = length if np.isscalar(length) else np.asarray(length)[mask]
                self.sub[l2].sample(sub_st, v[mask], ln, _SubContext(ctx, mask))
                st["rgba"][mask] = sub_st["rgba"]

    def finish(self, st):
        self._close(st, st["seg_label"] >= 0)
        rgba = st["rgba"]
        return {"image": rgba, "coverage": (rgba[..., 3] > 0).astype(np.float32)}
