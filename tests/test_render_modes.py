"""Render modes against analytic answers (both engines)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _render_helpers import (blob_volume, constant_classifier, ortho_camera, path_lengths_mm, ramp_classifier)
from voxel_voyage.core.render import Camera, render, view_camera
from voxel_voyage.core.render.modes import MU_WATER_PER_MM, SampleContext
from voxel_voyage.core.volume import Volume

ENGINES = ["shearwarp", "raycast"]


def _constant(n=(12, 10, 8), value=200, spacing=(1.0, 1.5, 2.0), **kw):
    return Volume(np.full(n, value, np.int16), spacing_mm=spacing, modality="CT", **kw)


# ----------------------------------------------------------------------------- X-ray
@pytest.mark.parametrize("engine", ENGINES)
def test_constant_cube_xray_is_path_length_times_mu(engine):
    vol = _constant(value=200)
    mu = MU_WATER_PER_MM * (1 + 200 / 1000)
    # axis-aligned: every ray crosses the full 15 mm along y; exact
    cam = ortho_camera(vol, toward=(0, 1, 0), width_mm=30, size=(32, 32))
    res = render(vol, camera=cam, mode="xray", engine=engine, step_mm=0.7)
    lengths = path_lengths_mm(vol, cam)
    inside = lengths > 0
    # warped silhouettes blend with the outside; compare where the pixel footprint is fully inside
    full = res.extras["coverage"] > 0.999
    np.testing.assert_allclose(res.image[full], (mu * lengths)[full], rtol=1e-5)
    from scipy import ndimage

    far_outside = ~ndimage.binary_dilation(inside, iterations=1)
    assert np.all(res.image[far_outside] < 1e-6)
    np.testing.assert_allclose(res.extras["transmission"], np.exp(-res.image), rtol=1e-5)
    # oblique: ray caster exact, slice order within one step of mu
    cam = ortho_camera(vol, toward=(0.5, 1.0, -0.3), width_mm=30, size=(32, 32))
    res = render(vol, camera=cam, mode="xray", engine=engine, step_mm=0.5)
    lengths = path_lengths_mm(vol, cam)
    full = (res.extras["coverage"] > 0.999) & (lengths > 2.0)
    err = np.abs(res.image[full] - (mu * lengths)[full])
    if engine == "raycast":
        assert err.max() <= 1e-5 * mu * lengths[full].max()
    else:
        # sample planes start on whole cells: up to half a step short or long at each end, plus the
        # warp's interpolation across the kinks of the path-length function
        assert err.mean() <= mu * 0.5 and err.max() <= 3 * mu * 0.5


# ----------------------------------------------------------------------------- MIP / MinIP / average
@pytest.mark.parametrize("engine", ENGINES)
def test_axis_aligned_mip_equals_np_max(engine):
    rng = np.random.default_rng(3)
    vox = rng.integers(-1000, 2000, size=(16, 12, 10)).astype(np.int16)
    vol = Volume(vox, spacing_mm=(1.0, 1.0, 1.0), origin_mm=(-7.5, -5.5, -4.5), modality="CT")
    # pixel centres on voxel centres: 16 x 10 pixels of 1 mm looking along +y
    cam = Camera(position_mm=(0, -100, 0), look_at_mm=(0, 0, 0), up=(0, 0, 1), width_mm=16, image_size=(16, 10))
    for mode, fn in (("mip", np.max), ("minip", np.min)):
        res = render(vol, camera=cam, mode=mode, engine=engine, step_mm=1.0)
        expect = fn(vox, axis=1).T[::-1, :]  # rows: superior first; cols: patient right first
        np.testing.assert_allclose(res.image, expect, atol=1e-3)
    res = render(vol, camera=cam, mode="average", engine=engine, step_mm=1.0)
    np.testing.assert_allclose(res.image, vox.mean(axis=1).T[::-1, :], rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("kind", ["ortho", "oblique", "perspective"])
def test_single_bright_voxel_shows_at_its_projected_pixel(engine, kind):
    vox = np.full((20, 22, 18), -1000, np.int16)
    ijk = (13, 8, 5)
    vox[ijk] = 3000
    vol = Volume(vox, spacing_mm=(0.8, 1.0, 1.3), modality="CT")
    if kind == "ortho":
        cam = view_camera(vol, view="ap", size=48)
    elif kind == "oblique":
        cam = view_camera(vol, view=None, azimuth_deg=37, elevation_deg=21, size=48)
    else:
        cam = view_camera(vol, view=None, azimuth_deg=-25, elevation_deg=10, perspective=True, fov_deg=40, size=48)
    res = render(vol, camera=cam, mode="mip", engine=engine, step_mm=0.25)
    x, y, _ = cam.project(vol.index_to_patient(np.asarray(ijk, float)))
    r, c = np.unravel_index(np.argmax(res.image), res.image.shape)
    assert abs((c + 0.5) - float(x)) <= 1.0 and abs((r + 0.5) - float(y)) <= 1.0


# ----------------------------------------------------------------------------- compositing
@pytest.mark.parametrize("engine", ENGINES)
def test_homogeneous_slab_composites_to_one_minus_exp_tau_l(engine):
    vol = _constant(n=(10, 9, 8), value=0, spacing=(1.0, 1.25, 1.0))
    alpha = 0.08
    tau = -np.log(1 - alpha)
    cls = constant_classifier(alpha, rgb=(1.0, 0.5, 0.25))
    cam = ortho_camera(vol, toward=(0, 1, 0), width_mm=20, size=(24, 24))
    for step in (0.3, 1.0):
        res = render(vol, camera=cam, mode="dvr", tf=cls, engine=engine, step_mm=step, early_termination=None)
        L = path_lengths_mm(vol, cam)
        # interior pixels (the final warp blends the outermost pixel row with the background)
        core = (res.extras["coverage"] > 0.999) & (L > 0)
        a_expect = 1 - np.exp(-tau * L)
        np.testing.assert_allclose(res.image[..., 3][core], a_expect[core], rtol=1e-4)
        np.testing.assert_allclose(res.image[..., 1][core], 0.5 * a_expect[core], rtol=1e-4)
        assert core.sum() > 0.5 * (L > 0).sum()
    # oblique rays: exact in the ray caster, within one step's optical depth in slice order
    cam = ortho_camera(vol, toward=(0.4, 1.0, 0.3), width_mm=20, size=(24, 24))
    res = render(vol, camera=cam, mode="dvr", tf=cls, engine=engine, step_mm=0.25, early_termination=None)
    L = path_lengths_mm(vol, cam)
    a_expect = 1 - np.exp(-tau * L)
    sel = (res.extras["coverage"] > 0.999) & (L > 1.0)
    err = np.abs(res.image[..., 3][sel] - a_expect[sel])
    if engine == "raycast":
        assert err.max() < 1e-4
    else:
        assert err.mean() < tau * 0.25 and err.max() < 3 * tau * 0.25


def _smooth_field_and_tf():
    """Values linear along y (the rays) plus smooth in-plane terms; a smooth bump transfer function."""
    from voxel_voyage.core.render import make_classifier

    n = (10, 40, 8)
    i, j, k = np.meshgrid(*[np.arange(s, dtype=np.float64) for s in n], indexing="ij")
    vox = (-1000 + 50 * j + 80 * np.sin(i / 2.0) + 60 * np.cos(k / 2.0)).astype(np.float32)
    vol = Volume(vox, spacing_mm=(1.0, 1.0, 1.0), modality="CT")
    v = np.linspace(-1100, 1100, 16384)
    alpha = (0.25 * np.exp(-(v / 250.0) ** 2)).astype(np.float32)
    rgb = np.stack([0.5 + 0.5 * np.tanh(v / 400), 0.5 - 0.4 * np.tanh(v / 300), 0.3 + 0 * v], 1).astype(np.float32)
    cls = make_classifier(rgb=rgb, alpha_per_mm=alpha, hu_min=-1100, hu_max=1100, shading={"enabled": False})
    return vol, cls


@pytest.mark.parametrize("engine,toward", [("raycast", (0, 1, 0)), ("raycast", (0.3, 1, 0.2)),
                                           ("shearwarp", (0, 1, 0))])
def test_halving_the_step_converges_at_second_order(engine, toward):
    """Midpoint samples with opacity correction integrate the emission-absorption model with O(step^2) error.

    (Slice order is checked with rays entering through the faces the sample planes follow; oblique
    entries there add an O(step) end term and the warp a step-independent resampling term, see
    docs/accuracy.md.)
    """
    vol, cls = _smooth_field_and_tf()
    cam = ortho_camera(vol, toward=toward, width_mm=6, size=(12, 12))  # every ray crosses the whole box
    kw = dict(mode="dvr", tf=cls, early_termination=None, skipping=False)
    ref = render(vol, camera=cam, engine="raycast", step_mm=1.0 / 64, **kw).image
    errs = []
    for s in (1.0, 0.5, 0.25):
        img = render(vol, camera=cam, engine=engine, step_mm=s, **kw).image
        errs.append(float(np.sqrt(np.mean((img - ref) ** 2))))
    errs = np.array(errs)
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(np.abs(orders - 2.0) < 0.3), (errs, orders)


def test_preintegrated_coarse_step_matches_post_classified_16x_finer_on_a_step_edge():
    """Pre-integration (core.preintegration tables) at 2 mm vs post-classification at 0.125 mm.

    Stated tolerance: max |difference| of premultiplied RGBA < 0.02, while post-classification at
    the same 2 mm step is off by at least three times as much on the same image.
    """
    from voxel_voyage.core.transfer import TransferFunction1D

    n = (20, 40, 16)
    j = np.arange(n[1], dtype=np.float64)
    # a linear ramp along the rays (y) crossing a hard opacity edge at 0 HU
    vox = np.broadcast_to((-800.0 + 40.0 * j)[None, :, None], n).astype(np.float32)
    vol = Volume(np.ascontiguousarray(vox), spacing_mm=(1.0, 1.0, 1.0), modality="CT")
    tf = TransferFunction1D(color_points=[[-1000, 0.2, 0.4, 1.0], [0, 1.0, 0.6, 0.2], [1000, 1.0, 1.0, 1.0]],
                            opacity_points=[[-1000, 0.0], [0, 0.0], [0, 0.6], [1000, 0.6]],
                            shading={"enabled": False, "ambient": 0.1, "diffuse": 0.9, "specular": 0.2,
                                     "specular_power": 10}, name="step-edge")
    cam = ortho_camera(vol, toward=(0.2, 1.0, 0.15), width_mm=30, size=(20, 20))
    kw = dict(mode="dvr", tf=tf, early_termination=None, skipping=False, lut_size=8192, engine="raycast")
    fine = render(vol, camera=cam, step_mm=2.0 / 16, **kw).image
    pre = render(vol, camera=cam, step_mm=2.0, preintegrated=True, preintegration_size=512, **kw).image
    post = render(vol, camera=cam, step_mm=2.0, **kw).image
    sel = fine[..., 3] > 0
    err_pre = np.abs(pre - fine)[sel].max()
    assert err_pre < 0.02
    assert np.abs(post - fine)[sel].max() > 3 * err_pre
    # slice order: rays through the front face (oblique side entries cut a partial first segment)
    i = np.arange(n[0], dtype=np.float64)
    vox2 = (vox + 150.0 * np.sin(i / 3.0)[:, None, None]).astype(np.float32)
    vol2 = Volume(np.ascontiguousarray(vox2), spacing_mm=(1.0, 1.0, 1.0), modality="CT")
    cam2 = ortho_camera(vol2, toward=(0, 1, 0), width_mm=12, size=(12, 12))
    fine2 = render(vol2, camera=cam2, step_mm=2.0 / 16, **kw).image
    sw = render(vol2, camera=cam2, step_mm=2.0, preintegrated=True, preintegration_size=512,
                **{**kw, "engine": "shearwarp"}).image
    post2 = render(vol2, camera=cam2, step_mm=2.0, **{**kw, "engine": "shearwarp"}).image
    err_sw = np.abs(sw - fine2).max()
    assert err_sw < 0.02
    assert np.abs(post2 - fine2).max() > 3 * err_sw


@pytest.mark.parametrize("engine", ENGINES)
def test_preclassified_and_postclassified_agree_on_smooth_data(engine):
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2)
    cam = view_camera(vol, view=None, azimuth_deg=20, elevation_deg=15, size=32)
    post = render(vol, camera=cam, mode="dvr", tf=cls, engine=engine, step_mm=0.5).image
    pre = render(vol, camera=cam, mode="dvr", tf=cls, engine=engine, step_mm=0.5, classification="pre").image
    assert np.sqrt(np.mean((pre - post) ** 2)) < 0.02


# ----------------------------------------------------------------------------- shading, iso, contour
@pytest.mark.parametrize("engine", ENGINES)
def test_iso_plane_depth_and_headlight_shading(engine):
    """A plane z = const seen from above: depth exact, a surface facing the eye gets ka + kd + ks."""
    n = (16, 16, 24)
    k = np.arange(n[2], dtype=np.float32)
    vox = np.broadcast_to((100.0 * (k - 12.3))[None, None, :], n).astype(np.float32)  # 0 at k = 12.3
    vol = Volume(np.ascontiguousarray(vox), spacing_mm=(1.0, 1.0, 1.0), modality="CT")
    # from below (feet): the first crossing of value >= 0 ... values rise with k, so look from the top down
    cam = ortho_camera(vol, toward=(0, 0, 1), up=(0, -1, 0), width_mm=20, size=(20, 20), distance=100.0)
    res = render(vol, camera=cam, mode="iso", iso_value=0.0, engine=engine, step_mm=0.25)
    hit = res.extras["coverage"] > 0.999
    assert hit.sum() > 100
    # camera plane at z = centre - 100; surface at z = 12.3 (index) -> centre is 11.5
    expect_depth = 100.0 + (12.3 - 11.5)
    np.testing.assert_allclose(res.extras["depth_mm"][hit], expect_depth, atol=0.05)
    ka, kd, ks = 0.1, 0.9, 0.2  # ShadingParams defaults
    col = np.array([0.93, 0.88, 0.78]) * (ka + kd) + ks
    np.testing.assert_allclose(res.image[hit][:, :3], np.broadcast_to(col, (hit.sum(), 3)), atol=1e-3)


@pytest.mark.parametrize("engine", ENGINES)
def test_contour_weights_silhouettes_over_faces(engine):
    from voxel_voyage.core.render import make_classifier

    vol = blob_volume(n=(30, 30, 30), spacing=(1.0, 1.0, 1.0), dtype=np.float32, sigma_mm=9.0)
    v = np.linspace(-1024, 3071, 4096)
    shell = np.where((v >= -400) & (v <= -100), 0.9, 0.0).astype(np.float32)  # a thin shell of the blob
    cls = make_classifier(rgb=np.ones((4096, 3), np.float32), alpha_per_mm=shell, hu_min=-1024, hu_max=3071,
                          shading={"enabled": False})
    cam = view_camera(vol, view="ap", size=40)
    res = render(vol, camera=cam, mode="contour", tf=cls, engine=engine, step_mm=0.5, contour_exponent=4)
    a = res.image[..., 3]
    centre = a[18:22, 18:22].mean()
    ring = a.max()
    assert ring > 0.3 and centre < 0.25 * ring


@pytest.mark.parametrize("engine", ENGINES)
def test_post_shading_only_changes_colour_not_opacity(engine):
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    cam = view_camera(vol, view=None, azimuth_deg=10, elevation_deg=30, size=32)
    flat = render(vol, camera=cam, mode="dvr", tf=cls, shading=None, engine=engine, step_mm=0.5).image
    lit = render(vol, camera=cam, mode="dvr", tf=cls, shading="post", engine=engine, step_mm=0.5).image
    np.testing.assert_allclose(lit[..., 3], flat[..., 3], atol=1e-6)
    assert not np.allclose(lit[..., :3], flat[..., :3])
    assert np.all(lit[..., :3] <= lit[..., 3:4] * 1.3 + 1e-6)  # ka + kd + ks = 1.2: premultiplied bound


def test_gradient_modulation_lowers_opacity_in_flat_regions():
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-1000, 400, 0.2)
    cam = view_camera(vol, view="ap", size=32)
    plain = render(vol, camera=cam, mode="dvr", tf=cls, step_mm=0.5).image
    mod = render(vol, camera=cam, mode="dvr", tf=cls, step_mm=0.5, gradient_modulation=True).image
    assert mod[..., 3].sum() < 0.9 * plain[..., 3].sum()
    assert np.all(mod[..., 3] <= plain[..., 3] + 1e-5)


# ----------------------------------------------------------------------------- engines agree
@pytest.mark.parametrize("mode", ["mip", "minip", "xray", "average", "dvr"])
def test_slice_order_matches_the_reference_ray_caster(mode):
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    for cam in (view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=40),
                view_camera(vol, view=None, azimuth_deg=-20, elevation_deg=10, perspective=True, fov_deg=40,
                            size=40)):
        kw = dict(mode=mode, tf=cls if mode == "dvr" else None, step_mm=0.5)
        a = render(vol, camera=cam, engine="shearwarp", **kw).image
        b = render(vol, camera=cam, engine="raycast", **kw).image
        scale = max(float(np.abs(b).max()), 1e-6)
        assert np.sqrt(np.mean((a - b) ** 2)) / scale < 0.01


def test_slab_blocks_stop_at_the_volume_edge_in_plane(monkeypatch):
    """Blocks of voxels never reach beyond the volume in-plane (every resampling path clamps to the
    block, so a sample past the last voxel centre reads that voxel), except for pre-classified
    blocks, which take voxel gradients on the block, and axes one voxel thick."""
    from voxel_voyage.core.render import sampling
    from voxel_voyage.core.render import shearwarp as sw

    assert sw._within_volume(-3, 10, 8) == (0, 7)
    assert sw._within_volume(2, 5, 8) == (2, 5)
    assert sw._within_volume(-3, 2, 1) == (-3, 2)  # one voxel: a lerp needs two, edge copies fill in
    assert sw._within_volume(9, 12, 8) == (9, 12)  # nothing left inside: as it was
    calls = []
    real = sw.extract_block

    def spy(vox, axis, k_range, u_range, v_range, **kw):
        calls.append((vox.shape, axis, kw.get("axes"), u_range, v_range))
        return real(vox, axis, k_range, u_range, v_range, **kw)

    monkeypatch.setattr(sw, "extract_block", spy)
    monkeypatch.setattr(sampling, "SLAB_CACHE_MAX_MB", 0)  # blocks, not views of a kept copy
    sampling.clear_slab_cache()
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=40)
    for kw in (dict(mode="mip"), dict(mode="minip"), dict(mode="dvr", tf=cls), dict(mode="iso", tf=cls)):
        calls.clear()
        a = render(vol, camera=cam, engine="shearwarp", step_mm=0.5, processes=1, **kw).image
        assert calls
        for shape, _, axes, u_range, v_range in calls:
            for (lo, hi), ax in zip((u_range, v_range), axes):
                assert 0 <= lo <= hi <= shape[ax] - 1
        if kw["mode"] != "iso":  # (first hits land on other sample positions than the ray caster's)
            b = render(vol, camera=cam, engine="raycast", step_mm=0.5, **kw).image
            assert np.sqrt(np.mean((a - b) ** 2)) / max(float(np.abs(b).max()), 1e-6) < 0.01
    calls.clear()
    render(vol, camera=cam, engine="shearwarp", step_mm=0.5, processes=1, mode="dvr", tf=cls,
           classification="pre")
    assert any(lo < 0 or hi > shape[ax] - 1 for shape, _, axes, u_range, v_range in calls
               for (lo, hi), ax in zip((u_range, v_range), axes))


def test_a_repeated_render_reads_a_kept_slab_order_copy_and_gives_the_same_image(monkeypatch):
    """The second render of the same voxels along the same principal axis keeps one read-only float32
    copy in slab order and takes views of it instead of converted blocks; bit-identical images."""
    import sys

    from voxel_voyage.core.render import sampling
    from voxel_voyage.core.render import shearwarp as sw
    from voxel_voyage.core.render.geometry import clip_region

    monkeypatch.setattr(sampling, "SLAB_CACHE_IN_BLENDER", True)
    sampling.clear_slab_cache()
    vol = blob_volume(dtype=np.int16)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=40)
    plan = sw.view_plan(vol, cam, clip_region(vol), 0.5)
    axes = (plan.u, plan.v)
    extracted = []
    real = sw.extract_block
    monkeypatch.setattr(sw, "extract_block", lambda *a, **k: extracted.append(1) or real(*a, **k))
    for kw in (dict(mode="mip"), dict(mode="dvr", tf=cls, shading=None), dict(mode="dvr", tf=cls, shading="post")):
        monkeypatch.setattr(sampling, "SLAB_CACHE_MAX_MB", 0)
        sampling.clear_slab_cache()
        ref = render(vol, camera=cam, step_mm=0.5, processes=1, **kw).image
        monkeypatch.setattr(sampling, "SLAB_CACHE_MAX_MB", 512)
        first = render(vol, camera=cam, step_mm=0.5, processes=1, **kw).image
        assert sampling.kept_slab_volume(vol.voxels, plan.p, axes) is None  # asked once: nothing kept
        extracted.clear()
        second = render(vol, camera=cam, step_mm=0.5, processes=1, **kw).image
        kept = sampling.kept_slab_volume(vol.voxels, plan.p, axes)
        assert kept is not None and not extracted  # views only
        assert kept.dtype == np.float32 and kept.flags.c_contiguous and not kept.flags.writeable
        np.testing.assert_array_equal(kept, np.moveaxis(vol.voxels, [plan.p, *axes], [0, 1, 2]))
        for img in (first, second):
            np.testing.assert_array_equal(img, ref)
        two = render(vol, camera=cam, step_mm=0.5, processes=2, **kw).image  # forked workers see it too
        np.testing.assert_allclose(two, ref, rtol=1e-5, atol=1e-5)
    # one copy at a time: another axis replaces it; too large or inside Blender: none
    other = (plan.p + 1) % 3
    rest = tuple(a for a in range(3) if a != other)
    for _ in range(2):
        sampling.slab_order_volume(vol.voxels, other, rest)
    assert sampling.kept_slab_volume(vol.voxels, other, rest) is not None
    assert sampling.kept_slab_volume(vol.voxels, plan.p, axes) is None
    monkeypatch.setattr(sampling, "SLAB_CACHE_MAX_MB", vol.voxels.size * 4 / 2 ** 20 / 2)
    sampling.clear_slab_cache()
    assert all(sampling.slab_order_volume(vol.voxels, plan.p, axes) is None for _ in range(3))
    monkeypatch.setattr(sampling, "SLAB_CACHE_MAX_MB", 512)
    monkeypatch.setattr(sampling, "SLAB_CACHE_IN_BLENDER", False)
    monkeypatch.setitem(sys.modules, "bpy", object())
    assert all(sampling.slab_order_volume(vol.voxels, plan.p, axes) is None for _ in range(3))
    sampling.clear_slab_cache()


def test_a_batch_of_planes_resampled_over_part_of_the_rectangle_is_that_part_of_the_whole():
    """Dense slabs resample each batch of planes over the union of its planes' valid rectangles only
    (they drift along a slab); the values are those of the whole rectangle, bit for bit."""
    from voxel_voyage.core.render import shearwarp as sw
    from voxel_voyage.core.render.geometry import clip_region
    from voxel_voyage.core.render.sampling import extract_block

    vol = blob_volume(dtype=np.float32)
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=40)
    plan = sw.view_plan(vol, cam, clip_region(vol), 0.5)
    n_u, n_v, n_p = (int(x) for x in plan.n_uvp)
    data = extract_block(vol.voxels, plan.p, (0, n_p - 1), (0, n_u - 1), (0, n_v - 1), axes=(plan.u, plan.v))
    blk = sw._Block(data, 0, 0, 0, n_p)
    mid = (plan.m_lo + plan.m_hi) // 2
    ms = list(range(mid - 3, mid + 3))
    rect = (0, plan.NA, 0, plan.NB)
    prep = sw._PreparedPlanes(plan, blk, ms, rect)
    assert prep.ok
    whole = prep.resample(1, 5)
    assert whole.shape == (4, plan.NB, plan.NA)
    for sub in ((3, plan.NA - 5, 2, plan.NB - 7), (0, 1, 0, 1), (0, plan.NA, plan.NB // 2, plan.NB)):
        part = prep.resample(1, 5, sub)
        np.testing.assert_array_equal(part, whole[:, sub[2]:sub[3], sub[0]:sub[1]])


def test_two_threads_give_the_same_image_as_one():
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
    for mode in ("mip", "dvr", "iso"):
        a = render(vol, camera=cam, mode=mode, tf=cls, step_mm=0.5, threads=1)
        b = render(vol, camera=cam, mode=mode, tf=cls, step_mm=0.5, threads=2)
        np.testing.assert_allclose(a.image, b.image, atol=2e-6)
        assert a.stats["samples_brute_force"] == b.stats["samples_brute_force"]


# ----------------------------------------------------------------------------- sparse compositing
class _FixedGradients(SampleContext):
    """A sample context with a fixed gradient per sample (flat index), a headlight and a validity mask."""

    prev = None
    prev_valid = None
    labels = None
    frame = np.eye(3, dtype=np.float32)

    def __init__(self, grads, valid):
        self._g = grads
        self.valid = valid

    def gradient(self, sel):
        return self._g[:, sel]

    def view(self, sel):
        return np.array([0.0, 0.0, 1.0], np.float32)


@pytest.mark.parametrize("layout", ["contiguous", "row block of an image", "transposed view"])
@pytest.mark.parametrize("kw", [dict(shading="post"), dict(shading="post", gradient_modulation=True),
                                dict(shading=None, gradient_modulation=True)])
@pytest.mark.parametrize("holes", [False, True])
@pytest.mark.parametrize("few_in_hull", [False, True])
def test_gradient_modes_composite_only_opaque_samples_exactly(layout, kw, holes, few_in_hull):
    """Shaded samples are looked up and composited only where they have opacity: the state must be
    what full-plane classification, shading, weighting and summing give (bit for bit, but for the
    rounding of post-shading's factors folded into the weights), whatever the layout of the state
    view, and the clear or invalid samples must leave their pixels alone, bit for bit."""
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.modes import _scale_channels

    from voxel_voyage.core.render.classify import make_classifier

    rng = np.random.default_rng(3)
    cls = ramp_classifier(-200, 600, 0.6, shading={"enabled": True})
    if holes:  # clear entries inside the opaque hull: candidates that are clear must add nothing
        a = cls.alpha_per_mm.copy()
        a[1500:3500:7] = 0.0
        cls = make_classifier(rgb=cls.rgb, alpha_per_mm=a, hu_min=cls.hu_min, hu_max=cls.hu_max, size=cls.size,
                              shading={"enabled": True})
    mode = build_mode("dvr", classifier=cls, **kw)
    assert mode.needs_gradient
    h, w = 23, 17
    base = np.zeros((40, 30, 4), np.float32)
    base[..., 3] = rng.random((40, 30)).astype(np.float32) * 0.9
    base[..., :3] = base[..., 3:] * rng.random((40, 30, 3)).astype(np.float32)
    if layout == "contiguous":
        acc = base[:h].reshape(-1, 4)[:h * w].reshape(h, w, 4)
    elif layout == "row block of an image":
        acc = base[5:5 + h, 3:3 + w]
    else:
        acc = np.swapaxes(base[3:3 + w, 5:5 + h], 0, 1)
    v = rng.uniform(-1500, 3500, (h, w)).astype(np.float32)  # outside the table on both sides too
    v[:4] = -1000.0  # clear
    if few_in_hull:  # at most half the samples within the opaque hull: they are gathered
        v[rng.random((h, w)) < 0.5] = -1000.0
    else:  # most of them: the whole plane is looked up
        v[4:] = np.abs(v[4:])
    grads = rng.normal(size=(3, h * w)).astype(np.float32)
    grads[:, ::7] = 0.0  # zero gradients
    valid = rng.random((h, w)) > 0.2
    length = np.float32(0.7)
    ctx = _FixedGradients(grads, valid)
    before = np.array(acc)
    # the full-plane reference: every sample classified, shaded where it counts, weighted and summed
    ref = np.array(acc)
    s = mode._gradient_effects(mode._classify_post(v, length), v, length, ctx)
    wgt = np.subtract(np.float32(1.0), ref[..., 3])
    wgt *= valid
    _scale_channels(s, wgt)
    ref += s
    mode.sample({"rgba": acc}, v, length, ctx)
    if kw.get("shading") == "post" and not kw.get("gradient_modulation"):
        # shading and the transmittance scale the rows in the same passes (another float32 rounding)
        np.testing.assert_allclose(acc, ref, rtol=4e-7, atol=6e-8)
    else:
        np.testing.assert_array_equal(acc, ref)
    untouched = ~valid | (cls.alpha_at(float(length)).take(mode._post_index(v), mode="clip") <= 0)
    assert np.any(untouched) and np.any(~untouched)
    np.testing.assert_array_equal(acc[untouched], before[untouched])
    assert np.all(np.isfinite(acc)) and np.all((acc[..., 3] >= 0) & (acc[..., 3] <= 1))
    assert (mode._opaque_candidates(v, ctx) is not None) is few_in_hull


# ----------------------------------------------------------------------------- the opaque hull
@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 300), first=st.integers(0, 299), width=st.integers(0, 299), seed=st.integers(0, 2 ** 31 - 1),
       hu_min=st.floats(-3000, 1000), span=st.floats(1.0, 5000))
def test_opaque_bounds_hold_every_value_that_looks_up_an_opaque_entry(n, first, width, seed, hu_min, span):
    """Every value whose (clamped) table entry has opacity lies within the bounds, including values
    beyond the table and on the entries' edges; the bounds stay within a tenth of an entry of the hull."""
    from voxel_voyage.core.render.classify import make_classifier

    rng = np.random.default_rng(seed)
    first = min(first, n - 1)
    last = min(first + width, n - 1)
    alpha = np.zeros(n, np.float32)
    alpha[first:last + 1] = rng.random(last - first + 1).astype(np.float32) * 0.9
    alpha[first] = alpha[last] = 0.5
    alpha[first:last + 1][rng.random(last - first + 1) < 0.3] = 0.0  # holes inside the hull
    alpha[first] = alpha[last] = 0.5
    cls = make_classifier(rgb=np.full((n, 3), 0.5, np.float32), alpha_per_mm=alpha, hu_min=hu_min,
                          hu_max=hu_min + span, size=n)
    lo, hi = cls.opaque_bounds()
    assert cls.hull_gapless() == bool(np.all(alpha[first:last + 1] > 0))
    step = span / (n - 1)
    edges = hu_min + (np.arange(-2, n + 2) - 0.5) * step
    v = np.concatenate([rng.uniform(hu_min - span, hu_min + 2 * span, 4000), edges,
                        np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)]).astype(np.float32)
    idx = cls.index(v)
    opaque = alpha[idx] > 0
    assert np.all(v[opaque] >= lo) and np.all(v[opaque] <= hi)
    assert (lo == -np.inf) == (first == 0) and (hi == np.inf) == (last == n - 1)
    if first > 0:
        assert abs(float(lo) - (hu_min + (first - 0.5) * step)) <= 0.1 * step + 1e-4 * max(1.0, abs(float(lo)))
    if last < n - 1:
        assert abs(float(hi) - (hu_min + (last + 0.5) * step)) <= 0.1 * step + 1e-4 * max(1.0, abs(float(hi)))
    clear = make_classifier(rgb=np.zeros((n, 3), np.float32), alpha_per_mm=np.zeros(n, np.float32), hu_min=hu_min,
                            hu_max=hu_min + span, size=n)
    assert clear.opaque_bounds() is None
    assert clear.hull_gapless()


