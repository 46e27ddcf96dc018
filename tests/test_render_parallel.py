"""Forked worker processes of the slice-order engine, and the BLAS-free small linear algebra.

Every forked render must give the image of the one-process render: the bands are independent
rays, so only summation order may differ.
"""

from __future__ import annotations

import os
import signal
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _render_helpers import blob_volume, empty_view_cache, needs_fork, ramp_classifier  # noqa: F401 (fixture)
from voxel_voyage.core.errors import ValidationError
from voxel_voyage.core.render import Importance, render, view_camera
from voxel_voyage.core.render import parallel
from voxel_voyage.core.small_linalg import inv3, rows_dot, rows_times

# Each test starts without cached views: a view rendered before in more than one band would bring
# the band cut it learned (shearwarp._BandBalance), which may stop terminated rays elsewhere
pytestmark = pytest.mark.usefixtures("empty_view_cache")


@pytest.fixture(scope="module")
def colon():
    from voxel_voyage.core.phantom import colon_phantom

    return colon_phantom(size=64, seed=1)


# ----------------------------------------------------------------------------- renders
@needs_fork
@pytest.mark.parametrize("mode", ["mip", "minip", "xray", "average", "dvr", "iso", "contour"])
def test_two_processes_give_the_image_of_one(mode):
    vol = blob_volume(dtype=np.float32)
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
    kw = dict(mode=mode, tf=cls if mode in ("dvr", "iso", "contour") else None, step_mm=0.5)
    one = render(vol, camera=cam, processes=1, **kw)
    two = render(vol, camera=cam, processes=2, **kw)
    assert one.stats["processes"] == 1
    assert two.stats["processes"] == 2
    np.testing.assert_allclose(two.image, one.image, rtol=1e-6, atol=2e-6)  # float32 rounding
    assert two.stats["samples_brute_force"] == one.stats["samples_brute_force"]
    for key in one.extras:
        np.testing.assert_allclose(two.extras[key], one.extras[key], rtol=1e-6, atol=2e-6)


@needs_fork
def test_forked_bands_on_the_phantom_with_effort_control(colon):
    vol, truth = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    for kw in (dict(mode="dvr", tf="CT-Colon-Wall"), dict(mode="dvr", tf="CT-Bone", shading="post", beta=4),
               dict(mode="mip", skipping=True), dict(mode="dvr", tf="CT-Bone", perspective=True)):
        kw = dict(kw)
        c = cam
        if kw.pop("perspective", False):
            c = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64, perspective=True, fov_deg=30)
        one = render(vol, camera=c, step_mm=1.0, processes=1, **kw)
        four = render(vol, camera=c, step_mm=1.0, processes=4, **kw)
        assert four.stats["processes"] >= 2
        # beta-acceleration's coarse tiles are composited in compact regions, whose boxes depend on
        # the bands: rays that early termination stopped may stop at another plane there; and a depth
        # run behind others stops its rays by their states as last read (_run_depth_chunks)
        tol = (1.0 - 0.99) if kw.get("beta") or four.stats.get("depth_runs", 0) > 1 else 2e-6
        np.testing.assert_allclose(four.image, one.image, rtol=1e-6, atol=tol)
        for key in ("samples_brute_force", "samples", "samples_skipped", "rays_terminated_early"):
            assert four.stats[key] >= 0
        assert four.stats["samples_brute_force"] == one.stats["samples_brute_force"]
    # importance: the focus mask comes back from the children too
    imp = Importance(sphere_mm=(tuple(truth.polyp_centers_mm[0]), 25.0), context_factor=4)
    one = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, importance=imp, processes=1)
    two = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, importance=imp, processes=2)
    if two.stats.get("depth_runs", 0) > 1:
        # a run behind may take samples of a ray the runs in front stop (_run_depth_chunks): within
        # the early-termination bound, and such rays may count as having sampled the focus
        np.testing.assert_allclose(two.image, one.image, rtol=1e-6, atol=1.0 - 0.99)
        assert np.all(two.extras["focus_mask"] >= one.extras["focus_mask"])
    else:
        np.testing.assert_allclose(two.image, one.image, rtol=1e-6, atol=2e-6)  # float32 rounding
        np.testing.assert_array_equal(two.extras["focus_mask"], one.extras["focus_mask"])


