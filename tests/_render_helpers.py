"""Small volumes, transfer tables and analytic helpers for the renderer tests."""

from __future__ import annotations

import numpy as np
import pytest

from voxel_voyage.core.render import Camera, make_classifier, parallel, shearwarp
from voxel_voyage.core.volume import Volume

#: tests that fork worker processes
needs_fork = pytest.mark.skipif(not parallel.fork_available(), reason="forked workers need Linux (os.fork)")


@pytest.fixture()
def empty_view_cache():
    """No cached views before the test, and none left after it."""
    shearwarp.clear_view_cache()
    yield
    shearwarp.clear_view_cache()


def blob_volume(n=(32, 32, 28), spacing=(1.0, 1.2, 1.5), *, dtype=np.int16, peak=500.0, sigma_mm=9.0,
                direction=None, origin=None) -> Volume:
    """A smooth Gaussian blob from -1000 HU (air) up to ``peak`` HU, centred in the grid."""
    i, j, k = np.meshgrid(*[np.arange(s, dtype=np.float64) for s in n], indexing="ij")
    c = [(s - 1) / 2.0 for s in n]
    r2 = ((i - c[0]) * spacing[0]) ** 2 + ((j - c[1]) * spacing[1]) ** 2 + ((k - c[2]) * spacing[2]) ** 2
    vox = (peak + 1000.0) * np.exp(-r2 / sigma_mm ** 2) - 1000.0
    vox = vox.astype(dtype) if np.dtype(dtype).kind == "f" else np.round(vox).astype(dtype)
    kw = {}
    if direction is not None:
        kw["direction"] = direction
    if origin is not None:
        kw["origin_mm"] = origin
    return Volume(vox, spacing_mm=spacing, modality="CT", **kw)


def centre_mm(vol: Volume) -> np.ndarray:
    return vol.index_to_patient((np.asarray(vol.shape) - 1) / 2.0)


def ortho_camera(vol: Volume, *, toward=(0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0), width_mm=None, size=(48, 48),
                 distance=500.0) -> Camera:
    """Orthographic camera looking along ``toward`` (LPS) at the volume centre."""
    c = centre_mm(vol)
    toward = np.asarray(toward, float) / np.linalg.norm(toward)
    if width_mm is None:
        width_mm = float(np.max(vol.extent_mm)) * 1.8
    return Camera(position_mm=tuple(c - distance * toward), look_at_mm=tuple(c), up=tuple(up),
                  projection="orthographic", width_mm=width_mm, image_size=size)


def constant_classifier(alpha_per_mm: float, rgb=(1.0, 0.5, 0.25), *, hu_min=-1024.0, hu_max=3071.0, size=4096,
                        shading=None):
    n = size
    return make_classifier(rgb=np.tile(np.asarray(rgb, np.float32), (n, 1)),
                           alpha_per_mm=np.full(n, alpha_per_mm, np.float32), hu_min=hu_min, hu_max=hu_max,
                           shading=shading or {"enabled": False})


def ramp_classifier(lo: float, hi: float, top_alpha: float, *, hu_min=-1024.0, hu_max=3071.0, size=4096,
                    shading=None, step_edge=False):
    """Opacity 0 below lo, rising linearly to top_alpha at hi (or jumping there when step_edge)."""
    v = np.linspace(hu_min, hu_max, size)
    if step_edge:
        a = np.where(v >= lo, top_alpha, 0.0)
    else:
        a = np.clip((v - lo) / (hi - lo), 0.0, 1.0) * top_alpha
    t = np.clip((v - hu_min) / (hu_max - hu_min), 0, 1)
    rgb = np.stack([0.3 + 0.7 * t, 0.8 - 0.5 * t, 0.2 + 0.3 * t], axis=1)
    return make_classifier(rgb=rgb.astype(np.float32), alpha_per_mm=a.astype(np.float32), hu_min=hu_min,
                           hu_max=hu_max, shading=shading or {"enabled": False})


def path_lengths_mm(vol: Volume, cam: Camera) -> np.ndarray:
    """Length of every pixel ray inside the voxel-edge box (H, W), by exact ray-box clipping."""
    from voxel_voyage.core.render.geometry import clip_region, ray_intervals

    o, d = cam.pixel_rays()
    a = vol.affine
    minv = np.linalg.inv(a[:3, :3])
    ti, to = ray_intervals((o - a[:3, 3]) @ minv.T, d @ minv.T, clip_region(vol), t_min=0.0)
    return np.maximum(to - ti, 0.0)
