"""Centerline: analytic tubes, the colon phantom's truth, the chest airway; polyline helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _colon_helpers import tube_volume
from hypothesis import given, settings
from hypothesis import strategies as st

from voxel_voyage.core.colon.centerline import (
    Centerline,
    extract_centerline,
    extract_centerlines,
    polyline_distance,
    resample_polyline,
)
from voxel_voyage.core.colon.segment import segment_lumen
from voxel_voyage.core.errors import ValidationError


@pytest.mark.parametrize("kind", ["straight", "u", "helix"])
def test_centerline_of_analytic_tubes(kind):
    vol, curve = tube_volume(kind, n_vox=64)
    seg = segment_lumen(vol)
    cl = extract_centerline(seg, step_mm=1.0)
    vox = min(vol.spacing_mm)
    d = polyline_distance(cl.points_mm, curve)
    assert d.mean() < 0.35 * vox
    assert d.max() < 1.5 * vox
    # it covers the tube end to end (the ends stop at the centre of the end caps)
    length = np.sum(np.linalg.norm(np.diff(curve, axis=0), axis=1))
    assert cl.length_mm == pytest.approx(length, rel=0.05)
    # equally spaced, inside the lumen, well away from the wall
    steps = np.linalg.norm(np.diff(cl.points_mm, axis=0), axis=1)
    assert steps.max() <= 1.0 + 1e-9 and steps.min() > 0.9
    assert cl.radius_mm.min() > 0.6 * 8.0


def test_a_polyp_on_one_side_does_not_pull_the_path_off_the_axis():
    # a wide straight tube (r 16 mm) with a 5-mm polyp bulging 7 mm in from one wall: the ridge of
    # the wall distance moves about 3 mm away from it; the centerline must stay near the tube axis
    vol, curve = tube_volume("straight", n_vox=64, radius_mm=16.0)
    sp = np.asarray(vol.spacing_mm)
    ii, jj, kk = np.meshgrid(*[np.arange(n) * s for n, s in zip(vol.shape, sp)], indexing="ij")
    rp = 5.0
    ball = (ii - (66.0 - 0.4 * rp)) ** 2 + (jj - 50.0) ** 2 + (kk - 50.0) ** 2 <= rp**2
    hu = vol.voxels.copy()
    hu[ball] = 40
    seg = segment_lumen(vol.with_voxels(hu))
    cl = extract_centerline(seg)
    vox = float(sp.min())
    d = polyline_distance(cl.points_mm, curve)
    assert d.mean() < 0.35 * vox
    assert d.max() < 1.0 * vox
    ijk = np.rint(seg.patient_to_index(cl.points_mm)).astype(int)
    assert seg.mask[tuple(ijk.T)].all()

def test_anisotropic_grid_and_user_ends():
    vol, curve = tube_volume("u", n_vox=56, spacing_scale=(1.0, 1.0, 1.6))
    seg = segment_lumen(vol)
    a, b = curve[300], curve[1700]
    cl = extract_centerline(seg, start_mm=a, end_mm=b, step_mm=2.0)
    assert np.linalg.norm(cl.points_mm[0] - a) < 2 * max(vol.spacing_mm)
    assert np.linalg.norm(cl.points_mm[-1] - b) < 2 * max(vol.spacing_mm)
    d = polyline_distance(cl.points_mm, curve)
    assert d.mean() < 0.5 * min(vol.spacing_mm)
    # every point is inside the lumen
    ijk = np.rint(seg.patient_to_index(cl.points_mm)).astype(int)
    assert seg.mask[tuple(ijk.T)].all()


def test_subsampled_graph_gives_the_same_path():
    vol, curve = tube_volume("helix", n_vox=64)
    seg = segment_lumen(vol)
    full = extract_centerline(seg)
    coarse = extract_centerline(seg, max_nodes=int(seg.mask.sum() // 6))
    d = polyline_distance(coarse.points_mm, curve)
    assert d.mean() < 0.5 * min(vol.spacing_mm)
    assert coarse.length_mm == pytest.approx(full.length_mm, rel=0.03)


def test_centerline_json_round_trip_and_queries():
    vol, _ = tube_volume("straight", n_vox=40)
    cl = extract_centerline(segment_lumen(vol))
    back = Centerline.from_dict(json.loads(cl.to_json()))
    np.testing.assert_allclose(back.points_mm, cl.points_mm, atol=1e-4)
    assert back.segment == cl.segment
    s, d = cl.nearest(cl.points_mm[5:6] + [3.0, 0, 0])
    assert d[0] == pytest.approx(3.0, abs=0.05)
    assert s[0] == pytest.approx(cl.arclength_mm[5], abs=0.3)
    r = cl.reversed()
    np.testing.assert_allclose(r.points_mm[0], cl.points_mm[-1])
    with pytest.raises(ValidationError):
        Centerline.from_dict({"points_mm": [[0, 0, 0]]})
    with pytest.raises(ValidationError):
        extract_centerline(segment_lumen(vol), step_mm=0)


def test_segments_get_one_centerline_each():
    vol, _ = tube_volume("straight", n_vox=56)
    hu = vol.voxels.copy()
    k = vol.shape[2] // 2
    hu[:, :, k - 2:k + 2] = 40
    seg = segment_lumen(vol.with_voxels(hu), order_start="inferior")
    cls = extract_centerlines(seg)
    assert [c.segment for c in cls] == [1, 2]
    assert cls[0].points_mm[-1][2] < cls[1].points_mm[0][2]  # colon order, both running upward
    assert cls[0].points_mm[0][2] < cls[0].points_mm[-1][2]


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-50, 50, allow_nan=False)] * 3), min_size=2, max_size=12),
       st.floats(0.2, 7.0))
def test_resample_keeps_the_polyline(pts, step):
    p = np.asarray(pts, float)
    q = resample_polyline(p, step_mm=step)
    np.testing.assert_allclose(q[0], p[0])
    np.testing.assert_allclose(q[-1], p[-1])
    assert np.all(np.linalg.norm(np.diff(q, axis=0), axis=1) <= step + 1e-9)
    assert polyline_distance(q, p).max() < 1e-6


def test_polyline_distance_brute_force():
    rng = np.random.default_rng(3)
    poly = rng.normal(size=(7, 3)) * 10
    pts = rng.normal(size=(50, 3)) * 12
    t = np.linspace(0, 1, 20001)
    dense = np.concatenate([a + (b - a) * t[:, None] for a, b in zip(poly[:-1], poly[1:])])
    brute = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=2), axis=1)
    np.testing.assert_allclose(polyline_distance(pts, poly), brute, atol=2e-3)


@pytest.fixture(scope="module")
def phantom128():
    phantom = pytest.importorskip("voxel_voyage.core.phantom")
    if not hasattr(phantom, "colon_phantom"):
        pytest.skip("core.phantom.colon_phantom is not there yet")
    return phantom.colon_phantom(size=128)


def test_phantom_centerline_follows_the_analytic_one(phantom128):
    vol, truth = phantom128
    seg = segment_lumen(vol)
    cl = extract_centerline(seg)
    vox = min(vol.spacing_mm)
    d = polyline_distance(cl.points_mm, truth.centerline_mm)
    assert d.mean() <= 1.0 * vox
    assert d.max() <= 3.0 * vox
    # the whole colon, rectum -> cecum (antegrade)
    assert cl.length_mm == pytest.approx(float(truth.centerline_arclength_mm[-1]), rel=0.06)
    assert np.linalg.norm(cl.points_mm[0] - truth.centerline_mm[-1]) < 30
    assert np.linalg.norm(cl.points_mm[-1] - truth.centerline_mm[0]) < 30
    ijk = np.rint(seg.patient_to_index(cl.points_mm)).astype(int)
    assert seg.mask[tuple(ijk.T)].all()


@pytest.mark.shared
def test_chest_ct_trachea_to_a_main_bronchus(shared_data):
    io = pytest.importorskip("voxel_voyage.core.io")
    vol = io.load_volume(shared_data / "chest-ct-dicom")
    seg = segment_lumen(vol, air_max_hu=-900, cleanse=False, order_start="superior")
    cl = extract_centerline(seg)
    top, bottom = cl.points_mm[0], cl.points_mm[-1]
    assert top[2] > bottom[2] + 80  # from the trachea high in the neck down to the carina and beyond
    assert abs(bottom[0] - top[0]) > 15  # it turns into a main bronchus (left or right)
    assert 100 < cl.length_mm < 300
    assert cl.radius_mm.min() > 0.5
    ijk = np.rint(seg.patient_to_index(cl.points_mm)).astype(int)
    assert seg.mask[tuple(ijk.T)].all()


def test_resample_keeps_the_last_point_behind_a_segment_below_rounding():
    """A last segment shorter than the rounding of the arc length (found by hypothesis) still ends
    the resampled polyline on the last point."""
    p = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.3176609185992804e-216], [0.0, 0.0, 0.0]])
    q = resample_polyline(p, step_mm=1.0)
    np.testing.assert_array_equal(q[0], p[0])
    np.testing.assert_array_equal(q[-1], p[-1])
    assert np.all(np.linalg.norm(np.diff(q, axis=0), axis=1) <= 1.0 + 1e-9)
