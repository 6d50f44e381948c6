"""The regressors' per-frame covariance from the 1-NN disagreement (carttrack.localizers.disagreement)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from carttrack.data import Video
from carttrack.localizers import disagreement as dis
from carttrack.localizers.disagreement import CHI2_MEDIAN, CueScale, DisagreementCov
from carttrack.localizers.retrieval import RetrievalIndex


def _exact_residuals(cue, s_pos, s_head, cov):
    """Residuals whose squared Mahalanobis distances are exactly the chi-square medians times s^2:
    the fitted factors are then s, exactly."""
    sx = np.sqrt(cov[0, 0])
    res = np.zeros((len(cue), 3))
    res[:, 0] = s_pos * np.sqrt(CHI2_MEDIAN[2]) * sx
    res[:, 2] = s_head * np.sqrt(CHI2_MEDIAN[1] * cov[2, 2])
    return res


def test_cue_scale_recovers_per_bin_factors_exactly():
    cov = np.diag([0.25, 0.36, 0.01])  # x and y uncorrelated: the x-only residuals' distance is x^2 / cov_xx
    cue = np.repeat(np.arange(10.0), 30)  # 10 bins of 30 frames, cue k in bin k
    s_pos = np.repeat(np.linspace(0.3, 3.0, 10), 30)
    s_head = np.repeat(np.linspace(0.5, 2.0, 10), 30)
    sc = CueScale.fit(cue, _exact_residuals(cue, s_pos, s_head, cov), cov, bins=10)
    assert np.allclose(sc.cue_m, np.arange(10.0))
    assert np.allclose(sc.pos, np.linspace(0.3, 3.0, 10)) and np.allclose(sc.head, np.linspace(0.5, 2.0, 10))
    # between knots: linear; beyond them: held
    sp, sh = sc.factors(np.array([-5.0, 0.5, 9.0, 50.0]))
    assert np.allclose(sp, [0.3, 0.45, 3.0, 3.0]) and np.allclose(sh, [0.5, 0.5 + 1.5 / 18, 2.0, 2.0])


def test_cue_scale_is_non_decreasing_and_robust_to_a_gross_error_per_bin():
    cov = np.diag([1.0, 1.0, 0.04])
    cue = np.repeat(np.arange(4.0), 21)
    s = np.repeat([1.0, 2.0, 0.5, 3.0], 21)  # bin 2 lower than bin 1: the running maximum holds 2
    res = _exact_residuals(cue, s, s, cov)
    res[::21, 0] = 1e3  # one gross error per bin: moves no median past the others
    sc = CueScale.fit(cue, res, cov, bins=4)
    assert np.allclose(sc.pos, [1.0, 2.0, 2.0, 3.0]) and np.all(np.diff(sc.head) >= 0)


def test_cue_scale_factors_are_bounded():
    """Exact validation predictions (zero residuals) would scale the covariance to zero."""
    cov = np.eye(3)
    cue = np.repeat(np.arange(5.0), 20)
    res = np.zeros((100, 3))
    res[80:, 0] = 1e4  # and a hopeless last bin
    sc = CueScale.fit(cue, res, cov, bins=5)
    assert np.allclose(sc.pos, [dis.MIN_FACTOR] * 4 + [dis.MAX_FACTOR]) and np.allclose(sc.head, dis.MIN_FACTOR)
    assert np.all(np.linalg.eigvalsh(sc.covariances(cov, cue)) > 0)


def test_cue_scale_covariances_closed_form():
    cov = np.array([[0.5, 0.1, 0.01], [0.1, 0.3, 0.0], [0.01, 0.0, 0.02]])
    sc = CueScale(np.array([0.0, 2.0]), np.array([1.0, 3.0]), np.array([2.0, 2.0]))
    c = sc.covariances(cov, np.array([0.0, 1.0, 2.0]))
    for i, sp in enumerate([1.0, 2.0, 3.0]):
        S = np.diag([sp, sp, 2.0])
        assert np.allclose(c[i], S @ cov @ S)
        assert np.all(np.linalg.eigvalsh(c[i]) > 0)


def test_cue_scale_too_few_frames_is_the_constant_covariance(caplog):
    cov = np.eye(3)
    n = dis.MIN_FRAMES - 1
    sc = CueScale.fit(np.arange(n, dtype=float), np.ones((n, 3)), cov)
    assert np.allclose(sc.covariances(cov, np.array([0.0, 100.0])), cov)
    assert "constant covariance" in caplog.text
    nan_cue = np.full(dis.MIN_FRAMES + 5, np.nan)  # non-finite frames are not used
    assert np.allclose(CueScale.fit(nan_cue, np.ones((len(nan_cue), 3)), cov).pos, 1.0)


@pytest.mark.parametrize("cue, res, bins", [(np.zeros(60), np.zeros((60, 2)), 10), (np.zeros((60, 1)), np.zeros((60, 3)), 10),
                                            (np.zeros(60), np.zeros((60, 3)), 0)])
def test_cue_scale_rejects_bad_input(cue, res, bins):
    with pytest.raises(ValueError):
        CueScale.fit(cue, res, np.eye(3), bins)


def test_check_cov_scale():
    assert dis.check_cov_scale("constant") == "constant"
    with pytest.raises(ValueError, match="unknown cov_scale 'per-frame'"):
        dis.check_cov_scale("per-frame")


def _video(vid, pos):
    n = len(pos)
    return Video(vid, [f"{vid}L{i:06d}.jpg" for i in range(n)], np.arange(n), [Path(f"/none/{vid}/{i}.jpg") for i in range(n)],
                 np.asarray(pos, float), np.zeros(n))


def test_cue_is_the_distance_to_the_1nn_reference_position():
    rng = np.random.default_rng(1)
    ref = rng.normal(size=(50, 8))
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    pos = rng.normal(size=(50, 2))
    q = ref[[3, 17, 42]] + 0.01 * rng.normal(size=(3, 8))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    index = RetrievalIndex.from_videos([_video(1, pos[:20]), _video(2, pos[20:])], [ref[:20], ref[20:]])
    pred = pos[[3, 17, 42]] + np.array([[0.0, 0.0], [3.0, 4.0], [0.0, -2.0]])
    assert np.allclose(dis.cue_m(pred, q, index), [0.0, 5.0, 2.0])


def test_disagreement_cov_scales_the_frames_that_disagree_with_their_1nn():
    """Validation frames whose regression sits on their 1-NN training frame get a small scale, the
    others a large one; a query's covariance follows its own cue."""
    rng = np.random.default_rng(2)
    n = 200
    feats = np.eye(n)  # every training frame its own direction
    train = _video(1, rng.uniform(0, 20, (n, 2)))
    far = np.arange(n) >= n // 2
    val_pred = train.pos_m + np.where(far[:, None], 5.0, 0.01)  # the second half disagrees by 5*sqrt(2) m
    err = np.where(far, 2.0, 0.2)
    val_truth = val_pred.copy()
    val_truth[:, 0] -= err  # residual = pred - truth = err along x
    res = np.column_stack([val_pred - val_truth, np.full(n, 0.01)])
    cov = np.diag([0.25, 0.25, 0.01])
    d = DisagreementCov.fit(cov, _video(2, val_truth), res, feats, [train], [feats], [train], [feats], bins=2)
    assert d.scale.pos[0] < 0.5 < 2.0 < d.scale.pos[-1]
    q_pred = train.pos_m[:2] + np.array([[0.0, 0.0], [6.0, 8.0]])
    c = d.covariances(cov, q_pred, feats[:2])
    assert c.shape == (2, 3, 3)
    assert np.allclose(c, d.scale.covariances(cov, np.array([0.0, 10.0]))) and c[0, 0, 0] < c[1, 0, 0]


