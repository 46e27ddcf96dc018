"""Virtual colonoscopy operators (``voxel_voyage.colon_*``): thin wrappers over colon_scene and friends.

Each validates in ``poll`` (with a message saying what to do first), calls
the module that does the work, reports the result in one line and every
refusal as one ``self.report({'ERROR'}, ...)`` line, never a traceback.
Operators that change data have ``UNDO``.  Guided Fly is modal: a timer
steps the core's :class:`FlyController` with the keyboard and mouse input
(:mod:`colon_fly`); its ``execute`` flies a fixed number of steps (scripts,
tests).
"""

from __future__ import annotations

import contextlib
import json
import os
import time

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, StringProperty

from ..core.errors import ValidationError, VoxelVoyageError
from . import (colon_aids, colon_camera, colon_cells, colon_fly, colon_render, colon_scene, volume_object)
from .colon_props import COVERAGE_POSES, COVERAGE_SHOWN, DIRECTIONS
from .operators import _report_error

#: What an operator turns into a one-line report instead of a traceback.
ERRORS = (VoxelVoyageError, OSError, RuntimeError, ValueError, TypeError, KeyError, MemoryError)


#: one reported line for the user (see operators._report_error)
_fail = _report_error


@contextlib.contextmanager
def _progress(context):
    wm = context.window_manager

    def update(fraction, _message=""):
        wm.progress_update(int(100 * max(0.0, min(1.0, float(fraction)))))

    wm.progress_begin(0, 100)
    try:
        yield update
    finally:
        wm.progress_end()


def _settings(context):
    return context.scene.voxel_voyage_colon


def _has_volume(context) -> bool:
    return context.scene is not None and volume_object.find_volume_object(context) is not None


class _NeedsVolume:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not _has_volume(context) or not hasattr(context.scene, "voxel_voyage_colon"):
            cls.poll_message_set("Import a study or load the colon phantom first")
            return False
        return True


class _NeedsMesh(_NeedsVolume):
    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if colon_scene.mesh_object() is None:
            cls.poll_message_set("Build the colon mesh first")
            return False
        return True


class _NeedsCenterline(_NeedsVolume):
    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if not colon_scene.has_centerlines(context):
            cls.poll_message_set("Compute the centerline first")
            return False
        return True


# --------------------------------------------------------------------------- phantom
class VOXELVOYAGE_OT_colon_load_phantom(bpy.types.Operator):
    """Build the synthetic CT colonography phantom (folds, polyps, tagged fluid) and import it as a volume"""

    bl_idname = "voxel_voyage.colon_load_phantom"
    bl_label = "Load Colon Phantom"
    bl_options = {"REGISTER", "UNDO"}

    size: IntProperty(name="Size", default=128, min=32, max=512,
                      description="In-plane matrix N (N x N x N*400/512 voxels)")
    seed: IntProperty(name="Noise Seed", default=0, min=0)

    @classmethod
    def poll(cls, context):
        if context.scene is None or not hasattr(context.scene, "voxel_voyage_colon"):
            cls.poll_message_set("Enable the Voxel Voyage add-on")
            return False
        return True

    def execute(self, context):
        from ..core.phantom import colon_phantom
        from .operators import rebuild

        t0 = time.perf_counter()
        try:
            with _progress(context) as progress:
                vol, truth = colon_phantom(size=self.size, seed=self.seed,
                                           progress=lambda f, m: progress(0.8 * f))
                settings = context.scene.voxel_voyage
                obj, _ = volume_object.import_volume(context, vol, scale_m_per_mm=settings.scale_m_per_mm,
                                                     progress=lambda f, m: progress(0.8 + 0.2 * f))
            for o in context.view_layer.objects:
                o.select_set(False)
            obj.select_set(True)
            context.view_layer.objects.active = obj
            settings.source_path = f"phantom:colon:{self.size}:{self.seed}"
            settings.preset = "CT-Bone"
            s = _settings(context)
            s.polyps_json = json.dumps({"centers_mm": np.asarray(truth.polyp_centers_mm).tolist(),
                                        "radii_mm": np.asarray(truth.polyp_radii_mm).tolist()})
            s.has_seed = False
            rebuild(context, obj=obj, op=self)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"colon phantom {vol.shape[0]}x{vol.shape[1]}x{vol.shape[2]}, "
                              f"{len(truth.polyp_radii_mm)} polyps, in {time.perf_counter() - t0:.1f} s")
        return {"FINISHED"}


