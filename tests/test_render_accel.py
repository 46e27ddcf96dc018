"""Effort control: early termination, empty-space skipping, beta-acceleration, importance; two-level rendering;
every preset and the hard cases give finite images."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _render_helpers import blob_volume, constant_classifier, ortho_camera, ramp_classifier
from voxel_voyage.core.errors import ValidationError
from voxel_voyage.core.render import Importance, LabelObject, make_classifier, render, view_camera
from voxel_voyage.core.render.bricks import BrickGrid, brick_grid
from voxel_voyage.core.transfer import list_presets, load_preset
from voxel_voyage.core.volume import Volume

ENGINES = ["shearwarp", "raycast"]


@pytest.fixture(scope="module")
def colon():
    from voxel_voyage.core.phantom import colon_phantom

    vol, truth = colon_phantom(size=64, seed=1)
    return vol, truth


# ----------------------------------------------------------------------------- min-max bricks
def test_brick_grid_bounds_every_voxel_of_each_brick_and_its_apron():
    rng = np.random.default_rng(0)
    vox = np.asfortranarray(rng.integers(-1000, 1000, size=(21, 17, 13)).astype(np.int16))
    g = brick_grid(vox, brick=4)
    B = 4
    for bi in range(g.grid_shape[0]):
        for bj in range(g.grid_shape[1]):
            for bk in range(g.grid_shape[2]):
                blk = vox[bi * B:bi * B + B + 1, bj * B:bj * B + B + 1, bk * B:bk * B + B + 1]
                assert g.vmin[bi, bj, bk] == blk.min() and g.vmax[bi, bj, bk] == blk.max()
    assert brick_grid(vox, brick=4) is g  # cached for this voxel array


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_slab_tile_counts_equal_the_per_ray_overlaps(seed):
    """Per-tile sample counts of every slab, from one pass, equal the brute-force overlap sums."""
    from voxel_voyage.core.render.shearwarp import _slab_tile_counts, _tile_reduce

    rng = np.random.default_rng(seed)
    T = 8
    na, nb = T * int(rng.integers(1, 4)), T * int(rng.integers(1, 4))
    n = int(rng.integers(1, 30))
    mf = rng.integers(-3, n + 3, (na, nb))
    me = mf + rng.integers(-3, n, (na, nb))
    me[rng.random((na, nb)) < 0.2] = 0  # rays that miss the box
    cuts = np.sort(rng.choice(np.arange(1, n + 5), size=min(int(rng.integers(1, 6)), n + 3), replace=False))
    bounds = np.concatenate([[0], cuts]) + int(rng.integers(-2, 3))
    got = _slab_tile_counts(mf, me, bounds, T)
    assert got.shape == (bounds.size - 1, na // T, nb // T)
    for s in range(bounds.size - 1):
        ref = _tile_reduce(np.maximum(np.minimum(me, bounds[s + 1]) - np.maximum(mf, bounds[s]), 0), T, np.sum)
        np.testing.assert_array_equal(got[s], ref)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), overhead=st.sampled_from([0.0, 3.0, 20.0, float("inf")]))
def test_cover_boxes_are_tight_disjoint_and_cover_every_active_tile(seed, overhead):
    from voxel_voyage.core.render.shearwarp import _cover_boxes, _split_regions

    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(1, 14)), int(rng.integers(1, 14)))
    active = rng.random(shape) < rng.uniform(0.05, 0.9)
    if rng.random() < 0.3:  # an L-shaped blob, where one cut pays
        active[:] = False
        active[: shape[0] // 2 + 1, :] = True
        active[:, : shape[1] // 2 + 1] = True
    boxes = _cover_boxes(active, overhead)
    cover = np.zeros(shape, int)
    for a0, a1, b0, b1 in boxes:
        sub = active[a0:a1, b0:b1]
        assert sub[0].any() and sub[-1].any() and sub[:, 0].any() and sub[:, -1].any()  # tight
        cover[a0:a1, b0:b1] += 1
    assert cover.max(initial=0) <= 1  # disjoint
    assert np.all(cover[active] == 1)  # every active tile composited once
    area = sum((a1 - a0) * (b1 - b0) for a0, a1, b0, b1 in boxes)
    base = _split_regions(active)
    base_area = sum((a1 - a0) * (b1 - b0) for a0, a1, b0, b1 in base)
    assert area <= base_area
    if overhead == float("inf"):
        assert sorted(boxes) == sorted(base)  # no cut pays: the gap-separated boxes
    else:
        # every extra box saved more than it costs
        assert base_area - area >= (len(boxes) - len(base)) * overhead


def test_a_box_with_no_more_inactive_tiles_than_a_region_costs_stays_whole():
    """No cut can save more tiles than a box's inactive ones (the parts' boxes keep every active
    tile), so such a box is taken whole without looking for a cut; one more inactive tile than a
    region costs, in a corner that one cut leaves out, and the box is cut."""
    from voxel_voyage.core.render.shearwarp import _cover_boxes

    active = np.ones((10, 10), bool)
    active[:3, :4] = False  # an L: 12 inactive tiles in one corner, one cut saves all 12
    assert _cover_boxes(active, 12.0) == [(0, 10, 0, 10)]
    boxes = _cover_boxes(active, 11.0)
    assert len(boxes) == 2
    assert sum((a1 - a0) * (b1 - b0) for a0, a1, b0, b1 in boxes) == 88


@settings(max_examples=40, deadline=None)
@given(az=st.floats(-180, 180), el=st.floats(-80, 80), perspective=st.booleans(), clip=st.booleans())
def test_vectorised_valid_rectangles_equal_the_per_plane_ones(az, el, perspective, clip):
    """The slab-wide :meth:`valid_rects` gives every plane's rectangle as :meth:`valid_rect` computes it
    alone (also in front of and behind the planes, and for a band of rows)."""
    from voxel_voyage.core.render.geometry import clip_region
    from voxel_voyage.core.render.shearwarp import NotSupported, ShearWarpPlan

    vol = blob_volume(dtype=np.float32)
    cam = view_camera(vol, view=None, azimuth_deg=az, elevation_deg=el, size=40, perspective=perspective,
                      fov_deg=25)
    box = None
    if clip:  # a clip box inside the volume: rectangles smaller than the planes
        corner = vol.affine[:3, :3] @ (np.array(vol.shape) - 1.0) + vol.affine[:3, 3]
        lo, hi = np.minimum(vol.affine[:3, 3], corner), np.maximum(vol.affine[:3, 3], corner)
        box = (tuple(lo + 0.2 * (hi - lo)), tuple(lo + 0.7 * (hi - lo)))
    region = clip_region(vol, clip_box_mm=box)
    try:
        plan = ShearWarpPlan(vol, cam, region, 0.7)
    except NotSupported:
        return
    fresh = ShearWarpPlan(vol, cam, region, 0.7)
    m0, m1 = plan.m_lo - 2, plan.m_hi + 2
    assert plan.valid_rects(m0, m1) == [fresh.valid_rect(m) for m in range(m0, m1)]
    assert [plan.valid_rect(m) for m in range(m0, m1)] == [fresh.valid_rect(m) for m in range(m0, m1)]
    half = (plan.NA // plan.tile // 2) * plan.tile
    if half > 0:
        band = plan.band(0, half)  # rows of its own: remembered rectangles of the whole plan do not apply
        assert band.valid_rects(m0, m1) == [fresh.band(0, half).valid_rect(m) for m in range(m0, m1)]
    assert plan.valid_rects(5, 5) == []


def test_reclassifying_after_a_tf_change_reads_no_voxels(colon):
    vol, _ = colon
    g = brick_grid(vol.voxels, brick=8)
    # a grid detached from any voxels still classifies
    detached = BrickGrid(brick=g.brick, vmin=g.vmin.copy(), vmax=g.vmax.copy(), shape=g.shape)
    for name in ("CT-Bone", "CT-Colon-Wall", "CT-Lung"):
        cls = make_classifier(load_preset(name), hu_min=-1024, hu_max=3071, size=4096)
        empty = detached.empty_for(cls)
        assert empty.shape == g.grid_shape and empty.dtype == bool
    # and render() reuses the cached grid: no second pass
    cam = view_camera(vol, view="ap", size=32)
    r1 = render(vol, camera=cam, mode="dvr", tf="CT-Bone")
    r2 = render(vol, camera=cam, mode="dvr", tf="CT-Lung")
    assert r2.stats["setup_seconds"] < 1.0 and brick_grid(vol.voxels, brick=8) is g
    assert r1.stats["samples_skipped"] > 0


def test_a_composites_brick_scores_are_kept_with_the_grid_by_its_opacity_table(colon):
    """The transposed brick scores of a composite render stay with the brick grid, found again by
    the opacity table's content: classifiers made afresh from one preset share them, another preset
    or view axis gets its own, they cannot be written to, and the images are those of scores made
    afresh."""
    vol, _ = colon
    g = brick_grid(vol.voxels, brick=8)
    g.__dict__.pop("_brick_scores_uvp", None)
    cam = view_camera(vol, view="ap", size=32)
    first = render(vol, camera=cam, mode="dvr", tf="CT-Bone", engine="shearwarp", processes=1)
    kept = dict(g.__dict__["_brick_scores_uvp"])
    assert len(kept) == 1
    again = render(vol, camera=cam, mode="dvr", tf="CT-Bone", engine="shearwarp", processes=1)
    assert g.__dict__["_brick_scores_uvp"] == kept  # the same arrays: not made again
    np.testing.assert_array_equal(again.image, first.image)
    (scores,) = kept.values()
    assert not scores.flags.writeable
    render(vol, camera=cam, mode="dvr", tf="CT-Lung", engine="shearwarp", processes=1)
    render(vol, camera=view_camera(vol, view="lateral", size=32), mode="dvr", tf="CT-Bone", engine="shearwarp",
           processes=1)
    assert len(g.__dict__["_brick_scores_uvp"]) == 3
    g.__dict__.pop("_brick_scores_uvp")
    fresh = render(vol, camera=cam, mode="dvr", tf="CT-Bone", engine="shearwarp", processes=1)
    np.testing.assert_array_equal(fresh.image, first.image)
    # MIP's scores are its bricks' maxima: found again per render (nothing to keep)
    render(vol, camera=cam, mode="mip", engine="shearwarp", processes=1)
    assert len(g.__dict__["_brick_scores_uvp"]) == 1


@pytest.mark.parametrize("view", ["ap", "lateral", "oblique"])
def test_slab_layer_means_are_the_means_over_each_slabs_bricks(colon, view):
    """``_slab_layer_means`` (prefix sums per brick layer) against the mean over each slab's own
    block of the brick grid, of the scores and of the share above 0.5."""
    from voxel_voyage.core.render import shearwarp as sw
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.geometry import clip_region

    vol, _ = colon
    cam = (view_camera(vol, view=None, azimuth_deg=35, elevation_deg=25, size=48) if view == "oblique"
           else view_camera(vol, view=view, size=48))
    cls = make_classifier(load_preset("CT-Bone"), hu_min=-1024, hu_max=3071, size=4096)
    mode = build_mode("dvr", classifier=cls, tf=cls, shading=None)
    plan = sw.view_plan(vol, cam, clip_region(vol), 1.0)
    grid = brick_grid(vol.voxels, brick=8)
    S = sw._brick_scores_uvp(plan, mode, grid, True)
    ms, starts, ends = sw._slab_ranges(plan, mode, 8)
    lo_p, hi_p, n_bp = plan.lo_uvp[2], plan.hi_uvp[2], S.shape[2]
    want_mean, want_share = [], []
    for si in range(starts.size):
        b = sw._brick_index(plan.P_of(np.array([ms[starts[si]], ms[ends[si] - 1]])), lo_p, hi_p, 8, n_bp)
        block = S[:, :, min(b):max(b) + 1]
        want_mean.append(float(np.mean(block, dtype=np.float64)))
        want_share.append(float(np.mean(block > 0.5)))
    np.testing.assert_allclose(sw._slab_layer_means(plan, S, ms, starts, ends, 8), want_mean, rtol=1e-12)
    np.testing.assert_allclose(sw._slab_layer_means(plan, S, ms, starts, ends, 8, above=0.5), want_share, rtol=1e-12)
    assert max(want_share) > 0 and min(want_share) < 1  # the case is real: some bricks matter, not all


# ----------------------------------------------------------------------------- ERT and skipping
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("preset,view", [("CT-Colon-Wall", "ap"), ("CT-Bone", "lateral"), ("CT-Lung", "ap")])
def test_termination_and_skipping_change_no_pixel_by_more_than_1_of_255(colon, engine, preset, view):
    vol, _ = colon
    cam = view_camera(vol, view=view, size=48)
    kw = dict(mode="dvr", tf=preset, engine=engine, step_mm=2.0)
    brute = render(vol, camera=cam, early_termination=None, skipping=False, **kw)
    # threshold t bounds the change by 1 - t: 0.998 keeps it below 1/255
    fast = render(vol, camera=cam, early_termination=0.998, skipping=True, **kw)
    assert np.abs(fast.image - brute.image).max() <= 1.0 / 255
    assert fast.stats["samples"] < brute.stats["samples"]
    assert fast.stats["samples_skipped"] > 0
    assert brute.stats["samples_skipped"] == 0 and brute.stats["rays_terminated_early"] == 0
    if preset == "CT-Colon-Wall":
        assert fast.stats["rays_terminated_early"] > 0
        # the colon-wall target: at least 3x fewer samples than brute force
        assert brute.stats["samples"] >= 3 * fast.stats["samples"]


@pytest.mark.parametrize("case", ["CT-Colon-Wall shaded", "CT-Bone", "iso", "pre-integrated", "beta",
                                  "two-level"])
def test_live_rays_kept_between_slabs_give_the_image_of_finding_them_every_slab(colon, monkeypatch, case):
    """Which rays still go on (``alive``) is kept from slab to slab and found again only over the boxes
    a slab composited (and everywhere after two-level rendering's interrupts): the same image and
    counters, bit for bit, as finding it over the whole image for every slab, in every mode that
    stops rays early."""
    from voxel_voyage.core.render import shearwarp

    vol, _ = colon
    cam = view_camera(vol, view="ap" if case != "CT-Bone" else "lateral", size=48)
    kw = dict(mode="dvr", tf="CT-Colon-Wall", shading="post", step_mm=1.0)
    if case == "two-level":
        # an opaque MIP object in front, then empty bricks (skipped: the MIP segment closes there, and its
        # rays stop), then a composited object behind
        n = 40
        vox = np.full((n, n, n), -1000.0, np.float32)
        labels = np.zeros((n, n, n), np.uint8)
        vox[:, 4:8, :], labels[:, 4:8, :] = 1000.0, 2
        vox[:, 28:34, :], labels[:, 28:34, :] = 200.0, 1
        vol = Volume(vox, spacing_mm=(1.0, 1.0, 1.0), modality="CT")
        cam = view_camera(vol, view="ap", size=32)
        objects = {1: LabelObject(mode="dvr", tf=ramp_classifier(0, 400, 0.5)),
                   2: LabelObject(mode="mip", tf=ramp_classifier(0, 800, 1.0))}
        kw = dict(mode="twolevel", labels=labels, objects=objects, step_mm=1.0)
    elif case == "CT-Bone":
        kw = dict(mode="dvr", tf="CT-Bone", shading=None, step_mm=1.0, early_termination=0.3)
    elif case == "iso":
        kw = dict(mode="iso", iso_value=-500.0, step_mm=1.0)
    elif case == "pre-integrated":
        kw["preintegrated"] = True
        kw["step_mm"] = 2.0
    elif case == "beta":
        kw["beta"] = 4
    kw.update(engine="shearwarp", processes=1)
    kept = render(vol, camera=cam, **kw)
    monkeypatch.setattr(shearwarp, "KEEP_ALIVE_BETWEEN_SLABS", False)
    every = render(vol, camera=cam, **kw)
    np.testing.assert_array_equal(kept.image, every.image)
    for key in ("samples", "samples_skipped", "samples_terminated", "rays_terminated_early"):
        assert kept.stats[key] == every.stats[key], key
    assert kept.stats["rays_terminated_early"] > 0


def _composited_rows(monkeypatch):
    """A counter of the sample rows composited into states by the batched paths (their one helper)."""
    from voxel_voyage.core.render import modes

    count = {"rows": 0}
    into = modes._composite_into_rows

    def counted_into(flat, idx, rows, weigh=None):
        count["rows"] += int(np.size(idx))
        return into(flat, idx, rows, weigh)

    monkeypatch.setattr(modes, "_composite_into_rows", counted_into)
    return count


STOP_PATHS = ["batches", "shaded batches", "plane by plane", "shaded plane by plane", "compact", "shaded compact",
              "perspective", "two processes"]


def _stop_render(vol, path, monkeypatch, **kw):
    """(images, rows composited, stats, stopped rays handed to regions) of two renders by ``path``,
    with ``STOP_EACH_RAY`` off and on; the last counts the stopped rays inside the active tiles of
    the regions composited (one process), where the render stops each ray."""
    from voxel_voyage.core.render import parallel, shearwarp

    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48,
                      perspective=path == "perspective", **({"fov_deg": 30} if path == "perspective" else {}))
    if path.startswith("shaded"):
        kw["shading"] = "post"
    if path.endswith("plane by plane"):
        monkeypatch.setattr(shearwarp, "UNSHADED_PLANE_BATCHES", False)
        monkeypatch.setattr(shearwarp, "_SHADE_BATCH_PLANES", 1)
    if path.endswith("compact"):
        monkeypatch.setattr(shearwarp, "COMPACT_EXTRA_COST", -1e9)  # every region compact
    if path == "two processes":
        kw["processes"] = 2
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", -1.0)  # row bands
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED", -1.0)
        # workers forked per render, so that they see STOP_EACH_RAY as set (kept ones keep theirs)
        monkeypatch.setattr(parallel, "KEEP_WORKERS", False)
    kw.setdefault("processes", 1)
    count = _composited_rows(monkeypatch)
    real = shearwarp._process_region
    handed = {"stopped": 0}

    def spy(plan, mode, vox, st, st_flat, stats, active, *args, alive=None, **more):
        if alive is not None:
            pix = np.repeat(np.repeat(active, plan.tile, axis=0), plan.tile, axis=1)
            handed["stopped"] += int(np.count_nonzero(pix & ~alive))
            np.testing.assert_array_equal(alive, st["rgba"][..., 3] < np.float32(mode.termination))
        return real(plan, mode, vox, st, st_flat, stats, active, *args, alive=alive, **more)

    monkeypatch.setattr(shearwarp, "_process_region", spy)
    images, rows, stats, stopped = [], [], [], []
    for stop in (False, True):
        monkeypatch.setattr(shearwarp, "STOP_EACH_RAY", stop)
        count["rows"] = handed["stopped"] = 0
        res = render(vol, camera=cam, engine="shearwarp", step_mm=0.6, **kw)
        images.append(res.image)
        rows.append(count["rows"])
        stats.append(res.stats)
        stopped.append(handed["stopped"])
    return images, rows, stats, stopped


def _opaque_wall():
    """(volume, table): air, an opaque wall (alpha per mm >= 1) across part of the view at y 6-10, its
    edge cutting the tiles, and soft matter behind it everywhere (y 14-40)."""
    vox = np.full((40, 44, 36), -1000.0, np.float32)
    vox[:, 6:10, :] = 1000.0
    vox[23:, 6:10, :] = -1000.0
    vox[:, 14:40, :] = 150.0
    cls = ramp_classifier(0.0, 900.0, 2.0)
    assert cls.any_opaque
    return Volume(vox, spacing_mm=(1.0, 1.0, 1.0), modality="CT"), cls


@pytest.mark.parametrize("path", STOP_PATHS)
def test_rays_stopped_at_an_opaque_wall_take_no_samples_and_change_nothing(monkeypatch, path):
    """A slab leaves out the samples of every ray stopped before it (``STOP_EACH_RAY``), also where
    other rays of its tile go on: behind an opaque wall whose edge cuts the tiles, with the threshold
    1.0 (a ray stops at opacity 1 exactly, so what it leaves out adds exact zeros), the image is the
    same bit for bit in every path, the regions are handed the stopped rays of their live tiles, and
    the batched paths composite far fewer samples."""
    vol, cls = _opaque_wall()
    (no_stop, stop), (rows_all, rows_kept), (st_all, st_kept), (_, stopped) = _stop_render(
        vol, path, monkeypatch, mode="dvr", tf=cls, early_termination=1.0)
    assert float(no_stop[..., 3].max()) >= 1.0 - 1e-6 and float(no_stop[..., 3].min()) < 0.9  # rays behind the wall and not
    np.testing.assert_array_equal(stop, no_stop)
    assert st_kept["samples_brute_force"] == st_all["samples_brute_force"]
    if path != "two processes":  # (the workers' regions are out of the spy's sight)
        assert stopped > 0
    if "batches" in path:
        assert rows_kept < 0.8 * rows_all, (rows_kept, rows_all)
    if path.endswith("compact"):
        # compact groups leave the stopped rays out of their gathers: their samples count as terminated
        assert st_kept["samples"] < st_all["samples"]
        assert st_kept["samples_terminated"] > st_all["samples_terminated"]


@pytest.mark.parametrize("processes", [1, 2])
def test_every_ray_stopped_with_samples_left_counts_once_as_terminated_early(monkeypatch, processes):
    """With each ray stopping by itself, ``rays_terminated_early`` counts the rays one by one: looking
    through an opaque wall (threshold 1.0) at matter behind it, exactly the rays that reached
    opacity 1 (every one of them has samples left behind the wall), in one process and in two (row
    bands and depth runs); stopping whole tiles only counts fewer."""
    from voxel_voyage.core.render import modes, parallel, shearwarp

    vol, cls = _opaque_wall()
    cam = view_camera(vol, view="ap", size=48)
    monkeypatch.setattr(parallel, "KEEP_WORKERS", False)  # workers see the constants set here
    finals = []
    real = modes.Composite.finish

    def spy(self, st):
        finals.append(np.array(st["rgba"][..., 3]))
        return real(self, st)

    monkeypatch.setattr(modes.Composite, "finish", spy)
    counts = {}
    for runs in ((False, True) if processes > 1 else (False,)):
        limit = 1.0 if runs else -1.0
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", limit)
        monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED", limit)
        for stop in (True, False):
            monkeypatch.setattr(shearwarp, "STOP_EACH_RAY", stop)
            finals.clear()
            res = render(vol, camera=cam, engine="shearwarp", mode="dvr", tf=cls, early_termination=1.0,
                         step_mm=0.6, processes=processes)
            assert (res.stats.get("depth_runs", 0) > 1) == runs
            counts[runs, stop] = (res.stats["rays_terminated_early"], int(np.count_nonzero(finals[-1] >= 1.0)))
    for (runs, stop), (counted, opaque) in counts.items():
        assert opaque > 100
        if stop:
            assert counted == opaque, (runs, counted, opaque)
        else:
            assert 0 < counted < opaque, (runs, counted, opaque)


@pytest.mark.parametrize("path", STOP_PATHS)
def test_rays_stopped_in_live_tiles_stay_within_the_termination_bound(colon, monkeypatch, path):
    """On the phantom with CT-Bone, leaving out the samples of each stopped ray changes no pixel by
    more than 1 - threshold against stopping whole tiles only; two processes (row bands) give the
    image of one."""
    vol, _ = colon
    (no_stop, stop), (rows_all, rows_kept), _, (_, stopped) = _stop_render(vol, path, monkeypatch, mode="dvr",
                                                                          tf="CT-Bone")
    assert np.all(np.isfinite(stop))
    np.testing.assert_allclose(stop, no_stop, rtol=0, atol=1.0 - 0.99 + 1e-6)
    assert float(np.abs(stop - no_stop).max()) > 0  # some rays did stop within live tiles
    if "batches" in path:
        assert rows_kept < rows_all
    if path == "two processes":
        from voxel_voyage.core.render import shearwarp

        cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=48)
        one = render(vol, camera=cam, engine="shearwarp", step_mm=0.6, mode="dvr", tf="CT-Bone", processes=1)
        assert shearwarp.STOP_EACH_RAY
        np.testing.assert_allclose(stop, one.image, rtol=0, atol=2e-6)
    else:
        assert stopped > 0


def test_mixed_tiles_are_kept_where_a_live_ray_meets_a_brick_that_matters(colon, monkeypatch):
    """``_mixed_tiles_needed`` (tiles with some terminated rays) in real renders against a ray-by-ray
    reference: a tile is kept where one of its live rays that samples the slab has, inside its own
    brick rectangle (u range from its row, v range from its column, at the slab's first and last
    planes), a brick whose score passes 0.5."""
    from voxel_voyage.core.render import shearwarp

    vol, _ = colon
    real = shearwarp._mixed_tiles_needed
    checked = []

    def reference(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes):
        def brick_of(x, lo, hi, n):
            return shearwarp._brick_index(np.array([x]), lo, hi, B, n)[0]

        m0, m1 = planes
        lo, hi = plan.lo_uvp, plan.hi_uvp
        maps = [plan.plane_map(Pa), plan.plane_map(Pb)]
        out = np.zeros(mixed.shape, bool)
        for t in np.flatnonzero(mixed.reshape(-1)):
            for p in tile_pix[t]:
                a, b = divmod(int(p), plan.NB)
                if not alive.reshape(-1)[p]:
                    continue
                if min(int(plan.me.reshape(-1)[p]), m1) <= max(int(plan.mf.reshape(-1)[p]), m0):
                    continue
                us = [mp[0] + mp[1] * a for mp in maps]
                vs = [mp[2] + mp[3] * b for mp in maps]
                u0, u1 = (int(brick_of(x, lo[0], hi[0], nbu)) for x in (min(us), max(us)))
                v0, v1 = (int(brick_of(x, lo[1], hi[1], nbv)) for x in (min(vs), max(vs)))
                if S2[u0:u1 + 1, v0:v1 + 1].max() > 0.5:
                    out.reshape(-1)[t] = True
                    break
        return out

    def spy(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes=None):
        got = real(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes=planes)
        np.testing.assert_array_equal(got, reference(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes))
        checked.append((int(np.count_nonzero(mixed)), int(np.count_nonzero(got))))
        if oblique and len(calls) < 4:
            calls.append((plan, S2.shape, alive.shape, tile_pix, Pa, Pb, B, nbu, nbv, planes))
        return got

    calls = []
    oblique = False
    monkeypatch.setattr(shearwarp, "_mixed_tiles_needed", spy)
    for view, kw in (("ap", dict(tf="CT-Colon-Wall")), ("lateral", dict(tf="CT-Bone", early_termination=0.3)),
                     (None, dict(tf="CT-Colon-Wall", shading="post"))):
        oblique = view is None  # its slabs' rays cross several bricks along u and v
        cam = view_camera(vol, view=view, size=48) if view else view_camera(vol, view=None, azimuth_deg=35,
                                                                          elevation_deg=20, size=48)
        render(vol, camera=cam, mode="dvr", step_mm=1.0, engine="shearwarp", processes=1, **kw)
    assert len(checked) > 3
    assert any(kept < n for n, kept in checked) and any(kept > 0 for _, kept in checked)
    # the oblique slabs with sparse random brick scores, live rays and mixed tiles: a lone brick that
    # matters may lie anywhere in a ray's rectangle
    assert len(calls) == 4
    rng = np.random.default_rng(5)
    for plan, s2_shape, alive_shape, tile_pix, Pa, Pb, B, nbu, nbv, planes in calls:
        for _ in range(6):
            S2 = (rng.random(s2_shape) < 0.04).astype(np.float32)
            alive = rng.random(alive_shape) < 0.6
            mixed = rng.random((plan.NA // plan.tile, plan.NB // plan.tile)) < 0.4
            np.testing.assert_array_equal(real(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes=planes),
                                          reference(plan, S2, mixed, alive, tile_pix, Pa, Pb, B, nbu, nbv, planes))


@pytest.mark.parametrize("engine", ENGINES)
def test_default_termination_bound(colon, engine):
    vol, _ = colon
    cam = view_camera(vol, view="ap", size=40)
    brute = render(vol, camera=cam, mode="dvr", tf="CT-Colon-Wall", engine=engine, step_mm=2.0,
                   early_termination=None)
    fast = render(vol, camera=cam, mode="dvr", tf="CT-Colon-Wall", engine=engine, step_mm=2.0)
    assert np.abs(fast.image - brute.image).max() <= 0.01 + 1e-6  # 1 - 0.99


@pytest.mark.parametrize("mode", ["mip", "minip", "xray", "iso"])
def test_skipping_is_exact_for_scalar_and_iso_modes(colon, mode):
    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=40)
    for engine in ENGINES:
        a = render(vol, camera=cam, mode=mode, engine=engine, step_mm=2.0, skipping=False)
        b = render(vol, camera=cam, mode=mode, engine=engine, step_mm=2.0, skipping=True)
        scale = max(1.0, float(np.abs(a.image).max()))
        assert np.abs(a.image - b.image).max() <= 1e-5 * scale
        if mode == "iso":  # (noisy air is not attenuation-free: X-ray keeps its samples)
            assert b.stats["samples"] < a.stats["samples"]


def test_mip_skipping_leaves_out_bricks_below_the_maximum_so_far(colon):
    """A bright layer at the front of every ray: nothing behind it can raise the maximum, so it is skipped."""
    vol, _ = colon
    vox = vol.voxels.copy()
    vox[:, :6, :] = 3000  # the anterior rows (j = 0 is anterior in LPS)
    bright = Volume(vox, spacing_mm=vol.spacing_mm, origin_mm=vol.origin_mm, direction=vol.direction)
    # AP, 40 px: every ray enters through the bright face (and the image is not on the voxel grid, so
    # the slice-order engine composites slabs instead of reducing voxels directly)
    cam = view_camera(bright, view=None, azimuth_deg=0, elevation_deg=0, size=40)
    for engine in ENGINES:
        a = render(bright, camera=cam, mode="mip", engine=engine, step_mm=2.0, skipping=False, threads=1)
        b = render(bright, camera=cam, mode="mip", engine=engine, step_mm=2.0, skipping=True, threads=1)
        assert np.abs(a.image - b.image).max() <= 1e-5 * 3000, engine
        assert b.stats["samples"] < 0.5 * a.stats["samples"], engine
        assert b.stats["samples"] + b.stats["samples_skipped"] == a.stats["samples"], engine


def test_mip_slabs_with_the_highest_bricks_go_first(colon):
    """A bright layer at the back of every ray: front to back nothing could be skipped before it, but
    the slice-order engine renders MIP/MinIP slabs by brick score, finds the maximum first and skips
    the rest; the image is that of brute force (max and min do not depend on the order)."""
    from voxel_voyage.core.render.shearwarp import _slab_order

    vol, _ = colon
    vox = vol.voxels.copy()
    vox[:, -6:, :] = 3000  # the posterior rows: the back of AP rays
    bright = Volume(vox, spacing_mm=vol.spacing_mm, origin_mm=vol.origin_mm, direction=vol.direction)
    cam = view_camera(bright, view=None, azimuth_deg=0, elevation_deg=0, size=40)
    a = render(bright, camera=cam, mode="mip", engine="shearwarp", step_mm=2.0, skipping=False, processes=1)
    b = render(bright, camera=cam, mode="mip", engine="shearwarp", step_mm=2.0, skipping=True, processes=1)
    np.testing.assert_array_equal(b.image, a.image)
    assert b.stats["samples"] < 0.5 * a.stats["samples"]
    # the order itself: descending mean brick score, and front to back for compositing modes
    from voxel_voyage.core.render.api import build_mode
    from voxel_voyage.core.render.geometry import clip_region
    from voxel_voyage.core.render.shearwarp import ShearWarpPlan, _slab_ranges

    plan = ShearWarpPlan(bright, cam, clip_region(bright), 2.0)
    grid = brick_grid(bright.voxels, brick=8)
    ms, starts, ends = _slab_ranges(plan, build_mode("mip", classifier=None), 8)
    S = np.ascontiguousarray(np.transpose(grid.vmax, plan.perm))
    order = _slab_order(plan, build_mode("mip", classifier=None), S, ms, starts, ends, 8)
    assert sorted(order) == list(range(starts.size)) and order[0] == starts.size - 1  # the bright back first
    dvr = build_mode("dvr", classifier=ramp_classifier(-600, 400, 0.2))
    assert _slab_order(plan, dvr, S, ms, starts, ends, 8) == list(range(starts.size))


def test_stats_add_up(colon):
    vol, _ = colon
    cam = view_camera(vol, view="ap", size=40)
    r = render(vol, camera=cam, mode="dvr", tf="CT-Colon-Wall", step_mm=2.0, threads=1)
    s = r.stats
    for k in ("seconds", "samples", "samples_skipped", "rays_terminated_early"):
        assert k in s
    assert s["samples"] + s["samples_skipped"] + s["samples_terminated"] <= s["samples_brute_force"] * 1.2
    assert s["samples"] > 0 and s["seconds"] > 0


# ----------------------------------------------------------------------------- beta and importance
@pytest.mark.parametrize("engine", ENGINES)
def test_beta_acceleration_cuts_samples_with_bounded_error(colon, engine):
    vol, _ = colon
    cam = view_camera(vol, view="lateral", size=40)
    kw = dict(mode="dvr", tf="CT-Soft-Tissue", engine=engine, step_mm=1.5, early_termination=None)
    ref = render(vol, camera=cam, **kw)
    beta = render(vol, camera=cam, beta=8, **kw)
    # per ray in the ray caster; per 8x8 tile (its least opaque ray) in slice order
    assert beta.stats["samples"] < (0.5 if engine == "raycast" else 0.8) * ref.stats["samples"]
    # coarse samples only where the transmittance is below 1/2: errors stay small
    assert np.sqrt(np.mean((beta.image - ref.image) ** 2)) < 0.03


def test_importance_samples_the_focus_finely_and_reports_its_error(colon):
    vol, truth = colon
    c = truth.polyp_centers_mm[0]
    cam = view_camera(vol, view="ap", size=48)
    imp = Importance(sphere_mm=(tuple(c), 30.0), context_factor=8, report_error=True)
    r = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, importance=imp, early_termination=None)
    ref = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, early_termination=None)
    fm = r.extras["focus_mask"]
    assert 0.02 < (fm > 0.5).mean() < 0.8
    assert r.stats["samples"] < 0.8 * ref.stats["samples"]
    assert "focus_rms_error" in r.stats and "context_rms_error" in r.stats
    assert r.stats["focus_rms_error"] < r.stats["context_rms_error"]
    d = np.sqrt(np.mean((r.image - ref.image) ** 2, axis=-1))
    assert r.stats["focus_rms_error"] == pytest.approx(float(np.sqrt((d[fm > 0.5] ** 2).mean())), rel=1e-4)
    for kw in (dict(box_mm=((c - 20).tolist(), (c + 20).tolist())), dict(label=5)):
        r2 = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=1.0, labels=truth.labels,
                    importance=Importance(**kw, context_factor=4), early_termination=None)
        assert r2.stats["samples"] < ref.stats["samples"]
    with pytest.raises(ValidationError):
        Importance()
    with pytest.raises(ValidationError):
        Importance(sphere_mm=((0, 0, 0), 5), context_factor=3)


# ----------------------------------------------------------------------------- two-level rendering
@pytest.mark.parametrize("engine", ENGINES)
def test_two_level_rendering_combines_per_label_modes(engine):
    n = (24, 24, 24)
    i, j, k = np.meshgrid(*[np.arange(s, dtype=np.float64) for s in n], indexing="ij")
    vox = np.full(n, -1000.0)
    labels = np.zeros(n, np.uint8)
    left = (i < 11) & (np.abs(j - 12) < 8) & (np.abs(k - 12) < 8)
    right = (i > 13) & (np.abs(j - 12) < 8) & (np.abs(k - 12) < 8)
    vox[left] = 200 + 20 * j[left]
    labels[left] = 1
    vox[right] = 300.0
    labels[right] = 2
    vol = Volume(vox.astype(np.float32), spacing_mm=(1.0, 1.0, 1.0), modality="CT")
    cam = ortho_camera(vol, toward=(0, 1, 0), width_mm=30, size=(30, 30))
    mip_tf = ramp_classifier(0, 800, 1.0)
    v = np.linspace(-1024, 3071, 4096)
    dvr_tf = make_classifier(rgb=np.tile(np.float32([1.0, 0.5, 0.25]), (4096, 1)),
                             alpha_per_mm=np.where((v > 250) & (v < 350), 0.1, 0.0).astype(np.float32),
                             hu_min=-1024, hu_max=3071, shading={"enabled": False})
    objects = {1: LabelObject(mode="mip", tf=mip_tf), 2: LabelObject(mode="dvr", tf=dvr_tf, shading=None)}
    two = render(vol, camera=cam, mode="twolevel", labels=labels, objects=objects, engine=engine, step_mm=0.5,
                 early_termination=None)
    # the MIP object alone: its maximum through the TF as one segment
    mip = render(vol, camera=cam, mode="mip", engine=engine, step_mm=0.5).image
    dvr = render(Volume(np.where(right, vox, -1000).astype(np.float32), spacing_mm=(1, 1, 1), modality="CT"),
                 camera=cam, mode="dvr", tf=dvr_tf, shading=None, engine=engine, step_mm=0.5,
                 early_termination=None).image
    x, _, _ = cam.project(vol.index_to_patient(np.array([[5.0, 12, 12], [19.0, 12, 12]])))
    cl, cr = int(x[0]), int(x[1])
    rows = slice(10, 20)
    a_mip = np.clip((mip[rows, cl] - 0) / 800, 0, 1)
    np.testing.assert_allclose(two.image[rows, cl, 3], a_mip, atol=0.02)
    np.testing.assert_allclose(two.image[rows, cr], dvr[rows, cr], atol=0.03)
    with pytest.raises(ValidationError):
        LabelObject(mode="dvr")
    with pytest.raises(ValidationError):
        render(vol, camera=cam, mode="twolevel", labels=labels)


def test_two_level_on_the_phantom_skin_mip_vessels_dvr_bone_contour(colon):
    vol, truth = colon
    objects = {1: LabelObject(mode="mip", window=(0, 300), color=(0.9, 0.75, 0.65), intensity=0.25),
               2: LabelObject(mode="mip", window=(0, 300), color=(0.9, 0.75, 0.65), intensity=0.25),
               4: LabelObject(mode="dvr", tf="CT-AAA"),
               3: LabelObject(mode="contour", tf="CT-Bone", contour_exponent=3),
               9: LabelObject(mode="contour", tf="CT-Bone", contour_exponent=3)}
    cam = view_camera(vol, view="ap", size=48)
    for engine in ENGINES:
        r = render(vol, camera=cam, mode="twolevel", labels=truth.labels, objects=objects, engine=engine,
                   step_mm=2.0)
        assert np.all(np.isfinite(r.image)) and r.image[..., 3].max() > 0.2
        assert np.all(r.image[..., :3] <= r.image[..., 3:4] * 1.3 + 1e-5)


# ----------------------------------------------------------------------------- finite everywhere
def test_every_preset_gives_a_finite_image(colon):
    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=20, elevation_deg=10, size=24)
    for info in list_presets():
        tf = load_preset(info.name)
        for mode in ("dvr", info.default_mode):
            r = render(vol, camera=cam, mode=mode, tf=tf, step_mm=3.0)
            assert np.all(np.isfinite(r.image)), (info.name, mode)
            if r.image.ndim == 3:
                assert r.image[..., 3].max() <= 1.0 + 1e-6 and r.image.min() >= -1e-6


HARD = {
    "constant": lambda: Volume(np.full((10, 12, 8), 300, np.int16), spacing_mm=(1, 1, 1), modality="CT"),
    "one-voxel slab": lambda: Volume(np.full((12, 10, 1), 500, np.int16), spacing_mm=(1, 1, 2), modality="CT"),
    "anisotropic oblique": lambda: blob_volume(n=(14, 18, 9), spacing=(0.4, 0.9, 3.0),
                                               direction=np.array([[0.8, 0, -0.6], [0, 1.0, 0], [0.6, 0, 0.8]])),
    "float": lambda: blob_volume(n=(10, 10, 10), dtype=np.float32),
}


@pytest.mark.parametrize("case", sorted(HARD))
@pytest.mark.parametrize("engine", ENGINES)
def test_hard_cases_give_finite_images(case, engine):
    vol = HARD[case]()
    opaque = constant_classifier(1.0, shading={"enabled": True})
    zero = constant_classifier(0.0)
    for cam in (view_camera(vol, view="ap", size=16), view_camera(vol, view="axial", size=16),
                view_camera(vol, view=None, azimuth_deg=33, elevation_deg=47, size=16, perspective=True)):
        for mode, kw in (("xray", {}), ("average", {}), ("mip", {}), ("minip", {}), ("iso", {"iso_value": 0.0}),
                         ("dvr", {"tf": opaque}), ("dvr", {"tf": opaque, "classification": "pre"}),
                         ("dvr", {"tf": zero}), ("dvr", {"tf": "CT-Bone", "preintegrated": True}),
                         ("contour", {"tf": opaque})):
            r = render(vol, camera=cam, mode=mode, engine=engine, step_mm=0.7, **kw)
            assert np.all(np.isfinite(r.image)), (case, mode, kw)
    # a fully opaque TF on a constant volume: alpha 1 wherever the rays meet it
    if case == "constant":
        r = render(vol, camera=view_camera(vol, view="ap", size=16), mode="dvr", tf=opaque, engine=engine)
        assert r.image[..., 3].max() == pytest.approx(1.0)


def test_render_validation_errors():
    vol = blob_volume(n=(8, 8, 8))
    with pytest.raises(ValidationError):
        render(vol, mode="volumetric")
    with pytest.raises(ValidationError):
        render(vol, step_mm=-1)
    with pytest.raises(ValidationError):
        render(vol, early_termination=1.5)
    with pytest.raises(ValidationError):
        render(vol, engine="gpu")
    with pytest.raises(ValidationError):
        render(vol, labels=np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(ValidationError):
        render(vol, mode="mip", preintegrated=True)
    with pytest.raises(ValidationError):
        render(vol, mode="dvr", classification="pre", shading="post")
    with pytest.raises(ValidationError):
        render("not a volume")


@settings(max_examples=15, deadline=None)
@given(az=st.floats(-180, 180), el=st.floats(-80, 80), seed=st.integers(0, 1000))
def test_invariants_on_random_views(az, el, seed):
    rng = np.random.default_rng(seed)
    vox = rng.integers(-1000, 1500, size=(9, 11, 7)).astype(np.int16)
    vol = Volume(vox, spacing_mm=(1.0, 0.8, 1.6), modality="CT")
    cam = view_camera(vol, view=None, azimuth_deg=az, elevation_deg=el, size=20)
    mip = render(vol, camera=cam, mode="mip", step_mm=0.5)
    assert mip.image.min() >= vox.min() - 1e-3 and mip.image.max() <= vox.max() + 1e-3
    minip = render(vol, camera=cam, mode="minip", step_mm=0.5)
    cov = (mip.extras["coverage"] > 0.999) & (minip.extras["coverage"] > 0.999)
    assert np.all(minip.image[cov] <= mip.image[cov] + 1e-3)
    xr = render(vol, camera=cam, mode="xray", step_mm=0.5)
    assert xr.image.min() >= 0
    dvr = render(vol, camera=cam, mode="dvr", tf="CT-Bone", step_mm=0.5)
    a = dvr.image[..., 3]
    assert a.min() >= -1e-6 and a.max() <= 1 + 1e-6
    assert np.all(dvr.image[..., :3] <= 1.3 * a[..., None] + 1e-5)
