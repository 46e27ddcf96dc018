"""TransferFunction1D: validation, sampling, LUTs, gradient opacity, windows, empty space, JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voxel_voyage.core.errors import ValidationError, VoxelVoyageError
from voxel_voyage.core.transfer import (
    ALPHA_MAX,
    RENDER_MODES,
    TAU_MAX_PER_MM,
    VALUE_RESOLUTION,
    Shading,
    TransferFunction1D,
    extinction_from_alpha,
    load_preset,
    opacity_correction,
    save_preset,
)


def ramp(**kw) -> TransferFunction1D:
    base = dict(
        color_points=[[-1000, 0, 0, 0], [0, 1, 0.5, 0], [1000, 1, 1, 1]],
        opacity_points=[[-1000, 0], [-500, 0], [0, 0.5], [500, 1.0], [1000, 1.0]],
        gradient_opacity_points=[[0, 0], [100, 1]],
        name="ramp",
    )
    base.update(kw)
    return TransferFunction1D(**base)


# --------------------------------------------------------------------------- constants and helpers
def test_clamp_constants():
    assert ALPHA_MAX == pytest.approx(1 - 1e-6)
    assert TAU_MAX_PER_MM == pytest.approx(-math.log(1e-6), rel=1e-9)  # about 13.8 per mm
    assert extinction_from_alpha(1.0) == pytest.approx(TAU_MAX_PER_MM)
    assert np.isfinite(extinction_from_alpha([0.0, 0.5, 1.0])).all()
    assert extinction_from_alpha(0.5) == pytest.approx(math.log(2))


def test_opacity_correction_formula_and_edges():
    a = np.array([0.0, 1e-9, 0.1, 0.5, 0.99, 1.0])
    for step in (0.25, 1.0, 3.0):
        expect = 1 - (1 - a) ** step
        np.testing.assert_allclose(opacity_correction(a, step_mm=step), expect, rtol=1e-12, atol=1e-15)
    # tiny opacities keep their precision (no 1 - (1 - x) cancellation)
    assert opacity_correction(1e-12, step_mm=2.0) == pytest.approx(2e-12, rel=1e-9)
    assert opacity_correction(1.0, step_mm=0.0) == 0.0
    assert opacity_correction(0.7, step_mm=1.0) == pytest.approx(0.7)
    with pytest.raises(ValidationError):
        opacity_correction(0.5, step_mm=-1)


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("field,points,needle", [
    ("opacity_points", [[0, 0.5]], "at least 2"),
    ("opacity_points", [[0, 0], [10, 1.5]], "point 1 (alpha=1.5)"),
    ("opacity_points", [[0, 0], [10, -0.1]], "point 1 (alpha=-0.1)"),
    ("opacity_points", [[0, 0], [float("nan"), 0.5]], "point 1: value is not finite"),
    ("opacity_points", [[0, 0], [float("inf"), 0.5]], "point 1: value is not finite"),
    ("opacity_points", [[10, 0], [0, 0.5]], "point 1 (value=0) comes before point 0"),
    ("opacity_points", [[0, 0], [1e7, 0.5]], "point 1 (value=1e+07)"),
    ("opacity_points", [[0, 0], [1, 2, 3]], "point 1 must be [value, alpha]"),
    ("opacity_points", [[0, 0], ["a", 1]], "point 1: value must be a number"),
    ("opacity_points", [[0, 0], [True, 1]], "point 1: value must be a number"),
    ("color_points", [[0, 0, 0, 0], [1, 0, 2, 0]], "colour point 1 (g=2)"),
    ("color_points", [[0, 0, 0]], "at least 2"),
    ("gradient_opacity_points", [[-1, 0], [10, 1]], "gradient-opacity point 0 (gradient=-1)"),
    ("gradient_opacity_points", [[0, 0], [10, 1.2]], "gradient-opacity point 1 (factor=1.2)"),
    ("gradient_opacity_points", [[0, 1]], "at least 2"),
])
def test_bad_points_name_the_point(field, points, needle):
    with pytest.raises(ValidationError) as exc:
        ramp(**{field: points})
    assert needle in str(exc.value)
    assert "\n" not in str(exc.value)


def test_several_bad_points_reported_in_one_line():
    with pytest.raises(ValidationError) as exc:
        ramp(opacity_points=[[0, 2], [1, 3], [2, -1], [3, 0.5]])
    msg = str(exc.value)
    assert "point 0" in msg and "point 1" in msg and "point 2" in msg and "\n" not in msg


@pytest.mark.parametrize("kw,needle", [
    ({"default_mode": "volume"}, "default_mode"),
    ({"default_window": (40, 0)}, "width must be positive"),
    ({"default_window": (40,)}, "default_window"),
    ({"name": ""}, "name"),
    ({"name": 3}, "name must be a string"),
    ({"shading": "on"}, "shading"),
])
def test_bad_fields(kw, needle):
    with pytest.raises(ValidationError) as exc:
        ramp(**kw)
    assert needle in str(exc.value)


def test_shading_validation():
    with pytest.raises(ValidationError):
        Shading(ambient=-0.1)
    with pytest.raises(ValidationError):
        Shading(enabled="yes")
    with pytest.raises(ValidationError):
        Shading(specular_power=float("nan"))


def test_is_immutable_and_arrays_read_only():
    tf = ramp()
    with pytest.raises(Exception):
        tf.name = "x"
    with pytest.raises(ValueError):
        tf.opacity_points[0, 1] = 0.3
    assert set(RENDER_MODES) == {"dvr", "iso", "mip", "minip", "xray", "average"}


# --------------------------------------------------------------------------- sampling
def test_sample_piecewise_linear_and_clamped():
    tf = ramp()
    rgb, a = tf.sample(np.array([-2000.0, -750, -250, 0, 250, 2000]))
    assert rgb.dtype == np.float32 and a.dtype == np.float32
    np.testing.assert_allclose(a, [0, 0, 0.25, 0.5, 0.75, 1.0], atol=1e-7)
    np.testing.assert_allclose(rgb[3], [1, 0.5, 0], atol=1e-7)
    np.testing.assert_allclose(rgb[0], [0, 0, 0])  # constant beyond the first point
    np.testing.assert_allclose(rgb[-1], [1, 1, 1])
    assert rgb.shape == (6, 3) and a.shape == (6,)


def test_sample_any_shape():
    tf = ramp()
    hu = np.linspace(-1000, 1000, 24).reshape(2, 3, 4)
    rgb, a = tf.sample(hu)
    assert rgb.shape == (2, 3, 4, 3) and a.shape == (2, 3, 4)
    rgb0, a0 = tf.sample(0.0)
    assert rgb0.shape == (3,) and a0.shape == ()


def test_jump_is_right_continuous():
    tf = ramp(opacity_points=[[-1000, 0], [100, 0], [100, 0.8], [1000, 0.8]])
    _, a = tf.sample(np.array([99.999, 100.0, 100.001]))
    np.testing.assert_allclose(a, [0, 0.8, 0.8], atol=1e-6)


def test_jump_at_the_first_or_last_point():
    # regression: a curve that starts (or ends) with a jump is constant outside its points
    tf = ramp(opacity_points=[[0, 0], [0, 1]])
    np.testing.assert_array_equal(tf.opacity(np.array([-1200.0, -1e-9, 0.0, 5.0])), [0, 0, 1, 1])
    tf = ramp(opacity_points=[[-10, 0.2], [0, 0.4], [0, 0.9]])
    np.testing.assert_allclose(tf.opacity(np.array([-20.0, -5, -1e-9, 0, 50])), [0.2, 0.3, 0.4, 0.9, 0.9])


def test_lut_evenly_spaced_with_endpoints():
    tf = ramp()
    rgb, a = tf.lut(hu_min=-1000, hu_max=1000, size=5)
    np.testing.assert_allclose(a, [0, 0, 0.5, 1, 1], atol=1e-7)
    assert rgb.shape == (5, 3) and rgb.dtype == np.float32
    with pytest.raises(ValidationError):
        tf.lut(hu_min=10, hu_max=0, size=4)
    with pytest.raises(ValidationError):
        tf.lut(hu_min=0, hu_max=10, size=1)


def test_extinction_lut_clamped():
    tf = ramp()
    tau = tf.extinction_lut(hu_min=-1000, hu_max=1000, size=5)
    assert tau.dtype == np.float32
    np.testing.assert_allclose(tau, [0, 0, math.log(2), TAU_MAX_PER_MM, TAU_MAX_PER_MM], rtol=1e-6)


def test_gradient_factor():
    tf = ramp()
    f = tf.gradient_factor(np.array([0, 50, 100, 500]))
    np.testing.assert_allclose(f, [0, 0.5, 1, 1])
    assert f.dtype == np.float32
    flat = ramp(gradient_opacity_points=[])
    np.testing.assert_array_equal(flat.gradient_factor(np.array([[0, 5], [7, 9]])), np.ones((2, 2), np.float32))


# --------------------------------------------------------------------------- windows and empty space
def test_remap_window_moves_curves():
    tf = ramp(default_window=(0, 1000))
    moved = tf.remap_window(200, 500)
    # v -> 200 + (v - 0) * 0.5
    np.testing.assert_allclose(moved.opacity_points[:, 0], [-300, -50, 200, 450, 700])
    np.testing.assert_allclose(moved.opacity_points[:, 1], tf.opacity_points[:, 1])
    np.testing.assert_allclose(moved.gradient_opacity_points[:, 0], [0, 50])
    assert moved.default_window == (200, 500)
    # the sampled curve is the old one seen through the map
    v = np.linspace(-1500, 1500, 301)
    np.testing.assert_allclose(moved.opacity(200 + 0.5 * v), tf.opacity(v), atol=1e-12)
    with pytest.raises(ValidationError):
        tf.remap_window(0, -5)


def test_remap_window_without_default_uses_ramps():
    tf = ramp()  # interior opacity points span -500..500: level 0, width 1000
    moved = tf.remap_window(100, 1000)  # a pure shift by +100
    np.testing.assert_allclose(moved.opacity_points[:, 0], [-900, -400, 100, 600, 1100])
    np.testing.assert_allclose(tf.remap_window(0, 500).opacity_points[:, 0], [-500, -250, 0, 250, 500])


def test_value_range_nonzero():
    assert ramp().value_range_nonzero() == (-500.0, math.inf)
    tf = ramp(opacity_points=[[-1000, 0], [-100, 0], [0, 0.5], [100, 0], [1000, 0]])
    assert tf.value_range_nonzero() == (-100.0, 100.0)
    assert ramp(opacity_points=[[-1000, 0.1], [0, 0]]).value_range_nonzero() == (-math.inf, 0.0)
    assert ramp(opacity_points=[[-1000, 0], [1000, 0]]).value_range_nonzero() is None


def test_is_zero_on():
    tf = ramp(opacity_points=[[-1000, 0], [-100, 0], [0, 0.5], [100, 0], [1000, 0]])
    assert tf.is_zero_on(-3000, -100)
    assert tf.is_zero_on(100, 3000)
    assert not tf.is_zero_on(-3000, -99)
    assert not tf.is_zero_on(-50, -40)
    assert not tf.is_zero_on(-1000, 1000)
    assert tf.is_zero_on(200, 150)  # order does not matter
    step = ramp(opacity_points=[[-1000, 0], [0, 0], [0, 1], [1000, 1]])
    assert step.is_zero_on(-500, -1e-6)
    assert not step.is_zero_on(-500, 0)  # conservative at the jump
    with pytest.raises(ValidationError):
        tf.is_zero_on(0, math.inf)


@settings(max_examples=60, deadline=None)
@given(lo=st.floats(-2000, 2000), width=st.floats(0, 500))
def test_is_zero_on_agrees_with_dense_sampling(lo, width):
    tf = load_preset("CT-Lung")
    hi = lo + width
    dense = tf.opacity(np.linspace(lo, hi, 2001))
    if tf.is_zero_on(lo, hi):
        assert np.all(dense == 0)  # never claims zero where there is opacity
    if np.any(dense > 0):
        assert not tf.is_zero_on(lo, hi)


# --------------------------------------------------------------------------- JSON
def test_json_round_trip_exact():
    tf = ramp(default_window=(12.5, 300), description="d", source="s", modality="MR", units="a.u.",
              default_mode="mip", shading=Shading(0.3, 0.6, 0.5, 40, False))
    back = TransferFunction1D.from_json(tf.to_json())
    for f in ("name", "modality", "description", "source", "units", "default_mode", "default_window", "shading"):
        assert getattr(back, f) == getattr(tf, f)
    for f in ("color_points", "opacity_points", "gradient_opacity_points"):
        np.testing.assert_array_equal(getattr(back, f), getattr(tf, f))
    assert TransferFunction1D.from_json(tf.to_json(indent=None)).name == tf.name


def test_save_preset_is_atomic_and_readable(tmp_path):
    tf = ramp()
    path = save_preset(tf, tmp_path / "sub" / "ramp.json")
    assert path.exists()
    assert [p.name for p in path.parent.iterdir()] == ["ramp.json"]  # no temp file left
    assert load_preset(str(path)).name == "ramp"


def _preset_dict():
    return json.loads(ramp().to_json())


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d.pop("opacity_points"), "missing field(s) ['opacity_points']"),
    (lambda d: d.update(colour_points=[]), "unknown preset field(s) ['colour_points']"),
    (lambda d: d.update(version=2), "version must be 1"),
    (lambda d: d.update(format="vtk"), "format must be"),
    (lambda d: d.update(default_window={"level": 1}), "default_window"),
    (lambda d: d.update(default_mode=3), "default_mode"),
    (lambda d: d["shading"].update(glossy=1), "shading has unknown field(s) ['glossy']"),
    (lambda d: d["shading"].pop("ambient"), "shading is missing field(s) ['ambient']"),
    (lambda d: d.update(opacity_points={"a": 1}), "opacity_points must be a list"),
    (lambda d: d["opacity_points"].__setitem__(1, [5, "x"]), "opacity point 1: alpha must be a number"),
])
def test_from_dict_validates_every_field(mutate, needle, tmp_path):
    d = _preset_dict()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValidationError) as exc:
        load_preset(str(path))
    assert needle in str(exc.value)
    assert str(path) in str(exc.value)  # the message names the file


def test_json_rejects_nan_and_non_json(tmp_path):
    text = _preset_dict()
    raw = json.dumps(text).replace('"alpha"', '"alpha"')
    raw = raw.replace("[-500, 0]", "[-500, NaN]")
    with pytest.raises(ValidationError, match="NaN is not allowed"):
        TransferFunction1D.from_json(raw)
    with pytest.raises(ValidationError, match="not valid JSON"):
        TransferFunction1D.from_json("{'name': 1}")
    with pytest.raises(ValidationError, match="must be a JSON object"):
        TransferFunction1D.from_json("[1, 2]")
    with pytest.raises(ValidationError, match="does not exist"):
        load_preset(str(tmp_path / "none.json"))


def test_load_preset_unknown_name_suggests():
    with pytest.raises(VoxelVoyageError) as exc:
        load_preset("CT-Bon")
    assert "CT-Bone" in str(exc.value)
    assert load_preset("ct-bone").name == "CT-Bone"


# --------------------------------------------------------------------------- properties
points = st.lists(st.tuples(st.floats(-3000, 3000), st.floats(0, 1)), min_size=2, max_size=8)


def test_points_closer_than_the_value_resolution_make_a_jump():
    # found by hypothesis: a jump at 0 HU, then a point 2.2e-311 HU further (the division overflowed)
    tf = ramp(opacity_points=[[0.0, 0.0], [0.0, 1.0], [2.225073858507e-311, 0.5], [5e-10, 0.25], [1.0, 0.0]])
    np.testing.assert_array_equal(tf.opacity_points[:, 0], [0.0, 0.0, 0.0, 0.0, 1.0])
    _, a = tf.sample(np.array([-1.0, 0.0, 0.5, 1.0, 3000.0]))
    np.testing.assert_allclose(a, [0.0, 0.25, 0.125, 0.0, 0.0])
    two = ramp(opacity_points=[[0.0, 0.0], [2 * VALUE_RESOLUTION, 1.0]])  # far enough apart: kept
    assert two.opacity_points[1, 0] == 2 * VALUE_RESOLUTION


def test_piecewise_linear_over_a_piece_of_subnormal_width_does_not_overflow():
    from voxel_voyage.core.transfer import _piecewise_linear

    xp = np.array([0.0, 0.0, 2.225073858507e-311])
    np.testing.assert_array_equal(_piecewise_linear(np.array([-1.0, 0.0, 1.0]), xp, np.array([0.0, 1.0, 0.5])),
                                  [0.0, 1.0, 0.5])


def test_preintegration_of_points_a_subnormal_distance_apart_is_finite():
    from voxel_voyage.core.preintegration import preintegrate

    tf = ramp(opacity_points=[[0.0, 0.0], [2.2e-311, 0.9], [100.0, 1.0]])
    tab = preintegrate(tf, hu_min=-1000, hu_max=3000, size=64, step_mm=0.5)
    assert np.all(np.isfinite(tab.color)) and np.all(np.isfinite(tab.alpha))
    assert 0.0 <= tab.alpha.min() and tab.alpha.max() <= 1.0


@settings(max_examples=80, deadline=None)
@given(pts=points, hu=st.lists(st.floats(-5000, 5000), min_size=1, max_size=20))
def test_sample_stays_in_range_and_matches_interp(pts, hu):
    pts = sorted(pts)
    tf = ramp(opacity_points=[list(p) for p in pts])
    _, a = tf.sample(np.asarray(hu))
    assert np.all((a >= 0) & (a <= 1))
    xs = tf.opacity_points[:, 0]  # as given, but for values closer than VALUE_RESOLUTION (a jump)
    np.testing.assert_allclose(xs, [p[0] for p in pts], rtol=0, atol=VALUE_RESOLUTION)
    if np.all(np.diff(xs) > 0):
        np.testing.assert_allclose(a, np.interp(hu, xs, tf.opacity_points[:, 1]), atol=1e-6)
