"""Issue 12 (hardening), the input side: configs (3), BOM (6), frame numbers (7), the
smaller ones (9), evaluate's plan (10, 11, 12, 14), one PCA basis (13), ensure_psd and
--k (15), Table I in radians with the paper's tables (16). On data the tests make."""
from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from carttrack import config as config_mod
from carttrack.cli import main
from carttrack.config import CONFIG_CLASSES, load_config
from carttrack.data import load_dataset
from carttrack.errors import ConfigError, DataError
from carttrack.io import read_predictions

# --- 3: every numeric config key finite and bounded -----------------------------------------


def _numeric_keys():
    for tracker, cls in CONFIG_CLASSES.items():
        for sec in dataclasses.fields(cls):
            for f in dataclasses.fields(sec.default_factory()):
                if f.type in ("int", "float", int, float):
                    yield tracker, sec.name, f.name, f.type in ("int", int)


NUMERIC = sorted(set(_numeric_keys()))


@pytest.mark.parametrize("tracker, section, key, is_int", NUMERIC)
def test_every_numeric_key_rejects_nan_inf_and_absurd_values(tmp_path, tracker, section, key, is_int):
    bad = ["99999999999999999", "-99999999999999999"] if is_int else ["nan", "inf", "-inf", "1e300", "-1e300"]
    for v in bad:
        p = tmp_path / "c.toml"
        p.write_text(f"[{section}]\n{key} = {v}\n")
        with pytest.raises(ConfigError) as e:
            load_config(tracker, p)
        assert f"{section}.{key}" in str(e.value) and "c.toml" in str(e.value)
        assert len(str(e.value)) < 200


def test_a_key_added_later_gets_the_rule_too(tmp_path):
    @dataclasses.dataclass(frozen=True)
    class NewSection:  # as another branch might add: no range written for it anywhere
        gain: float = 1.0
        steps: int = 3

    for data in ({"gain": math.nan}, {"gain": 1e300}, {"steps": 10 ** 17}):
        with pytest.raises(ConfigError, match="new"):
            config_mod._build(NewSection, data, "new.toml")
    assert config_mod._build(NewSection, {"gain": 2.5, "steps": 7}, "new.toml") == NewSection(2.5, 7)


def test_field_metadata_narrows_the_range():
    @dataclasses.dataclass(frozen=True)
    class S:
        frac: float = dataclasses.field(default=0.5, metadata={"range": (0.0, 1.0)})
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        config_mod._build(S, {"frac": 1.5}, "s.toml")


@pytest.mark.parametrize("tracker", ["pf", "smoother", "ukf", "fixedlag"])
def test_nan_config_is_one_line_error_before_tracking(tmp_path, capsys, tracker):
    src = tmp_path / "in.csv"
    src.write_text("t,x,y,theta\n" + "".join(f"{i / 3},{0.3 * i},0,0\n" for i in range(20)))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[motion]\njitter_sigma_m = nan\n")
    out = tmp_path / "o.csv"
    assert main(["smooth", str(src), "--out", str(out), "--tracker", tracker, "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "motion.jitter_sigma_m" in err[0] and not out.exists()


def test_config_with_a_bom_loads(tmp_path):
    p = tmp_path / "pf.toml"
    p.write_bytes(b"\xef\xbb\xbf[pf]\nparticles = 321\n")
    assert load_config("pf", p).pf.particles == 321


# --- 6: UTF-8 BOM -------------------------------------------------------------------------------

@pytest.mark.parametrize("header, rows", [
    ("name,t,x,y,theta", ["000020.jpg,0.3333333333333333,0,0,0", "000040.jpg,0.6666666666666666,1,0,0"]),
    ("name,x,y,theta", ["000020.jpg,0,0,0", "000040.jpg,1,0,0"]),
])
def test_bom_before_the_header(tmp_path, header, rows):
    p = tmp_path / "p.csv"
    p.write_bytes(b"\xef\xbb\xbf" + ("\n".join([header] + rows) + "\n").encode())
    m = read_predictions(p)
    assert m.names == ("000020.jpg", "000040.jpg")
    assert m.t_s.tolist() == pytest.approx([20 / 60, 40 / 60])


def test_bom_in_a_list(tiny_dataset):
    lst = tiny_dataset / "training_list.csv"
    lst.write_bytes(b"\xef\xbb\xbf" + lst.read_bytes())
    ds = load_dataset(tiny_dataset)
    assert ds.video(0).names[0] == "000020.jpg"


# --- 7: frame numbers ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["1L9223372036854775808.jpg", "1L9223372036854775807.jpg", "1L1000000000.jpg",
                                  "99999L000020.jpg"])
