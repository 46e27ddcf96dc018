"""Images from the numpy renderer inside Blender: previews, MIP and MinIP.

A path tracer integrates light along rays; it cannot take the maximum or
minimum of a field along a ray.  MIP and MinIP therefore come from
:func:`voxel_voyage.core.render.render` (the same camera as the Blender
camera, see :mod:`scene_setup`), as image datablocks:

* the panel's preview shows the image (``Render Preview``);
* a final render (F12, ``scripts/render.py``) shows it on an emission plane
  parented to the camera and filling its frame exactly, rendered with one
  sample, a box filter and nearest-texel lookup so every output pixel is the
  core's pixel.  We chose the plane over a compositor background because
  the compositor's API differs between Blender 4.5 and 5.0 while a textured
  plane renders identically in Cycles and EEVEE in both.

Pixels are stored scene-linear (``srgb_to_linear(value / 255)``) so that the
Standard view transform writes the core's 8-bit values back unchanged.
"""

from __future__ import annotations

import threading
import time

import bpy
import numpy as np
from mathutils import Matrix

from ..core.errors import ValidationError, VoxelVoyageError
from ..core.render import render, to_display
from . import pipeline, scene_setup, volume_object
from .shading import srgb_to_linear

CLASSES = ()

PLANE = "VV Image Plane"
PREVIEW_IMAGE = "VV Preview"
#: image property with the warnings of the core render that made it, one per line
WARNINGS_PROP = "voxel_voyage_warnings"


def linear_to_srgb(c) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


class _Cancelled(Exception):
    pass


def core_render(volume, *, camera, mode: str, tf=None, progress=None):
    """The numpy renderer's result for ``mode`` (tf used by dvr/iso; MIP/MinIP take its window)."""
    if mode not in ("mip", "minip", "xray", "dvr", "iso", "average"):
        raise ValidationError(f"the numpy renderer has no Blender preview for mode {mode!r}")
    return render(volume, camera=camera, mode=mode, tf=tf, progress=progress)


def display_pixels(result, *, window=None) -> np.ndarray:
    """8-bit display image (H, W, 3), row 0 at the top, as the core shows it."""
    u8 = to_display(result, window=window)
    if u8.ndim == 2:
        u8 = np.repeat(u8[..., None], 3, axis=2)
    return np.ascontiguousarray(u8[..., :3])


def image_from_pixels(name: str, u8: np.ndarray, *, image=None):
    """An image datablock holding ``u8`` (H, W, 3 uint8, top row first) as scene-linear floats."""
    h, w = u8.shape[:2]
    if image is not None and tuple(image.size) != (w, h):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.get(name)
        if image is not None and tuple(image.size) != (w, h):
            bpy.data.images.remove(image)
            image = None
    if image is None:
        image = bpy.data.images.new(name, width=w, height=h, alpha=True, float_buffer=True)
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = srgb_to_linear(u8.astype(np.float64) / 255.0)
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).reshape(-1))
    image.update()
    image.preview_ensure()  # here, not in the panel's draw(), which may not write to data
    image["voxel_voyage_image"] = True
    return image


def pixels_of(image) -> np.ndarray:
    """Inverse of :func:`image_from_pixels`: (H, W, 3) uint8, top row first."""
    w, h = image.size
    buf = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(buf)
    rgb = buf.reshape(h, w, 4)[::-1, :, :3]
    return (linear_to_srgb(rgb) * 255.0 + 0.5).astype(np.uint8)


def _window_for(mode, tf, level, width):
    """Display window of a scalar image: the user's, else a preset made for this mode, else automatic.

    A DVR preset's window (CT-Bone's, say) would turn a MinIP black, so a
    preset's window is used only when the preset's own mode is this one.
    """
    if mode in ("mip", "minip", "average"):
        if level is not None and width is not None:
            return (float(level), float(width))
        if tf is not None and tf.default_window is not None and tf.default_mode == mode:
            return tuple(tf.default_window)
    return None


def render_core_image(volume, *, camera, mode: str, tf=None, level=None, width=None, name: str | None = None):
    """Render with the core and store the display image as a datablock (see the module docstring)."""
    result = core_render(volume, camera=camera, mode=mode, tf=tf if mode in ("dvr", "iso") else None)
    u8 = display_pixels(result, window=_window_for(mode, tf, level, width))
    img = image_from_pixels(name or f"VV {mode.upper()}", u8)
    img["voxel_voyage_mode"] = mode
    img[WARNINGS_PROP] = "\n".join(result.warnings)
    return img


