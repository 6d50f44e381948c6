"""evaluation/regression_tracker_check.py on the tiny synthetic dataset: several folds in one
call, per-fold sums written as JSON, the pooled line = the frame-weighted mean of the folds."""
from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

from carttrack.data import load_dataset

SCRIPT = Path(__file__).resolve().parents[1] / "evaluation" / "regression_tracker_check.py"


def _script():
    spec = importlib.util.spec_from_file_location("regression_tracker_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _unequal_videos(root: Path) -> Path:
    """Video 2 keeps its first 8 labelled frames of 12, so a plain mean of the fold means differs
    from the frame-weighted one."""
    drop = set(load_dataset(root).video(2).names[8:])
    lab = root / "training_list.csv"
    rows = lab.read_text().splitlines()
    lab.write_text("\n".join(r for r in rows if r.split(",")[0].strip() not in drop) + "\n")
    assert len(load_dataset(root).video(2)) == 8
    return root


def test_folds_pool_frame_weighted_and_the_json_sums_match(tiny_dataset, tmp_path, capsys):
    tiny_dataset = _unequal_videos(tiny_dataset)
    out = tmp_path / "sums.json"
    args = ["--data", str(tiny_dataset), "--localizer", "posenet", "--videos", "0,2", "--cache", str(tmp_path / "c"),
            "--option", "finetune_from=null", "--option", "hidden=16", "--option", "epochs=2", "--option", "betas=[500]",
            "--covs", "mcd,full", "--trackers", "smoother", "--out", str(out)]
    assert _script().main(args) == 0
    text = capsys.readouterr().out
    blob = json.loads(out.read_text())
    assert blob["options"] == {"finetune_from": None, "hidden": 16, "epochs": 2, "betas": [500]}
    assert set(blob["sums"]) == {"raw", "mcd/smoother", "full/smoother"}
    for key, per in blob["sums"].items():
        assert set(per) == {"0", "2"} and per["0"][0] == 12 and per["2"][0] == 8
        # the printed per-fold mean is the fold's sum / frames ...
        if key == "raw":
            for vid, (n, spe, soe) in per.items():
                m = re.search(rf"fold {vid}: raw ([0-9.]+) m ([0-9.]+) deg", text)
                assert float(m.group(1)) == pytest.approx(spe / n, abs=0.006)
        # ... and the pooled one the frame-weighted mean of every fold
        n = sum(r[0] for r in per.values())
        pooled = sum(r[1] for r in per.values()) / n
        m = re.search(rf"{re.escape(key)}: ([0-9.]+) m [0-9.]+ deg \({n} frames\)", text)
        assert m and float(m.group(1)) == pytest.approx(pooled, abs=0.006)


def test_bad_arguments_are_refused(tiny_dataset, tmp_path):
    mod = _script()
    base = ["--data", str(tiny_dataset), "--cache", str(tmp_path / "c")]
    with pytest.raises(SystemExit):
        mod.main(base + ["--video", "0", "--videos", "0,2"])
    with pytest.raises(SystemExit):
        mod.main(base + ["--videos", "0,3"])  # 3 is the blind video
    with pytest.raises(SystemExit):
        mod.main(base + ["--videos", "0", "--covs", "mcd,bogus"])
