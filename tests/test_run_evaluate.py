"""`run` and `evaluate` end to end on the small synthetic store: real trackers with their
calibration pairs, and a trained regression localizer (CNN features, a short PoseNet fit)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import carttrack.protocol as protocol
from carttrack.data import load_dataset
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, evaluate_lovo
from carttrack.run import run_video
from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store

SMALL = SyntheticConfig(size="small", seed=0)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def ds(cache):
    return load_dataset(ensure_synthetic_store(cache, SMALL, progress=False))


@pytest.fixture
def pairs_seen(monkeypatch):
    """Every list of calibration pairs the trackers' store contexts are built from."""
    seen = []
    real = protocol.calibration_pairs

    def recording(*a, **k):
        seen.append(real(*a, **k))
        return seen[-1]
    monkeypatch.setattr(protocol, "calibration_pairs", recording)
    return seen


def test_run_with_the_smoother_calibrates_on_the_references_and_beats_1nn(ds, cache, pairs_seen):
    # odometry off: its wiring into run and evaluate is tests/test_odometry_wiring.py's (a camera
    # calibration per reference set would triple this module's time)
    res = run_video(ds, 0, "cnn", "smoother", k=5, cache_dir=cache, verify=False, odometry=False)
    assert [v.video_id for v in res.reference] == [v for v in ds.labelled_ids if v != 0]
    assert list(res.trajectory.names) == list(res.video.names) and res.trajectory.cov is not None
    assert np.all(np.isfinite(res.trajectory.cov))
    # one calibration pair per reference video: that video localized against the others
    (pairs,) = pairs_seen
    assert [v.video_id for _, v in pairs] == [v.video_id for v in res.reference]
    assert all(list(m.names) == list(v.names) and m.k == 5 for m, v in pairs)
    pe_track, _ = frame_errors(res.trajectory, res.video)
    pe_1nn, _ = frame_errors(res.measurements.best(), res.video)
    assert pe_track.mean() < pe_1nn.mean() and pe_track.max() < 3.0


def test_run_tc_is_the_search_and_tracks_nothing(ds, cache, pairs_seen):
    res = run_video(ds, 0, "cnn", "tc", k=5, cache_dir=cache, verify=False)
    assert pairs_seen == []  # no tracker, no store context
    assert np.all(np.hypot(*np.diff(res.trajectory.pos_m, axis=0).T) <= 4.0 + 1e-9)
    assert np.array_equal(res.trajectory.pos_m, res.measurements.pos_m[:, 0])


def test_evaluate_pf_and_smoother_on_cnn(ds, cache, pairs_seen):
    ev = evaluate_lovo(ds, ["cnn"], ["none", "tc", "pf", "smoother"], k=5, cache_dir=cache, videos=[0, 1],
                       verify=False, odometry=False)
    assert ev.methods == ["cnn", "cnn+tc", "cnn+pf", "cnn+smoother"] and ev.videos == [0, 1]
    assert len(pairs_seen) == 2  # one store context per fold, calibrated
    for v in (0, 1):
        r = ev.get("cnn+smoother", v)
        assert r.trajectory.cov is not None and len(r.pe) == len(ds.video(v))
        assert np.array_equal(r.pe, frame_errors(r.trajectory, ds.video(v))[0])
    pooled = {m: ev.stats(m) for m in ev.methods}
    assert pooled["cnn+smoother"].frames == len(ds.video(0)) + len(ds.video(1))
    assert pooled["cnn+smoother"].pos_mean_m < pooled["cnn"].pos_mean_m
    assert pooled["cnn+pf"].pos_max_m < pooled["cnn"].pos_max_m


def test_evaluate_a_regression_localizer(ds, cache, pairs_seen):
    folds = FoldLocalizer(cache, k=1, finetune_from=None, hidden=32, epochs=3, betas=(500.0,))  # a short frozen-head fit
    ev = evaluate_lovo(ds, ["posenet"], ["none", "tc", "pf"], k=1, cache_dir=cache, videos=[1],
                       verify=False, odometry=False, fold_localizer=folds)
    assert ev.methods == ["posenet", "posenet+pf"]
    assert ev.skipped == ["posenet+tc: skipped, tc (the 4 m temporal constraint) searches a retrieval index; "
                          "posenet is a regressor"]
    assert pairs_seen == []  # the trained localizers' trackers use the config's default scales
    assert any("trackers on posenet: the config's default measurement scales" in n for n in ev.notes)
    reg = ev.get("posenet", 1)
    assert reg.trajectory.cov is not None and np.all(np.isfinite(ev.get("posenet+pf", 1).pe))
