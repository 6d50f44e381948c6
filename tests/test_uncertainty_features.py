"""The feature study of issue 15 (evaluation/uncertainty_features.py): its features and fits."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from carttrack import uncertainty as U
from carttrack.measurement import Measurements, Trajectory

EVAL = Path(__file__).resolve().parents[1] / "evaluation"


def _study():
    sys.path.insert(0, str(EVAL))
    try:
        spec = importlib.util.spec_from_file_location("uncertainty_features", EVAL / "uncertainty_features.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(EVAL))


def _run(rng, n=900, k=4, vid=0):
    """A recorded run: stated std 0.1 m; the true errors are 0.1 m where the top-1 retrieval
    similarity is high and 0.4 m where it is low (stretches of 60 frames)."""
    low = (np.arange(n) // 60) % 2 == 1
    score = np.where(low, 0.80, 0.95)[:, None] - 0.01 * np.arange(k)[None] + rng.normal(0, 0.005, (n, k))
    truth = np.cumsum(rng.normal(0, 0.1, (n, 2)), 0)
    track = truth + rng.standard_normal((n, 2)) * np.where(low, 0.4, 0.1)[:, None]
    cands = track[:, None] + rng.normal(0, 0.3, (n, k, 2))
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = 0.01
    cov[:, 2, 2] = 1e-4
    return dict(names=tuple(f"f{i}" for i in range(n)), tpos=track, th=np.zeros(n), cov=cov, mpos=cands,
                mh=np.zeros((n, k)), score=score, valid=np.ones((n, k), bool), gpos=truth, gh=np.zeros(n), vid=vid)


def test_the_studys_disagreement_is_the_calibrations():
    st = _study()
    r = _run(np.random.default_rng(0))
    n = len(r["names"])
    traj = Trajectory(r["names"], np.arange(n) / 3.0, r["tpos"], r["th"], r["cov"])
    meas = Measurements(r["names"], np.arange(n) / 3.0, r["mpos"], r["mh"], r["score"], r["valid"])
    assert np.allclose(st.features(r)["near3"], U.disagreement_m(traj, meas))
    assert all(np.isfinite(v).all() and v.shape == (n,) for v in st.features(r).values())


def test_a_feature_that_tracks_the_error_scale_wins_the_inner_loss_and_holds_on_a_new_run():
    st = _study()
    rng = np.random.default_rng(1)
    refs = st.Runs([_run(rng, vid=i) for i in range(4)])
    query = st.Runs([_run(rng, vid=9)], refs.floor)
    one = st.inner_loss(refs, lambda s, m: st.fit_bins(s, m, "ns15", 1))
    two = st.inner_loss(refs, lambda s, m: st.fit_bins(s, m, "ns15", 2))
    assert two < one / 3
    p = st.fit_bins(refs, np.ones(len(refs.run), bool), "ns15", 2)
    n = query.nees(p(query))
    assert all(st.in_range(n))
    low = query.f["ns15"] > np.median(query.f["ns15"])
    assert np.median(p(query)[low]) > 4 * np.median(p(query)[~low])   # ~ (0.4 / 0.1)^2 = 16