class _Valid:
    """A sample context with only a validity mask (post-classified compositing without gradients)."""

    prev = None
    prev_valid = None
    labels = None

    def __init__(self, valid):
        self.valid = valid


@pytest.mark.parametrize("layout", ["contiguous", "row block of an image", "transposed view"])
@pytest.mark.parametrize("tf", ["ramp", "window", "opaque everywhere", "clear", "mostly opaque"])
@pytest.mark.parametrize("masked", [False, True])
def test_unshaded_compositing_takes_only_the_opaque_hull_exactly(layout, tf, masked):
    """Post-classified compositing gathers the samples inside the table's opaque hull where they are
    few: the state must be bit for bit what classifying, weighting and summing every sample gives,
    for values and states that are blocks of larger planes too, and the clear samples leave their
    pixels alone."""
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.modes import _scale_channels

    rng = np.random.default_rng(5)
    if tf == "ramp":
        cls = ramp_classifier(-200, 600, 0.6)
    elif tf == "mostly opaque":
        cls = ramp_classifier(-1400, -1300, 0.6)
    elif tf == "opaque everywhere":
        cls = constant_classifier(0.3)
    else:
        cls = ramp_classifier(-200, 600, 0.6)
        a = cls.alpha_per_mm.copy()
        if tf == "window":
            a[3000:] = 0.0  # clear again above about 2000 HU
        else:
            a[:] = 0.0
        from voxel_voyage.core.render.classify import make_classifier

        cls = make_classifier(rgb=cls.rgb, alpha_per_mm=a, hu_min=cls.hu_min, hu_max=cls.hu_max, size=cls.size)
    mode = build_mode("dvr", classifier=cls, shading=None, gradient_modulation=False)
    assert not mode.needs_gradient
    h, w = 23, 17
    base = np.zeros((40, 30, 4), np.float32)
    base[..., 3] = rng.random((40, 30)).astype(np.float32) * 0.9
    base[..., :3] = base[..., 3:] * rng.random((40, 30, 3)).astype(np.float32)
    plane = rng.uniform(-1500, 3500, (40, 30)).astype(np.float32)  # outside the table on both sides too
    plane[:9] = -1000.0  # clear rows
    plane[rng.random((40, 30)) < 0.5] = -1000.0  # and clear samples in between
    if layout == "contiguous":
        acc = base[:h].reshape(-1, 4)[:h * w].reshape(h, w, 4)
        v = plane.reshape(-1)[:h * w].reshape(h, w)
    elif layout == "row block of an image":
        acc = base[5:5 + h, 3:3 + w]
        v = plane[5:5 + h, 3:3 + w]
    else:
        acc = np.swapaxes(base[3:3 + w, 5:5 + h], 0, 1)
        v = plane[3:3 + w, 5:5 + h].T
    valid = rng.random((h, w)) > 0.2 if masked else None
    length = np.float32(0.7)
    before = np.array(acc)
    ref = np.array(acc)
    s = mode._classify_post(v, length)
    wgt = np.subtract(np.float32(1.0), ref[..., 3])
    if valid is not None:
        wgt *= valid
    _scale_channels(s, wgt)
    ref += s
    mode.sample({"rgba": acc}, v, length, _Valid(valid))
    np.testing.assert_array_equal(acc, ref)
    clear = cls.alpha_at(float(length)).take(mode._post_index(v), mode="clip") <= 0
    if valid is not None:
        clear |= ~valid
    np.testing.assert_array_equal(acc[clear], before[clear])
    assert np.all(np.isfinite(acc)) and np.all((acc[..., 3] >= 0) & (acc[..., 3] <= 1))
    cand = mode._opaque_candidates(v, _Valid(valid))
    if tf in ("opaque everywhere", "mostly opaque"):
        assert cand is None  # every sample is looked up in place
    else:
        assert cand is not None and cand.size < v.size


