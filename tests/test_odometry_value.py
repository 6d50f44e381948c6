"""The odometry value object: shapes, conventions and strictness."""
import numpy as np
import pytest

from carttrack.measurement import Measurements
from carttrack.odometry import Odometry


def _odo(n=4):
    o = Odometry.empty(n, "test")
    th = o.dtheta_rad.copy(); th[1:] = [0.1, 4.0, np.nan][: n - 1]
    sth = np.where(np.isfinite(th), 0.01, np.nan)
    return Odometry(th, sth, o.dpos_m, o.sigma_xy_m, o.dir_rad, o.sigma_dir_rad, "test")


def test_empty_has_nothing():
    o = Odometry.empty(3)
    assert len(o) == 3 and not o.has_rotation.any() and not o.has_displacement.any() and not o.has_direction.any()


def test_angles_wrapped_and_flags():
    o = _odo()
    assert o.has_rotation.tolist() == [False, True, True, False]
    assert o.dtheta_rad[2] == pytest.approx(4.0 - 2 * np.pi)


def test_known_value_needs_sigma():
    o = Odometry.empty(3)
    th = o.dtheta_rad.copy(); th[1] = 0.2
    with pytest.raises(ValueError, match="step 1.*sigma"):
        Odometry(th, o.sigma_theta_rad, o.dpos_m, o.sigma_xy_m, o.dir_rad, o.sigma_dir_rad)


def test_step_zero_must_be_empty_and_dpos_paired():
    o = Odometry.empty(3)
    th = o.dtheta_rad.copy(); th[0] = 0.2
    with pytest.raises(ValueError, match="step 0"):
        Odometry(th, np.full(3, 0.1), o.dpos_m, o.sigma_xy_m, o.dir_rad, o.sigma_dir_rad)
    d = o.dpos_m.copy(); d[1, 0] = 0.3
    with pytest.raises(ValueError, match="together"):
        Odometry(o.dtheta_rad, o.sigma_theta_rad, d, np.full(3, 0.1), o.dir_rad, o.sigma_dir_rad)


def test_travels_with_measurements():
    n, k = 4, 2
    m = Measurements(tuple("abcd"), np.arange(n) / 3.0, np.zeros((n, k, 2)), np.zeros((n, k)), np.ones((n, k)),
                     np.ones((n, k), bool), odometry=_odo(n))
    assert m.top(1).odometry is m.odometry
    with pytest.raises(ValueError, match="expected 4"):
        Measurements(tuple("abcd"), np.arange(n) / 3.0, np.zeros((n, k, 2)), np.zeros((n, k)), np.ones((n, k)),
                     np.ones((n, k), bool), odometry=Odometry.empty(3))
