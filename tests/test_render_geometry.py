"""Cameras, view orientation, ray-box clipping, clip boxes and planes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _render_helpers import blob_volume, ortho_camera, path_lengths_mm
from voxel_voyage.core.errors import GeometryError, ValidationError
from voxel_voyage.core.render import Camera, render, view_camera
from voxel_voyage.core.render.geometry import clip_region, ray_intervals
from voxel_voyage.core.volume import Volume


def _marker_volume(where):
    """Air with one bright voxel: 'right' (low x), 'superior' (high z) or 'anterior' (low y)."""
    vox = np.full((21, 23, 19), -1000, np.int16)
    ijk = {"right": (2, 11, 9), "superior": (10, 11, 17), "anterior": (10, 1, 9)}[where]
    vox[ijk] = 1000
    return Volume(vox, spacing_mm=(1.0, 1.0, 1.0), origin_mm=(-10.0, -11.0, -9.0), modality="CT")


def _peak(vol, view, engine):
    cam = view_camera(vol, view=view, size=64)
    img = render(vol, camera=cam, mode="mip", engine=engine, step_mm=0.5).image
    return np.unravel_index(np.argmax(img), img.shape)


@pytest.mark.parametrize("engine", ["shearwarp", "raycast"])
def test_standard_views_follow_radiological_orientation(engine):
    half = 32
    right, sup, ant = (_marker_volume(w) for w in ("right", "superior", "anterior"))
    # AP: patient's right on the image left, head up
    assert _peak(right, "ap", engine)[1] < half
    assert _peak(sup, "ap", engine)[0] < half
    # PA: the patient's right is on the image right, head up
    assert _peak(right, "pa", engine)[1] > half
    assert _peak(sup, "pa", engine)[0] < half
    # lateral (from the patient's left): anterior on the image left, head up
    assert _peak(ant, "lateral", engine)[1] < half
    assert _peak(sup, "lateral", engine)[0] < half
    # axial (from the feet): anterior up, the patient's right on the image left
    assert _peak(ant, "axial", engine)[0] < half
    assert _peak(right, "axial", engine)[1] < half


def test_project_inverts_rays_orthographic_and_perspective():
    vol = blob_volume()
    for cam in (view_camera(vol, view=None, azimuth_deg=25, elevation_deg=-15, size=(40, 30)),
                view_camera(vol, view="lateral", perspective=True, fov_deg=35, size=(30, 40))):
        x = np.array([0.5, 12.25, 29.5])
        y = np.array([3.5, 20.0, 29.5])
        o, d = cam.rays(x, y)
        pts = o + 123.0 * d
        px, py, depth = cam.project(pts)
        np.testing.assert_allclose(px, x, atol=1e-9)
        np.testing.assert_allclose(py, y, atol=1e-9)
        assert np.all(depth > 0)
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)


def test_view_camera_frames_the_whole_volume():
    vol = blob_volume(n=(20, 30, 12), spacing=(0.7, 0.7, 2.5))
    for kw in (dict(view="ap"), dict(view="axial"), dict(view=None, azimuth_deg=40, elevation_deg=30),
               dict(view="lateral", perspective=True, fov_deg=25)):
        cam = view_camera(vol, size=(50, 40), **kw)
        x, y, depth = cam.project(vol.corners_patient())
        assert np.all((x >= 0) & (x <= 50) & (y >= 0) & (y <= 40)), kw
        assert np.all(depth > 0)


def test_camera_validation():
    with pytest.raises(GeometryError):
        Camera(position_mm=(0, 0, 0), look_at_mm=(0, 0, 0), width_mm=10)
    with pytest.raises(GeometryError):
        Camera(position_mm=(0, -10, 0), look_at_mm=(0, 0, 0), up=(0, 1, 0), width_mm=10)
    with pytest.raises(ValidationError):
        Camera(position_mm=(0, -10, 0), look_at_mm=(0, 0, 0), projection="fisheye", width_mm=10)
    with pytest.raises(ValidationError):
        Camera(position_mm=(0, -10, 0), look_at_mm=(0, 0, 0), projection="perspective", fov_deg=180)
    with pytest.raises(ValidationError):
        Camera(position_mm=(0, -10, 0), look_at_mm=(0, 0, 0), width_mm=-1)
    with pytest.raises(ValidationError):
        view_camera(blob_volume(), view="sideways")


@settings(max_examples=40, deadline=None)
@given(o=st.lists(st.floats(-30, 60), min_size=3, max_size=3),
       d=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_ray_box_intervals_match_brute_force(o, d):
    d = np.asarray(d, float)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.3, -0.2, 0.9])
    d /= np.linalg.norm(d)
    vol = Volume(np.zeros((10, 12, 8), np.int16), spacing_mm=(1.0, 1.0, 1.0))
    region = clip_region(vol)
    ti, to = ray_intervals(np.asarray(o)[None], d[None], region, t_min=-np.inf)
    t = np.linspace(-200, 200, 40001)
    p = np.asarray(o)[None, :] + t[:, None] * d[None, :]
    inside = region.contains(p)
    if inside.any():
        assert ti[0] == pytest.approx(t[inside].min(), abs=0.02)
        assert to[0] == pytest.approx(t[inside].max(), abs=0.02)
    else:
        assert to[0] <= ti[0] + 0.02


def test_clip_planes_and_box_cut_the_rays():
    vol = Volume(np.full((20, 20, 20), 0, np.int16), spacing_mm=(1.0, 1.0, 1.0), origin_mm=(-9.5, -9.5, -9.5),
                 modality="CT")
    cam = ortho_camera(vol, toward=(0, 1, 0), width_mm=30, size=(30, 30))
    full = render(vol, camera=cam, mode="xray", engine="raycast", step_mm=0.25).image
    # keep y >= 0 (posterior half): every path halves
    half = render(vol, camera=cam, mode="xray", engine="raycast", step_mm=0.25,
                  clip_planes=[((0, 0, 0), (0, 1, 0))]).image
    cov = full > 0
    np.testing.assert_allclose(half[cov], full[cov] / 2, rtol=1e-3)
    for eng in ("shearwarp", "raycast"):
        boxed = render(vol, camera=cam, mode="xray", engine=eng, step_mm=0.25,
                       clip_box_mm=((-5, -5, -5), (5, 5, 5))).image
        mu = 0.0193
        assert boxed.max() == pytest.approx(mu * 10.0, rel=0.03)
        # nothing outside the clip box's footprint
        x, y, _ = cam.project(np.array([[-5.6, 0, 0], [5.6, 0, 0]]))
        cols = np.arange(30) + 0.5
        outside = (cols < x.min()) | (cols > x.max())
        assert np.all(boxed[:, outside] == 0)
    sw = render(vol, camera=cam, mode="xray", engine="shearwarp", step_mm=0.25,
                clip_planes=[((0, 0, 0), (0, 1, 0))]).image
    np.testing.assert_allclose(sw[cov], half[cov], rtol=0.03)


def test_oblique_volume_axes_and_anisotropic_spacing_give_the_same_image_as_resampled_geometry():
    """A volume stored with rotated axes renders like the same object stored axis-aligned."""
    th = np.deg2rad(30)
    rot = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1.0]])
    a = blob_volume(n=(30, 30, 24), spacing=(1.0, 1.0, 1.25), dtype=np.float32)
    c = a.index_to_patient((np.asarray(a.shape) - 1) / 2.0)
    origin_b = c - rot @ (((np.asarray(a.shape) - 1) / 2.0) * np.asarray(a.spacing_mm))
    b = Volume(a.voxels, spacing_mm=a.spacing_mm, direction=rot, origin_mm=origin_b, modality="CT")
    cam = ortho_camera(a, toward=(0.2, 1.0, -0.1), width_mm=60, size=(40, 40))
    for mode in ("xray", "mip"):
        ia = render(a, camera=cam, mode=mode, engine="raycast", step_mm=0.5).image
        ib = render(b, camera=cam, mode=mode, engine="raycast", step_mm=0.5).image
        scale = np.abs(ia).max()
        # the blob is (nearly) rotation invariant about its centre in the x-y plane
        assert np.sqrt(np.mean((ia - ib) ** 2)) / scale < 0.02
        sw = render(b, camera=cam, mode=mode, engine="shearwarp", step_mm=0.5).image
        assert np.sqrt(np.mean((sw - ib) ** 2)) / scale < 0.02


def test_path_length_helper_is_exact_for_axis_aligned_rays():
    vol = Volume(np.zeros((10, 7, 5), np.int16), spacing_mm=(1.0, 2.0, 3.0), modality="CT")
    cam = ortho_camera(vol, toward=(0, 1, 0), width_mm=14, size=(10, 10))
    lengths = path_lengths_mm(vol, cam)
    assert lengths.max() == pytest.approx(14.0)


@settings(max_examples=40, deadline=None)
@given(st.integers(3, 12), st.integers(3, 12), st.integers(0, 2**31 - 1))
def test_the_final_warp_of_rgba_equals_four_scalar_warps(na, nb, seed):
    """The 16-byte-row lookup of RGBA images gives what four scalar lookups give, fill outside included."""
    from voxel_voyage.core.render.shearwarp import _Warp

    rng = np.random.default_rng(seed)
    a = rng.uniform(-2.5, na + 1.5, size=(5, 7))  # some positions outside the grid
    b = rng.uniform(-2.5, nb + 1.5, size=(5, 7))
    warp = _Warp(na, nb, a, b)
    img = rng.random((na, nb, 4)).astype(np.float32)
    got = warp(img, np.float32(0.25))
    want = np.stack([warp(np.ascontiguousarray(img[..., c]), np.float32(0.25)) for c in range(4)], axis=-1)
    np.testing.assert_array_equal(got, want)
    inside = (a >= -1) & (a <= na) & (b >= -1) & (b <= nb)
    assert np.all(got[~inside] == np.float32(0.25))


def _bilinear_reference(img, a, b, fill):
    """Bilinear lookup, pixel by pixel in float64, of ``img`` padded by one pixel of ``fill``."""
    na, nb = img.shape[:2]
    pad = np.full((na + 2, nb + 2) + img.shape[2:], fill, np.float64)
    pad[1:-1, 1:-1] = img
    out = np.full(a.shape + img.shape[2:], fill, np.float64)
    for idx in np.ndindex(a.shape):
        x, y = a[idx], b[idx]
        if not (-1 <= x <= na and -1 <= y <= nb):  # NaN fails both tests
            continue
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        i0, j0 = x0 + 1, y0 + 1
        i1, j1 = min(i0 + 1, na + 1), min(j0 + 1, nb + 1)
        out[idx] = ((1 - fx) * ((1 - fy) * pad[i0, j0] + fy * pad[i0, j1])
                    + fx * ((1 - fy) * pad[i1, j0] + fy * pad[i1, j1]))
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.sampled_from([0.0, -1024.0, 3.5]), st.integers(0, 2**31 - 1))
def test_the_final_warp_is_a_bilinear_lookup_with_fill_beyond_the_edge(na, nb, fill, seed):
    """The warp's sparse product against a pixel-by-pixel float64 lookup: positions inside, within one
    pixel of the edge (half fill), outside and NaN, scalar and RGBA images, zero and other fills."""
    from voxel_voyage.core.render.shearwarp import _Warp

    rng = np.random.default_rng(seed)
    a = rng.uniform(-2.0, na + 1.0, size=(6, 5))
    b = rng.uniform(-2.0, nb + 1.0, size=(6, 5))
    a[0, 0], b[0, 0] = np.nan, 1.0
    a[1, 1], b[1, 1] = float(na), float(nb)  # the last position inside: all fill
    a[2, 2], b[2, 2] = -1.0, 0.0
    a[3, 3], b[3, 3] = float(na - 1), float(nb - 1)  # exactly the last pixel
    warp = _Warp(na, nb, a, b)
    for img in (rng.uniform(-1000, 2000, (na, nb)).astype(np.float32), rng.random((na, nb, 4)).astype(np.float32)):
        got = warp(img, np.float32(fill))
        want = _bilinear_reference(img, a, b, fill)
        assert got.dtype == np.float32 and got.shape == want.shape
        scale = max(1.0, float(np.abs(img).max()), abs(fill))
        np.testing.assert_allclose(got, want, rtol=0, atol=4e-7 * scale)
        assert np.all(got[0, 0] == np.float32(fill))  # NaN position
        np.testing.assert_array_equal(got[3, 3], img[na - 1, nb - 1])
    # a constant image equal to the fill stays the fill (to a float32 rounding of the weights' sum)
    const = np.full((na, nb), fill, np.float32)
    np.testing.assert_allclose(warp(const, np.float32(fill)), np.full(a.shape, fill, np.float32), rtol=3e-7)