@pytest.mark.parametrize("case", ["oblique", "fine step", "compact", "perspective", "twolevel"])
def test_the_slice_engines_cos_view_shortcut_equals_the_normalised_gradient(monkeypatch, case):
    """``|n . v|`` straight from the plane differences (parallel rays) against ``_cos_view`` of the
    gradients and view the same context gives, on every shaded plane of real renders; perspective
    contexts offer no shortcut and shade through the gradients."""
    from voxel_voyage.core.render import shearwarp
    from voxel_voyage.core.render.modes import _cos_view

    shortcut = shearwarp._PlaneContext.cos_view
    seen = {"calls": 0, "none": 0, "worst": 0.0}

    def checked(self, sel):
        got = shortcut(self, sel)
        if got is None:
            seen["none"] += 1
            return None
        want, _ = _cos_view(self.gradient(sel), self.view(sel), need_mag=False)
        assert got.dtype == np.float32 and got.shape == want.shape
        assert np.all((got >= 0) & (got <= 1))
        seen["calls"] += 1
        seen["worst"] = max(seen["worst"], float(np.abs(got - want).max(initial=0.0)))
        return got

    monkeypatch.setattr(shearwarp._PlaneContext, "cos_view", checked)
    vol = blob_volume(n=(40, 36, 30), spacing=(0.8, 1.1, 1.6), dtype=np.int16)
    cls = ramp_classifier(-600, 400, 0.15, shading={"enabled": True})
    kw = dict(mode="dvr", tf=cls, shading="post", engine="shearwarp", processes=1, step_mm=0.7)
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    if case == "fine step":
        kw["step_mm"] = 0.25
    elif case == "compact":
        kw["dense_fraction"] = 2.0  # every region compact
    elif case == "perspective":
        cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48, perspective=True, fov_deg=35)
    elif case == "twolevel":
        kw = dict(mode="twolevel", labels=(vol.voxels > 0).astype(np.uint8), engine="shearwarp", processes=1,
                  objects={1: dict(mode="dvr", tf=cls, shading="post")}, step_mm=0.7)
    if case == "compact":
        kw.pop("engine")
        kw.pop("dense_fraction")
        from voxel_voyage.core.render.api import build_mode
        from voxel_voyage.core.render.geometry import clip_region

        mode = build_mode("dvr", classifier=cls, tf=cls, shading="post")
        shearwarp.shear_warp(vol, cam, mode, step_mm=0.7, region=clip_region(vol), dense_fraction=2.0)
    else:
        img = render(vol, camera=cam, **kw).image
        assert np.all(np.isfinite(img))
    if case == "perspective":
        assert seen["none"] > 0 and seen["calls"] == 0
    else:
        assert seen["calls"] > 0
        assert seen["worst"] <= 2e-6