# --------------------------------------------------------------------------- lumen, mesh, centerline
class VOXELVOYAGE_OT_colon_segment(_NeedsVolume, bpy.types.Operator):
    """Segment the gas-filled lumen (automatic, or grown from the 3D cursor), cleansing tagged fluid"""

    bl_idname = "voxel_voyage.colon_segment"
    bl_label = "Segment Lumen"

    from_cursor: BoolProperty(name="From 3D Cursor", default=False,
                              description="Grow from the 3D cursor (off: find the gas automatically)")

    def invoke(self, context, event):
        self.from_cursor = _settings(context).seed_from_cursor
        return self.execute(context)

    def execute(self, context):
        try:
            seed = tuple(context.scene.cursor.location) if self.from_cursor else None
            with _progress(context) as progress:
                lum = colon_scene.segment(context, seed_world=seed, progress=lambda f, m: progress(f))
        except ERRORS as exc:
            return _fail(self, exc)
        if _settings(context).target == "AIRWAY":
            msg = (f"airway {lum.volume_ml:.1f} mL in {len(lum.segments)} segment(s) "
                   "(bronchoscopy: below -900 HU, no cleansing, path from the trachea)")
        else:
            msg = (f"lumen {lum.volume_ml:.1f} mL in {len(lum.segments)} segment(s), "
                   f"fluid cleansed {lum.fluid_ml:.1f} mL")
        self.report({"INFO"}, msg + (" (seed at the cursor)" if seed else ""))
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_build_mesh(_NeedsVolume, bpy.types.Operator):
    """Mesh the lumen wall (marching cubes) into the 'VV Colon' object, normals into the lumen"""

    bl_idname = "voxel_voyage.colon_build_mesh"
    bl_label = "Build Colon Mesh"

    def execute(self, context):
        t0 = time.perf_counter()
        try:
            with _progress(context) as progress:
                fresh = not colon_scene.has_lumen(context)
                if fresh:
                    colon_scene.lumen(context, progress=lambda f, m: progress(0.5 * f))
                obj, mesh = colon_scene.build_mesh(context, progress=lambda f, m: progress(0.5 + 0.5 * f))
                from . import colon_cells as cells_mod

                cells_mod.remove_cells(context)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"{obj.name}: {mesh.n_faces} faces, {mesh.area_mm2() / 100:.0f} cm² of wall"
                              + (" (lumen segmented first)" if fresh else "")
                              + f" in {time.perf_counter() - t0:.1f} s")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_centerline(_NeedsVolume, bpy.types.Operator):
    """Extract the centerline of each lumen segment as the 'VV Centerline' curve (world space)"""

    bl_idname = "voxel_voyage.colon_centerline"
    bl_label = "Compute Centerline"

    def execute(self, context):
        try:
            with _progress(context) as progress:
                fresh = not colon_scene.has_lumen(context)
                if fresh:
                    colon_scene.lumen(context, progress=lambda f, m: progress(0.5 * f))
                obj, cls = colon_scene.build_centerlines(context, progress=lambda f, m: progress(0.5 + 0.5 * f))
        except ERRORS as exc:
            return _fail(self, exc)
        lengths = ", ".join(f"{c.length_mm:.0f}" for c in cls)
        self.report({"INFO"}, f"{obj.name}: {len(cls)} centerline(s), {lengths} mm"
                              + (" (lumen segmented first)" if fresh else ""))
        return {"FINISHED"}


# --------------------------------------------------------------------------- fly-through
class VOXELVOYAGE_OT_colon_flythrough(_NeedsCenterline, bpy.types.Operator):
    """Key the endoscope camera along the centerline (rotation-minimising, no twist) at a speed in mm/s"""

    bl_idname = "voxel_voyage.colon_flythrough"
    bl_label = "Create Fly-through"

    direction: EnumProperty(name="Direction", items=DIRECTIONS, default="antegrade")
    speed_mm_s: FloatProperty(name="Speed", default=20.0, min=0.5, max=500.0, description="mm per second")

    def invoke(self, context, event):
        s = _settings(context)
        self.direction, self.speed_mm_s = s.direction, s.speed_mm_s
        return self.execute(context)

    def execute(self, context):
        s = _settings(context)
        s.direction, s.speed_mm_s = self.direction, self.speed_mm_s
        try:
            cam, path, frames = colon_camera.create_flythrough(context, direction=self.direction,
                                                               speed_mm_s=self.speed_mm_s)
            if colon_cells.cell_objects():
                colon_cells.key_visibility(context)
        except ERRORS as exc:
            return _fail(self, exc)
        fps = colon_camera.scene_fps(context.scene)
        self.report({"INFO"}, f"{cam.name}: {self.direction} {path.arclength_mm[-1]:.0f} mm at "
                              f"{self.speed_mm_s:g} mm/s = {len(frames)} frames ({len(frames) / fps:.1f} s at "
                              f"{fps:g} fps)")
        return {"FINISHED"}