@needs_fork
@pytest.mark.parametrize("mode", ["mip", "minip", "xray", "average"])
def test_order_free_modes_split_the_slabs_between_processes(colon, mode):
    """MIP, MinIP, X-ray and average hand whole slabs to the workers and merge partial states: the
    same image (max and min exactly, sums to float rounding), every slab rendered exactly once (no
    plane resampled twice), skipping still counted."""
    vol, truth = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    one = render(vol, camera=cam, mode=mode, step_mm=0.5, processes=1)
    two = render(vol, camera=cam, mode=mode, step_mm=0.5, processes=2)
    assert two.stats["processes"] == 2
    if mode in ("mip", "minip"):
        np.testing.assert_array_equal(two.image, one.image)  # max and min are exact in any order
    else:
        np.testing.assert_allclose(two.image, one.image, rtol=1e-5, atol=1e-5)  # sums in another order
    np.testing.assert_array_equal(two.extras["coverage"], one.extras["coverage"])
    assert two.stats["slabs"] == one.stats["slabs"] > 1
    assert two.stats["samples_brute_force"] == one.stats["samples_brute_force"]
    s2 = two.stats
    assert s2["samples"] + s2["samples_skipped"] + s2["samples_coarsened"] == s2["samples_brute_force"]
    # the focus mask of importance sampling is merged from both workers
    imp = Importance(sphere_mm=(tuple(truth.polyp_centers_mm[0]), 25.0), context_factor=4)
    one = render(vol, camera=cam, mode=mode, step_mm=1.0, importance=imp, processes=1)
    two = render(vol, camera=cam, mode=mode, step_mm=1.0, importance=imp, processes=2)
    np.testing.assert_allclose(two.image, one.image, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(two.extras["focus_mask"], one.extras["focus_mask"])


def test_a_peer_state_lets_a_worker_skip_more_without_changing_the_merged_image(colon, monkeypatch):
    """What a slab-sharing worker gains from the other workers' partial maxima, without forking: a
    peer that already holds the final maxima lets the worker skip more, and max-merging their states
    still gives the whole image."""
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.bricks import brick_grid
    from voxel_voyage.core.render.geometry import clip_region
    from voxel_voyage.core.render import shearwarp
    from voxel_voyage.core.render.shearwarp import _BAND_STATS, ShearWarpPlan, _run_slabs

    monkeypatch.setattr(shearwarp, "REGION_OVERHEAD_TILES", 0.0)  # a small image: let single tiles count
    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    mode = build_mode("mip", classifier=None)
    plan = ShearWarpPlan(vol, cam, clip_region(vol), 1.0, plane_offset=mode.plane_offset)
    kw = dict(interpolation="linear", skipping=True, bricks=brick_grid(vol.voxels, brick=8), beta=None,
              importance=None, labels=None, focus_labels=None, dense_fraction=None, progress=None)

    def run(**extra):
        st = mode.init_state((plan.NA, plan.NB))
        stats = {k: 0 for k in _BAND_STATS}
        _run_slabs(plan, vol, mode, st, stats, **kw, **extra)
        return st, stats

    whole, s_whole = run()
    n = s_whole["slabs"]
    assert n >= 4
    front = list(range(n // 2))  # the front slabs: air before the body, where a worker alone has no maximum yet
    alone, s_alone = run(slab_ids=front)
    helped, s_helped = run(slab_ids=front, peer_states=[whole])
    assert s_alone["slabs"] == s_helped["slabs"] == len(front)
    assert s_helped["samples"] < s_alone["samples"]
    # what the helped worker left out could not raise any maximum
    np.testing.assert_array_equal(np.maximum(whole["acc"], helped["acc"]), whole["acc"])
    np.testing.assert_array_equal(np.maximum(whole["acc"], alone["acc"]), whole["acc"])
    with pytest.raises(ValueError, match="slab 99 of a plan"):
        run(slab_ids=[99])


def test_front_to_back_compositing_does_not_claim_to_be_order_free():
    from voxel_voyage.core.render.api import build_mode

    cls = ramp_classifier(-600, 400, 0.2)
    comp = build_mode("dvr", classifier=cls)
    assert not comp.order_free
    with pytest.raises(NotImplementedError, match="composites in order"):
        comp.combine({}, {})
    assert all(build_mode(m, classifier=None).order_free for m in ("mip", "minip", "xray", "average"))


@needs_fork
def test_a_work_queue_hands_each_task_to_exactly_one_process():
    import time

    def worker():
        got = []
        for task in queue:
            got.append(task)
            time.sleep(0.0005)
        return got

    with parallel.WorkQueue(range(300)) as queue:
        parts = parallel.run_forked([worker, worker, worker])
    taken = [t for part in parts for t in part]
    assert sorted(taken) == list(range(300))  # every task once, none twice
    assert all(part == sorted(part) for part in parts)  # each worker takes them in queue order
    assert sum(1 for part in parts if part) >= 2  # the children took some too
    _assert_no_children_left()


@needs_fork
def test_shaded_composite_splits_the_depth_between_processes(colon, monkeypatch):
    """Shaded and unshaded DVR hand runs of consecutive slabs to the workers and merge them front to back with
    the over operator: without early termination the image of one process (float rounding); with it,
    rays behind another run may go on a little longer, so pixels move by less than 1 - threshold."""
    from voxel_voyage.core.render import shearwarp

    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    cls = ramp_classifier(-300, 200, 0.5, shading={"enabled": True})
    # this table stops many rays early: the renders would take row bands by themselves
    monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED", 1.0)
    monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", 1.0)
    # runs behind read the runs in front every slab, or every few slabs (stale between: safe)
    for (shading, et), every in zip((("post", None), ("post", 0.99), (None, None), (None, 0.99), ("post", 0.99),
                                     (None, 0.99)), (4, 4, 4, 4, 1, 1)):
        monkeypatch.setattr(shearwarp, "FRONT_READ_EVERY_SLABS", every)
        kw = dict(mode="dvr", tf=cls, step_mm=0.5, shading=shading)
        one = render(vol, camera=cam, processes=1, early_termination=et, **kw)
        two = render(vol, camera=cam, processes=2, early_termination=et, **kw)
        assert two.stats["processes"] == 2
        assert two.stats["depth_runs"] >= 2
        assert two.stats["slabs"] == one.stats["slabs"] > 2  # every slab rendered once
        assert two.stats["samples_brute_force"] == one.stats["samples_brute_force"]
        if et is None:
            np.testing.assert_allclose(two.image, one.image, rtol=1e-5, atol=1e-5)
            assert two.stats["samples"] == one.stats["samples"]
        else:
            assert one.stats["rays_terminated_early"] > 0  # the case is real
            assert np.abs(two.image - one.image).max() <= (1.0 - et) + 1e-5
            assert one.stats["samples"] <= two.stats["samples"] <= two.stats["samples_brute_force"]
            assert two.stats["rays_terminated_early"] > 0


@needs_fork
@pytest.mark.parametrize("variant", ["contour", "gradient_modulation", "preintegrated", "preintegrated_unshaded",
                                     "unshaded", "preclassified", "preshaded", "perspective", "importance"])
def test_depth_runs_of_every_composite_variant_merge_to_the_one_process_image(colon, variant):
    vol, truth = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    cls = ramp_classifier(-300, 200, 0.5, shading={"enabled": True})
    kw = dict(mode="dvr", tf=cls, shading="post", step_mm=1.0, early_termination=None)
    if variant == "contour":
        kw.update(mode="contour", shading=None)
    elif variant == "gradient_modulation":
        kw.update(shading=None, gradient_modulation=True)
    elif variant == "preintegrated":
        kw.update(tf="CT-Bone", preintegrated=True)
    elif variant == "preintegrated_unshaded":
        kw.update(tf="CT-Bone", preintegrated=True, shading=None)
    elif variant == "unshaded":
        kw.update(shading=None)
    elif variant in ("preclassified", "preshaded"):
        kw.update(classification="pre", shading="pre" if variant == "preshaded" else None)
    elif variant == "perspective":
        cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64, perspective=True, fov_deg=30)
    else:
        kw.update(importance=Importance(sphere_mm=(tuple(truth.polyp_centers_mm[0]), 25.0), context_factor=4))
    one = render(vol, camera=cam, processes=1, **kw)
    two = render(vol, camera=cam, processes=2, **kw)
    assert two.stats["depth_runs"] >= 2
    np.testing.assert_allclose(two.image, one.image, rtol=1e-5, atol=1e-5)
    for key in one.extras:
        np.testing.assert_allclose(two.extras[key], one.extras[key], rtol=1e-5, atol=1e-5)


@needs_fork
def test_depth_runs_are_taken_only_where_they_pay(colon, monkeypatch):
    """Row bands stay with beta-acceleration and where an opacity lower bound says that many bricks
    lie behind what stops the rays (the runs behind could not know it): above 0.1 of them shaded,
    above 0.05 unshaded (row bands repeat less work there)."""
    from voxel_voyage.core.render import shearwarp
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.bricks import brick_grid

    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=64)
    clear = ramp_classifier(-300, 200, 0.05, shading={"enabled": True})
    dense = ramp_classifier(-1100, -1050, 1.0, step_edge=True, shading={"enabled": True})  # opaque fog, air too
    base = dict(mode="dvr", step_mm=1.0, processes=2)
    assert "depth_runs" in render(vol, camera=cam, tf=clear, shading="post", **base).stats
    assert "depth_runs" in render(vol, camera=cam, tf=clear, shading=None, **base).stats
    assert "depth_runs" not in render(vol, camera=cam, tf=clear, shading="post", beta=4, **base).stats
    assert "depth_runs" not in render(vol, camera=cam, tf=dense, shading="post", **base).stats
    assert "depth_runs" not in render(vol, camera=cam, tf=dense, shading=None, **base).stats
    # the two limits apply apart: an unshaded render takes bands once its own limit is below the share
    monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", -1.0)
    assert "depth_runs" not in render(vol, camera=cam, tf=clear, shading=None, **base).stats
    assert "depth_runs" in render(vol, camera=cam, tf=clear, shading="post", **base).stats
    grid = brick_grid(vol.voxels, brick=8)
    mode_dense = build_mode("dvr", classifier=dense, shading="post")
    mode_clear = build_mode("dvr", classifier=clear, shading="post")
    for axis in range(3):
        for sigma in (1.0, -1.0):
            assert mode_dense.occluded_share(grid, axis, sigma, 8.0) > 0.5
            assert mode_clear.occluded_share(grid, axis, sigma, 8.0) < 0.05
    assert build_mode("dvr", classifier=dense, early_termination=None).occluded_share(grid, 0, 1.0, 8.0) == 0.0


def test_the_occluded_share_counts_the_bricks_behind_an_opaque_layer():
    """Analytic case: bricks 8 mm deep, opacity 0.5 per mm (extinction ln 2 per mm) from 0 HU up.  One
    brick of 100 HU alone has optical depth 8 ln 2 = 5.5 > -ln(1 - 0.99), so everything behind it
    is occluded; bricks that also hold air (least extinction 0) matter but bound nothing."""
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.bricks import BrickGrid

    cls = ramp_classifier(0.0, 1.0, 0.5, step_edge=True)
    vmax = np.full((3, 3, 6), 100.0, np.float32)
    vmin = vmax.copy()
    grid = BrickGrid(brick=8, vmin=vmin, vmax=vmax, shape=(24, 24, 48))
    mode = build_mode("dvr", classifier=cls)
    assert mode.occluded_share(grid, 2, 1.0, 8.0) == pytest.approx(5 / 6)  # all behind the first layer
    vmin[...] = -1000.0
    vmin[:, :, 1] = 100.0  # only layer 1 is surely opaque
    assert mode.occluded_share(grid, 2, 1.0, 8.0) == pytest.approx(4 / 6)  # layers 2-5
    assert mode.occluded_share(grid, 2, -1.0, 8.0) == pytest.approx(1 / 6)  # from behind: layer 0
    # along the layer: only its own columns are stopped, after their first brick (2 of 3, in 3 of 18 columns)
    assert mode.occluded_share(grid, 0, 1.0, 8.0) == pytest.approx(6 / 54)
    assert mode.occluded_share(grid, 2, 1.0, 0.5) == 0.0  # half a millimetre does not stop a ray
    vmax[:, :, 3:] = -1000.0  # air only: these bricks do not matter at all
    assert mode.occluded_share(grid, 2, 1.0, 8.0) == pytest.approx(1 / 3)


def test_the_occluded_share_is_remembered_with_the_grid_by_the_tables_content(colon, monkeypatch):
    """Every render makes its classifier afresh: the share found for one is found again for an equal
    table (no second pass over the grid) and computed anew for another table or another grid."""
    from voxel_voyage.core.render import shearwarp
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.bricks import brick_grid
    from voxel_voyage.core.render.geometry import clip_region

    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=48)
    plan = shearwarp.view_plan(vol, cam, clip_region(vol), 1.0)
    voxels = vol.voxels.copy()  # a grid of its own: other tests' renders filled the volume's
    grid = brick_grid(voxels, brick=8)
    calls = []
    composite = type(build_mode("dvr", classifier=ramp_classifier(-300, 200, 0.05)))
    real = composite.occluded_share

    def counted(self, *a):
        calls.append(self.cls.fingerprint)
        return real(self, *a)

    monkeypatch.setattr(composite, "occluded_share", counted)
    modes = [build_mode("dvr", classifier=ramp_classifier(-300, 200, 0.05), shading="post") for _ in range(2)]
    other = build_mode("dvr", classifier=ramp_classifier(-1100, -1050, 1.0, step_edge=True), shading="post")
    assert modes[0].cls is not modes[1].cls and modes[0].cls.fingerprint == modes[1].cls.fingerprint
    assert other.cls.fingerprint != modes[0].cls.fingerprint
    got = [shearwarp._depth_runs_pay(plan, m, grid) for m in (*modes, other, other)]
    assert got == [True, True, False, False]
    assert len(calls) == 2  # one for each table
    more = vol.voxels.copy()
    assert shearwarp._depth_runs_pay(plan, modes[0], brick_grid(more, brick=8)) and len(calls) == 3


