"""Thin operators: each validates, calls the core or :mod:`pipeline`, and reports.

Every refusal is a one-line ``self.report({'ERROR'}, ...)`` (never a
traceback); long steps show progress (``wm.progress_*`` while importing, a
modal timer, cancellable with Esc, while the numpy renderer works).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..core.errors import VoxelVoyageError
from . import pipeline, previews, volume_object


def _settings(context):
    return context.scene.voxel_voyage


def _report_error(op, exc: BaseException) -> set:
    """One line in the status bar and the Info log; the operator is cancelled (nothing half-done stays)."""
    if isinstance(exc, VoxelVoyageError):
        op.report({"ERROR"}, str(exc))
    elif isinstance(exc, ImportError):
        op.report({"ERROR"}, f"a package Voxel Voyage needs is missing ({exc}); reinstall the extension")
    else:  # a bug or an environment problem: one clear line for the user, the details in the console
        op.report({"ERROR"}, f"{type(exc).__name__}: {exc} (details in the system console)")
        traceback.print_exception(exc, file=sys.stderr)
    return {"CANCELLED"}


def _has_volume(context) -> bool:
    return context.scene is not None and volume_object.find_volume_object(context) is not None


def rebuild(context, *, obj=None, op=None) -> dict:
    """Apply the scene settings (preset, window, mode, engine, quality, view...) to the volume object.

    ``op``: the operator that reports the build's warnings (a CT preset on values that are not HU...).
    """
    s = _settings(context)
    obj = obj or volume_object.find_volume_object(context)
    if obj is None:
        raise VoxelVoyageError("no Voxel Voyage volume in the scene; import a study first")
    level = s.window_level_hu if s.use_window else None
    width = s.window_width_hu if s.use_window else None
    built = pipeline.apply_mode(
        context, obj, preset=s.preset, mode=s.render_mode, engine=s.engine, quality=s.quality,
        samples=s.samples or None, view=s.view, size=s.size_px, lighting=s.lighting_flag(), level=level,
        width=width, iso_hu=None if s.iso_auto else s.iso_hu, use_clip=s.use_clip)
    if op is not None:
        for text in built.get("warnings", ()):
            op.report({"WARNING"}, text)
    return built


class _VolumeOperator:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not _has_volume(context):
            cls.poll_message_set("Import a study first (Voxel Voyage > Import Volume)")
            return False
        return True


# --------------------------------------------------------------------------- import
_SERIES_CACHE: dict = {}


def _series_for(path: str) -> list:
    if not path:
        return []
    key = (path, os.path.getmtime(path) if os.path.exists(path) else 0)
    if key not in _SERIES_CACHE:
        from ..core.io import list_series

        try:
            _SERIES_CACHE[key] = list_series(path)
        except (VoxelVoyageError, ImportError, OSError):  # the series menu stays empty; execute() reports
            _SERIES_CACHE[key] = []
    return _SERIES_CACHE[key]


def _input_path(props) -> str:
    """The folder or file the import operator's file browser points at."""
    path = props.filepath or props.directory
    if path and os.path.isdir(path):
        return path.rstrip("/\\") or path
    if path and not os.path.exists(path) and props.directory:
        return props.directory
    return path


def _series_items(self, context):
    items = [("AUTO", "Largest Series", "The loadable series with the most slices")]
    for info in _series_for(_input_path(self)):
        if info.uid:
            label = f"{info.description or info.modality} ({info.slices} slices)"
            items.append((info.uid, label[:60], info.uid if not info.problem else f"{info.uid}: {info.problem}"))
    _series_items.keep = items  # Blender needs the strings alive
    return items