# ----------------------------------------------------------------------------- span numbering
def test_a_blocks_span_numbers_its_items_by_their_place_in_the_plane():
    """``_value_span`` / ``_pixel_span`` of a block of a C-order plane: item (r, c) at r * step + c;
    ``_clear_row_gaps`` clears exactly the items between the block's rows."""
    from voxel_voyage.core.render.modes import _clear_row_gaps, _pixel_span, _value_span

    rng = np.random.default_rng(3)
    plane = rng.random((9, 13)).astype(np.float32)
    block = plane[2:7, 3:11]
    flat, step = _value_span(block)
    assert step == 13 and flat.shape == ((5 - 1) * 13 + 8,)
    r, c = np.meshgrid(np.arange(5), np.arange(8), indexing="ij")
    np.testing.assert_array_equal(flat[(r * step + c).ravel()], block.ravel())
    acc = rng.random((9, 13, 4)).astype(np.float32)
    rows, pstep = _pixel_span(acc[2:7, 3:11])
    assert pstep == 13
    np.testing.assert_array_equal(rows[(r * step + c).ravel()], acc[2:7, 3:11].reshape(-1, 4))
    mask = np.ones(flat.shape, bool)
    _clear_row_gaps(mask, 5, 8, 13)
    want = np.zeros(flat.shape, bool)
    want[(r * step + c).ravel()] = True
    np.testing.assert_array_equal(mask, want)
    assert _value_span(plane[:, ::2]) is None and _value_span(plane[0]) is None
    assert _pixel_span(acc[:, :, :3]) is None