def test_merging_a_run_behind_in_place_gives_the_copying_merge():
    from voxel_voyage.core.render.api import build_mode

    mode = build_mode("dvr", classifier=ramp_classifier(-300, 200, 0.05))
    rng = np.random.default_rng(3)
    alpha = rng.random((5, 7, 1)).astype(np.float32)
    front = {"rgba": np.concatenate([rng.random((5, 7, 3)).astype(np.float32) * alpha, alpha], axis=-1)}
    back = {"rgba": rng.random((5, 7, 4)).astype(np.float32)}
    want = front["rgba"] + back["rgba"] * (1.0 - front["rgba"][..., 3:])
    kept = back["rgba"].copy()
    a = {"rgba": front["rgba"].copy()}
    mode.merge_behind(a, back)
    np.testing.assert_array_equal(back["rgba"], kept)  # not consumed: unchanged
    b = {"rgba": front["rgba"].copy()}
    mode.merge_behind(b, back, consume=True)
    np.testing.assert_allclose(a["rgba"], want, rtol=1e-6)
    np.testing.assert_array_equal(b["rgba"], a["rgba"])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 3.0, allow_nan=False, width=32), min_size=2, max_size=80),
       st.lists(st.tuples(st.floats(-1100, 3100), st.floats(0, 2000)), min_size=1, max_size=30))