# --------------------------------------------------------------------------- translucent wall
class VOXELVOYAGE_OT_colon_translucent(_NeedsVolume, bpy.types.Operator):
    """Digital biopsy: the CT-Colon-Translucent preset on the volume under a faint wall (or back to opaque)"""

    bl_idname = "voxel_voyage.colon_translucent"
    bl_label = "Translucent Wall"

    enable: BoolProperty(name="Translucent", default=True, description="Off: the opaque mucosa again")

    def execute(self, context):
        s = _settings(context)
        try:
            if self.enable:
                obj, plan = colon_render.apply_volume_preset(context, colon_render.TRANSLUCENT_PRESET)
                if colon_scene.mesh_object() is not None:
                    s.wall_style = "TRANSLUCENT"
                msg = (f"{colon_render.TRANSLUCENT_PRESET} on {obj.name} ({plan.shader}); "
                       "render with Cycles to see the tissue beneath the wall")
            else:
                s.wall_style = "MUCOSA"
                vol = volume_object.find_volume_object(context)
                if vol is not None:
                    vol.hide_render = True
                msg = "opaque mucosa (the volume is hidden in renders)"
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, msg)
        return {"FINISHED"}


# --------------------------------------------------------------------------- coverage
class VOXELVOYAGE_OT_colon_coverage(_NeedsMesh, bpy.types.Operator):
    """Tag the wall the fly-through sees (keyed poses, or both ways along the centerline): green seen, red not"""

    bl_idname = "voxel_voyage.colon_coverage"
    bl_label = "Show Coverage"

    which: EnumProperty(name="Show", items=COVERAGE_SHOWN, default="both")
    poses: EnumProperty(name="Poses", items=COVERAGE_POSES, default="AUTO",
                        description="Camera poses the visibility is computed from")
    recompute: BoolProperty(name="Recompute", default=True,
                            description="Compute again (off: only recolour by the chosen direction)")

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if not colon_scene.has_centerlines(context):
            cls.poll_message_set("Compute the centerline first")
            return False
        return True

    def invoke(self, context, event):
        s = _settings(context)
        self.which, self.poses = s.coverage_shown, s.coverage_poses
        return self.execute(context)

    def execute(self, context):
        s = _settings(context)
        s.coverage_shown = self.which
        t0 = time.perf_counter()
        try:
            cov = colon_scene.coverage(context) if not self.recompute else None
            if cov is None:
                with _progress(context) as progress:
                    cov = colon_scene.compute_coverage(context, poses=self.poses,
                                                       progress=lambda f, m: progress(f))
            else:
                colon_scene.show_coverage(context, self.which)
                s.wall_style = "COVERAGE"
        except ERRORS as exc:
            return _fail(self, exc)
        if s.coverage_source.startswith("keyed:"):
            d = s.coverage_source.split(":", 1)[1]
            n = cov.n_poses.get(d)
            total = cov.params.get("keyed_frames")
            of = f" ({n} of {total} keyed poses)" if n is not None and total is not None else " (keyed poses)"
            msg = f"seen from the {d} fly-through {cov.percent(d):.1f}%{of}; {len(cov.patches)} unseen region(s)"
            if cov.polyps:
                k = sum(bool(p[f"seen_{d}"]) for p in cov.polyps)
                msg += f"; polyps seen {k}/{len(cov.polyps)}"
            self.report({"INFO"}, msg + f" [{time.perf_counter() - t0:.1f} s]")
            return {"FINISHED"}
        msg = (f"seen antegrade {cov.percent('antegrade'):.1f}%, retrograde {cov.percent('retrograde'):.1f}%, "
               f"both {cov.percent('both'):.1f}%; {len(cov.patches)} unseen region(s)")
        if cov.polyps:
            n = sum(bool(p["seen_both"]) for p in cov.polyps)
            na = sum(bool(p["seen_antegrade"]) for p in cov.polyps)
            nr = sum(bool(p["seen_retrograde"]) for p in cov.polyps)
            msg += f"; polyps seen {n}/{len(cov.polyps)} (antegrade {na}, retrograde {nr})"
        self.report({"INFO"}, msg + f" [{time.perf_counter() - t0:.1f} s]")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_next_unseen(_NeedsMesh, bpy.types.Operator):
    """Point the inspection camera at the largest unseen region not yet visited"""

    bl_idname = "voxel_voyage.colon_next_unseen"
    bl_label = "Go To Next Unseen Region"

    reset: BoolProperty(name="Start Over", default=False, description="Forget the regions already visited")

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        obj = colon_scene.mesh_object()
        if colon_scene.SEEN_ATTRS["antegrade"] not in obj.data.attributes:
            cls.poll_message_set("Show Coverage first")
            return False
        if not colon_scene.has_centerlines(context):
            cls.poll_message_set("Compute the centerline first")
            return False
        return True

    def execute(self, context):
        try:
            cam, patch, index, remaining, frac = colon_camera.next_unseen(context, reset=self.reset)
            if patch is None:
                self.report({"INFO"}, "every unseen region has been visited (Start Over to go round again)")
                return {"CANCELLED"}
            colon_camera.look_through(context, cam)
            colon_aids.refresh(context)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"unseen region {index + 1}: {patch.area_mm2:.0f} mm² at {patch.arclength_mm:.0f} mm "
                              f"along segment {patch.segment}, {100 * frac:.0f}% of it in view; "
                              f"{remaining} more to visit")
        return {"FINISHED"}