def _span_renders(monkeypatch, kw, cam, vol, *, span_share=None):
    """The image with span-numbered samples and with them switched off, and how many planes took spans."""
    from voxel_voyage.core.render import modes, shearwarp

    taken = {"n": 0}
    real = modes.Composite._sample_opaque_span

    def spy(self, acc, v, length, ctx):
        done = real(self, acc, v, length, ctx)
        taken["n"] += bool(done)
        return done

    monkeypatch.setattr(modes.Composite, "_sample_opaque_span", spy)
    monkeypatch.setattr(shearwarp, "_SHADE_BATCH_PLANES", 1)  # plane by plane (batches: the tests below)
    if span_share is not None:
        monkeypatch.setattr(shearwarp, "_SPAN_GRADIENT_SHARE", span_share)
    with_span = render(vol, camera=cam, **kw).image
    n = taken["n"]
    with monkeypatch.context() as m:
        m.setattr(shearwarp._PlaneContext, "span_context", lambda self: None)
        without = render(vol, camera=cam, **kw).image
    return with_span, without, n


def _gradient_case(case):
    """(volume, render keywords) of the blob with a shaded ramp table, changed for ``case``: "gradient
    opacity", "contour", "gap in the hull" (a clear gap inside the opaque hull), "opaque everywhere"
    or "anisotropic"; any other case keeps them."""
    from voxel_voyage.core.render import make_classifier

    vol = blob_volume(n=(40, 36, 30), spacing=(0.8, 1.1, 1.6), dtype=np.int16)
    shading = {"enabled": True, "ambient": 0.15, "diffuse": 0.7, "specular": 0.3, "specular_power": 12}
    cls = ramp_classifier(-600, 400, 0.15, shading=shading)
    kw = dict(mode="dvr", tf=cls, shading="post", engine="shearwarp", processes=1, step_mm=0.7)
    if case == "gradient opacity":
        kw["tf"] = make_classifier(rgb=cls.rgb, alpha_per_mm=cls.alpha_per_mm, hu_min=cls.hu_min, hu_max=cls.hu_max,
                                   shading=shading, gradient_factor=lambda g: np.clip(np.asarray(g) / 40.0, 0, 1))
    elif case == "contour":
        kw = dict(mode="contour", tf=cls, engine="shearwarp", processes=1, step_mm=0.7)
    elif case == "gap in the hull":
        a = cls.alpha_per_mm.copy()
        v = np.linspace(cls.hu_min, cls.hu_max, a.size)
        a[(v > -200) & (v < 100)] = 0.0
        gapped = make_classifier(rgb=cls.rgb, alpha_per_mm=a, hu_min=cls.hu_min, hu_max=cls.hu_max, shading=shading)
        assert not gapped.hull_gapless() and cls.hull_gapless()
        kw["tf"] = gapped
    elif case == "opaque everywhere":
        kw["tf"] = constant_classifier(0.05, shading=shading)
    elif case == "anisotropic":
        vol = blob_volume(n=(44, 40, 12), spacing=(0.7, 0.7, 3.0), dtype=np.int16)
        kw["step_mm"] = 0.4
    return vol, kw