def test_min_tau_between_is_the_least_extinction_of_the_entries_used(taus, ranges):
    from voxel_voyage.core.render.api import make_classifier

    n = len(taus)
    cls = make_classifier(rgb=np.ones((n, 3), np.float32), alpha_per_mm=np.asarray(taus, np.float32),
                          hu_min=-1024.0, hu_max=3071.0)
    lo = np.array([r[0] for r in ranges])
    hi = lo + np.array([r[1] for r in ranges])
    got = cls.min_tau_between(lo, hi)
    i0 = np.clip(np.floor(lo * cls.scale + cls.offset), 0, n - 1).astype(int)
    i1 = np.maximum(np.clip(np.floor(hi * cls.scale + cls.offset), 0, n - 1).astype(int), i0)
    want = np.array([cls.tau[a:b + 1].min() for a, b in zip(i0, i1)], np.float32)
    np.testing.assert_array_equal(got, want)
    # zero least extinction exactly where the range touches a transparent entry
    assert np.all((got == 0) >= cls.zero_between(lo, hi))


@needs_fork
def test_stealing_ranges_hand_out_consecutive_runs_each_task_once():
    """Workers of unequal speed: every task goes to exactly one range, each range is a run of
    consecutive tasks taken in order, and the ranges sorted by their first task tile 0..n."""
    import time

    n_tasks = 120
    with parallel.StealingRanges([(0, 60), (60, 120)], max_ranges=40) as ranges:

        def worker(me, delay):
            def f():
                got = []
                r = me
                while r is not None:
                    while True:
                        t = ranges.take(r)
                        if t is None:
                            break
                        got.append((r, t))
                        time.sleep(delay)
                    r = ranges.steal()
                return got
            return f

        parts = parallel.run_forked([worker(0, 0.004), worker(1, 0.0005)])
        starts = {r: ranges.start(r) for r in range(ranges.n_ranges)}
    taken = sorted(t for part in parts for _, t in part)
    assert taken == list(range(n_tasks))
    by_range = {}
    for part in parts:
        for r, t in part:
            by_range.setdefault(r, []).append(t)
    assert len(by_range) > 2  # the fast worker stole from the slow one
    for r, ts in by_range.items():
        assert ts == list(range(ts[0], ts[0] + len(ts)))
        assert ts[0] == starts[r]
    runs = sorted(by_range.values(), key=lambda ts: ts[0])
    assert [t for ts in runs for t in ts] == list(range(n_tasks))
    with pytest.raises(ValueError, match="below the 2 initial ranges"):
        parallel.StealingRanges([(0, 1), (1, 2)], max_ranges=1)
    _assert_no_children_left()


