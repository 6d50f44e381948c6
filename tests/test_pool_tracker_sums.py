"""evaluation/pool_tracker_sums.py: per-fold error sums of separate tracker checks pool
exactly (frame-weighted), and a fold given twice or another localizer's file is refused."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

EVAL = Path(__file__).resolve().parents[1] / "evaluation"


def _mod():
    spec = importlib.util.spec_from_file_location("pool_tracker_sums", EVAL / "pool_tracker_sums.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(path, localizer, sums):
    path.write_text(json.dumps({"localizer": localizer, "options": {}, "odometry": True, "sums": sums}))
    return path


def test_pool_is_frame_weighted_and_refuses_bad_sets(tmp_path, capsys):
    m = _mod()
    a = _write(tmp_path / "a.json", "posenet", {"raw": {"0": [10, 30.0, 50.0]}, "mcd/smoother": {"0": [10, 10.0, 20.0]}})
    b = _write(tmp_path / "b.json", "posenet", {"raw": {"1": [30, 30.0, 90.0], "2": [60, 60.0, 60.0]},
                                                "mcd/smoother": {"1": [30, 15.0, 30.0], "2": [60, 30.0, 30.0]}})
    loc, out = m.pool([a, b])
    assert loc == "posenet"
    assert out["raw"][:3] == (100, 1.2, 2.0) and out["raw"][3] == ["0", "1", "2"]   # (30+30+60)/100, not mean of means
    assert out["mcd/smoother"][:3] == (100, 0.55, 0.8)
    assert m.main([str(a), str(b)]) == 0 and "1.20 m 2.0 deg (100 frames, folds 0, 1, 2)" in capsys.readouterr().out
    with pytest.raises(ValueError, match="fold 0 of 'raw' already given"):
        m.pool([a, a])
    other = _write(tmp_path / "c.json", "svr-posenet", {"raw": {"4": [5, 5.0, 5.0]}, "mcd/smoother": {"4": [5, 1.0, 1.0]}})
    with pytest.raises(ValueError, match="localizer 'svr-posenet'"):
        m.pool([a, other])
    fewer = _write(tmp_path / "d.json", "posenet", {"raw": {"4": [5, 5.0, 5.0]}})
    with pytest.raises(ValueError, match="keys"):
        m.pool([a, fewer])
    (tmp_path / "e.json").write_text("{")
    with pytest.raises(SystemExit):
        m.main([str(tmp_path / "e.json")])