# --------------------------------------------------------------------------- guided fly (modal)
class VOXELVOYAGE_OT_colon_guided_fly(_NeedsCenterline, bpy.types.Operator):
    """Fly the inspection camera yourself: the potential field guides you, the wall stops you (Esc: back to the path)"""

    bl_idname = "voxel_voyage.colon_guided_fly"
    bl_label = "Guided Fly"

    steps: IntProperty(name="Steps", default=60, min=1, max=100000,
                       description="Scripted flight (execute): number of time steps")
    dt_s: FloatProperty(name="Time Step", default=1.0 / 30.0, min=1e-3, max=0.1)
    thrust: FloatVectorProperty(name="Thrust", size=3, default=(0.0, 0.0, 1.0), min=-1.0, max=1.0,
                                description="Scripted flight: (right, up, forward) stick, -1..1")
    turn: FloatVectorProperty(name="Turn", size=2, default=(0.0, 0.0), min=-1.0, max=1.0,
                              description="Scripted flight: (yaw, pitch), -1..1")

    _timer = None
    _session = None
    _camera = None
    _last = 0.0

    def _start(self, context):
        s = _settings(context)
        ctl, state, cam = colon_camera.fly_setup(context, off_mode=s.fly_mode)
        self._camera = cam
        self._session = colon_fly.GuidedFlySession(ctl, state, off_mode=s.fly_mode,
                                                   mouse_sensitivity=s.mouse_sensitivity)
        return self._session

    def _place(self, context):
        s = _settings(context)
        colon_camera.set_pose(self._camera, self._session.state.pose(s.fov_deg),
                              scale_m_per_mm=colon_scene.scale_of(context))

    def execute(self, context):
        try:
            sess = self._start(context)
            sess.held.clear()
            d0 = float(sess.controller.field.distance_to_target_mm(sess.state.position_mm[None])[0])
            for _ in range(self.steps):
                sess.state = sess.controller.step(sess.state, dt_s=self.dt_s, thrust=tuple(self.thrust),
                                                  turn=tuple(self.turn))
            self._place(context)
            colon_aids.refresh(context)
            f = sess.controller.field
            p = sess.state.position_mm[None]
            d1, clear = float(f.distance_to_target_mm(p)[0]), float(f.clearance_mm(p)[0])
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"flew {self.steps} steps ({sess.state.mode}): {d0 - d1:+.0f} mm toward the end, "
                              f"wall {clear:.1f} mm away")
        return {"FINISHED"}

    def invoke(self, context, event):
        if context.window is None or context.area is None or context.area.type != "VIEW_3D":
            self.report({"ERROR"}, "Guided Fly runs in a 3D viewport (for scripts use it with execute and steps)")
            return {"CANCELLED"}
        try:
            self._start(context)
            colon_camera.look_through(context, self._camera)
            self._place(context)
        except ERRORS as exc:
            return _fail(self, exc)
        wm = context.window_manager
        self._timer = wm.event_timer_add(1.0 / 30.0, window=context.window)
        self._last = time.perf_counter()
        wm.modal_handler_add(self)
        context.area.header_text_set(self._session.status())
        return {"RUNNING_MODAL"}

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if context.area is not None:
            context.area.header_text_set(None)

    def modal(self, context, event):
        sess = self._session
        try:
            if event.type == "TIMER":
                now = time.perf_counter()
                sess.tick(now - self._last)
                self._last = now
                self._place(context)
                if sess.ticks % 3 == 0:
                    colon_aids.refresh(context)
                context.area.header_text_set(sess.status())
                return {"RUNNING_MODAL"}
            if event.type in ("MIDDLEMOUSE", "WHEELUPMOUSE", "WHEELDOWNMOUSE"):
                return {"PASS_THROUGH"}
            dx = event.mouse_x - event.mouse_prev_x if event.type == "MOUSEMOVE" else 0.0
            dy = event.mouse_y - event.mouse_prev_y if event.type == "MOUSEMOVE" else 0.0
            what = sess.handle(event.type, event.value, dx, dy)
        except ERRORS as exc:
            self._end(context)
            return _fail(self, exc)
        if what == "finish":
            self._end(context)
            colon_aids.refresh(context)
            self.report({"INFO"}, "guided fly ended; the inspection camera stays here")
            return {"FINISHED"}
        return {"RUNNING_MODAL"} if what == "handled" else {"PASS_THROUGH"}