def test_a_thief_takes_the_larger_back_part_and_a_last_task_whole():
    """Its victim is busy with a task it took already: of 3 tasks left the thief takes 2, of 4 the
    back 2, and a single task left is taken whole (a worker then never waits on a task no one has
    started); None only where no range has a task left."""
    with parallel.StealingRanges([(0, 4)], max_ranges=8) as ranges:
        assert ranges.take(0) == 0  # 1, 2, 3 left
        r = ranges.steal()
        assert (ranges.start(r), ranges.take(r)) == (2, 2)
        assert ranges.take(0) == 1 and ranges.take(0) is None
        last = ranges.steal()  # 3 is left, not started
        assert (ranges.start(last), ranges.take(last), ranges.take(last), ranges.take(r)) == (3, 3, None, None)
        assert ranges.steal() is None
        assert sorted(ranges.start(q) for q in range(ranges.n_ranges)) == [0, 2, 3]
    with parallel.StealingRanges([(0, 5)], max_ranges=8) as ranges:
        assert ranges.take(0) == 0  # 1, 2, 3, 4 left
        r = ranges.steal()
        assert (ranges.start(r), ranges.take(r), ranges.take(r), ranges.take(r)) == (3, 3, 4, None)
        assert (ranges.take(0), ranges.take(0), ranges.take(0)) == (1, 2, None)


