"""The slice-order engine's view cache: a view's plan is made once and re-used exactly.

A plan holds only geometry (rays, planes, slab tile counts, the final warp), so a render that
finds its view in the cache must give the image of a render that builds the plan afresh, whatever
mode, transfer function or voxel values came before.
"""

from __future__ import annotations

import numpy as np
import pytest

from _render_helpers import blob_volume, empty_view_cache, needs_fork, ramp_classifier  # noqa: F401 (fixture)
from voxel_voyage.core.render import render, view_camera
from voxel_voyage.core.render import shearwarp
from voxel_voyage.core.volume import Volume

pytestmark = pytest.mark.usefixtures("empty_view_cache")


def _fresh(vol, **kw):
    shearwarp.clear_view_cache()
    return render(vol, **kw)


CASES = [dict(mode="mip"), dict(mode="minip"), dict(mode="xray"), dict(mode="dvr", tf="CT-Bone"),
         dict(mode="dvr", tf="CT-Bone", shading="post"), dict(mode="dvr", tf="CT-Colon-Wall"),
         dict(mode="dvr", tf="CT-Bone", beta=4), dict(mode="iso")]


@pytest.mark.parametrize("processes", [1, pytest.param(2, marks=needs_fork)])
def test_cached_views_give_the_images_of_fresh_plans(processes):
    """Modes and transfer functions one after another on one view: each image equals its fresh render
    (the per-mode brick scores must not leak from one render into the next through the cache)."""
    vol = blob_volume(n=(40, 36, 30), dtype=np.int16)
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
    fresh = [_fresh(vol, camera=cam, step_mm=0.5, processes=processes, **kw) for kw in CASES]
    shearwarp.clear_view_cache()
    for _ in range(2):
        for kw, ref in zip(CASES, fresh):
            res = render(vol, camera=cam, step_mm=0.5, processes=processes, **kw)
            tol = 0.0 if processes == 1 else 1.0 - 0.99  # runs of slabs: termination may come later
            np.testing.assert_allclose(res.image, ref.image, rtol=0, atol=tol, err_msg=str(kw))
            if processes == 1:
                assert res.stats["samples"] == ref.stats["samples"], kw
                assert res.stats["samples_skipped"] == ref.stats["samples_skipped"], kw
            assert res.stats["samples_brute_force"] == ref.stats["samples_brute_force"], kw
    assert len(shearwarp._VIEW_CACHE) == 1  # every mode here samples planes at the same offset


def test_the_same_geometry_with_other_voxels_renders_those_voxels():
    """The cache key is the geometry: a volume of the same grid but other values re-uses the plan and
    still shows its own values (the brick grid is per voxel array)."""
    a = blob_volume(n=(32, 32, 28), dtype=np.float32)
    b = Volume(np.ascontiguousarray(a.voxels[::-1]), spacing_mm=a.spacing_mm, modality="CT")
    cam = view_camera(a, view=None, azimuth_deg=40, elevation_deg=10, size=40)
    ref_b = _fresh(b, camera=cam, mode="mip", step_mm=0.7)
    shearwarp.clear_view_cache()
    render(a, camera=cam, mode="mip", step_mm=0.7)
    res_b = render(b, camera=cam, mode="mip", step_mm=0.7)
    assert len(shearwarp._VIEW_CACHE) == 1
    np.testing.assert_array_equal(res_b.image, ref_b.image)


