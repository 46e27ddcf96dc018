"""One call that turns a volume object, a preset and a mode into a renderable scene.

Operators, ``scripts/render.py`` and ``voxelvoyage blender-render`` all use
:func:`apply_mode`, so the panel, headless renders and tests build the same
nodes and settings.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..core.errors import ValidationError
from ..core.render.api import value_warnings
from ..core.render.modes import MU_WATER_PER_MM
from ..core.transfer import TransferFunction1D, load_preset
from ..core.vdb import GRID_GRADIENT
from . import scene_setup, shading, volume_object

CLASSES = ()

CLIP_BOX = "VV Clip Box"


def _remove_object(name: str) -> None:
    obj = bpy.data.objects.get(name)
    if obj is None:
        return
    kind, data = obj.type, obj.data
    bpy.data.objects.remove(obj)
    store = {"MESH": bpy.data.meshes, "LIGHT": bpy.data.lights, "CAMERA": bpy.data.cameras}.get(kind)
    if store is not None and data is not None and data.users == 0:
        store.remove(data)


def transfer_function(preset: str | TransferFunction1D, *, level: float | None = None,
                      width: float | None = None) -> TransferFunction1D:
    """A preset by name (or as is), remapped onto a window when both level and width are given."""
    tf = preset if isinstance(preset, TransferFunction1D) else load_preset(preset)
    if level is not None and width is not None:
        tf = tf.remap_window(level, width)
    return tf


def clipping_value(tf: TransferFunction1D, *, density_map, mode: str) -> float:
    """Blender's volume ``clipping``: stored densities below it count as empty space and are skipped.

    Below the lowest value with non-zero opacity nothing is visible, so the
    renderers need not march through it (lungs and fat under CT-Bone, air
    under every preset).  X-ray sees every value above air.
    """
    default = 0.001
    if mode == "xray":
        return default
    rng = tf.value_range_nonzero()
    if rng is None or not np.isfinite(rng[0]):
        return default
    return float(max(default, float(density_map.to_stored(rng[0])) - 1e-4))


def xray_reference_depth(volume, camera) -> float:
    """A line integral of attenuation that should show as white: the 99.5th percentile of a quick sum projection.

    Sums ``mu`` (per mm) along the volume axis closest to the viewing direction
    on a 4x coarser grid; the exposure then maps that optical depth to white.
    """
    d = np.abs(volume.direction.T @ np.asarray(camera.forward))
    axis = int(np.argmax(d))
    step = 4
    vox = np.asarray(volume.voxels[::step, ::step, ::step], dtype=np.float32)
    mu = np.maximum(MU_WATER_PER_MM * (1.0 + vox / 1000.0), 0.0)
    depth = mu.sum(axis=axis) * volume.spacing_mm[axis] * step
    return float(max(np.percentile(depth, 99.5), 1e-3))


def apply_mode(context, obj, *, preset: str | TransferFunction1D = "CT-Bone", mode: str | None = None,
               engine: str = "cycles", quality: str = "standard", samples: int | None = None,
               view: str = "anterior", size=96, lighting: bool | None = None, level: float | None = None,
               width: float | None = None, iso_hu: float | None = None, perspective: bool = False,
               azimuth_deg=None, elevation_deg=None, zoom: float = 1.0, use_clip: bool = True) -> dict:
    """Build materials, camera, lights and render settings for ``mode`` on the volume object ``obj``.

    Returns a dict of what was built (``plan``, ``settings``, ``material``...).
    """
    rec = volume_object.record_of(obj)
    if rec is None:
        raise ValidationError(f"{getattr(obj, 'name', obj)!r} is not a Voxel Voyage volume; import a study first")
    scene = context.scene
    tf = transfer_function(preset, level=level, width=width)
    mode = mode or tf.default_mode
    if mode == "average":
        raise ValidationError("the average-intensity mode is only in the numpy renderer (voxelvoyage render)")
    plan = shading.plan_for(mode, tf=tf, lighting=lighting, quality=quality)
    volume = volume_object.volume_of(obj)
    scale = float(rec["scale_m_per_mm"])
    cam = scene_setup.named_camera(volume, view=view, size=size, perspective=perspective,
                                   azimuth_deg=azimuth_deg, elevation_deg=elevation_deg, zoom=zoom)
    cam_obj = scene_setup.apply_camera(scene, cam, volume=volume, scale_m_per_mm=scale)
    scene_setup.set_black_world(scene)
    scene.render.dither_intensity = 0.0
    dmap = volume_object.density_map_of(rec)
    clip = bpy.data.objects.get(CLIP_BOX) if use_clip else None
    built = {"plan": plan, "tf": tf, "camera": cam, "camera_object": cam_obj,
             "warnings": value_warnings(volume, tf=None if mode in ("mip", "minip") else tf, mode=mode,
                                        vmin=float(rec["value_min"]), vmax=float(rec["value_max"]))}

    from . import previews

    if plan.uses_volume_shader:
        old = obj.data.materials[0] if len(obj.data.materials) else None
        mat = shading.build_volume_material(tf, plan=plan, density_map=dmap, value_min=rec["value_min"],
                                            value_max=rec["value_max"],
                                            has_gradient_grid=GRID_GRADIENT in rec.get("grids", []),
                                            clip_object=clip, material=old)
        if old is None:
            obj.data.materials.append(mat)
        obj.hide_render = False
        obj.hide_viewport = False
        obj.data.render.clipping = clipping_value(tf, density_map=dmap, mode=mode)
        built["clipping"] = obj.data.render.clipping
        _remove_object(shading.ISO_OBJECT)
        previews.remove_image_plane()
        built["material"] = mat
    elif plan.shader == "surface":
        iso = float(iso_hu) if iso_hu is not None else shading.iso_value(tf)
        built["iso_object"] = _iso_surface(context, obj, tf, iso_hu=iso, density_map=dmap)
        built["iso_hu"] = iso
        obj.hide_render = True
        previews.remove_image_plane()
    else:  # mip / minip from the numpy renderer
        img = previews.render_core_image(volume, camera=cam, mode=mode, tf=tf, level=level, width=width)
        built["image"] = img
        built["image_plane"] = previews.show_image_plane(scene, cam_obj, img, camera=cam, scale_m_per_mm=scale)
        obj.hide_render = True
        _remove_object(shading.ISO_OBJECT)
    scene_setup.set_key_light(scene, needed=plan.needs_lights, camera_obj=cam_obj)
    built["settings"] = scene_setup.configure_render(scene, plan=plan, engine=engine, quality=quality,
                                                     samples=samples, volume_obj=obj)
    if mode == "xray":
        ref = xray_reference_depth(volume, cam)
        built["settings"]["exposure"] = scene_setup.set_exposure_for_xray(scene, optical_depth_ref=ref)
        built["settings"]["xray_reference_depth"] = ref
    settings = scene.voxel_voyage if hasattr(scene, "voxel_voyage") else None
    if settings is not None:
        settings.render_mode = mode
    return built


def _iso_surface(context, volume_obj, tf, *, iso_hu: float, density_map):
    """A mesh object whose Volume to Mesh modifier extracts the iso surface from the volume object."""
    obj = bpy.data.objects.get(shading.ISO_OBJECT)
    if obj is None:
        mesh = bpy.data.meshes.new(shading.ISO_OBJECT)
        obj = bpy.data.objects.new(shading.ISO_OBJECT, mesh)
        context.scene.collection.objects.link(obj)
    mod = obj.modifiers.get("VV Volume to Mesh") or obj.modifiers.new("VV Volume to Mesh", "VOLUME_TO_MESH")
    mod.object = volume_obj
    mod.grid_name = "density"
    mod.threshold = float(density_map.to_stored(iso_hu))
    mod.resolution_mode = "GRID"
    mod.use_smooth_shade = True
    mat = shading.build_iso_material(tf, iso_hu=iso_hu, material=obj.data.materials[0] if obj.data.materials else None)
    if not obj.data.materials:
        obj.data.materials.append(mat)
    obj["voxel_voyage_iso_hu"] = float(iso_hu)
    return obj


def fit_clip_box(context, volume_obj, *, fraction: float = 1.0):
    """Create (or refit) the clip-box empty around the whole scan, scaled by ``fraction``.

    The empty's unit cube (display size 1, so it spans -1..1 in its own
    space) is the kept region; the volume material's Texture Coordinate node
    reads positions in the empty's space.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValidationError(f"clip box size must be in (0, 1], got {fraction}")
    rec = volume_object.record_of(volume_obj)
    if rec is None:
        raise ValidationError("the clip box needs a Voxel Voyage volume")
    box = bpy.data.objects.get(CLIP_BOX)
    if box is None:
        box = bpy.data.objects.new(CLIP_BOX, None)
        box.empty_display_type = "CUBE"
        box.empty_display_size = 1.0
        context.scene.collection.objects.link(box)
    vol = volume_object.volume_of(volume_obj)
    n = np.asarray(vol.shape, dtype=np.float64)
    centre_ijk = (n - 1.0) / 2.0
    from ..core.vdb import object_matrix

    scale = float(rec["scale_m_per_mm"])
    local = np.eye(4)
    local[:3, :3] = np.diag(vol.extent_mm / 2.0 * fraction)  # half extents in mm along i, j, k
    local[:3, 3] = centre_ijk * np.asarray(vol.spacing_mm)
    from mathutils import Matrix

    box.matrix_world = Matrix((object_matrix(vol, scale_m_per_mm=scale) @ local).tolist())
    box.hide_render = True
    box["voxel_voyage_clip_box"] = True
    return box
