"""evaluation/pool_cached_folds.py on the tiny synthetic dataset: folds benchmarked by two
invocations with other options pool into one report; an uncached fold is refused, nothing
is trained."""
from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from carttrack.data import load_dataset
from carttrack.metrics import frame_errors
from carttrack.protocol import FoldLocalizer, lovo_folds

EVAL = Path(__file__).resolve().parents[1] / "evaluation"


def _load(name):
    sys.path.insert(0, str(EVAL))
    try:
        spec = importlib.util.spec_from_file_location(name, EVAL / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(EVAL))


A = {"finetune_from": None, "hidden": 16, "epochs": 2, "betas": [500]}  # frozen heads (quick)
B = {"finetune_from": None, "hidden": 16, "epochs": 3, "betas": [250]}


def test_two_option_groups_pool_into_one_report(tiny_dataset, tmp_path):
    cache = tmp_path / "c"
    bench, pool = _load("localizers_benchmark"), _load("pool_cached_folds")
    common = ["--data", str(tiny_dataset), "--localizers", "posenet", "--cache", str(cache)]
    for vid, opts in (("0", A), ("2", B)):
        bench.main(common + ["--videos", vid, "--out", str(tmp_path / f"b{vid}.md")]
                   + [f"--option={k}={json.dumps(v)}" for k, v in opts.items()])
    out = tmp_path / "pooled.md"
    groups = ["--group", "0", json.dumps(A), "--group", "2", json.dumps(B)]
    assert pool.main(common + groups + ["--no-feature-timing", "--out", str(out)]) == 0
    text = out.read_text()
    assert f"- options of test video(s) 0: `{json.dumps(A)}`" in text
    assert f"--group 0 '{json.dumps(A)}'" in text  # the command line can be pasted back
    # the pooled row = every frame of both folds, each fold from its own options' measurements
    ds = load_dataset(tiny_dataset)
    pe = []
    for vid, opts in ((0, A), (2, B)):
        (test, refs), = lovo_folds(ds, [vid])
        m = FoldLocalizer(cache, 10, 0, persist=True, **opts).localize_all("posenet", test, refs)["nn"]
        assert not m.fresh
        pe.append(frame_errors(m.measurements.best(), test)[0])
    row = re.search(r"\| posenet \| regression \| all \| (\d+) \| ([0-9.]+) \|", text)
    assert int(row.group(1)) == 24 and float(row.group(2)) == pytest.approx(np.concatenate(pe).mean(), abs=0.006)
    assert pe[0].mean() != pytest.approx(pe[1].mean(), abs=1e-6)


def test_an_uncached_fold_is_refused_and_nothing_is_trained(tiny_dataset, tmp_path, capsys):
    pool = _load("pool_cached_folds")
    cache = tmp_path / "c"
    args = ["--data", str(tiny_dataset), "--localizers", "posenet", "--cache", str(cache),
            "--group", "0", json.dumps(A), "--no-feature-timing", "--out", str(tmp_path / "p.md")]
    with pytest.raises(SystemExit):
        pool.main(args)
    err = capsys.readouterr().err
    assert "posenet, test video 0" in err and "not in the measurement cache" in err
    assert not (cache / "models").exists() and not (tmp_path / "p.md").exists()
    with pytest.raises(SystemExit):  # one test video in two groups
        pool.main(args[:-3] + ["--group", "0", json.dumps(B), "--no-feature-timing", "--out", str(tmp_path / "p.md")])
    assert "in more than one --group" in capsys.readouterr().err