class VOXELVOYAGE_OT_import_volume(bpy.types.Operator):
    """Import a CT/MR study (DICOM folder or DICOMDIR, NIfTI, NRRD, MetaImage) as a placed Volume object"""

    bl_idname = "voxel_voyage.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="File", subtype="FILE_PATH", options={"SKIP_SAVE"})
    directory: StringProperty(name="Folder", subtype="DIR_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default="*.dcm;*.nii;*.nii.gz;*.nrrd;*.nhdr;*.mha;*.mhd;DICOMDIR;*",
                                options={"HIDDEN"})
    series: EnumProperty(name="Series", items=_series_items, description="DICOM series to load")
    resample: BoolProperty(name="Resample Isotropic", default=False,
                           description="Resample to cubic voxels first (slower; off keeps the scanner grid)")
    resample_mm: FloatProperty(name="Voxel Size", default=0.0, min=0.0, soft_max=5.0, unit="NONE",
                               description="Isotropic voxel size in mm (0: the finest spacing)")
    gradient: BoolProperty(name="Gradient Grid", default=False,
                           description="Also write |grad HU| for gradient-opacity presets (more memory)")
    preset: StringProperty(name="Preset", default="", description="Preset to apply (empty: CT-Bone for CT)")

    def input_path(self) -> str:
        return _input_path(self)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "series")
        layout.prop(self, "resample")
        row = layout.row()
        row.enabled = self.resample
        row.prop(self, "resample_mm")
        layout.prop(self, "gradient")

    def execute(self, context):
        from ..core.io import load_volume

        path = self.input_path()
        if not path:
            self.report({"ERROR"}, "choose a DICOM folder, DICOMDIR, .nii/.nii.gz, .nrrd or .mha file")
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 100)
        t0 = time.perf_counter()

        def progress(fraction, _message, lo=0.0, hi=1.0):
            wm.progress_update(int(100 * (lo + (hi - lo) * max(0.0, min(1.0, fraction)))))

        try:
            uid = None if self.series in ("", "AUTO") else self.series
            if uid is None:
                loadable = [i for i in _series_for(path) if i.uid and not i.problem]
                if len(loadable) > 1:
                    uid = max(loadable, key=lambda i: i.slices).uid
                    self.report({"INFO"}, f"{len(loadable)} series found; loading the largest "
                                          f"(choose another under Series)")
            vol = load_volume(path, series_uid=uid, progress=lambda f, m: progress(f, m, 0.0, 0.5))
            if self.resample:
                vol = vol.resample_isotropic(spacing_mm=self.resample_mm or None,
                                             progress=lambda f, m: progress(f, m, 0.5, 0.7))
            s = _settings(context)
            obj, info = volume_object.import_volume(context, vol, scale_m_per_mm=s.scale_m_per_mm,
                                                    gradient=self.gradient,
                                                    progress=lambda f, m: progress(f, m, 0.7, 1.0))
            for o in context.view_layer.objects:
                o.select_set(False)
            obj.select_set(True)
            context.view_layer.objects.active = obj
            s.source_path = path
            if self.preset:
                s.preset = self.preset
            elif vol.modality.upper() == "CT":
                s.preset = "CT-Bone"
            elif vol.modality.upper() == "MR":
                s.preset = "MR-Default"
            rebuild(context, obj=obj, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        finally:
            wm.progress_end()
        s.last_import_seconds = time.perf_counter() - t0
        cache = "reused" if not info.rebuilt else "written"
        self.report({"INFO"}, f"imported {obj.name}: {vol.shape[0]}x{vol.shape[1]}x{vol.shape[2]} in "
                              f"{s.last_import_seconds:.1f} s (VDB {cache})")
        return {"FINISHED"}


# --------------------------------------------------------------------------- preset, window, mode, quality
class VOXELVOYAGE_OT_apply_preset(_VolumeOperator, bpy.types.Operator):
    """Apply a transfer-function preset to the volume (materials and render settings)"""

    bl_idname = "voxel_voyage.apply_preset"
    bl_label = "Apply Preset"

    preset: StringProperty(name="Preset", default="", description="Preset name (empty: the panel's)")
    use_default_mode: BoolProperty(name="Preset's Mode", default=False,
                                   description="Switch to the mode the preset was designed for")

    def execute(self, context):
        from ..core.transfer import load_preset

        s = _settings(context)
        try:
            if self.preset:
                tf = load_preset(self.preset)  # validates the name with a clear error
                s.preset = tf.name
            tf = load_preset(s.preset)
            if self.use_default_mode and tf.default_mode in {"dvr", "xray", "mip", "minip", "iso"}:
                s.render_mode = tf.default_mode
            if tf.default_window is not None:
                s.window_level_hu, s.window_width_hu = tf.default_window
            rebuild(context, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        self.report({"INFO"}, f"preset {s.preset} applied ({s.render_mode})")
        return {"FINISHED"}


class VOXELVOYAGE_OT_window_level(_VolumeOperator, bpy.types.Operator):
    """Set the window (level and width, HU) the preset's curves are stretched onto"""

    bl_idname = "voxel_voyage.window_level"
    bl_label = "Window/Level"

    level: FloatProperty(name="Level", default=40.0, description="Window centre (HU)")
    width: FloatProperty(name="Width", default=400.0, min=1.0, description="Window width (HU)")
    reset: BoolProperty(name="Reset to Preset", default=False, description="Use the preset as published")

    def invoke(self, context, event):
        s = _settings(context)
        self.level, self.width = s.window_level_hu, s.window_width_hu
        return self.execute(context)

    def execute(self, context):
        s = _settings(context)
        if self.width <= 0:
            self.report({"ERROR"}, f"window width must be positive, got {self.width:g}")
            return {"CANCELLED"}
        try:
            if self.reset:
                from ..core.transfer import load_preset

                s.use_window = False
                win = load_preset(s.preset).default_window
                if win is not None:
                    s.window_level_hu, s.window_width_hu = win
            else:
                s.use_window = True
                s.window_level_hu, s.window_width_hu = self.level, self.width
            rebuild(context, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        return {"FINISHED"}


class VOXELVOYAGE_OT_render_mode(_VolumeOperator, bpy.types.Operator):
    """Switch the render mode (DVR, X-ray, MIP, MinIP, isosurface) and engine"""

    bl_idname = "voxel_voyage.render_mode"
    bl_label = "Render Mode"

    mode: EnumProperty(name="Mode", items=[(a, b, c) for a, b, c in (
        ("dvr", "Volume (DVR)", ""), ("xray", "X-ray", ""), ("mip", "MIP", ""), ("minip", "MinIP", ""),
        ("iso", "Isosurface", ""))], default="dvr")
    engine: EnumProperty(name="Engine", items=(("KEEP", "Keep", "Keep the current engine"),
                                               ("cycles", "Cycles", ""), ("eevee", "EEVEE", "")), default="KEEP")

    def invoke(self, context, event):
        self.mode = _settings(context).render_mode
        return self.execute(context)

    def execute(self, context):
        s = _settings(context)
        s.render_mode = self.mode
        if self.engine != "KEEP":
            s.engine = self.engine
        try:
            built = rebuild(context, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        self.report({"INFO"}, f"{self.mode}: {built['plan'].shader} on {built['settings']['engine']}")
        return {"FINISHED"}


class VOXELVOYAGE_OT_quality(_VolumeOperator, bpy.types.Operator):
    """Set the render quality (samples, step rate, EEVEE volume resolution)"""

    bl_idname = "voxel_voyage.quality"
    bl_label = "Quality"

    quality: EnumProperty(name="Quality", items=(("draft", "Draft", ""), ("standard", "Standard", ""),
                                                 ("high", "High", "")), default="standard")
    samples: bpy.props.IntProperty(name="Samples", default=0, min=0, max=4096,
                                   description="Samples per pixel (0: the level's)")

    def invoke(self, context, event):
        s = _settings(context)
        self.quality, self.samples = s.quality, s.samples
        return self.execute(context)

    def execute(self, context):
        s = _settings(context)
        s.quality, s.samples = self.quality, self.samples
        try:
            built = rebuild(context, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        self.report({"INFO"}, f"quality {self.quality}: {built['settings'].get('samples')} samples")
        return {"FINISHED"}


# --------------------------------------------------------------------------- clip box
class VOXELVOYAGE_OT_clip_box(_VolumeOperator, bpy.types.Operator):
    """Add a box that cuts the volume (move and scale it in the viewport), or remove it"""

    bl_idname = "voxel_voyage.clip_box"
    bl_label = "Clip Box"

    action: EnumProperty(name="Action", items=(("ADD", "Add / Fit", "Add the box around the whole volume"),
                                               ("REMOVE", "Remove", "Remove the clip box")), default="ADD")
    fraction: FloatProperty(name="Size", default=1.0, min=0.05, max=1.0, subtype="FACTOR",
                            description="Box size relative to the volume")

    def execute(self, context):
        try:
            obj = volume_object.find_volume_object(context)
            if self.action == "REMOVE":
                box = bpy.data.objects.get(pipeline.CLIP_BOX)
                if box is None:
                    self.report({"WARNING"}, "there is no clip box")
                    return {"CANCELLED"}
                bpy.data.objects.remove(box)
            else:
                pipeline.fit_clip_box(context, obj, fraction=self.fraction)
                _settings(context).use_clip = True
            rebuild(context, obj=obj, op=self)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        return {"FINISHED"}


# --------------------------------------------------------------------------- render preview
class VOXELVOYAGE_OT_render_preview(_VolumeOperator, bpy.types.Operator):
    """Render the volume with the numpy renderer (MIP, MinIP, X-ray, DVR) into the preview image"""

    bl_idname = "voxel_voyage.render_preview"
    bl_label = "Render Preview"
    bl_options = {"REGISTER"}

    mode: EnumProperty(name="Mode", items=(("SCENE", "Scene's Mode", ""), ("mip", "MIP", ""),
                                           ("minip", "MinIP", ""), ("xray", "X-ray", ""), ("dvr", "DVR", ""),
                                           ("iso", "Isosurface", "")), default="SCENE")
    size: bpy.props.IntProperty(name="Size", default=256, min=16, max=2048)

    _timer = None
    _thread = None
    _job = None

    def _job_args(self, context):
        s = _settings(context)
        obj = volume_object.find_volume_object(context)
        mode = s.render_mode if self.mode == "SCENE" else self.mode
        level = s.window_level_hu if s.use_window else None
        width = s.window_width_hu if s.use_window else None
        return dict(obj=obj, mode=mode, preset=s.preset, view=s.view, size=self.size, level=level, width=width)

    def execute(self, context):  # synchronous (background mode, scripts, tests)
        try:
            img = previews.preview_for(context, **self._job_args(context))
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        _settings(context).preview_image = img
        for text in previews.image_warnings(img):
            self.report({"WARNING"}, text)
        self.report({"INFO"}, f"preview {img.name} ({img.size[0]}x{img.size[1]})")
        return {"FINISHED"}

    def invoke(self, context, event):
        try:
            args = self._job_args(context)
            job = previews.PreviewJob(**args)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        self._job = job
        self._thread = threading.Thread(target=job.run, daemon=True)
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        job = self._job
        if event.type == "ESC":
            job.cancel()
        if event.type != "TIMER" and event.type != "ESC":
            return {"PASS_THROUGH"}
        wm.progress_update(int(100 * job.fraction))
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if job.cancelled:
            self.report({"WARNING"}, "preview cancelled")
            return {"CANCELLED"}
        if job.error is not None:
            return _report_error(self, job.error)
        try:
            img = job.finish(context)
        except Exception as exc:  # noqa: BLE001 - the operator boundary: one reported line, never a traceback
            return _report_error(self, exc)
        _settings(context).preview_image = img
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        for text in previews.image_warnings(img):
            self.report({"WARNING"}, text)
        self.report({"INFO"}, f"preview {img.name} in {job.seconds:.1f} s")
        return {"FINISHED"}


CLASSES = (
    VOXELVOYAGE_OT_import_volume,
    VOXELVOYAGE_OT_apply_preset,
    VOXELVOYAGE_OT_window_level,
    VOXELVOYAGE_OT_render_mode,
    VOXELVOYAGE_OT_quality,
    VOXELVOYAGE_OT_clip_box,
    VOXELVOYAGE_OT_render_preview,
)


def _menu_import(self, context):
    self.layout.operator(VOXELVOYAGE_OT_import_volume.bl_idname, text="CT/MR Volume (Voxel Voyage)")


def register_extra():
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)


def unregister_extra():
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