def test_frame_and_video_numbers_are_range_checked(tmp_path, tiny_dataset, name):
    lst = tiny_dataset / "training_list.csv"
    lines = lst.read_text().splitlines()
    lines[4] = name + lines[4][lines[4].index(","):]
    lst.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as e:
        load_dataset(tiny_dataset)
    assert "out of range" in str(e.value) and e.value.line == 5 and "training_list.csv" in str(e.value)
    p = tmp_path / "p.csv"
    p.write_text(f"name,x,y,theta\n000020.jpg,0,0,0\n{name},1,0,0\n")
    with pytest.raises(DataError, match="out of range") as e:
        read_predictions(p)
    assert e.value.line == 3


# --- 9: the smaller ones --------------------------------------------------------------------------

def _bad(tmp_path, text):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(DataError) as e:
        read_predictions(p)
    assert "bad.csv" in str(e.value)
    return e.value


@pytest.mark.parametrize("text, match, line", [
    ("t,x,y,theta\n1,0,0,0\n2,0,0," + "1" * 140000 + "\n", "field larger than field limit", 3),
    ("t,x,y,theta\n1,0,0,0\n1e300,0,0,0\n", "'t' is out of range", 3),
    ("t,x,y,theta\n1,1e300,0,0\n", "'x' is out of range", 2),
    ("t,x,y,theta,score\n1,0,0,0,1e300\n", "'score' is out of range", 2),
    ("t,x,y,u,v\n1,0,0,1e300,1e300\n", "'u' is out of range", 2),
    ("name,t,x,y,theta,rank\nframeA,0.25,0,0,0,0\nframeA,0.5,1,0,0,1\n", "rank 1 row has t=0.5", 3),
    ("name,t,x,y,theta\n000020.jpg,5.0,0,0,0\n", "means t=0.333333", 2),
    ("t,x,y,theta,cov_xx\n1,0,0,0,1\n", "without cov_xy, cov_yy", 1),
    ("t,x,y,theta,sigma_heading_rad\n1,0,0,0,1\n", "without cov_xx, cov_xy, cov_yy", 1),
    ("t,x,y,u,theta\n1,0,0,1,0\n", "one of u, v", 1),
])
def test_prediction_rules(tmp_path, text, match, line):
    e = _bad(tmp_path, text)
    assert match in str(e) and e.line == line
    assert len(str(e)) < 300  # no 308-digit numbers, no 140,000-character fields


def test_long_field_in_a_list(tiny_dataset):
    lst = tiny_dataset / "training_list.csv"
    lst.write_text(lst.read_text() + "1L000999.jpg," + "1" * 140000 + ",0,1,0\n")
    with pytest.raises(DataError, match="field larger") as e:
        load_dataset(tiny_dataset)
    assert e.value.line == 37


def test_huge_coordinates_are_rejected_quietly(tmp_path, tiny_dataset):
    lst = tiny_dataset / "training_list.csv"
    lines = lst.read_text().splitlines()
    lines[2] = "000060.jpg, 1e300, 1e300, 1, 0, 2"
    lst.write_text("\n".join(lines) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning leaks out
        with pytest.raises(DataError, match="out of range") as e:
            load_dataset(tiny_dataset)
        e2 = _bad(tmp_path, "t,x,y,u,v\n1,1e300,0,1,0\n")
    assert e.value.line == 3 and len(str(e.value)) < 300 and len(str(e2)) < 300


def test_config_without_effect_is_an_error(tmp_path, tiny_dataset, capsys):
    src = tmp_path / "in.csv"
    src.write_text("t,x,y,theta\n1,0,0,0\n2,1,0,0\n")
    for extra in ([], ["--config", str(tmp_path / "missing.toml")]):
        rc = main(["smooth", str(src), "--out", str(tmp_path / "o.csv"), "--tracker", "none",
                   "--config", str(tmp_path / "pf.toml"), *extra])
        assert rc == 2 and "has no effect with --tracker none" in capsys.readouterr().err
    assert main(["run", "1", "--data", str(tiny_dataset), "--tracker", "tc", "--config", str(tmp_path / "x.toml"),
                 "--out", str(tmp_path / "t.csv"), "--cache", str(tmp_path / "c")]) == 2
    assert "has no effect with --tracker tc" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(tiny_dataset), "--trackers", "none,tc", "--config-dir", str(tmp_path),
                 "--out-dir", str(tmp_path / "e"), "--cache", str(tmp_path / "c")]) == 2
    assert "--config-dir has no effect" in capsys.readouterr().err
    # a missing or broken file with a tracker that reads it: an error before the work
    (tmp_path / "broken.toml").write_text("[pf\n")
    for cfg, match in (("missing.toml", "does not exist"), ("broken.toml", "not valid TOML")):
        assert main(["smooth", str(src), "--out", str(tmp_path / "o.csv"), "--tracker", "pf",
                     "--config", str(tmp_path / cfg)]) == 2
        assert match in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "c").exists()