@pytest.mark.parametrize("case", ["post-shaded", "whole-span differences", "shifted gathers", "gradient opacity",
                                  "contour", "gap in the hull", "opaque everywhere"])
def test_span_numbered_samples_give_the_block_numbered_image(monkeypatch, case):
    """Post-classified compositing with gradient effects on span-numbered samples (one index array for
    selection, lookups, gradients and compositing) gives the image of block-numbered samples bit for
    bit: shading, gradient opacity and contours, both ways of taking the differences, a table with a
    clear gap inside its opaque hull (zero-opacity candidates are filtered) and one opaque everywhere
    (no candidates to gather: the block-numbered path takes it)."""
    vol, kw = _gradient_case(case)
    share = None
    if case == "whole-span differences":
        share = 1e9
    elif case == "shifted gathers":
        share = 1e-9
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    with_span, without, n = _span_renders(monkeypatch, kw, cam, vol, span_share=share)
    np.testing.assert_array_equal(with_span, without)
    assert np.all(np.isfinite(with_span)) and float(with_span[..., 3].max()) > 0.1
    if case == "opaque everywhere":
        assert n == 0
    else:
        assert n > 0


# ----------------------------------------------------------------------------- state transposes
def test_a_state_block_moves_transposed_as_16_byte_pixels_with_the_same_bytes():
    """``_put_swapped`` / ``_swapped`` against ``np.swapaxes``: RGBA float32 blocks of a larger state
    (pixels moved as 16-byte items, NaN payloads and signed zeros kept bit for bit), and arrays whose
    items are no 16-byte pixels (a scalar plane, 3 channels, a strided channel axis) by the plain copy."""
    from voxel_voyage.core.render.shearwarp import _pixels16, _put_swapped, _swapped

    rng = np.random.default_rng(3)
    st = rng.normal(size=(13, 17, 4)).astype(np.float32)
    st.reshape(-1)[::7] = np.float32(-0.0)
    bits = st.view(np.uint32)
    bits.reshape(-1)[5::11] = 0x7FC00123  # a NaN with a payload
    block = st[2:11, 3:15]
    out = _swapped(block)
    assert out.flags.c_contiguous and out.shape == (12, 9, 4)
    np.testing.assert_array_equal(out.view(np.uint32), np.swapaxes(block, 0, 1).view(np.uint32))
    dst = np.zeros((20, 20, 4), np.float32)
    _put_swapped(dst[1:13, 4:13], block)
    want = np.zeros_like(dst)
    want[1:13, 4:13] = np.swapaxes(block, 0, 1)
    np.testing.assert_array_equal(dst.view(np.uint32), want.view(np.uint32))
    for other in (st[..., 0], st[..., :3], st[:, :, ::2], rng.normal(size=(6, 5, 2)).astype(np.float64)):
        assert _pixels16(other) is None or other.shape[2] * other.itemsize == 16
        np.testing.assert_array_equal(_swapped(other), np.swapaxes(other, 0, 1))
    assert _pixels16(st[..., 0]) is None and _pixels16(st[..., :3]) is None and _pixels16(st[:, :, ::2]) is None


