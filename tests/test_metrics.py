import math

import numpy as np
import pytest

from carttrack.angles import angle_diff_rad, circular_mean_rad, wrap_rad
from carttrack.measurement import Trajectory
from carttrack.metrics import (ErrorStats, eq1_distance, implausible_speed_fraction, lower_bound,
                               orientation_error_deg, position_error_m)


def test_wrap_and_diff():
    assert wrap_rad(math.pi) == pytest.approx(-math.pi)
    assert wrap_rad(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert angle_diff_rad(math.radians(179), math.radians(-179)) == pytest.approx(math.radians(-2))
    np.testing.assert_allclose(wrap_rad(np.array([0.0, 2 * math.pi, -3 * math.pi])), [0.0, 0.0, -math.pi], atol=1e-12)


def test_circular_mean_across_pi():
    m = circular_mean_rad(np.radians([170.0, -170.0]))
    assert abs(abs(math.degrees(m)) - 180.0) < 1e-9


def test_errors_closed_form():
    assert position_error_m([0, 0], [3, 4]) == pytest.approx(5.0)
    assert orientation_error_deg(math.radians(350), math.radians(10)) == pytest.approx(20.0)
    assert orientation_error_deg(0.0, math.pi) == pytest.approx(180.0)


def test_error_stats_closed_form():
    s = ErrorStats.from_errors(np.array([0.0, 1.0, 3.0, 4.0]), np.array([1.0, 2.0, 3.0, 10.0]))
    assert s.frames == 4 and s.pos_mean_m == 2.0 and s.pos_median_m == 2.0 and s.pos_max_m == 4.0
    assert s.pos_p95_m == pytest.approx(3.85) and s.ori_mean_deg == 4.0 and s.ori_median_deg == 2.5
    assert s.frac_pos_over_2m == 0.5  # 3 m and 4 m; exactly 2 m would not count
    assert "pos err mean=2.000 m" in s.summary() and ">2 m: 50.00%" in s.summary()


def test_implausible_speed_fraction():
    t = np.array([0.0, 1.0, 2.0, 2.0, 3.0])
    pos = np.array([[0, 0], [1, 0], [4, 0], [9, 0], [9.5, 0]], float)
    traj = Trajectory(tuple("abcde"), t, pos, np.zeros(5))
    # pairs with dt > 0: 1 m/s, 3 m/s, (dt = 0 skipped), 0.5 m/s -> 1 of 3 too fast
    assert implausible_speed_fraction(traj) == pytest.approx(1 / 3)
    assert implausible_speed_fraction(traj, max_speed_mps=5.0) == 0.0
    assert implausible_speed_fraction(Trajectory(("a",), np.zeros(1), np.zeros((1, 2)), np.zeros(1))) == 0.0


def test_eq1_distance():
    assert eq1_distance(2.0, 10.0, 0.0) == 10.0
    assert eq1_distance(2.0, 10.0, 1.0) == 2.0
    assert eq1_distance(2.0, 10.0, 0.5) == 6.0
    with pytest.raises(ValueError):
        eq1_distance(1.0, 1.0, 1.5)


def test_lower_bound_closed_form():
    # one query at the origin heading 0; refs: (1 m away, same heading) and (0 m, 90 deg off)
    ref_pos = np.array([[1.0, 0.0], [0.0, 0.0]])
    ref_head = np.array([0.0, math.pi / 2])
    rows = {r.alpha: r for r in lower_bound(np.zeros((1, 2)), np.zeros(1), ref_pos, ref_head)}
    assert rows[1.0].mean_pos_err_m == 0.0 and rows[1.0].mean_ori_err_deg == pytest.approx(90.0)
    assert rows[0.0].mean_pos_err_m == 1.0 and rows[0.0].mean_ori_err_deg == 0.0
    # Eq. (1) with d_o in radians (the paper's definition): d = a*1 vs d = (1-a)*pi/2, so the
    # heading-exact ref (1 m off) wins while a < (pi/2)/(1+pi/2) = 0.611, the position-exact one after
    assert rows[0.6].mean_pos_err_m == 1.0 and rows[0.6].mean_ori_err_deg == 0.0
    assert rows[0.7].mean_pos_err_m == 0.0 and rows[0.7].mean_ori_err_deg == pytest.approx(90.0)
    # lower bound is monotone: more alpha, never more position error
    pes = [rows[a].mean_pos_err_m for a in sorted(rows)]
    assert all(b <= a for a, b in zip(pes, pes[1:]))
