"""Odometry wired into `evaluate` (leave-one-video-out): the query and every
calibration pair get their visual odometry; ``"both"`` compares without/with in one run."""
from __future__ import annotations

import numpy as np

from carttrack.angles import wrap_rad
from carttrack.data import load_dataset
from carttrack.protocol import evaluate_lovo, odometry_modes
from carttrack.odometry import Odometry


class FakeVisualOdometry:
    """The labelled heading change of every step (NaN across a gap), recording its calls."""

    def __init__(self):
        self.calls = []

    def estimate(self, video, reference):
        self.calls.append((video.video_id, tuple(r.video_id for r in reference)))
        n = len(video.names)
        od = Odometry.empty(n, "fake")
        dth = od.dtheta_rad.copy()
        sig = od.sigma_theta_rad.copy()
        t = video.frame / 60.0
        for i in range(1, n):
            if t[i] - t[i - 1] < 1.0:
                dth[i] = wrap_rad(video.heading_rad[i] - video.heading_rad[i - 1])
                sig[i] = 0.01
        return Odometry(dth, sig, od.dpos_m, od.sigma_xy_m, od.dir_rad, od.sigma_dir_rad, "fake")


def test_odometry_modes():
    assert odometry_modes(None) == (True,) and odometry_modes(True) == (True,)
    assert odometry_modes(False) == (False,) and odometry_modes("both") == (False, True)


def test_evaluate_with_and_without_odometry(tmp_path, tiny_dataset):
    ds = load_dataset(tiny_dataset)
    vo = FakeVisualOdometry()
    ev = evaluate_lovo(ds, ("cnn",), ("none", "pf"), k=3, cache_dir=tmp_path / "c", verify=False,
                       odometry="both", visual_odometry=vo)
    assert set(ev.methods) == {"cnn", "cnn+pf", "cnn+odom+pf"}
    # per fold: the query against its references, and each reference against the other references
    for q in ds.labelled_ids:
        refs = tuple(v for v in ds.labelled_ids if v != q)
        assert (q, refs) in vo.calls
        for r in refs:
            assert (r, tuple(o for o in refs if o != r)) in vo.calls
    a = {r.video: r.trajectory.heading_rad for r in ev.results if r.method == "cnn+pf"}
    b = {r.video: r.trajectory.heading_rad for r in ev.results if r.method == "cnn+odom+pf"}
    assert any(not np.array_equal(a[v], b[v]) for v in a)  # the odometry reached the tracker
    vo2 = FakeVisualOdometry()
    ev2 = evaluate_lovo(ds, ("cnn",), ("none",), k=3, cache_dir=tmp_path / "c", verify=False, visual_odometry=vo2)
    assert vo2.calls == [] and set(ev2.methods) == {"cnn"}  # no tracker uses it: not computed


def test_cli_odometry_switches(tmp_path, tiny_dataset, capsys):
    from carttrack.cli import main
    from carttrack.io import read_trajectory
    out_on, out_off = tmp_path / "on.csv", tmp_path / "off.csv"
    common = ["--data", str(tiny_dataset), "--cache", str(tmp_path / "c"), "--no-progress", "--tracker", "pf", "--k", "3"]
    assert main(["run", "1", "--out", str(out_on), *common]) == 0
    assert main(["run", "1", "--out", str(out_off), "--no-odometry", *common]) == 0
    assert len(read_trajectory(out_on)) == len(read_trajectory(out_off))
    assert main(["evaluate", "--data", str(tiny_dataset), "--out-dir", str(tmp_path / "e"), "--trackers", "none",
                 "--compare-odometry", "--no-odometry", "--cache", str(tmp_path / "c")]) == 2
    assert "exclude each other" in capsys.readouterr().err