def image_warnings(img) -> list:
    """The warnings of the core render that made ``img`` (a CT preset on values that are not HU, ...)."""
    return [line for line in str(img.get(WARNINGS_PROP, "")).splitlines() if line]


# --------------------------------------------------------------------------- image plane
def _plane_mesh():
    mesh = bpy.data.meshes.get(PLANE) or bpy.data.meshes.new(PLANE)
    if len(mesh.vertices) != 4:
        mesh.clear_geometry()
        mesh.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
        uv = mesh.uv_layers.new(name="UVMap")
        for loop, co in zip(uv.data, ((0, 0), (1, 0), (1, 1), (0, 1))):
            loop.uv = co
        mesh.update()
    return mesh


def _plane_material(image):
    from . import compat

    mat = bpy.data.materials.get(PLANE) or bpy.data.materials.new(PLANE)
    nt = compat.node_tree_of(mat)
    nt.nodes.clear()
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"
    tex.extension = "EXTEND"
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 1.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(tex.outputs["Color"], em.inputs["Color"])
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    return mat


def show_image_plane(scene, camera_obj, image, *, camera, scale_m_per_mm: float):
    """Put ``image`` on a plane that fills the camera frame exactly (final renders of MIP/MinIP)."""
    mesh = _plane_mesh()
    obj = bpy.data.objects.get(PLANE)
    if obj is None:
        obj = bpy.data.objects.new(PLANE, mesh)
    if obj.name not in scene.collection.objects:
        scene.collection.objects.link(obj)
    mat = _plane_material(image)
    if not mesh.materials:
        mesh.materials.append(mat)
    else:
        mesh.materials[0] = mat
    cam = camera_obj.data
    w, h = image.size
    dist = max(cam.clip_start * 10.0, 1e-3 * scale_m_per_mm * 10.0)
    if cam.type == "ORTHO":
        half_w = cam.ortho_scale / 2.0
    else:
        half_h = dist * np.tan(cam.angle_y / 2.0)
        half_w = half_h * w / h
    half_h = half_w * h / w
    obj.parent = None
    obj.matrix_world = camera_obj.matrix_world @ Matrix.Translation((0.0, 0.0, -dist)) @ Matrix.Diagonal(
        (half_w, half_h, 1.0, 1.0))
    obj.visible_shadow = False
    obj["voxel_voyage_image_plane"] = True
    return obj


def remove_image_plane() -> None:
    obj = bpy.data.objects.get(PLANE)
    if obj is not None:
        bpy.data.objects.remove(obj)


# --------------------------------------------------------------------------- previews (panel)
class PreviewJob:
    """A core render in a worker thread: cancellable, with a progress fraction."""

    def __init__(self, *, obj, mode, preset, view, size, level=None, width=None):
        if obj is None:
            raise ValidationError("no Voxel Voyage volume in the scene; import a study first")
        self.volume = volume_object.volume_of(obj)
        self.tf = pipeline.transfer_function(preset, level=level, width=width)
        self.mode = mode
        self.level, self.width = level, width
        self.camera = scene_setup.named_camera(self.volume, view=view, size=size)
        self.fraction = 0.0
        self.cancelled = False
        self.error = None
        self.result = None
        self.seconds = 0.0
        self._stop = threading.Event()

    def cancel(self):
        self._stop.set()

    def _progress(self, fraction, _message):
        self.fraction = float(fraction)
        if self._stop.is_set():
            raise _Cancelled()

    def run(self):
        t0 = time.perf_counter()
        try:
            self.result = core_render(self.volume, camera=self.camera, mode=self.mode,
                                      tf=self.tf if self.mode in ("dvr", "iso") else None, progress=self._progress)
        except _Cancelled:
            self.cancelled = True
        except VoxelVoyageError as exc:
            self.error = exc
        except (MemoryError, ValueError, RuntimeError) as exc:  # reported by the operator, never a traceback
            self.error = exc
        self.seconds = time.perf_counter() - t0

    def finish(self, context):
        u8 = display_pixels(self.result, window=_window_for(self.mode, self.tf, self.level, self.width))
        img = image_from_pixels(PREVIEW_IMAGE, u8)
        img["voxel_voyage_mode"] = self.mode
        img[WARNINGS_PROP] = "\n".join(self.result.warnings)  # the operator reports them
        return img


def preview_for(context, *, obj, mode, preset, view, size, level=None, width=None):
    """Synchronous preview (background mode, scripts, tests): the ``VV Preview`` image."""
    job = PreviewJob(obj=obj, mode=mode, preset=preset, view=view, size=size, level=level, width=width)
    job.run()
    if job.error is not None:
        raise job.error
    return job.finish(context)