# ----------------------------------------------------------------------------- batches of planes
def test_a_batch_clears_exactly_the_positions_outside_its_planes_blocks():
    """``_PlaneBatch.clear`` against a brute-force mask of every plane's block (an empty plane in
    between is cleared whole)."""
    from voxel_voyage.core.render.shearwarp import _PlaneBatch

    n, nb, na = 4, 7, 9
    blocks = {0: (1, 6, 2, 8), 1: (0, 7, 0, 9), 3: (2, 3, 4, 5)}
    batch = _PlaneBatch(np.zeros((n, nb, na), np.float32), blocks)
    assert batch.n_valid == 5 * 6 + 7 * 9 + 1 and batch.starts.tolist() == [0, 63, 126, 189, 252]
    mask = np.ones(n * nb * na, bool)
    batch.clear(mask)
    want = np.zeros((n, nb, na), bool)
    for i, (r0, r1, c0, c1) in batch._blocks.items():
        want[i, r0:r1, c0:c1] = True
    np.testing.assert_array_equal(mask.reshape(n, nb, na), want)


def test_a_slab_of_planes_resampled_at_once_equals_the_planes_one_by_one(monkeypatch):
    """``_TransposedPlanes.slab`` fills one array with the batched products: bit for bit the planes
    the plane-by-plane source gives (``_csr_times`` into a given array adds to its zeros)."""
    from voxel_voyage.core.render import shearwarp as sw
    from voxel_voyage.core.render.geometry import clip_region

    vol = blob_volume(n=(40, 36, 30), spacing=(0.8, 1.1, 1.6), dtype=np.int16)
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    seen = []
    real = sw._dense_gradient_slab_t

    def spy(plan, mode, st, stats, plane, rect, m0, m1, G, km, crect, **kw):
        if isinstance(plane, sw._TransposedPlanes) and not seen:
            Y = plane.slab(m0 - km, m1 - 1 + km)
            assert Y is not None and Y.flags.c_contiguous
            one = sw._TransposedPlanes(plane.plan, plane.blk, rect, {"samples_interpolated": 0})
            for i, m in enumerate(range(m0 - km, m1 + km)):
                np.testing.assert_array_equal(Y[i], one(m))
            seen.append(Y.shape)
        return real(plan, mode, st, stats, plane, rect, m0, m1, G, km, crect, **kw)

    from voxel_voyage.core.render.api import build_mode

    cls = ramp_classifier(-600, 400, 0.15, shading={"enabled": True})
    mode = build_mode("dvr", classifier=cls, tf=cls, shading="post")
    monkeypatch.setattr(sw, "_dense_gradient_slab_t", spy)
    sw.shear_warp(vol, cam, mode, step_mm=0.7, region=clip_region(vol))
    assert seen