def test_a_work_queue_ends_instead_of_blocking_and_refuses_what_does_not_fit():
    with parallel.WorkQueue([]) as queue:
        assert queue.take() is None
    queue = parallel.WorkQueue([7, 3])
    assert list(queue) == [7, 3]
    assert queue.take() is None
    queue.close()
    assert queue.take() is None
    with pytest.raises(ValueError, match="at most 16384 tasks"):
        parallel.WorkQueue(range(20000))


def test_processes_is_validated_and_chosen():
    vol = blob_volume(dtype=np.float32)
    cam = view_camera(vol, view="ap", size=24)
    with pytest.raises(ValidationError, match="processes"):
        render(vol, camera=cam, mode="mip", processes=0)
    # automatic: a small render stays in this process
    assert render(vol, camera=cam, mode="mip").stats["processes"] == 1
    assert parallel.choose_processes(None, 10) == 1
    assert parallel.choose_processes(1, 10 ** 9) == 1
    with pytest.raises(ValueError):
        parallel.choose_processes(0, 10)


def test_automatic_choice_forks_large_renders_only_where_safe(monkeypatch):
    big = parallel.AUTO_MIN_SAMPLES
    monkeypatch.delitem(sys.modules, "bpy", raising=False)
    monkeypatch.setattr(parallel, "fork_available", lambda: True)
    monkeypatch.setattr(parallel, "_cpu_count", lambda: 8)
    assert parallel.choose_processes(None, big) == parallel.AUTO_MAX_PROCESSES
    assert parallel.choose_processes(None, big - 1) == 1
    monkeypatch.setattr(parallel, "_cpu_count", lambda: 1)
    assert parallel.choose_processes(None, big) == 1
    monkeypatch.setattr(parallel, "_cpu_count", lambda: 8)
    monkeypatch.setitem(sys.modules, "bpy", object())  # inside Blender: never automatically
    assert parallel.choose_processes(None, big) == 1
    assert parallel.choose_processes(3, big) == 3  # asked for explicitly
    monkeypatch.setattr(parallel, "fork_available", lambda: False)
    assert parallel.choose_processes(3, big) == 1


