import csv
import json
import subprocess
import sys

import pytest

from carttrack.cli import main
from conftest import SHARED


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_run_labelled(tmp_path, tiny_dataset, capsys):
    out = tmp_path / "t.csv"
    rc = main(["run", "1", "--data", str(tiny_dataset), "--out", str(out), "--tracker", "none",
               "--cache", str(tmp_path / "c"), "--no-progress", "--plot", str(tmp_path / "t.png")])
    assert rc == 0
    rows = _rows(out)
    assert len(rows) == 12
    assert {"name", "t", "x", "y", "u", "v"} <= set(rows[0])
    ts = [float(r["t"]) for r in rows]
    assert ts == sorted(ts)
    text = capsys.readouterr().out
    assert "pos err mean=" in text and "median=" in text and "p95=" in text and "max=" in text
    assert "ori err mean=" in text
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_run_unlabelled(tmp_path, tiny_dataset, capsys):
    out = tmp_path / "t3.csv"
    assert main(["run", "3", "--data", str(tiny_dataset), "--out", str(out), "--tracker", "tc",
                 "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    assert len(_rows(out)) == 12
    assert "unlabelled" in capsys.readouterr().out


def test_data_env(tmp_path, tiny_dataset, monkeypatch):
    monkeypatch.setenv("CARTTRACK_DATA", str(tiny_dataset))
    out = tmp_path / "t.csv"
    assert main(["run", "2", "--out", str(out), "--tracker", "none", "--cache", str(tmp_path / "c"),
                 "--no-progress"]) == 0
    assert len(_rows(out)) == 12


def test_bad_data_one_line_error(tmp_path, tiny_dataset):
    lst = tiny_dataset / "training_list.csv"
    lines = lst.read_text().splitlines()
    lines[3] = "1L000080.jpg, 1, 2, 3"
    lst.write_text("\n".join(lines) + "\n")
    out = tmp_path / "t.csv"
    p = subprocess.run([sys.executable, "-m", "carttrack.cli", "run", "1", "--data", str(tiny_dataset),
                        "--out", str(out), "--cache", str(tmp_path / "c")], capture_output=True, text=True)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "training_list.csv:4" in err[0] and "malformed row" in err[0]
    assert not out.exists()


def test_unknown_video(tmp_path, tiny_dataset, capsys):
    assert main(["run", "9", "--data", str(tiny_dataset), "--out", str(tmp_path / "t.csv"),
                 "--cache", str(tmp_path / "c")]) == 2
    assert "no video 9" in capsys.readouterr().err


def test_evaluate_and_lowerbound(tmp_path, tiny_dataset, capsys):
    od = tmp_path / "eval"
    assert main(["evaluate", "--data", str(tiny_dataset), "--out-dir", str(od), "--trackers", "none,tc",
                 "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    md = (od / "evaluate.md").read_text()
    for v in ("| 0 |", "| 1 |", "| 2 |", "| all |"):
        assert v in md
    rows = _rows(od / "evaluate.csv")
    assert {r["method"] for r in rows} == {"cnn", "cnn+tc"}
    assert {r["video"] for r in rows} == {"0", "1", "2", "all"}
    assert (od / "fig5.png").is_file()
    assert main(["lowerbound", "--data", str(tiny_dataset)]) == 0
    assert "alpha" in capsys.readouterr().out


def test_evaluate_rejects_unknown_tracker(tmp_path, tiny_dataset, capsys):
    assert main(["evaluate", "--data", str(tiny_dataset), "--trackers", "none,magic",
                 "--cache", str(tmp_path / "c")]) == 2
    assert "unknown tracker magic" in capsys.readouterr().err


@pytest.mark.skipif(not (SHARED / "training_list.csv").is_file(),
                    reason=f"needs the real EgoCart data at {SHARED} (absent here)")
def test_real_video4_agrees_with_independent_scorer(tmp_path, capsys):
    # A real-data store of two videos: the first 800 frames of video 4 (the query) and all of video 6
    # (the reference), the real images linked and their label rows copied verbatim. Geometry off and
    # a fresh cache: the check is the scorer's agreement on real frames, in ~20 s on 2 cores from
    # nothing (the whole of video 4 against the four others took ~1 min, with geometry most of CI).
    ds = tmp_path / "egocart4"
    (ds / "images").mkdir(parents=True)
    rows = [r for r in (SHARED / "training_list.csv").read_text().splitlines() if r.strip()]
    v4 = sorted((r for r in rows if r.startswith("4L")), key=lambda r: int(r.split(",")[0][2:8]))[:800]
    keep = v4 + [r for r in rows if r.startswith("6L")]
    for r in keep:
        name = r.split(",")[0].strip()
        (ds / "images" / name).symlink_to(SHARED / "images" / name)
    (ds / "training_list.csv").write_text("\n".join(keep) + "\n")
    out = tmp_path / "t.csv"
    assert main(["run", "4", "--data", str(ds), "--out", str(out), "--tracker", "none",
                 "--no-progress", "--no-verify", "--no-odometry",
                 "--cache", str(tmp_path / "cache")]) == 0
    text = capsys.readouterr().out
    assert len(_rows(out)) == 800
    p = subprocess.run([sys.executable, str(SHARED.parent / "tools" / "score_trajectory.py"),
                        str(ds / "training_list.csv"), str(out), "--video", "4", "--json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    ref = json.loads(p.stdout)
    assert ref["pe_median"] < 5.0  # real retrieval (2.2 m against one reference video), not a degenerate run
    assert f"pos err mean={ref['pe_mean']:.3f} m" in text
    assert f"median={ref['pe_median']:.3f} m" in text
    assert f"max={ref['pe_max']:.3f} m" in text
    assert f"ori err mean={ref['oe_mean']:.2f} deg" in text


def test_smooth_own_output_and_external(tmp_path, tiny_dataset, capsys):
    out = tmp_path / "t.csv"
    assert main(["run", "1", "--data", str(tiny_dataset), "--out", str(out), "--tracker", "none",
                 "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    sm = tmp_path / "s.csv"
    for tracker in ("pf", "smoother", "ukf"):
        assert main(["smooth", str(out), "--out", str(sm), "--tracker", tracker, "--map-data", str(tiny_dataset)]) == 0
        rows = _rows(sm)
        assert [r["name"] for r in rows] == [r["name"] for r in _rows(out)]
        assert {"cov_xx", "cov_xy", "cov_yy", "sigma_heading_rad"} <= set(rows[0])
        assert all(float(r["cov_xx"]) > 0 and float(r["sigma_heading_rad"]) > 0 for r in rows)
    # its own output goes back in
    sm2 = tmp_path / "s2.csv"
    assert main(["smooth", str(sm), "--out", str(sm2), "--tracker", "smoother"]) == 0
    assert len(_rows(sm2)) == 12
    # an external prediction file: t only, theta, ranked candidates with scores
    ext = tmp_path / "ext.csv"
    lines = ["t,x,y,theta,score,rank"]
    for i in range(20):
        lines.append(f"{i / 3:.4f},{0.3 * i:.3f},0.0,0.0,0.9,0")
        lines.append(f"{i / 3:.4f},{0.3 * i:.3f},6.0,0.0,0.85,1")
    ext.write_text("\n".join(lines) + "\n")
    sm3 = tmp_path / "s3.csv"
    assert main(["smooth", str(ext), "--out", str(sm3), "--tracker", "pf"]) == 0
    rows = _rows(sm3)
    assert len(rows) == 20
    assert max(abs(float(r["y"])) for r in rows) < 1.0  # stays on the consistent rank-0 track


def test_smooth_bad_input_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,theta\n1,0,0,0\n0.5,0,0,0\n")
    out = tmp_path / "o.csv"
    p = subprocess.run([sys.executable, "-m", "carttrack.cli", "smooth", str(bad), "--out", str(out)],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "bad.csv:3" in p.stderr and "unsorted time" in p.stderr
    assert not out.exists()


def test_bad_config_rejected(tmp_path, tiny_dataset, capsys):
    cfg = tmp_path / "pf.toml"
    cfg.write_text("[pf]\nparticels = 10\n")
    out = tmp_path / "t.csv"
    assert main(["run", "1", "--data", str(tiny_dataset), "--out", str(out), "--tracker", "pf",
                 "--config", str(cfg), "--cache", str(tmp_path / "c"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "particels" in err and "pf.toml" in err
    assert not out.exists()
