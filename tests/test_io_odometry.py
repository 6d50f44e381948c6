"""External odometry columns (odom_*) of the prediction CSV read by `carttrack smooth`."""
from __future__ import annotations

import math

import numpy as np
import pytest

from carttrack.cli import main
from carttrack.errors import DataError
from carttrack.io import ODOM_SIGMA_THETA_RAD, ODOM_SIGMA_XY_M, read_predictions, read_trajectory


def _write(tmp_path, header: str, rows: list[str], name="p.csv"):
    p = tmp_path / name
    p.write_text(header + "\n" + "\n".join(rows) + "\n")
    return p


def test_round_trip_of_every_subset(tmp_path):
    rng = np.random.default_rng(0)
    n = 6
    dth = rng.uniform(-0.3, 0.3, n)
    dxy = rng.normal(size=(n, 2)) * 0.2
    rows = []
    for i in range(n):
        cells = ["", "", "", "", ""] if i == 0 else [repr(float(dth[i])), repr(float(dxy[i, 0])), repr(float(dxy[i, 1])), "0.01", "0.04"]
        if i == 3:
            cells = [repr(float(dth[i])), "", "", "0.01", ""]  # a gyro step: rotation only
        if i == 4:
            cells = ["", "", "", "", ""]  # nothing for this step
        rows.append(f"{i / 3:.6f},{i * 0.3},0,1,0," + ",".join(cells))
    p = _write(tmp_path, "t,x,y,u,v,odom_dtheta,odom_dx,odom_dy,odom_sigma_theta,odom_sigma_xy", rows)
    od = read_predictions(p).odometry
    assert od is not None and len(od) == n
    assert np.isnan(od.dtheta_rad[[0, 4]]).all() and np.isnan(od.dpos_m[[0, 3, 4]]).all()
    for i in (1, 2, 3, 5):
        assert od.dtheta_rad[i] == pytest.approx(dth[i], abs=1e-14) and od.sigma_theta_rad[i] == 0.01  # wrapped
    for i in (1, 2, 5):
        assert tuple(od.dpos_m[i]) == tuple(dxy[i]) and od.sigma_xy_m[i] == 0.04
    assert np.isnan(od.dir_rad).all()


def test_dtheta_alone_and_default_sigmas(tmp_path):
    p = _write(tmp_path, "t,x,y,theta,odom_dtheta", ["0,0,0,0,", "0.5,0.3,0,0.1,0.1", "1.0,0.6,0,0.2,6.0"])
    od = read_predictions(p).odometry
    assert od.sigma_theta_rad[1] == ODOM_SIGMA_THETA_RAD
    assert od.dtheta_rad[2] == pytest.approx(6.0 - 2 * math.pi)  # wrapped
    assert np.isnan(od.dpos_m).all()
    p = _write(tmp_path, "t,x,y,theta,odom_dx,odom_dy", ["0,0,0,0,,", "0.5,0.3,0,0,0.3,0.0"], "q.csv")
    assert read_predictions(p).odometry.sigma_xy_m[1] == ODOM_SIGMA_XY_M


def test_no_odometry_columns_no_odometry(tmp_path):
    p = _write(tmp_path, "t,x,y,theta", ["0,0,0,0", "0.5,0.3,0,0"])
    assert read_predictions(p).odometry is None


@pytest.mark.parametrize("header, rows, rule", [
    ("t,x,y,theta,odom_dx", ["0,0,0,0,", "1,0,0,0,0.3"], "odom_dx, odom_dy without the other"),
    ("t,x,y,theta,odom_sigma_theta", ["0,0,0,0,", "1,0,0,0,0.1"], "odom_sigma_theta without odom_dtheta"),
    ("t,x,y,theta,odom_dtheta,odom_sigma_xy", ["0,0,0,0,,", "1,0,0,0,0.1,"], "odom_sigma_xy without"),
    ("t,x,y,theta,odom_dtheta", ["0,0,0,0,0.1", "1,0,0,0,0.1"], "first frame has odometry"),
    ("t,x,y,theta,odom_dtheta", ["0,0,0,0,", "1,0,0,0,abc"], "not a number"),
    ("t,x,y,theta,odom_dtheta", ["0,0,0,0,", "1,0,0,0,nan"], "NaN or infinite"),
    ("t,x,y,theta,odom_dtheta", ["0,0,0,0,", "1,0,0,0,9"], "out of range"),
    ("t,x,y,theta,odom_dtheta,odom_sigma_theta", ["0,0,0,0,,", "1,0,0,0,0.1,"], "given together"),
    ("t,x,y,theta,odom_dtheta,odom_sigma_theta", ["0,0,0,0,,", "1,0,0,0,,0.1"], "given together"),
    ("t,x,y,theta,odom_dtheta,odom_sigma_theta", ["0,0,0,0,,", "1,0,0,0,0.1,0"], "must be positive"),
    ("t,x,y,theta,odom_dx,odom_dy", ["0,0,0,0,,", "1,0,0,0,0.3,"], "given together"),
    ("t,x,y,theta,odom_dx,odom_dy,odom_sigma_xy", ["0,0,0,0,,,", "1,0,0,0,0.3,0,-1"], "must be positive"),
    ("t,x,y,theta,odom_dx,odom_dy,odom_sigma_xy", ["0,0,0,0,,,", "1,0,0,0,,,0.1"], "given together"),
    ("t,x,y,theta,odom_dx,odom_dy", ["0,0,0,0,,", "1,0,0,0,5e3,0"], "out of range"),
    ("t,x,y,theta,rank,odom_dtheta", ["0,0,0,0,0,", "1,0,0,0,0,0.1", "1,1,0,0,1,0.1"], "rank 1 row has odometry"),
])
def test_bad_cells_name_file_line_and_rule(tmp_path, header, rows, rule):
    p = _write(tmp_path, header, rows)
    with pytest.raises(DataError) as e:
        read_predictions(p)
    msg = str(e.value)
    assert rule in msg and "p.csv" in msg, msg
    line = 1 if "without" in rule else 2 if "first frame" in rule else len(rows) + 1
    assert f"p.csv:{line}:" in msg, msg


def test_smooth_uses_external_odometry(tmp_path, capsys):
    """`carttrack smooth` with a gyro column: the heading follows the gyro where the
    positions alone say little (noisy headings), and the file without it differs."""
    rng = np.random.default_rng(3)
    n = 90
    h = np.cumsum(np.r_[0.0, np.full(n - 1, 0.02)])
    xy = np.cumsum(0.3 * np.c_[np.cos(h), np.sin(h)], axis=0)
    hm = h + rng.normal(size=n) * 0.3
    rows, rows0 = [], []
    for i in range(n):
        base = f"{i / 3:.6f},{xy[i, 0] + rng.normal() * 0.2:.6f},{xy[i, 1] + rng.normal() * 0.2:.6f},{hm[i]:.6f}"
        rows.append(base + (",," if i == 0 else f",{0.02 + rng.normal() * 0.002:.6f},0.003"))
        rows0.append(base)
    p = _write(tmp_path, "t,x,y,theta,odom_dtheta,odom_sigma_theta", rows)
    p0 = _write(tmp_path, "t,x,y,theta", rows0, "p0.csv")
    errs = {}
    for name, src in (("odo", p), ("none", p0)):
        out = tmp_path / f"{name}.csv"
        assert main(["smooth", str(src), "--out", str(out), "--tracker", "smoother"]) == 0
        t = read_trajectory(out)
        errs[name] = np.degrees(np.abs(np.angle(np.exp(1j * (t.heading_rad - h))))).mean()
    assert errs["odo"] < 0.7 * errs["none"], errs