def test_where_fork_is_unavailable_an_explicit_count_renders_in_one_process(monkeypatch):
    monkeypatch.setattr(parallel, "fork_available", lambda: False)
    vol = blob_volume(dtype=np.float32)
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
    r = render(vol, camera=cam, mode="mip", processes=2, step_mm=0.5)
    assert r.stats["processes"] == 1


# ----------------------------------------------------------------------------- run_forked
@needs_fork
def test_run_forked_returns_values_and_shared_arrays_in_order():
    bufs = [parallel.shared_empty((3, 4), np.float32) for _ in range(3)]

    def job(n):
        def f():
            bufs[n][...] = n + 1
            return {"n": n, "pid": os.getpid()}
        return f

    out = parallel.run_forked([job(n) for n in range(3)])
    assert [o["n"] for o in out] == [0, 1, 2]
    assert out[0]["pid"] == os.getpid() and len({o["pid"] for o in out}) == 3
    for n, b in enumerate(bufs):
        assert np.all(b == n + 1)
    assert parallel.run_forked([]) == []


@needs_fork
def test_a_failing_child_raises_its_error_with_its_traceback_here():
    def bad():
        raise ValueError("band 1 broke")

    with pytest.raises(parallel.WorkerError, match="ValueError: band 1 broke") as info:
        parallel.run_forked([lambda: 1, bad, lambda: 3])
    assert "Traceback" in str(info.value)
    _assert_no_children_left()


@needs_fork
def test_a_killed_child_is_reported_by_its_signal():
    def die():
        os.kill(os.getpid(), signal.SIGKILL)

    with pytest.raises(parallel.WorkerError, match="signal 9"):
        parallel.run_forked([lambda: 0, die])
    _assert_no_children_left()


@needs_fork
def test_when_the_parent_job_fails_the_children_are_stopped_and_reaped():
    import time

    def slow():
        time.sleep(30)
        return 1

    def bad():
        raise KeyError("parent band")

    t0 = time.perf_counter()
    with pytest.raises(KeyError, match="parent band"):
        parallel.run_forked([bad, slow, slow])
    assert time.perf_counter() - t0 < 10
    _assert_no_children_left()


@needs_fork
def test_where_fork_fails_the_jobs_run_here(monkeypatch):
    real_fork = os.fork
    calls = []

    def fork_once():
        calls.append(1)
        if len(calls) > 1:
            raise OSError(12, "Cannot allocate memory")
        return real_fork()

    monkeypatch.setattr(os, "fork", fork_once)
    bufs = [parallel.shared_empty((2,), np.float32) for _ in range(4)]

    def job(n):
        def f():
            bufs[n][...] = n
            return n
        return f

    info = {}
    assert parallel.run_forked([job(n) for n in range(4)], info=info) == [0, 1, 2, 3]
    assert info["forked"] == 1
    for n, b in enumerate(bufs):
        assert np.all(b == n)
    monkeypatch.setattr(os, "fork", real_fork)
    _assert_no_children_left()
    # and a whole render still gives the one-process image
    monkeypatch.setattr(os, "fork", lambda: (_ for _ in ()).throw(OSError(11, "Resource temporarily unavailable")))
    vol = blob_volume(dtype=np.float32)
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
    a = render(vol, camera=cam, mode="mip", step_mm=0.5, processes=1)
    b = render(vol, camera=cam, mode="mip", step_mm=0.5, processes=2)
    np.testing.assert_allclose(b.image, a.image, rtol=1e-6, atol=2e-6)
    assert b.stats["processes"] == 1  # what really ran
    # depth runs too: the parent takes the other runs over by stealing them
    cls = ramp_classifier(-600, 400, 0.2, shading={"enabled": True})
    a = render(vol, camera=cam, mode="dvr", tf=cls, shading="post", step_mm=0.5, processes=1)
    b = render(vol, camera=cam, mode="dvr", tf=cls, shading="post", step_mm=0.5, processes=2)
    assert b.stats["depth_runs"] >= 2 and b.stats["processes"] == 1
    assert b.stats["slabs"] == a.stats["slabs"]
    np.testing.assert_allclose(b.image, a.image, rtol=1e-5, atol=1e-5)


