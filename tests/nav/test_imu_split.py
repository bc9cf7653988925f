"""A measurement time inside an IMU sample: the partial increment under a changing rate."""

import numpy as np
import pytest

from lunarsim.nav.ekf import _ImuStream
from lunarsim.nav.measurements import ImuBlock


def _block(w0=0.01, alpha=0.002, f0=2.0, jerk=0.05, dt=1.0, n=10):
    """Increments of a z rotation theta(t) = w0 t + alpha t^2 / 2 and of a z specific force
    f0 + jerk t (the rotation is about z: the z axis of a sample's start axes is unchanged)."""
    t = dt * np.arange(1, n + 1)
    th = lambda s: w0 * s + 0.5 * alpha * s * s  # noqa: E731
    v = lambda s: f0 * s + 0.5 * jerk * s * s  # noqa: E731
    g = np.zeros((n, 3))
    a = np.zeros((n, 3))
    g[:, 2] = th(t) - th(t - dt)
    a[:, 2] = v(t) - v(t - dt)
    return ImuBlock(t, g, a, "increments"), th, v


@pytest.mark.parametrize("x", [0.16, 0.5, 0.9])
def test_partial_sample_follows_a_linearly_changing_rate(x):
    imu, th, v = _block()
    s = _ImuStream(imu)
    zero = np.zeros(3)
    ta, tm, tb = 4.0, 4.0 + x, 5.0
    g1, a1, d1 = s.slice(ta, tm, zero, zero)
    g2, a2, d2 = s.slice(tm, tb, zero, zero)
    # exact for a rate linear in time (the neighbours' mean rates give its slope)
    assert g1[0, 2] == pytest.approx(th(tm) - th(ta), abs=1e-14)
    assert a1[0, 2] == pytest.approx(v(tm) - v(ta), abs=1e-13)
    assert g2[0, 2] == pytest.approx(th(tb) - th(tm), abs=1e-14)
    assert a2[0, 2] == pytest.approx(v(tb) - v(tm), abs=1e-13)
    assert d1[0] + d2[0] == pytest.approx(1.0)
    # pro rata would be off by alpha x (1 - x) / 2: far above the tolerance above
    assert abs(x * imu.gyro[4, 2] - (th(tm) - th(ta))) > 1e-5


def test_partial_samples_at_the_ends_and_bias():
    imu, th, _ = _block()
    s = _ImuStream(imu)
    bg = np.array([0.0, 0.0, 1e-3])
    # first and last samples (one-sided slope) still follow the linear rate
    g, _, d = s.slice(0.0, 0.3, bg, np.zeros(3))
    assert g[0, 2] == pytest.approx(th(0.3) - th(0.0) - 1e-3 * 0.3, abs=1e-14)
    g, _, d = s.slice(9.0, 9.7, bg, np.zeros(3))
    assert g[0, 2] == pytest.approx(th(9.7) - th(9.0) - 1e-3 * 0.7, abs=1e-14)
    # whole samples are untouched
    g, _, d = s.slice(2.0, 5.0, np.zeros(3), np.zeros(3))
    assert np.allclose(g[:, 2], imu.gyro[2:5, 2], rtol=0, atol=0)
