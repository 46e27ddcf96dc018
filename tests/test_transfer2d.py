"""2D transfer functions over (value, gradient magnitude): Kniss box and triangle primitives, the 2D LUT."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voxel_voyage.core.errors import ValidationError
from voxel_voyage.core.transfer2d import (
    ArchPrimitive,
    BoxPrimitive,
    LookupTable2D,
    TransferFunction2D,
    TrianglePrimitive,
)


def test_box_constant_inside_zero_outside():
    box = BoxPrimitive(hu_range=(100, 300), grad_range=(10, 50), color=(1, 0, 0), alpha=0.6)
    tf = TransferFunction2D([box])
    _, a = tf.sample(np.array([50, 100, 200, 300, 301, 200, 200]), np.array([20, 20, 20, 20, 20, 5, 60]))
    np.testing.assert_allclose(a, [0, 0.6, 0.6, 0.6, 0, 0, 0], atol=1e-7)


def test_box_soft_edges():
    box = BoxPrimitive(hu_range=(0, 100), grad_range=(0, 10), color=(1, 1, 1), alpha=1.0, soft_hu=20)
    np.testing.assert_allclose(box.opacity(np.array([0, 10, 20, 50, 90, 100]), 5.0), [0, 0.5, 1, 1, 0.5, 0])


def test_triangle_at_a_subnormal_gradient_is_its_apex_only_without_overflow():
    tri = TrianglePrimitive(center_hu=100, width_hu=50, grad_top=100, color=(1, 1, 1), alpha=0.8)
    a = tri.opacity(np.array([101.0, 100.0, 100.0]), np.array([1e-310, 1e-310, 0.0]))
    np.testing.assert_array_equal(a, [0.0, 0.8, 0.0])


def test_triangle_widens_with_gradient():
    tri = TrianglePrimitive(center_hu=-480, width_hu=400, grad_top=100, color=(1, 0.8, 0.6), alpha=0.9)
    assert ArchPrimitive is TrianglePrimitive
    # at the top the half width is 200 HU; at half height 100 HU
    np.testing.assert_allclose(tri.opacity(np.array([-480, -380, -280, -80]), 100.0), [0.9, 0.45, 0, 0])
    np.testing.assert_allclose(tri.opacity(np.array([-480, -430, -380]), 50.0), [0.9, 0.45, 0])
    assert tri.opacity(-480, 0.0) == 0  # the apex has no width: homogeneous material stays clear
    assert tri.opacity(-480, 101.0) == 0  # above the widget
    low = TrianglePrimitive(center_hu=0, width_hu=100, grad_top=10, color=(1, 1, 1), alpha=1, grad_min=5)
    assert low.opacity(0, 4.0) == 0 and low.opacity(0, 6.0) == 1


def test_overlap_adds_extinction_and_emission():
    a = BoxPrimitive(hu_range=(0, 10), grad_range=(0, 10), color=(1, 0, 0), alpha=0.5)
    b = BoxPrimitive(hu_range=(0, 10), grad_range=(0, 10), color=(0, 0, 1), alpha=0.75)
    rgb, alpha = TransferFunction2D([a, b]).sample(5.0, 5.0)
    assert alpha == pytest.approx(1 - 0.5 * 0.25)
    ta, tb = math.log(2), math.log(4)
    np.testing.assert_allclose(rgb, [ta / (ta + tb), 0, tb / (ta + tb)], rtol=1e-6)
    rgb0, a0 = TransferFunction2D([a, b]).sample(50.0, 5.0)
    assert a0 == 0 and np.all(rgb0 == 0)


def test_lut_rasterises_on_nodes_and_samples_back():
    tri = TrianglePrimitive(center_hu=0, width_hu=200, grad_top=100, color=(0.2, 0.4, 0.6), alpha=0.8)
    tf = TransferFunction2D([tri], name="arch")
    lut = tf.lut(hu_min=-200, hu_max=200, grad_max=100, size_hu=41, size_grad=11)
    assert lut.rgb.shape == (41, 11, 3) and lut.alpha.shape == (41, 11)
    assert lut.rgb.dtype == np.float32
    assert lut.alpha[20, 10] == pytest.approx(0.8)  # value 0, gradient 100
    assert lut.alpha[30, 10] == pytest.approx(0.0, abs=1e-7)  # value 100: edge of the tent
    _, a = lut.sample(0.0, 100.0, interpolation="nearest")
    assert a == pytest.approx(0.8)
    rgb, a = lut.sample(np.array([0.0, 5.0]), np.array([100.0, 95.0]))
    _, a_direct = tf.sample(np.array([0.0, 5.0]), np.array([100.0, 95.0]))
    np.testing.assert_allclose(a, a_direct, atol=0.02)
    np.testing.assert_allclose(rgb[0], [0.2, 0.4, 0.6], atol=1e-6)  # premultiplied interpolation keeps hue
    _, a_out = lut.sample(1e6, -5.0)  # clamped
    assert np.isfinite(a_out)


def test_lookup_table_validation():
    with pytest.raises(ValidationError):
        LookupTable2D(np.zeros((4, 4, 3)), np.zeros((4, 5)), 0, 1, 1)
    with pytest.raises(ValidationError):
        LookupTable2D(np.zeros((4, 4, 3)), np.full((4, 4), np.nan), 0, 1, 1)
    with pytest.raises(ValidationError):
        LookupTable2D(np.zeros((4, 4, 3)), np.zeros((4, 4)), 1, 0, 1)
    lut = LookupTable2D(np.ones((3, 3, 3)) * 2, np.ones((3, 3)) * 1.5, 0, 1, 1)
    assert lut.rgb.max() == 1 and lut.alpha.max() == 1


@pytest.mark.parametrize("make,needle", [
    (lambda: BoxPrimitive(hu_range=(10, 0), grad_range=(0, 1), color=(1, 1, 1), alpha=1), "high > low"),
    (lambda: BoxPrimitive(hu_range=(0, 10), grad_range=(-1, 1), color=(1, 1, 1), alpha=1), "grad_range low"),
    (lambda: BoxPrimitive(hu_range=(0, 10), grad_range=(0, 1), color=(1, 2, 1), alpha=1), "color component"),
    (lambda: BoxPrimitive(hu_range=(0, 10), grad_range=(0, 1), color=(1, 1, 1), alpha=1.5), "alpha"),
    (lambda: BoxPrimitive(hu_range=(0, 10), grad_range=(0, 1), color=(1, 1, 1), alpha=1, soft_hu=6), "soft_hu"),
    (lambda: TrianglePrimitive(center_hu=0, width_hu=0, grad_top=1, color=(1, 1, 1), alpha=1), "positive"),
    (lambda: TrianglePrimitive(center_hu=0, width_hu=1, grad_top=1, color=(1, 1), alpha=1), "color"),
    (lambda: TrianglePrimitive(center_hu=0, width_hu=1, grad_top=1, color=(1, 1, 1), alpha=1, grad_min=2), "grad_min"),
    (lambda: TransferFunction2D(["box"]), "primitive 0"),
])
def test_primitive_validation(make, needle):
    with pytest.raises(ValidationError, match=needle):
        make()


def test_dict_round_trip_and_validation():
    tf = TransferFunction2D([BoxPrimitive(hu_range=(0, 10), grad_range=(0, 5), color=(1, 0, 0), alpha=0.5, soft_hu=2),
                             TrianglePrimitive(center_hu=-480, width_hu=300, grad_top=80, color=(1, 1, 1), alpha=1)],
                            name="two")
    back = TransferFunction2D.from_dict(tf.to_dict())
    assert back.to_dict() == tf.to_dict()
    with pytest.raises(ValidationError, match="kind"):
        TransferFunction2D.from_dict({"primitives": [{"kind": "circle"}]})
    with pytest.raises(ValidationError, match="unknown field"):
        TransferFunction2D.from_dict({"primitives": [{"kind": "box", "hue": 1}]})
    with pytest.raises(ValidationError, match="unknown 2D"):
        TransferFunction2D.from_dict({"colour": 1})