@pytest.mark.parametrize("mode", ["mip", "minip"])
@pytest.mark.parametrize("skipping", [True, False])
def test_mip_folding_a_batch_of_planes_gives_the_plane_by_plane_image(monkeypatch, mode, skipping):
    """MIP and MinIP fold each batch of planes into one before it meets the state, each plane set to
    the fill value outside its own valid rectangle: bit for bit the image of taking the planes one by
    one (max and min are exact in any order), with the same samples counted, in an oblique view
    whose planes' rectangles drift along each slab (so the fill is needed)."""
    from voxel_voyage.core.render import shearwarp

    rng = np.random.default_rng(7)
    vox = rng.normal(0.0, 300.0, (40, 36, 30)).astype(np.float32)
    vox[5:20, 8:30, 4:26] += 900.0  # a bright box, so that skipping has bricks to leave out
    vol = Volume(voxels=vox, spacing_mm=(0.8, 1.1, 1.6))
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    folded, real = [], shearwarp._stack_planes

    def spy(mode_, acc_t, Y, chunk, *args):
        rects = {t[1:] for t in chunk}
        folded.append(len(rects) > 1)  # planes of one batch with different rectangles
        return real(mode_, acc_t, Y, chunk, *args)

    monkeypatch.setattr(shearwarp, "_stack_planes", spy)
    kw = dict(mode=mode, step_mm=0.5, skipping=skipping, processes=1)
    stacked = render(vol, camera=cam, **kw)
    assert folded and any(folded)
    monkeypatch.setattr(shearwarp, "STACK_PLANES", False)
    one_by_one = render(vol, camera=cam, **kw)
    np.testing.assert_array_equal(stacked.image, one_by_one.image)
    assert stacked.stats["samples"] == one_by_one.stats["samples"]
    assert stacked.stats["samples_skipped"] == one_by_one.stats["samples_skipped"]


@settings(max_examples=60, deadline=None)
@given(q=st.integers(1, 5), seed=st.integers(0, 2 ** 31 - 1), minimum=st.booleans())
def test_reduce_planes_does_what_the_planes_one_by_one_do(q, seed, minimum):
    """``reduce_planes`` of a stack against sampling its planes in turn, with fill values (which must
    leave the state as it is) and infinities among the samples."""
    from voxel_voyage.core.render.modes import MIP, MinIP

    mode = MinIP() if minimum else MIP()
    rng = np.random.default_rng(seed)
    planes = rng.normal(0.0, 100.0, (q, 5, 6)).astype(np.float32)
    planes[rng.random(planes.shape) < 0.3] = np.float32(mode.stack_fill)
    planes[rng.random(planes.shape) < 0.05] = -np.float32(mode.stack_fill)
    start = mode.init_state((5, 6))
    some = rng.random((5, 6)) < 0.5
    start["acc"][some] = rng.normal(0.0, 100.0, (5, 6)).astype(np.float32)[some]
    one, folded = {"acc": start["acc"].copy()}, {"acc": start["acc"].copy()}
    ctx = SampleContext()
    for plane in planes:
        mode.sample(one, plane, np.float32(0.5), ctx)
    mode.sample(folded, mode.reduce_planes(planes), np.float32(0.5), ctx)
    np.testing.assert_array_equal(folded["acc"], one["acc"])
    still = {"acc": start["acc"].copy()}
    mode.sample(still, np.full((5, 6), mode.stack_fill, np.float32), np.float32(0.5), ctx)
    np.testing.assert_array_equal(still["acc"], start["acc"])


@pytest.mark.parametrize("case", ["post-shaded", "gradient opacity", "contour", "gap in the hull", "anisotropic",
                                  "windows of planes", "unshaded"])
def test_planes_shaded_in_batches_give_the_plane_by_plane_image(monkeypatch, case):
    """Samples of several planes selected, looked up and shaded at once, then composited plane by
    plane (``Composite.sample_planes``), give the plane-by-plane image up to float32 rounding (the
    transmittance multiplies the shaded colour instead of each shading term); unshaded, bit for bit."""
    from voxel_voyage.core.render import modes, shearwarp

    vol, kw = _gradient_case(case)
    if case == "unshaded":
        kw["shading"] = None
    elif case == "windows of planes":
        # a few planes per window: each window resamples its own neighbour planes
        monkeypatch.setattr(shearwarp, "SLAB_PLANES_MAX_BYTES", 1)
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    taken = {"n": 0}
    real = modes.Composite.sample_planes

    def spy(self, state_rows, batch, length, **kw):
        done = real(self, state_rows, batch, length, **kw)
        taken["n"] += bool(done)
        return done

    monkeypatch.setattr(modes.Composite, "sample_planes", spy)
    batched = render(vol, camera=cam, **kw)
    assert taken["n"] > 0
    with monkeypatch.context() as m:
        m.setattr(shearwarp, "_SHADE_BATCH_PLANES", 1)
        m.setattr(shearwarp, "UNSHADED_PLANE_BATCHES", False)
        one_by_one = render(vol, camera=cam, **kw)
    if case == "unshaded":
        np.testing.assert_array_equal(batched.image, one_by_one.image)  # the same passes in the same order
    np.testing.assert_allclose(batched.image, one_by_one.image, rtol=0, atol=2e-6)
    assert batched.stats["samples"] == one_by_one.stats["samples"]
    assert np.all(np.isfinite(batched.image)) and float(batched.image[..., 3].max()) > 0.1


@pytest.mark.parametrize("case", ["composite", "shaded", "gradient opacity", "contour", "mip", "xray", "iso",
                                  "pre-classified"])
def test_compact_and_dense_regions_give_the_same_image(case):
    """Every region composited from compact ray groups and every region composited densely (its
    inactive tiles included) give the same image within float32 rounding, where early termination
    stops many rays (the default choice between them takes dense regions down to a third of their
    box active, so the default renders seldom take the compact path)."""
    from voxel_voyage.core.render import shearwarp
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.geometry import clip_region

    vol, kw = _gradient_case("gradient opacity" if case == "gradient opacity" else
                             "contour" if case == "contour" else "post-shaded")
    cls = kw["tf"]
    opaque = ramp_classifier(-600, 0, 0.9, shading={"enabled": True})
    if case == "composite":
        mode = build_mode("dvr", classifier=opaque, tf=opaque, shading=None)
    elif case == "shaded":
        mode = build_mode("dvr", classifier=opaque, tf=opaque, shading="post")
    elif case in ("gradient opacity", "contour"):
        mode = build_mode(kw["mode"], classifier=cls, tf=cls, shading=kw.get("shading"))
    elif case == "pre-classified":
        mode = build_mode("dvr", classifier=opaque, tf=opaque, classification="pre", shading=None)
    elif case == "iso":
        mode = build_mode("iso", classifier=opaque, tf=opaque, iso_value=100.0)
    else:
        mode = build_mode(case, classifier=opaque, tf=opaque)
    cam = view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48)
    images = []
    for fraction in (2.0, 0.0):
        out, stats = shearwarp.shear_warp(vol, cam, mode, step_mm=0.6, region=clip_region(vol),
                                          dense_fraction=fraction)
        images.append(np.asarray(out["image"], np.float64))
        assert stats["compact_slabs" if fraction > 1 else "dense_slabs"] > 0
        assert stats["dense_slabs" if fraction > 1 else "compact_slabs"] == 0
    assert np.all(np.isfinite(images[0]))
    np.testing.assert_allclose(images[0], images[1], rtol=0, atol=2e-5)
