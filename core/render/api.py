"""``render()``: one entry point for every mode and both engines."""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError, ValidationError
from ..volume import Volume
from .bricks import brick_grid
from .camera import Camera, view_camera
from .classify import Classifier, make_classifier
from .geometry import clip_region
from .importance import Importance
from .modes import MIP, MU_WATER_PER_MM, Average, Composite, Isosurface, MinIP, XRay
from .raycast import raycast
from .sampling import INTERPOLATIONS
from .shearwarp import NotSupported, shear_warp

__all__ = ["render", "RenderResult", "MODES", "ENGINES", "build_mode", "to_display", "value_warnings",
           "HU_AIR_CHECK"]

#: threads of the slice-order engine when ``render(threads=None)``.  One: on the 2-core bench
#: machine two row bands on threads ran at 0.8-1.0x the speed of one (the interpreter lock between
#: the numpy calls), while the same bands in forked processes ran 1.3-1.5x faster
#: (``processes``, see :mod:`.parallel`).
DEFAULT_THREADS = 1

#: Render modes of :func:`render`.
MODES = ("xray", "average", "mip", "minip", "dvr", "iso", "contour", "twolevel")
#: Traversal engines.
ENGINES = ("auto", "shearwarp", "raycast")
SCALAR_MODES = ("xray", "average", "mip", "minip")


