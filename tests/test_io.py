import math

import numpy as np
import pytest

from carttrack.errors import DataError
from carttrack.cache import atomic_save_npz
from carttrack.io import (load_measurements, read_predictions, read_trajectory, save_measurements,
                          write_trajectory)
from carttrack.measurement import Measurements, Trajectory


def _traj(n=5, cov=True):
    rng = np.random.default_rng(1)
    c = None
    if cov:
        c = np.tile(np.diag([0.04, 0.09, 0.01]), (n, 1, 1))
        c[:, 0, 1] = c[:, 1, 0] = 0.01
    return Trajectory(tuple(f"4L{20 * (i + 1):06d}.jpg" for i in range(n)), np.arange(1, n + 1) / 3.0,
                      rng.normal(size=(n, 2)), rng.uniform(-math.pi, math.pi, n), c, "test")


def test_round_trip(tmp_path):
    t = _traj()
    p = write_trajectory(tmp_path / "t.csv", t)
    header = p.read_text().splitlines()[0].split(",")
    assert header[:7] == ["name", "t", "x", "y", "u", "v", "theta"]
    r = read_trajectory(p)
    assert r.names == t.names
    np.testing.assert_allclose(r.pos_m, t.pos_m, atol=1e-6)
    np.testing.assert_allclose(np.cos(r.heading_rad - t.heading_rad), 1.0, atol=1e-9)
    np.testing.assert_allclose(r.cov[:, :2, :2], t.cov[:, :2, :2], rtol=1e-5)
    np.testing.assert_allclose(r.cov[:, 2, 2], t.cov[:, 2, 2], rtol=1e-4)
    np.testing.assert_allclose(r.t_s, t.t_s, atol=1e-4)


def test_round_trip_without_cov(tmp_path):
    t = _traj(cov=False)
    r = read_trajectory(write_trajectory(tmp_path / "t.csv", t))
    assert r.cov is None


def test_ranked_candidates(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("name,x,y,theta,score,rank\n"
                 "000020.jpg,0,0,0,0.9,0\n000020.jpg,5,5,1,0.8,1\n"
                 "000040.jpg,1,0,0,0.7,0\n")
    m = read_predictions(p)
    assert m.k == 2 and len(m) == 2
    assert m.valid.tolist() == [[True, True], [True, False]]
    assert m.t_s.tolist() == pytest.approx([20 / 60, 40 / 60])
    assert m.score[0].tolist() == [0.9, 0.8]


@pytest.mark.parametrize("text,match,line", [
    ("name,x,y\n000020.jpg,0,0\n", "u,v or theta", 1),
    ("x,y,theta\n0,0,0\n", "name or t", 1),
    ("t,x,y,theta\n1,0,0,0\n1,1,0,0\n", "duplicate time", 3),
    ("t,x,y,theta\n2,0,0,0\n1,1,0,0\n", "unsorted time", 3),
    ("t,x,y,theta\n1,nan,0,0\n", "NaN", 2),
    ("t,x,y,u,v\n1,0,0,0.5,0.5\n", "unit vector", 2),
    ("t,x,y,theta\n1,0,0\n", "fewer fields", 2),
    ("name,x,y,theta\nfoo,0,0,0\n", "not an EgoCart frame name", 2),
    ("t,x,y,theta,cov_xx,cov_xy,cov_yy\n1,0,0,0,1,2,1\n", "positive definite", 2),
    ("t,x,y,theta,rank\n1,0,0,0,1\n", "does not follow its rank 0", 2),
    ("t,x,y,theta\n", "no data rows", None),
])
def test_bad_predictions(tmp_path, text, match, line):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(DataError) as e:
        read_predictions(p)
    assert match in str(e.value) and "bad.csv" in str(e.value)
    assert e.value.line == line


def test_write_is_atomic(tmp_path, monkeypatch):
    import carttrack.cache as cache
    p = tmp_path / "t.csv"
    p.write_text("old\n")

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(cache.os, "replace", boom)
    with pytest.raises(OSError):
        write_trajectory(p, _traj())
    assert p.read_text() == "old\n"
    assert [q.name for q in tmp_path.iterdir()] == ["t.csv"]


def _meas(cov: bool, ref: bool) -> Measurements:
    rng = np.random.default_rng(3)
    n, k = 4, 3
    valid = np.ones((n, k), bool)
    valid[1, 2] = False
    return Measurements(tuple(f"2L{i:06d}.jpg" for i in range(n)), np.arange(n) / 3.0, rng.normal(size=(n, k, 2)),
                        rng.uniform(-math.pi, math.pi, (n, k)), rng.uniform(size=(n, k)), valid,
                        np.tile(np.diag([0.1, 0.2, 0.03]), (n, k, 1, 1)) if cov else None,
                        rng.integers(0, 99, (n, k)) if ref else None, "retrieval:x")


@pytest.mark.parametrize("cov,ref", [(False, True), (True, False)])
def test_measurements_file_round_trip_is_exact(tmp_path, cov, ref):
    m = _meas(cov, ref)
    back = load_measurements(save_measurements(tmp_path / "m.npz", m))
    assert back.names == m.names and back.source == m.source
    for f in ("t_s", "pos_m", "heading_rad", "score", "valid", "cov", "ref_index"):
        a, b = getattr(m, f), getattr(back, f)
        assert (a is None and b is None) or (np.array_equal(a, b) and a.dtype == b.dtype), f


def test_measurements_file_reader_is_strict(tmp_path):
    m = _meas(False, False)
    arrays = dict(names=np.array(m.names), t_s=m.t_s, pos_m=m.pos_m, heading_rad=m.heading_rad, score=m.score,
                  valid=m.valid, source=np.array(m.source))
    with pytest.raises(DataError, match="does not exist"):
        load_measurements(tmp_path / "none.npz")
    atomic_save_npz(tmp_path / "a.npz", **{k: v for k, v in arrays.items() if k != "score"})
    with pytest.raises(DataError, match="a.npz.*missing array.*score"):
        load_measurements(tmp_path / "a.npz")
    atomic_save_npz(tmp_path / "b.npz", **arrays, extra=np.zeros(1))
    with pytest.raises(DataError, match="unknown array.*extra"):
        load_measurements(tmp_path / "b.npz")
    atomic_save_npz(tmp_path / "c.npz", **{**arrays, "t_s": m.t_s[:2]})
    with pytest.raises(DataError, match="c.npz.*inconsistent.*t_s"):
        load_measurements(tmp_path / "c.npz")
    raw = save_measurements(tmp_path / "d.npz", m).read_bytes()
    (tmp_path / "d.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="d.npz.*not a readable measurements file"):
        load_measurements(tmp_path / "d.npz")