# --------------------------------------------------------------------------- bookmarks
class VOXELVOYAGE_OT_colon_add_bookmark(_NeedsVolume, bpy.types.Operator):
    """Bookmark the camera's view with a label and note (kept in the .blend)"""

    bl_idname = "voxel_voyage.colon_add_bookmark"
    bl_label = "Add Bookmark"

    label: StringProperty(name="Label", default="")
    note: StringProperty(name="Note", default="")
    size_mm: FloatProperty(name="Size", default=0.0, min=0.0, description="Measured size (mm, 0: none)")

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if context.scene.camera is None:
            cls.poll_message_set("The scene needs a camera (create a fly-through)")
            return False
        return True

    def invoke(self, context, event):
        s = _settings(context)
        self.label, self.note, self.size_mm = s.bookmark_label, s.bookmark_note, s.bookmark_size_mm
        return self.execute(context)

    def execute(self, context):
        try:
            b = colon_aids.add_bookmark(context, label=self.label, note=self.note, size_mm=self.size_mm or None)
        except ERRORS as exc:
            return _fail(self, exc)
        s = _settings(context)
        s.bookmark_label = s.bookmark_note = ""
        s.bookmark_size_mm = 0.0
        where = f" at {b.arclength_mm:.0f} mm" if b.arclength_mm is not None else ""
        self.report({"INFO"}, f"bookmark '{b.label}'{where} ({len(colon_aids.notebook(context))} in the notebook)")
        return {"FINISHED"}


class _NeedsNotebook(_NeedsVolume):
    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if not _settings(context).notebook_json:
            cls.poll_message_set("No bookmarks yet")
            return False
        return True


class VOXELVOYAGE_OT_colon_goto_bookmark(_NeedsNotebook, bpy.types.Operator):
    """Put the inspection camera at a bookmark's view"""

    bl_idname = "voxel_voyage.colon_goto_bookmark"
    bl_label = "Go To Bookmark"

    bookmark_id: StringProperty(name="Bookmark", default="")

    def execute(self, context):
        try:
            cam, b = colon_aids.goto_bookmark(context, self.bookmark_id)
            colon_camera.look_through(context, cam)
            colon_aids.refresh(context)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"at bookmark '{b.label}'")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_remove_bookmark(_NeedsNotebook, bpy.types.Operator):
    """Remove a bookmark from the notebook"""

    bl_idname = "voxel_voyage.colon_remove_bookmark"
    bl_label = "Remove Bookmark"

    bookmark_id: StringProperty(name="Bookmark", default="")

    def execute(self, context):
        try:
            nb = colon_aids.notebook(context)
            b = nb.remove(self.bookmark_id)
            colon_aids.store_notebook(context, nb)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"removed '{b.label}' ({len(nb)} left)")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_export_bookmarks(_NeedsNotebook, bpy.types.Operator):
    """Export the findings notebook as JSON"""

    bl_idname = "voxel_voyage.colon_export_bookmarks"
    bl_label = "Export Bookmarks"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="bookmarks.json")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        if not self.filepath or self.filepath == "bookmarks.json":
            base = bpy.path.abspath("//") if bpy.data.filepath else os.path.expanduser("~")
            self.filepath = os.path.join(base, "bookmarks.json")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            if not path.lower().endswith(".json"):
                raise ValidationError("the notebook is written as .json", path=path)
            if os.path.isdir(path):
                raise ValidationError("is a folder; give a file name", path=path)
            nb = colon_aids.notebook(context)
            out = nb.save(path)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"{len(nb)} bookmark(s) -> {out}")
        return {"FINISHED"}


