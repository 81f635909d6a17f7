"""Angle wrapping: the scalar keeps in-range headings as they are, the vectorised one is the formula."""

import math

import numpy as np

from ovmm.world.geometry import wrap_angle, wrap_angles


def test_wrap_angle_maps_to_the_half_open_range_and_keeps_in_range_floats():
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert math.isclose(wrap_angle(3 * math.pi / 2), -math.pi / 2)
    assert math.isclose(wrap_angle(-7.0), -7.0 + 2 * math.pi)
    for a in (0.1, -3.0, 3.1, 1e-17):
        assert wrap_angle(a) is a  # the same float: a replayed heading is never rounded


def test_wrap_angles_is_elementwise_and_agrees_with_the_scalar_to_rounding():
    a = np.array([[0.0, math.pi, -math.pi, 7.0], [-7.0, 3 * math.pi, 1.0, -1.0]])
    out = wrap_angles(a)
    assert out.shape == a.shape and out.dtype == np.float64
    np.testing.assert_allclose(out, [[0.0, -math.pi, -math.pi, 7.0 - 2 * math.pi],
                                     [-7.0 + 2 * math.pi, -math.pi, 1.0, -1.0]], atol=1e-12)
    assert ((out >= -math.pi) & (out < math.pi)).all()
    np.testing.assert_allclose(out.ravel(), [wrap_angle(float(v)) for v in a.ravel()], atol=1e-12)
    assert float(wrap_angles(5.0)) == (5.0 + math.pi) % (2 * math.pi) - math.pi