@dataclass
class RenderResult:
    """A rendered image and how it was made.

    Attributes
    ----------
    image : float32 array
        (H, W) for scalar modes (X-ray: line integral of mu, dimensionless;
        average/MIP/MinIP: values, HU for CT), (H, W, 4) premultiplied RGBA
        for dvr, iso, contour and twolevel.
    stats : dict
        ``seconds``, ``samples``, ``samples_skipped``, ``rays_terminated_early``,
        ``samples_terminated``, ``samples_brute_force``, ``engine``, ``step_mm`` ...
        ``rays_terminated_early``: the rays that early termination stopped while they still had
        samples ahead (slice order, compositing: each ray by itself, found at the start of the slab
        after the one where it stopped; other modes: the rays of tiles that stopped whole).
    extras : dict
        ``coverage`` (H, W) (1 where rays met the volume), X-ray
        ``transmission`` (Beer-Lambert ``exp(-image)``), iso ``depth_mm``,
        importance ``focus_mask``.
    warnings : list of str
        Sentences for the user (see :func:`value_warnings`); the image is made all the same.
    """

    image: np.ndarray
    stats: dict
    extras: dict = field(default_factory=dict)
    camera: Camera | None = None
    mode: str = ""
    window: tuple | None = None
    #: what the caller should be told about this image (e.g. a CT preset on values that are not HU)
    warnings: list = field(default_factory=list)

    def to_uint8(self, *, window=None) -> np.ndarray:
        return to_display(self, window=window)

    def save_png(self, path, *, window=None) -> Path:
        from ..display import save_png

        return save_png(path, self.to_uint8(window=window))

    def save_npy(self, path) -> Path:
        """The float image as .npy, atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npy", dir=path.parent)
        os.close(fd)
        try:
            np.save(tmp, np.ascontiguousarray(self.image, dtype=np.float32), allow_pickle=False)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path


def to_display(result: RenderResult, *, window=None, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """8-bit picture of a result.

    RGBA modes: colour over ``background``.  X-ray: the line integral from 0
    (air, dark) to its 99.5th percentile (bone, bright), like a radiograph.
    MIP/MinIP/average: ``window`` (level, width), else the result's window
    (a preset's), else the 1st..99.5th percentile of the covered pixels.
    """
    img = np.asarray(result.image, dtype=np.float32)
    if img.ndim == 3:
        rgb = img[..., :3] + (1.0 - img[..., 3:4]) * np.asarray(background, np.float32)
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    cov = result.extras.get("coverage")
    sel = img[cov > 0.5] if cov is not None and np.any(cov > 0.5) else img.reshape(-1)
    if window is None:
        window = result.window
    if window is None:
        if result.mode == "xray":
            hi = float(np.percentile(sel, 99.5)) if sel.size else 1.0
            window = (hi / 2.0, max(hi, 1e-6))
        else:
            lo, hi = (np.percentile(sel, [1.0, 99.5]) if sel.size else (0.0, 1.0))
            window = ((lo + hi) / 2.0, max(float(hi - lo), 1e-6))
    level, width = float(window[0]), float(window[1])
    f = (img - (level - width / 2.0)) / width
    return (np.clip(f, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


#: lowest value of a CT in HU that holds air (-1000 HU) somewhere; volumes whose values all lie above
#: it and that do not say they are HU are probably not HU (raw scanner units, MR, a mask)
HU_AIR_CHECK = -500.0


def value_warnings(volume: Volume, *, tf=None, mode: str, vmin: float, vmax: float) -> list:
    """What to tell the user before trusting an image of these values with this transfer function.

    A CT preset (``tf.units == "HU"``) or the X-ray mode (which turns HU into attenuation) on a
    volume that is MR, or that does not say its values are HU and holds nothing as low as air
    (:data:`HU_AIR_CHECK`), classifies the wrong tissues; an MR preset on a CT in HU likewise.
    Returns sentences (empty when nothing looks wrong); the render goes on either way.
    """
    out = []
    units = str(volume.units).strip()
    modality = str(volume.modality).strip().upper()
    says_hu = units.upper() == "HU"
    rng = f"{vmin:g} to {vmax:g}" + (f" {units}" if units else "")
    wants_hu = mode == "xray" or (tf is not None and str(getattr(tf, "units", "")).upper() == "HU")
    if mode == "xray":
        what, harm, fix = "the X-ray mode", "the attenuation is wrong", "convert the values to HU"
    else:
        what = f"the preset {getattr(tf, 'name', '')!r}"
        harm, fix = "its classes fall on the wrong tissues", "convert the values to HU, or pick a preset made for them"
    if wants_hu and modality == "MR":
        out.append(f"{what} is made for CT, but this volume is MR (values {rng}): {harm}")
    elif wants_hu and not says_hu and vmin > HU_AIR_CHECK:
        out.append(f"{what} expects HU, but these values ({rng}, units {repr(units) if units else 'not given'}) "
                   f"never reach air (about -1000 HU): if they are not HU, {harm} ({fix})")
    elif (mode != "xray" and tf is not None and str(getattr(tf, "modality", "")).upper() == "MR"
          and (modality == "CT" or says_hu)):
        out.append(f"the preset {getattr(tf, 'name', '')!r} is made for MR, but this volume is CT in HU "
                   f"(values {rng}); choose a CT preset")
    return out


def _default_tf(volume: Volume):
    from ..transfer import load_preset

    return load_preset("CT-Bone" if volume.modality.upper() in ("CT", "OT", "") else "MR-Default")


def _iso_from_tf(cls: Classifier) -> float | None:
    nz = np.flatnonzero(cls.alpha_per_mm >= 0.5 * max(float(cls.alpha_per_mm.max()), 1e-6))
    if nz.size == 0:
        return None
    return cls.hu_min + nz[0] * (cls.hu_max - cls.hu_min) / (cls.size - 1)


def build_mode(mode: str, *, classifier: Classifier | None, tf=None, early_termination=0.99,
               classification="post", shading="auto", gradient_modulation="auto", contour_exponent=4.0,
               preintegration=None, iso_value=None, mu_water_per_mm=MU_WATER_PER_MM, background=0.0,
               labels=None, objects=None):
    """The :class:`~.modes.Mode` object :func:`render` uses (exposed for tests and the bench)."""
    term = None if (early_termination is None or early_termination is False) else float(early_termination)
    if mode == "xray":
        return XRay(mu_water_per_mm=mu_water_per_mm)
    if mode == "average":
        return Average(background=background)
    if mode == "mip":
        return MIP(background=background)
    if mode == "minip":
        return MinIP(background=background)
    if mode in ("dvr", "contour"):
        sh = shading
        if sh == "auto":
            sh = "post" if classifier.shading.enabled else None
            if classification == "pre" and sh is not None:
                sh = "pre"
        gm = gradient_modulation
        if gm == "auto":
            gm = classifier.gradient_factor is not None and classification == "post"
        return Composite(classifier, classification=classification, shading=sh, gradient_modulation=bool(gm),
                         contour_exponent=contour_exponent if mode == "contour" else None,
                         preintegration=preintegration, termination=term)
    if mode == "iso":
        thr = iso_value
        if thr is None and classifier is not None:
            thr = _iso_from_tf(classifier)
        if thr is None:
            thr = 300.0
        return Isosurface(float(thr), classifier=classifier)
    if mode == "twolevel":
        from .twolevel import TwoLevel

        if labels is None or not objects:
            raise ValidationError("two-level rendering needs a labels map and an objects mapping")
        return TwoLevel(objects, labels=labels, termination=term)
    raise ValidationError(f"unknown render mode {mode!r}; choose one of {', '.join(MODES)}")


def render(volume: Volume, *, camera: Camera | None = None, mode: str = "mip", tf=None, step_mm: float | None = None,
           early_termination: float | None = 0.99, skipping: bool = True, labels=None, objects=None,
           engine: str = "auto", interpolation: str = "linear", classification: str = "post",
           shading="auto", gradient_modulation="auto", contour_exponent: float = 4.0, preintegrated=False,
           preintegration_size: int = 512, iso_value: float | None = None, beta: int | None = None,
           importance: Importance | None = None, clip_box_mm=None, clip_planes=None,
           mu_water_per_mm: float = MU_WATER_PER_MM, background: float | None = None, lut_size: int | None = None,
           brick: int = 8, intermediate_scale: float | None = None, threads: int | None = None,
           processes: int | None = None, window=None, progress=None) -> RenderResult:
    """Render ``volume`` in one of :data:`MODES`.

    Parameters
    ----------
    camera : :class:`~.camera.Camera` (default: :func:`~.camera.view_camera`, AP, 512 px)
    mode : "xray", "average", "mip", "minip", "dvr", "iso", "contour" or "twolevel"
    tf : transfer function (anything with ``lut()``; a preset name is loaded), or a
        :class:`~.classify.Classifier`.  dvr/contour default: CT-Bone (MR-Default for MR).
    step_mm : sample distance along the rays (default: the smallest voxel spacing)
    early_termination : opacity at which rays stop (None/False: off)
    skipping : empty-space skipping with the min-max brick grid
    labels, objects : two-level rendering: a label map (same shape, 0..63) and
        ``{label: LabelObject or dict}`` (see :mod:`.twolevel`)
    engine : "auto" (slice order, the ray caster where it cannot), "shearwarp", "raycast"
    interpolation : "linear" (trilinear) or "nearest"
    classification : "post" or "pre"
    shading : "auto" (the TF's shading flag), None, "post" or "pre"
    gradient_modulation : "auto" (when the TF has gradient opacity), True, False
    contour_exponent : k of the contour mode's ``(1 - |n.v|)**k``
    preintegrated : False, True (build the table with core.preintegration), or a table
    iso_value : threshold of the iso mode (default: where the TF reaches half its top opacity)
    beta : beta-acceleration, largest step multiplier (2, 4, 8; None: off)
    importance : :class:`~.importance.Importance` focus/context sampling
    clip_box_mm, clip_planes : see :func:`~.geometry.clip_region`
    mu_water_per_mm : X-ray attenuation of water
    background : value of rays that miss (MIP/MinIP/average; default: the volume minimum)
    lut_size : classification table size (default: one entry per integer value, at most 8192)
    brick : min-max brick edge in voxels
    intermediate_scale : shear-warp intermediate pixel spacing multiplier (None: automatic)
    threads : worker threads of the slice-order engine (default 1: row bands on two threads measured
        0.8-1.0x the one-thread speed on the 2-core bench machine, see docs/accuracy.md)
    processes : forked worker processes of the slice-order engine: they share the slabs for the
        order-free modes (MIP, MinIP, X-ray, average), runs of consecutive slabs for compositing
        where few bricks lie behind what surely stops the rays (at most 30 % shaded, 5 % unshaded),
        and one row band each otherwise (see :mod:`.parallel`); None: automatic, up to :data:`~.parallel.AUTO_MAX_PROCESSES` on large
        renders where forking is safe (Linux, outside Blender), else 1.  Where the platform cannot
        fork, a number above 1 renders in one process (``stats["processes"]`` says what ran).  The
        workers are kept for the next renders of the same volume object (``stats["kept_workers"]``;
        :func:`.parallel.run_tasks`, :func:`.parallel.shutdown_workers`); they see the volume as it
        was when they were forked, so change its voxels by assigning a new array, not in place.
    window : (level, width) for :meth:`RenderResult.to_uint8` (default: the preset's)
    progress : callable(fraction, message)
    """
    t0 = time.perf_counter()
    if not isinstance(volume, Volume):
        raise ValidationError(f"render needs a Volume, got {type(volume).__name__}")
    if mode not in MODES:
        raise ValidationError(f"unknown render mode {mode!r}; choose one of {', '.join(MODES)}")
    if engine not in ENGINES:
        raise ValidationError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if interpolation not in INTERPOLATIONS:
        raise ValidationError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if step_mm is None:
        step_mm = float(min(volume.spacing_mm))
    step_mm = float(step_mm)
    if not (math.isfinite(step_mm) and step_mm > 0):
        raise ValidationError(f"step must be a positive length in mm, got {step_mm}")
    if step_mm < 1e-3 * min(volume.spacing_mm):
        raise ValidationError(f"step {step_mm} mm is below a thousandth of the voxel size")
    if early_termination not in (None, False):
        et = float(early_termination)
        if not (0.0 < et <= 1.0):
            raise ValidationError(f"early-termination threshold must be in (0, 1], got {early_termination}")
    if beta is not None and int(beta) not in (1, 2, 4, 8, 16):
        raise ValidationError(f"beta must be 2, 4, 8 or 16 (the largest step multiplier), got {beta}")
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != volume.shape:
            raise ValidationError(f"labels shape {labels.shape} differs from the volume's {volume.shape}")
    if importance is not None and not isinstance(importance, Importance):
        raise ValidationError("importance must be an Importance(...)")
    if threads is None:
        threads = DEFAULT_THREADS
    threads = int(threads)
    if not 1 <= threads <= 64:
        raise ValidationError(f"threads must be 1..64, got {threads}")
    if processes is not None:
        processes = int(processes)
        if not 1 <= processes <= 64:
            raise ValidationError(f"processes must be 1..64, got {processes}")
    if camera is None:
        camera = view_camera(volume, view="ap", size=512)
    if not isinstance(camera, Camera):
        raise ValidationError(f"camera must be a Camera, got {type(camera).__name__}")
    region = clip_region(volume, clip_box_mm=clip_box_mm, clip_planes=clip_planes)
    bricks = brick_grid(volume.voxels, brick=int(brick))
    vmin = float(bricks.vmin.min())
    vmax = float(bricks.vmax.max())
    if vmax <= vmin:
        vmax = vmin + 1.0
    if lut_size is None:
        if volume.voxels.dtype.kind in "iub" and vmax - vmin + 1 <= 8192:
            lut_size = int(vmax - vmin) + 1
        else:
            lut_size = 4096
    lut_size = max(int(lut_size), 2)
    tf_obj = tf
    if isinstance(tf, str):
        from ..transfer import load_preset

        tf_obj = load_preset(tf)
    classifier = None
    if mode in ("dvr", "contour", "iso") or (tf_obj is not None and mode not in SCALAR_MODES + ("twolevel",)):
        if tf_obj is None and mode != "iso":
            tf_obj = _default_tf(volume)
        if tf_obj is not None:
            classifier = make_classifier(tf_obj, hu_min=vmin, hu_max=vmax, size=lut_size)
    if window is None and tf_obj is not None and mode in ("mip", "minip", "average"):
        window = getattr(tf_obj, "default_window", None)
    table = None
    if preintegrated is not False and preintegrated is not None:
        if mode not in ("dvr", "contour"):
            raise ValidationError("pre-integration applies to the dvr and contour modes")
        if preintegrated is True:
            try:
                from ..preintegration import preintegrate
            except ImportError:  # pragma: no cover - the module ships with the package
                raise MissingDependencyError("core.preintegration is not available") from None
            table = preintegrate(tf_obj, hu_min=vmin, hu_max=vmax, size=int(preintegration_size), step_mm=step_mm)
        else:
            table = preintegrated
    if background is None:
        background = vmin
    m = build_mode(mode, classifier=classifier, tf=tf_obj, early_termination=early_termination,
                   classification=classification, shading=shading, gradient_modulation=gradient_modulation,
                   contour_exponent=contour_exponent, preintegration=table, iso_value=iso_value,
                   mu_water_per_mm=mu_water_per_mm, background=background, labels=labels, objects=objects)
    if mode == "twolevel":
        m.prepare(vmin=vmin, vmax=vmax, lut_size=lut_size, bricks=bricks)
    warnings = value_warnings(volume, tf=tf_obj if mode not in SCALAR_MODES else None, mode=mode, vmin=vmin,
                              vmax=vmax)
    mode_labels = labels if m.needs_labels else None
    focus_labels = labels if (importance is not None and importance.label is not None) else None
    t_setup = time.perf_counter() - t0

    def run(eng, imp):
        if eng in ("auto", "shearwarp"):
            try:
                return shear_warp(volume, camera, m, step_mm=step_mm, region=region, interpolation=interpolation,
                                  skipping=skipping, bricks=bricks, beta=beta, importance=imp, labels=mode_labels,
                                  focus_labels=focus_labels, intermediate_scale=intermediate_scale,
                                  threads=threads, processes=processes, progress=progress)
            except NotSupported as exc:
                if eng == "shearwarp":
                    raise ValidationError(f"the slice-order engine cannot render this view: {exc}") from None
                out, st = raycast(volume, camera, m, step_mm=step_mm, region=region, interpolation=interpolation,
                                  skipping=skipping, bricks=bricks, beta=beta, labels=mode_labels,
                                  progress=progress)
                st["fallback"] = str(exc)
                return out, st
        return raycast(volume, camera, m, step_mm=step_mm, region=region, interpolation=interpolation,
                       skipping=skipping, bricks=bricks, beta=beta, labels=mode_labels, progress=progress)

    if region.empty:
        h, w = camera.image_size[1], camera.image_size[0]
        shape = (h, w, 4) if m.rgba else (h, w)
        img = np.zeros(shape, np.float32) if m.rgba or mode == "xray" else np.full(shape, background, np.float32)
        stats = {"samples": 0, "samples_skipped": 0, "rays_terminated_early": 0, "samples_terminated": 0,
                 "samples_brute_force": 0, "engine": "none", "step_mm": step_mm, "seconds": 0.0}
        return RenderResult(img, stats, {"coverage": np.zeros((h, w), np.float32)}, camera, mode, window, warnings)
    if importance is not None and engine == "raycast":
        raise ValidationError("importance sampling is implemented in the slice-order engine (engine='auto')")
    out, stats = run(engine, importance)
    image = out.pop("image")
    extras = out
    if importance is not None and importance.report_error:
        ref_out, _ = run(engine, None)
        ref = ref_out["image"]
        fm = extras.get("focus_mask")
        diff = (image - ref).reshape(image.shape[0], image.shape[1], -1)
        d2 = np.mean(diff.astype(np.float64) ** 2, axis=-1)
        if fm is not None and np.any(fm > 0.5):
            stats["focus_rms_error"] = float(np.sqrt(d2[fm > 0.5].mean()))
            stats["focus_max_error"] = float(np.sqrt(d2[fm > 0.5].max()))
        if fm is not None and np.any(fm <= 0.5):
            stats["context_rms_error"] = float(np.sqrt(d2[fm <= 0.5].mean()))
        stats["rms_error"] = float(np.sqrt(d2.mean()))
    stats["mode"] = mode
    stats["mode_details"] = m.describe()
    stats["setup_seconds"] = t_setup
    stats["render_seconds"] = stats.get("seconds", 0.0)
    stats["seconds"] = time.perf_counter() - t0
    stats["image_size"] = list(camera.image_size)
    stats["lut"] = {"hu_min": vmin, "hu_max": vmax, "size": lut_size}
    stats["early_termination"] = None if early_termination in (None, False) else float(early_termination)
    stats["skipping"] = bool(skipping)
    return RenderResult(image=image, stats=stats, extras=extras, camera=camera, mode=mode, window=window,
                        warnings=warnings)