# --------------------------------------------------------------------------- aids
class VOXELVOYAGE_OT_colon_sync_slices(_NeedsVolume, bpy.types.Operator):
    """Axial, coronal and sagittal slices at the camera, updated on every frame change"""

    bl_idname = "voxel_voyage.colon_sync_slices"
    bl_label = "Synchronised Slices"

    enable: BoolProperty(name="On", default=True)

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if context.scene.camera is None:
            cls.poll_message_set("The scene needs a camera (create a fly-through)")
            return False
        return True

    def execute(self, context):
        s = _settings(context)
        try:
            s.sync_slices = self.enable
            if self.enable:
                imgs = colon_aids.update_slices(context)
        except ERRORS as exc:
            s.sync_slices = False
            return _fail(self, exc)
        if self.enable:
            self.report({"INFO"}, "slices at the camera: " + ", ".join(i.name for i in imgs.values()))
        else:
            self.report({"INFO"}, "synchronised slices off")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_overview(_NeedsCenterline, bpy.types.Operator):
    """Bird's-eye overview: the lumen from the front with the path and the camera, and an overview camera"""

    bl_idname = "voxel_voyage.colon_overview"
    bl_label = "Bird's-eye Overview"

    live: BoolProperty(name="Live", default=True, description="Redraw the camera marker on every frame change")
    look_through: BoolProperty(name="Look Through", default=False,
                               description="Make the overview camera the scene camera")

    def execute(self, context):
        s = _settings(context)
        try:
            with _progress(context) as progress:
                progress(0.1)
                img = colon_aids.update_overview(context)
                cam = colon_aids.overview_camera(context)
            s.sync_overview = self.live
            if self.look_through:
                colon_camera.look_through(context, cam)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"{img.name} ({img.size[0]}x{img.size[1]}) and {cam.name}")
        return {"FINISHED"}


class VOXELVOYAGE_OT_colon_cells(_NeedsMesh, bpy.types.Operator):
    """Cut the colon into cells with portals and key each cell's visibility from the fly-through"""

    bl_idname = "voxel_voyage.colon_cells"
    bl_label = "Cells and Portals"

    action: EnumProperty(name="Action", items=(("ADD", "Split", "One object per cell, visibility keyed"),
                                               ("REMOVE", "Remove", "Back to the whole mesh")), default="ADD")

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if colon_camera.endoscope() is None:
            cls.poll_message_set("Create the fly-through first")
            return False
        return True

    def execute(self, context):
        try:
            if self.action == "REMOVE":
                n = colon_cells.remove_cells(context)
                self.report({"INFO"}, f"removed {n} cell object(s); the whole mesh is back")
                return {"FINISHED"}
            info = colon_cells.build_cells(context)
        except ERRORS as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"{info['cells']} cells; on average {info['mean_visible']:.1f} visible per frame "
                              f"({100 * info.get('faces_visible_fraction', 1.0):.0f}% of the faces) over "
                              f"{info['frames']} frames")
        return {"FINISHED"}


CLASSES = (
    VOXELVOYAGE_OT_colon_load_phantom,
    VOXELVOYAGE_OT_colon_segment,
    VOXELVOYAGE_OT_colon_build_mesh,
    VOXELVOYAGE_OT_colon_centerline,
    VOXELVOYAGE_OT_colon_flythrough,
    VOXELVOYAGE_OT_colon_translucent,
    VOXELVOYAGE_OT_colon_coverage,
    VOXELVOYAGE_OT_colon_next_unseen,
    VOXELVOYAGE_OT_colon_guided_fly,
    VOXELVOYAGE_OT_colon_add_bookmark,
    VOXELVOYAGE_OT_colon_goto_bookmark,
    VOXELVOYAGE_OT_colon_remove_bookmark,
    VOXELVOYAGE_OT_colon_export_bookmarks,
    VOXELVOYAGE_OT_colon_sync_slices,
    VOXELVOYAGE_OT_colon_overview,
    VOXELVOYAGE_OT_colon_cells,
)


def register_extra():
    if colon_aids.on_frame_change not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(colon_aids.on_frame_change)


def unregister_extra():
    while colon_aids.on_frame_change in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.remove(colon_aids.on_frame_change)
    colon_scene.forget()