def test_regression_measurements_take_one_or_per_frame_covariances():
    from carttrack.localizers.training import regression_measurements
    video = type("V", (), {"names": ["a", "b", "c"], "t_s": np.arange(3.0), "__len__": lambda self: 3})()
    pred = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 1.0], [2.0, 2.0, -1.0, 0.0]])
    one = regression_measurements(video, pred, np.eye(3), "s")
    assert one.cov.shape == (3, 1, 3, 3) and np.allclose(one.cov, np.eye(3))
    per = np.stack([np.eye(3) * (i + 1) for i in range(3)])
    many = regression_measurements(video, pred, per, "s")
    assert many.cov.shape == (3, 1, 3, 3) and np.allclose(many.cov[:, 0], per)


def test_cov_scale_names_the_source_not_the_model(tmp_path):
    from conftest import FakeExtractor

    from carttrack.features import FeatureStore
    from carttrack.localizers.posenet import PoseNetLocalizer
    from carttrack.localizers.svr import SVRConfig, SVRLocalizer
    store = FeatureStore(FakeExtractor(), tmp_path)
    a = PoseNetLocalizer(store, cov_scale="constant", finetune_from=None)
    b = PoseNetLocalizer(store, finetune_from=None)
    assert b.cov_scale == "nn-disagreement" and a.train_params() == b.train_params() and a.source != b.source
    with pytest.raises(ValueError, match="cov_scale"):
        PoseNetLocalizer(store, cov_scale="bogus", finetune_from=None)
    with pytest.raises(ValueError, match="cov_scale"):
        SVRConfig(cov_scale="bogus")
    sa, sb = SVRLocalizer(a, "svr-posenet", cov_scale="constant"), SVRLocalizer(a, "svr-posenet")
    assert sa.train_params() == sb.train_params() and sa.source != sb.source