def test_a_changed_view_is_a_new_plan_and_the_cache_stays_bounded():
    vol = blob_volume(n=(30, 30, 24), dtype=np.int16)
    cls = ramp_classifier(-600, 400, 0.2)
    for k, az in enumerate([0, 15, 30, 45, 60, 75]):
        cam = view_camera(vol, view=None, azimuth_deg=az, elevation_deg=5, size=32)
        res = render(vol, camera=cam, mode="dvr", tf=cls, step_mm=0.8)
        ref = _fresh(vol, camera=cam, mode="dvr", tf=cls, step_mm=0.8)
        np.testing.assert_array_equal(res.image, ref.image)
        assert len(shearwarp._VIEW_CACHE) <= shearwarp.VIEW_CACHE_SIZE
    # other steps, sizes, clip boxes and perspective are other views
    cam = view_camera(vol, view="ap", size=32)
    shearwarp.clear_view_cache()
    render(vol, camera=cam, mode="mip", step_mm=0.8)
    render(vol, camera=cam, mode="mip", step_mm=0.6)
    assert len(shearwarp._VIEW_CACHE) == 2
    c = vol.index_to_patient((np.asarray(vol.shape) - 1) / 2.0)
    box = (tuple(c - 5.0), tuple(c + 5.0))
    clipped = render(vol, camera=cam, mode="mip", step_mm=0.8, clip_box_mm=box)
    np.testing.assert_array_equal(clipped.image, _fresh(vol, camera=cam, mode="mip", step_mm=0.8,
                                                        clip_box_mm=box).image)


def test_cached_plan_arrays_are_read_only():
    """Every render of a view shares the plan's arrays: writing into one is an error, not a silent
    change of the next render."""
    vol = blob_volume(n=(24, 24, 20), dtype=np.int16)
    cam = view_camera(vol, view="lateral", size=32)
    render(vol, camera=cam, mode="mip", step_mm=0.8)
    (plan,) = shearwarp._VIEW_CACHE.values()
    assert not plan.mf.flags.writeable and not plan.me.flags.writeable
    with pytest.raises(ValueError):
        plan.mf[0, 0] = 1
    shearwarp.VIEW_CACHE_SIZE, old = 0, shearwarp.VIEW_CACHE_SIZE
    try:
        render(vol, camera=cam, mode="mip", step_mm=0.8)
        assert len(shearwarp._VIEW_CACHE) == 0  # size 0: nothing kept
    finally:
        shearwarp.VIEW_CACHE_SIZE = old


def test_the_cache_keeps_to_its_memory_budget():
    vol = blob_volume(n=(24, 24, 20), dtype=np.int16)
    old = shearwarp.VIEW_CACHE_MAX_MB
    shearwarp.VIEW_CACHE_MAX_MB = 1e-3  # about 1 kB: only the view just asked for stays
    try:
        for az in (0, 20, 40):
            render(vol, camera=view_camera(vol, view=None, azimuth_deg=az, elevation_deg=0, size=32),
                   mode="mip", step_mm=0.8)
            assert len(shearwarp._VIEW_CACHE) == 1
        (plan,) = shearwarp._VIEW_CACHE.values()
        assert shearwarp._held_bytes(plan) > 1000
    finally:
        shearwarp.VIEW_CACHE_MAX_MB = old


def test_renders_from_several_threads_share_the_cache_safely():
    """Threads rendering overlapping views at once (a preview beside a batch) get their fresh images."""
    from concurrent.futures import ThreadPoolExecutor

    vol = blob_volume(n=(28, 28, 24), dtype=np.int16)
    cams = [view_camera(vol, view=None, azimuth_deg=az, elevation_deg=10, size=32) for az in (0, 25, 50, 75, 100)]
    refs = [_fresh(vol, camera=c, mode="dvr", tf="CT-Bone", step_mm=0.8).image for c in cams]
    shearwarp.clear_view_cache()
    jobs = [k % len(cams) for k in range(30)]
    with ThreadPoolExecutor(max_workers=4) as pool:
        images = list(pool.map(lambda k: render(vol, camera=cams[k], mode="dvr", tf="CT-Bone", step_mm=0.8,
                                                processes=1).image, jobs))
    for k, img in zip(jobs, images):
        np.testing.assert_array_equal(img, refs[k])
    assert len(shearwarp._VIEW_CACHE) <= shearwarp.VIEW_CACHE_SIZE