def _assert_no_children_left():
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)


# ----------------------------------------------------------------------------- small linear algebra
@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=9, max_size=9))
def test_inv3_agrees_with_numpy(vals):
    m = np.array(vals).reshape(3, 3)
    try:
        ref = np.linalg.inv(m)
        cond = np.linalg.cond(m)
    except np.linalg.LinAlgError:
        ref, cond = None, np.inf
    if not np.isfinite(cond) or cond > 1e8:
        return  # near-singular: either may refuse, neither result is meaningful
    np.testing.assert_allclose(inv3(m) @ m, np.eye(3), atol=1e-6 * cond)
    np.testing.assert_allclose(inv3(m), ref, rtol=1e-6, atol=1e-9 * cond * np.abs(ref).max())


def test_inv3_refuses_singular_and_misshapen_matrices():
    with pytest.raises(np.linalg.LinAlgError):
        inv3(np.zeros((3, 3)))
    with pytest.raises(np.linalg.LinAlgError):
        inv3([[1, 2, 3], [2, 4, 6], [0, 0, 1]])
    with pytest.raises(ValueError):
        inv3(np.eye(2))
    a = np.diag([0.7, 0.7, 2.5]) @ np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(inv3(a), np.linalg.inv(a), rtol=1e-12)


def test_rows_products_equal_matmul():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 7, 3))
    m = rng.normal(size=(3, 3))
    v = rng.normal(size=3)
    np.testing.assert_allclose(rows_times(x, m), x @ m, rtol=1e-12)
    np.testing.assert_allclose(rows_dot(x, v), x @ v, rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_fronts=st.integers(1, 3), termination=st.sampled_from([0.5, 0.9, 0.99, 1.0]))
def test_a_run_behind_stops_its_rays_where_the_light_of_all_runs_up_to_it_falls_to_the_threshold(seed, n_fronts,
                                                                                                    termination):
    """``Composite.front_limit`` / ``alive_behind``: a ray behind fronts of transmittance T goes on
    while T (1 - alpha) > 1 - termination (float64 reference; within float32 rounding of that
    boundary either answer is right), fronts that let no light through stop every ray behind them,
    and clear fronts leave ``alive``."""
    from voxel_voyage.core.render.modes import Composite

    rng = np.random.default_rng(seed)
    mode = Composite(ramp_classifier(-600, 400, 0.2), termination=termination)
    shape = (7, 9)

    def state(alpha):
        rgba = np.zeros(shape + (4,), np.float32)
        rgba[..., 3] = alpha
        return {"rgba": rgba}

    def alphas():
        a = rng.random(shape).astype(np.float32)
        a[rng.random(shape) < 0.2] = 0.0
        a[rng.random(shape) < 0.1] = 1.0
        return a

    fronts = [state(alphas()) for _ in range(n_fronts)]
    own = state(alphas())
    limit = mode.front_limit(fronts)
    got = mode.alive_behind(own, limit)
    trans = np.prod([1.0 - f["rgba"][..., 3].astype(np.float64) for f in fronts], axis=0)
    light = trans * (1.0 - own["rgba"][..., 3].astype(np.float64))
    want = light > 1.0 - termination
    near = np.abs(light - (1.0 - termination)) <= 1e-6
    assert np.array_equal(got[~near], want[~near])
    assert not np.any(got[trans == 0.0])
    clear = [state(np.zeros(shape, np.float32))]
    np.testing.assert_array_equal(mode.alive_behind(own, mode.front_limit(clear)), mode.alive(own))
    assert mode.front_limit([]) is None