# --- 10, 11, 12, 14: what evaluate runs ---------------------------------------------------------

class _FakeLocalization:
    """A fold localization from the ground truth (no model): what evaluate_lovo consumes."""

    def __init__(self):
        self.calls = []

    def localize_all(self, lname, video, refs, searches):
        from carttrack.measurement import Measurements
        from carttrack.protocol import FoldLocalization
        self.calls.append((lname, video.video_id, tuple(searches)))
        n = len(video)
        m = Measurements(tuple(video.names), video.t_s.copy(), video.pos_m[:, None, :].copy(),
                         video.heading_rad[:, None].copy(), np.ones((n, 1)), np.ones((n, 1), bool),
                         np.tile(np.diag([0.1, 0.1, 0.05]), (n, 1, 1, 1)), None, f"fake:{lname}")
        return {how: FoldLocalization(m, 0.01) for how in searches}


@pytest.fixture
def record_contexts(monkeypatch):
    import carttrack.protocol as ex
    seen = []

    def fake_store_context(lname, refs, cache_dir, k, seed, calibrate=True, progress=False, geometry=None,
                           odometry=None):
        from carttrack.trackers import StoreContext
        seen.append((lname, calibrate))
        return StoreContext(np.concatenate([r.pos_m for r in refs]), np.concatenate([r.heading_rad for r in refs]),
                            [], None, seed)
    monkeypatch.setattr(ex, "store_context", fake_store_context)
    return seen


def test_tc_on_a_regressor_is_skipped_up_front_and_said(tiny_dataset, record_contexts):
    from carttrack.protocol import evaluate_lovo
    fake = _FakeLocalization()
    ev = evaluate_lovo(load_dataset(tiny_dataset), ["posenet", "cnn"], ["none", "tc", "ukf"], fold_localizer=fake,
                       videos=[1], verify=False)
    assert ev.methods == ["posenet", "posenet+ukf", "cnn", "cnn+tc", "cnn+ukf"]
    assert ev.skipped == ["posenet+tc: skipped, tc (the 4 m temporal constraint) searches a retrieval index; "
                          "posenet is a regressor"]
    assert ("posenet", 1, ("nn",)) in fake.calls and ("cnn", 1, ("nn", "tc")) in fake.calls
    # 12: one calibration policy, the same as run's, stated
    assert record_contexts == [("posenet", False), ("cnn", True)]
    assert any("trackers on posenet: the config's default measurement scales" in n for n in ev.notes)
    assert any("trackers on cnn: measurement scales calibrated" in n for n in ev.notes)


def test_run_refuses_tc_on_a_regressor_before_training(tmp_path, tiny_dataset, capsys):
    assert main(["run", "1", "--data", str(tiny_dataset), "--localizer", "svr-triplet", "--tracker", "tc",
                 "--out", str(tmp_path / "t.csv"), "--cache", str(tmp_path / "c")]) == 2
    assert "is a regressor" in capsys.readouterr().err and not (tmp_path / "c").exists()


