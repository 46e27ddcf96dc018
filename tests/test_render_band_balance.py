"""Row bands cut by the work counted on earlier renders of the same view (``shearwarp._BandBalance``).

The samples of a ray are the first estimate of its work; skipping, early termination and compact
slabs make rows cost more or less than that, and the bands of the next render follow what the
previous ones did.  The cut must stay tile-aligned and cover every row, converge instead of
oscillating, and change pixels only within the early-termination bound.
"""

from __future__ import annotations

import numpy as np
import pytest

from _render_helpers import blob_volume, empty_view_cache, needs_fork, ramp_classifier  # noqa: F401 (fixture)
from voxel_voyage.core.render import render, shearwarp, view_camera
from voxel_voyage.core.render.modes import MIP, Composite

pytestmark = pytest.mark.usefixtures("empty_view_cache")


@pytest.fixture(scope="module")
def colon():
    from voxel_voyage.core.phantom import colon_phantom

    return colon_phantom(size=64, seed=1)


def _plan(vol, cam):
    """The cached plan of the view just rendered, as one render gets it."""
    render(vol, camera=cam, mode="mip", step_mm=0.5, processes=1)
    (plan,) = shearwarp._VIEW_CACHE.values()
    return plan.for_render()


def _covers(bands, plan):
    assert bands[0][0] == 0 and bands[-1][1] == plan.NA
    for (lo, hi), (lo2, _) in zip(bands, bands[1:]):
        assert hi == lo2
    for lo, hi in bands:
        assert hi > lo and lo % plan.tile == 0 and hi % plan.tile == 0


def test_bands_follow_the_rates_of_their_rows():
    vol = blob_volume(n=(48, 44, 40), dtype=np.int16)
    plan = _plan(vol, view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=64))
    nta = plan.NA // plan.tile
    plain = shearwarp._bands(plan, 2)
    assert shearwarp._bands(plan, 2, rates=np.ones(nta)) == plain
    _covers(plain, plan)
    cut = plain[0][1] // plan.tile
    heavy_top = np.ones(nta)
    heavy_top[:cut] = 3.0  # the first band's rows cost three times their samples
    moved = shearwarp._bands(plan, 2, rates=heavy_top)
    _covers(moved, plan)
    assert moved[0][1] < plain[0][1]
    for n in (3, 4):
        _covers(shearwarp._bands(plan, n, rates=heavy_top), plan)
    # work only in the last row of tiles: every band still gets at least one row of tiles
    last = np.zeros(nta)
    last[-1] = 1.0
    _covers(shearwarp._bands(plan, 2, rates=last), plan)


def test_measured_work_moves_the_cut_towards_the_band_that_did_more():
    vol = blob_volume(n=(48, 44, 40), dtype=np.int16)
    plan = _plan(vol, view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=64))
    mode = MIP()
    kw = dict(skipping=True)
    bal = shearwarp._BandBalance(plan, mode, kw, 2)
    assert bal.rates is None and bal.kept is None
    bands = bal.bands()
    assert bands == shearwarp._bands(plan, 2)
    # the first band did four times the work of the second
    bal.measured(bands, [4.0, 1.0])
    again = shearwarp._BandBalance(plan, mode, kw, 2)
    assert again.rates is not None and np.all(np.isfinite(again.rates)) and np.all(again.rates > 0)
    cut = bands[0][1] // plan.tile
    assert again.rates[:cut].mean() > again.rates[cut:].mean()
    assert again.bands()[0][1] < bands[0][1]
    _covers(again.bands(), plan)
    # rates are per mode, per number of bands and per effort setting: others start from the samples
    assert shearwarp._BandBalance(plan, Composite(ramp_classifier(-600, 400, 0.2)), kw, 2).rates is None
    assert shearwarp._BandBalance(plan, mode, kw, 3).rates is None
    assert shearwarp._BandBalance(plan, mode, dict(skipping=False), 2).rates is None
    # work within the share keeps the cut for good
    even = shearwarp._BandBalance(plan, mode, dict(skipping=False), 2)
    even.measured(bands, [1.0, 1.0 + 0.5 * shearwarp.BAND_REBALANCE_MIN_SHARE])
    kept = shearwarp._BandBalance(plan, mode, dict(skipping=False), 2)
    assert kept.bands() == [tuple(b) for b in bands]
    kept.measured(bands, [9.0, 1.0])  # nothing is learned once a cut is kept
    assert shearwarp._BandBalance(plan, mode, dict(skipping=False), 2).bands() == [tuple(b) for b in bands]
    # nonsense work counts teach nothing
    for n, work in enumerate(([0.0, 1.0], [np.nan, 1.0], [np.inf, 1.0])):
        fresh = shearwarp._BandBalance(plan, mode, kw, 4 + n)
        fresh.measured(shearwarp._bands(plan, 2), work)
        assert shearwarp._BandBalance(plan, mode, kw, 4 + n).rates is None


def test_cuts_that_would_cycle_settle_on_the_best_one_tried():
    """Work that jumps with the cut (regions change with it) cannot make the bands oscillate: once
    the rates lead back to a cut tried before, the cut with the least spread is kept."""
    vol = blob_volume(n=(48, 44, 40), dtype=np.int16)
    plan = _plan(vol, view_camera(vol, view=None, azimuth_deg=30, elevation_deg=20, size=64))
    first = shearwarp._bands(plan, 2)[0][1]

    def work(bands):
        # below the first cut the top band always looks light, from it on always heavy
        return [1.0, 3.0] if bands[0][1] < first else [3.0 + bands[0][1] / 100.0, 1.0]

    seen = []
    for _ in range(12):
        bal = shearwarp._BandBalance(plan, MIP(), {}, 2)
        bands = bal.bands()
        _covers(bands, plan)
        seen.append(tuple(bands))
        bal.measured(bands, work(bands))
    assert len(set(seen[-4:])) == 1
    final = shearwarp._BandBalance(plan, MIP(), {}, 2)
    assert final.kept is not None
    spread = {cut: s for cut, s in final.tried.items()}
    assert spread[tuple(tuple(b) for b in final.kept)] == min(spread.values())


@needs_fork
def test_repeated_renders_settle_on_one_cut_within_the_termination_bound(colon, monkeypatch):
    monkeypatch.setattr(shearwarp, "DEPTH_RUNS_MAX_OCCLUDED_UNSHADED", -1.0)  # row bands, not depth runs
    vol, _ = colon
    cam = view_camera(vol, view=None, azimuth_deg=25, elevation_deg=15, size=96)
    kw = dict(mode="dvr", tf="CT-Bone", shading=None, step_mm=0.5)
    one = render(vol, camera=cam, processes=1, **kw)
    cuts, images = [], []
    for _ in range(7):
        res = render(vol, camera=cam, processes=2, **kw)
        assert res.stats["processes"] == 2
        cuts.append(res.stats["bands"])
        images.append(res.image)
        _covers([tuple(b) for b in res.stats["bands"]], shearwarp._VIEW_CACHE[next(iter(shearwarp._VIEW_CACHE))])
        # cutting elsewhere only moves where terminated rays stop
        np.testing.assert_allclose(res.image, one.image, rtol=0, atol=(1.0 - 0.99) + 2e-6)
        assert res.stats["samples_brute_force"] == one.stats["samples_brute_force"]
    assert cuts[-1] == cuts[-2] == cuts[-3]  # settled
    np.testing.assert_array_equal(images[-1], images[-2])