def test_run_states_its_calibration_policy(tmp_path, tiny_dataset, capsys):
    from carttrack.methods import calibrates, calibration_note
    assert calibrates("cnn") and not calibrates("posenet") and not calibrates("svr-posenet")
    assert calibrates("posenet", True) and not calibrates("cnn", False)
    assert main(["run", "1", "--data", str(tiny_dataset), "--tracker", "ukf", "--out", str(tmp_path / "t.csv"),
                 "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    assert "calibration: " + calibration_note("cnn") in capsys.readouterr().out


def test_config_dir_fixedlag_reads_smoother_toml(tmp_path, tiny_dataset, record_contexts):
    from carttrack.protocol import evaluate_lovo, tracker_config_path
    (tmp_path / "smoother.toml").write_text("[fixedlag]\nlag_s = 1.5\n")
    assert tracker_config_path(tmp_path, "fixedlag") == tmp_path / "smoother.toml"
    assert tracker_config_path(tmp_path, "pf") is None and tracker_config_path(None, "pf") is None
    ev = evaluate_lovo(load_dataset(tiny_dataset), ["cnn"], ["fixedlag", "pf"], fold_localizer=_FakeLocalization(),
                       videos=[2], config_dir=tmp_path, verify=False)
    assert f"fixedlag: config {tmp_path / 'smoother.toml'}" in ev.notes
    assert f"pf: defaults (no pf.toml in {tmp_path})" in ev.notes
    (tmp_path / "smoother.toml").write_text("[fixedlag]\nlag_s = nan\n")
    fake = _FakeLocalization()
    with pytest.raises(ConfigError, match="fixedlag.lag_s"):
        evaluate_lovo(load_dataset(tiny_dataset), ["cnn"], ["fixedlag"], fold_localizer=fake, config_dir=tmp_path, verify=False)
    assert fake.calls == []  # before any fold


def test_unlabelled_test_video_is_one_line_error(tmp_path, tiny_dataset, capsys):
    assert main(["evaluate", "--data", str(tiny_dataset), "--videos", "1,3", "--trackers", "none",
                 "--out-dir", str(tmp_path / "e"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "video 3 is unlabelled" in err[0] and not (tmp_path / "c").exists()
    assert main(["evaluate", "--data", str(tiny_dataset), "--videos", "8", "--trackers", "none",
                 "--out-dir", str(tmp_path / "e"), "--cache", str(tmp_path / "c")]) == 2
    assert "no video 8" in capsys.readouterr().err


# --- 13: one PCA basis per dataset ---------------------------------------------------------------

def _six_dof_rows(names, pts, yaw):
    rows = []
    for n, (x, y, z), a in zip(names, pts, yaw):
        # camera looks along world (cos a, sin a, 0): optical axis +z rotated onto it
        from scipy.spatial.transform import Rotation
        r = Rotation.from_matrix(np.column_stack([[math.sin(a), -math.cos(a), 0], [0, 0, -1],
                                                  [math.cos(a), math.sin(a), 0]]))
        qx, qy, qz, qw = r.as_quat()
        rows.append(f"{n}, {x}, {y}, {z}, {qw}, {qx}, {qy}, {qz}")
    return rows


def test_two_6dof_lists_share_one_pca_basis(tmp_path):
    from conftest import write_image
    root = tmp_path / "ds"
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    # list A spreads along x, list B along y: alone, each list's PCA would pick its own first axis
    a_pts = np.column_stack([np.linspace(-10, 10, 12), rng.normal(0, 0.5, 12), np.full(12, 1.2)])
    b_pts = np.column_stack([rng.normal(0, 0.5, 12), np.linspace(-10, 10, 12), np.full(12, 1.2)])
    b_pts[0] = a_pts[3]  # the same world pose appears in both lists
    names_a = [f"1L{20 * (i + 1):06d}.jpg" for i in range(12)]
    names_b = [f"2L{20 * (i + 1):06d}.jpg" for i in range(12)]
    for i, n in enumerate(names_a + names_b):
        write_image(root / "images" / n, i)
    yaw = np.linspace(0, 2, 12)
    yaw_b = yaw.copy()
    yaw_b[0] = yaw[3]
    (root / "a_list.csv").write_text("\n".join(_six_dof_rows(names_a, a_pts, yaw)) + "\n")
    (root / "b_list.csv").write_text("\n".join(_six_dof_rows(names_b, b_pts, yaw_b)) + "\n")
    ds = load_dataset(root)
    va, vb = ds.video(1), ds.video(2)
    np.testing.assert_allclose(vb.pos_m[0], va.pos_m[3], atol=1e-9)
    assert abs(math.remainder(vb.heading_rad[0] - va.heading_rad[3], 2 * math.pi)) < 1e-9
    # distances within and across lists are the world's (one rigid frame for both)
    d_world = np.linalg.norm(a_pts[5, :2] - b_pts[7, :2])
    assert np.linalg.norm(va.pos_m[5] - vb.pos_m[7]) == pytest.approx(d_world, rel=1e-9)
    # a 3-DOF list beside them: not one frame, an error naming both
    (root / "c_list.csv").write_text("3L000020.jpg, 0, 0, 1, 0\n")
    write_image(root / "images" / "3L000020.jpg", 99)
    with pytest.raises(DataError, match="6-DOF list in a dataset with a 3-DOF list"):
        load_dataset(root)


# --- 15: ensure_psd, --k above top_k -------------------------------------------------------------

def test_ensure_psd_lifts_negative_eigenvalues_and_keeps_good_ones():
    from carttrack.trackers.common import ensure_psd
    bad = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 0.5]])  # eigenvalues -1, 0.5, 3
    out = ensure_psd(bad, eps=1e-6)
    w = np.linalg.eigvalsh(out)
    assert w.min() == pytest.approx(1e-6) and w.max() == pytest.approx(3.0)
    np.testing.assert_allclose(out, out.T)
    good = np.diag([0.2, 0.3, 0.01])
    np.testing.assert_array_equal(ensure_psd(good), good)  # nothing added to a good covariance
    batch = ensure_psd(np.stack([bad, good, 0.5 * (bad + bad.T) - 4 * np.eye(3)]))
    assert (np.linalg.eigvalsh(batch) >= 1e-9 * (1 - 1e-6)).all()
    assert np.linalg.eigvalsh(ensure_psd(np.zeros((3, 3)), 1e-12, rel=1e-9)).min() > 0


def test_k_above_top_k_is_not_silently_cut(tmp_path, tiny_dataset, capsys, caplog):
    assert main(["run", "1", "--data", str(tiny_dataset), "--tracker", "pf", "--k", "20",
                 "--out", str(tmp_path / "t.csv"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "--k 20 is more than measurement.top_k = 10" in err and not (tmp_path / "c").exists()
    cfg = tmp_path / "pf.toml"
    cfg.write_text("[measurement]\ntop_k = 20\n")
    assert main(["evaluate", "--data", str(tiny_dataset), "--trackers", "none,pf", "--k", "30",
                 "--config-dir", str(tmp_path), "--out-dir", str(tmp_path / "e"), "--cache", str(tmp_path / "c")]) == 2
    assert "--k 30 is more than measurement.top_k = 20" in capsys.readouterr().err
    # smooth: a file with more ranks than top_k is tracked on the first top_k, and says so
    src = tmp_path / "in.csv"
    src.write_text("t,x,y,theta,rank\n" + "".join(f"{i},{i},0,0,0\n{i},{i},5,0,1\n" for i in range(1, 6)))
    cfg.write_text("[measurement]\ntop_k = 1\n")
    assert main(["smooth", str(src), "--out", str(tmp_path / "o.csv"), "--tracker", "pf", "--config", str(cfg)]) == 0
    assert "uses the first 1" in caplog.text


# --- 16: Table I with d_o in radians, the paper's tables beside ours ------------------------------

def test_lowerbound_and_evaluate_show_the_papers_tables(tmp_path, tiny_dataset, capsys, record_contexts):
    from carttrack import paper
    from carttrack.protocol import evaluate_lovo
    from carttrack.reports import write_reports
    assert main(["lowerbound", "--data", str(tiny_dataset)]) == 0
    out = capsys.readouterr().out
    assert "d_o[rad]" in out and "paper mean pos" in out and paper.SPLIT_NOTE in out
    assert "17.31" in out  # the paper's alpha = 0.9 orientation error
    ev = evaluate_lovo(load_dataset(tiny_dataset), ["cnn"], ["none", "tc"], fold_localizer=_FakeLocalization(), verify=False)
    md = write_reports(ev, tmp_path / "r", "cnn+tc", plots=False)["markdown"].read_text()
    assert "Table I" in md and "Table II of the paper" in md and paper.SPLIT_NOTE in md
    assert "| 1-NN VGG16 | 0.72 | 7.32 | 0.28 | 3.11 | cnn | 0.000 |" in md  # ours beside the paper's row
    assert "| 0.5 | 0.16 | 4.99 | 0.14 | 3.44 |" in md
    assert "d_o [rad]" in md
