"""Store maps (issue 14): the .ctmap format, runs against a map, frame folders and video
files, TUM files, and the batch runner (in-process and on a small local Ray)."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from carttrack.cli import main
from carttrack.errors import DataError
from conftest import make_dataset


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A tiny dataset (labelled 0, 1, 2; blind 3), its map and one cache for the module."""
    root = tmp_path_factory.mktemp("store")
    ds = make_dataset(root / "ds")
    cache = root / "cache"
    smap = root / "store.ctmap"
    assert main(["map", "build", "--data", str(ds), "--out", str(smap), "--cache", str(cache), "--no-progress"]) == 0
    frames = root / "frames3"
    frames.mkdir()
    for p in sorted((ds / "images").glob("3L*.jpg")):
        (frames / p.name).symlink_to(p)
    return {"root": root, "ds": ds, "cache": cache, "map": smap, "frames": frames}


# --- format -----------------------------------------------------------------------------

def test_map_holds_every_component(store):
    from carttrack.storemap import REQUIRED, StoreMap
    m = StoreMap.load(store["map"])
    assert set(REQUIRED) <= set(m.components) and "odometry" in m.components
    assert [v.video_id for v in m.reference] == [0, 1, 2] and m.n_frames == 36
    assert m.k == 10 and m.verify
    assert len(m.calibration_pairs()) == 3
    p = m.provenance
    assert p["videos"] == [0, 1, 2] and p["index"] == "sq6" and p["reference_images_sha256"]
    assert m.manifest["version"] == 1 and m.manifest["format"] == "carttrack-storemap"
    assert m.camera().focal_px > 0


def _rewrite(src: Path, dst: Path, manifest_fn=None, drop=(), replace=None):
    with zipfile.ZipFile(src) as z:
        man = json.loads(z.read("manifest.json"))
        members = {n: z.read(n) for n in z.namelist() if n != "manifest.json"}
    if manifest_fn:
        manifest_fn(man)
    for n, data in (replace or {}).items():
        members[n] = data
    with zipfile.ZipFile(dst, "w") as z:
        z.writestr("manifest.json", json.dumps(man))
        for n, data in members.items():
            if n not in drop:
                z.writestr(n, data)
    return dst


@pytest.mark.parametrize("case, message", [
    ("missing", "store map does not exist"),
    ("text", "not a ZIP archive"),
    ("truncated", "not a ZIP archive"),
    ("foreign_zip", "no manifest.json"),
    ("foreign_format", "does not say format"),
    ("newer", "format version 99 is newer"),
    ("no_component", "component 'camera' is missing"),
    ("no_file", "file index.npz of component 'index' is missing"),
    ("flipped", "component 'calibration' fails its sha256"),
    ("unknown_required", "needs a newer carttrack"),
])
def test_damaged_or_foreign_map_one_line_error(store, tmp_path, case, message):
    from carttrack.storemap import StoreMap
    src = store["map"]
    bad = tmp_path / "bad.ctmap"
    if case == "text":
        bad.write_text("hello\n")
    elif case == "truncated":
        bad.write_bytes(src.read_bytes()[: src.stat().st_size // 3])
    elif case == "foreign_zip":
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("data.txt", "x")
    elif case == "foreign_format":
        _rewrite(src, bad, lambda m: m.update(format="something-else"))
    elif case == "newer":
        _rewrite(src, bad, lambda m: m.update(version=99))
    elif case == "no_component":
        _rewrite(src, bad, lambda m: m["components"].pop("camera"))
    elif case == "no_file":
        _rewrite(src, bad, drop=("index.npz",))
    elif case == "flipped":
        with zipfile.ZipFile(src) as z:
            data = bytearray(z.read("calibration.npz"))
        data[len(data) // 2] ^= 0xFF
        _rewrite(src, bad, replace={"calibration.npz": bytes(data)})
    elif case == "unknown_required":
        _rewrite(src, bad, lambda m: m["components"].__setitem__(
            "future", {"file": "future.npz", "sha256": "0" * 64, "bytes": 0, "required": True, "meta": {}}))
    with pytest.raises(DataError) as e:
        StoreMap.load(tmp_path / "nothing.ctmap" if case == "missing" else bad)
    assert message in str(e.value) and "\n" not in str(e.value)
    # the CLI: one line, exit status 2, no traceback
    p = subprocess.run([sys.executable, "-m", "carttrack.cli", "map", "info",
                        str(tmp_path / "nothing.ctmap" if case == "missing" else bad)], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len([ln for ln in p.stderr.splitlines() if ln.strip()]) == 1 and message in p.stderr


def test_unknown_optional_component_is_kept_and_ignored(store, tmp_path):
    """A later component is one more manifest entry."""
    import hashlib
    import io

    from carttrack.storemap import StoreMap, map_id_of
    buf = io.BytesIO()
    np.savez(buf, scale=np.array([1.5]))
    data = buf.getvalue()

    def add(m):
        m["components"]["future"] = {"file": "future.npz", "sha256": hashlib.sha256(data).hexdigest(),
                                     "bytes": len(data), "required": False, "meta": {"what": "vo"}}
        m["map_id"] = map_id_of(m["components"])
    out = _rewrite(store["map"], tmp_path / "plus.ctmap", add, replace={"future.npz": data})
    m = StoreMap.load(out)
    assert m.component("future").arrays["scale"][0] == 1.5
    assert len(m.calibration_pairs()) == 3


@pytest.mark.parametrize("spec", ["exact", "f16", "sq6", "sq8", "pq8", "pca16-sq6", "pca16-f16"])
def test_index_component_round_trip(spec):
    """Every index kind reads back with the same similarities (codes and quantizer)."""
    from carttrack.data import Video
    from carttrack.localizers.retrieval import build_index
    from carttrack.storemap import Component, index_from_component
    rng = np.random.default_rng(0)
    vids = [Video(i, [f"{i}L{j:06d}.jpg" for j in range(300)], np.arange(300), [], rng.normal(size=(300, 2)),
                  rng.normal(size=300)) for i in range(2)]
    feats = [rng.normal(size=(300, 32)).astype(np.float32) for _ in vids]
    feats = [f / np.linalg.norm(f, axis=1, keepdims=True) for f in feats]
    idx = build_index(vids, feats, spec)

    class Loc:  # what index_component reads of a localizer
        name = "cnn"
        source = "retrieval:test"

        class index_spec:
            pass

        class store:
            class extractor:
                name = "fake"
                params = {"v": 1}
    from carttrack.localizers.retrieval import IndexSpec
    Loc.index_spec = IndexSpec(spec)
    from carttrack.storemap import index_component
    comp = index_component(idx, Loc, 10)
    back = index_from_component(Component(comp.meta, {k: np.array(v) for k, v in comp.arrays.items()}), vids)
    q = feats[0][:20]
    np.testing.assert_array_equal(idx.similarity(q), back.similarity(q))


# --- runs against the map: the same trajectory as on the dataset -----------------------

@pytest.mark.parametrize("tracker", ["smoother", "pf", "tc"])
def test_map_run_equals_dataset_run(store, tmp_path, tracker):
    from carttrack.data import load_dataset
    from carttrack.frames import load_frames
    from carttrack.run import run_video
    from carttrack.maprun import MapRunner
    from carttrack.storemap import StoreMap
    ds = load_dataset(store["ds"])
    a = run_video(ds, 3, "cnn", tracker, 10, store["cache"])
    runner = MapRunner(StoreMap.load(store["map"]), store["cache"])
    b = runner.run(load_frames(store["frames"]), tracker)
    assert a.trajectory.names == b.trajectory.names
    np.testing.assert_array_equal(a.trajectory.t_s, b.trajectory.t_s)
    np.testing.assert_array_equal(a.trajectory.pos_m, b.trajectory.pos_m)
    np.testing.assert_array_equal(a.trajectory.heading_rad, b.trajectory.heading_rad)


def test_map_run_without_odometry_equals_dataset_run_without(store):
    """--no-odometry against a map drops the pairs' odometry too: the dataset's --no-odometry run,
    while with odometry on the map estimates the same query odometry as the dataset run."""
    from carttrack.data import load_dataset
    from carttrack.frames import load_frames
    from carttrack.run import run_video
    from carttrack.maprun import MapRunner
    from carttrack.storemap import StoreMap
    ds = load_dataset(store["ds"])
    a = run_video(ds, 3, "cnn", "smoother", 10, store["cache"], odometry=False)
    runner = MapRunner(StoreMap.load(store["map"]), store["cache"], odometry=False)
    assert runner.odometry is None and all(m.odometry is None for m, _ in runner.pairs)
    b = runner.run(load_frames(store["frames"]), "smoother")
    assert b.measurements.odometry is None
    np.testing.assert_array_equal(a.trajectory.pos_m, b.trajectory.pos_m)
    np.testing.assert_array_equal(a.trajectory.heading_rad, b.trajectory.heading_rad)
    on = MapRunner(StoreMap.load(store["map"]), store["cache"]).run(load_frames(store["frames"]), "smoother")
    ref = run_video(ds, 3, "cnn", "smoother", 10, store["cache"])  # odometry on (the default)
    assert on.measurements.odometry is not None and ref.measurements.odometry is not None
    np.testing.assert_array_equal(on.measurements.odometry.dtheta_rad, ref.measurements.odometry.dtheta_rad)
    np.testing.assert_array_equal(on.measurements.odometry.dir_rad, ref.measurements.odometry.dir_rad)


def test_cli_run_map_frames_same_file_as_dataset_run(store, tmp_path, capsys):
    common = ["--cache", str(store["cache"]), "--no-progress"]
    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    assert main(["run", "3", "--data", str(store["ds"]), "--out", str(a)] + common) == 0
    assert main(["run", "--map", str(store["map"]), "--frames", str(store["frames"]), "--out", str(b),
                 "--plot", str(tmp_path / "b.png")] + common) == 0
    assert main(["run", "3", "--data", str(store["ds"]), "--map", str(store["map"]), "--out", str(c)] + common) == 0
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()
    assert (tmp_path / "b.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "off the map" in out and "(from the map)" in out


def test_run_map_option_errors(store, tmp_path):
    common = ["--cache", str(store["cache"]), "--no-progress", "--out", str(tmp_path / "x.csv")]
    cases = [
        (["run", "--frames", str(store["frames"])], "--frames needs --map"),
        (["run", "--map", str(store["map"])], "give --frames PATH"),
        (["run", "--map", str(store["map"]), "--frames", str(store["frames"]), "--k", "5"], "built with k=10"),
        (["run", "--map", str(store["map"]), "--frames", str(store["frames"]), "--no-verify"],
         "built with verification on"),
        (["run", "1", "--data", str(store["ds"]), "--map", str(store["map"])], "one of the store map's reference"),
        (["run", "3", "--data", str(store["ds"]), "--every", "2"], "--every applies to --frames only"),
    ]
    for argv, msg in cases:
        p = subprocess.run([sys.executable, "-m", "carttrack.cli"] + argv + common, capture_output=True, text=True)
        assert p.returncode == 2, (argv, p.stderr)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and msg in lines[0], (argv, p.stderr)


# --- frames -----------------------------------------------------------------------------

def _images(folder: Path, names):
    import cv2
    folder.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(names):
        cv2.imwrite(str(folder / n), np.full((144, 256, 3), 10 * i % 255, np.uint8))


def test_frames_folder_times_csv_and_every(tmp_path):
    from carttrack.frames import load_frames
    _images(tmp_path / "f", ["a.jpg", "b.jpg", "c.jpg", "d.png"])
    (tmp_path / "f" / "times.csv").write_text("name,t\nb.jpg,0.5\na.jpg,1.0\nd.png,1.25\nc.jpg,2\n")
    v = load_frames(tmp_path / "f")
    assert v.names == ["b.jpg", "a.jpg", "d.png", "c.jpg"]
    np.testing.assert_array_equal(v.t_s, [0.5, 1.0, 1.25, 2.0])
    v2 = load_frames(tmp_path / "f", every=2)
    assert v2.names == ["b.jpg", "d.png"] and list(v2.t_s) == [0.5, 1.25]


def test_frames_folder_egocart_names(tmp_path):
    from carttrack.frames import load_frames
    _images(tmp_path / "f", ["5L000120.jpg", "5L000060.jpg"])
    (tmp_path / "f" / "notes.txt").write_text("other files are ignored")
    v = load_frames(tmp_path / "f")
    assert v.names == ["5L000060.jpg", "5L000120.jpg"] and list(v.t_s) == [1.0, 2.0]


@pytest.mark.parametrize("names, times, message", [
    ([], None, "no frames in the folder"),
    (["img_1.jpg"], None, "bad frame name 'img_1.jpg'"),
    (["3L000060.jpg", "3R000060.jpg"], None, "share frame number 60"),
    (["a.jpg", "b.jpg"], "name,t\na.jpg,1\n", "frame b.jpg of the folder has no time"),
    (["a.jpg", "b.jpg"], "name,t\na.jpg,1\nb.jpg,1\n", "does not increase"),
    (["a.jpg"], "name,time\na.jpg,1\n", "header must be name,t"),
    (["a.jpg"], "name,t\nz.jpg,1\n", "is not an image in"),
    (["a.jpg"], "name,t\na.jpg,nan\n", "must be finite"),
    (["a.jpg"], "name,t\na.jpg,abc\n", "t is not a number"),
    (["a.jpg"], "name,t\na.jpg,1,2\n", "row has 3 fields"),
])
def test_frames_folder_errors(tmp_path, names, times, message):
    from carttrack.frames import load_frames
    f = tmp_path / "f"
    _images(f, names)
    if times is not None:
        (f / "times.csv").write_text(times)
    with pytest.raises(DataError) as e:
        load_frames(f)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_frames_empty_image_and_missing_path(tmp_path):
    from carttrack.frames import load_frames
    _images(tmp_path / "f", ["3L000060.jpg"])
    (tmp_path / "f" / "3L000080.jpg").write_bytes(b"")
    with pytest.raises(DataError, match="3L000080.jpg: frame is an empty file"):
        load_frames(tmp_path / "f")
    with pytest.raises(DataError, match="does not exist"):
        load_frames(tmp_path / "nope")
    (tmp_path / "junk.mp4").write_bytes(b"not a video at all")
    with pytest.raises(DataError, match="not a video OpenCV can open"):
        load_frames(tmp_path / "junk.mp4", cache_dir=tmp_path / "c")


def test_frames_video_file(tmp_path):
    """A video file: every N-th frame, times from the stream, decoded frames cached."""
    import cv2

    from carttrack.frames import load_frames
    path = tmp_path / "cart.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 180))
    assert w.isOpened()
    for i in range(9):
        w.write(np.full((180, 320, 3), 20 * i, np.uint8))
    w.release()
    v = load_frames(path, every=3, cache_dir=tmp_path / "c")
    assert v.names == ["f00000000.png", "f00000003.png", "f00000006.png"]
    np.testing.assert_allclose(v.t_s, [0.0, 0.3, 0.6], atol=1e-6)
    img = cv2.imread(str(v.image_paths[1]))
    assert img.shape == (144, 256, 3)
    again = load_frames(path, every=3, cache_dir=tmp_path / "c")  # from the frame cache
    assert again.names == v.names and list(again.t_s) == list(v.t_s)


# --- TUM ----------------------------------------------------------------------------------

def _traj(n=20, seed=0):
    from carttrack.measurement import Trajectory
    rng = np.random.default_rng(seed)
    return Trajectory(tuple(f"{i}" for i in range(n)), np.cumsum(rng.random(n)) + 1e9 * (seed == 1),
                      rng.normal(scale=20, size=(n, 2)), rng.uniform(-math.pi, math.pi, n))


@pytest.mark.parametrize("seed", [0, 1])
def test_tum_round_trip(tmp_path, seed):
    from carttrack.io import read_tum, write_tum
    tr = _traj(seed=seed)
    write_tum(tmp_path / "t.tum", tr)
    back = read_tum(tmp_path / "t.tum")
    np.testing.assert_array_equal(back.t_s, tr.t_s)
    np.testing.assert_array_equal(back.pos_m, tr.pos_m)
    np.testing.assert_allclose(np.cos(back.heading_rad - tr.heading_rad), 1.0, atol=1e-12)
    lines = (tmp_path / "t.tum").read_text().splitlines()
    assert lines[0].startswith("#")
    f = [float(x) for x in lines[1].split()]
    assert len(f) == 8 and f[3] == 0.0 and f[4] == 0.0 and f[5] == 0.0
    assert abs(math.hypot(f[6], f[7]) - 1.0) < 1e-12


@pytest.mark.parametrize("text, message", [
    ("1 0 0 0 0 0 0\n", "has 7 fields"),
    ("1,0,0,0,0,0,0,1\n", "comma-separated"),
    ("1 0 0 0 0 0 0 2\n", "unit quaternion"),
    ("1 0 0 0 0.7071068 0 0 0.7071068\n", "not a floor pose"),
    ("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "unsorted timestamp"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "duplicate timestamp"),
    ("1 x 0 0 0 0 0 1\n", "not a number: 'x'"),
    ("1 nan 0 0 0 0 0 1\n", "NaN or infinite"),
    ("1 1e7 0 0 0 0 0 1\n", "position out of range"),
    ("# only a comment\n", "no poses"),
])
def test_tum_reader_is_strict(tmp_path, text, message):
    from carttrack.io import read_tum
    p = tmp_path / "t.tum"
    p.write_text(text)
    with pytest.raises(DataError) as e:
        read_tum(p)
    assert message in str(e.value) and str(p) in str(e.value)


def test_tum_heading_of_a_yaw_quaternion(tmp_path):
    from carttrack.io import read_tum
    p = tmp_path / "t.txt"
    h = 2.5
    p.write_text(f"# comment\n\n10.0 1 2 0.3 0 0 {math.sin(h / 2)} {math.cos(h / 2)}\n")
    tr = read_tum(p)
    assert tr.names == ("10.0",) and tr.t_s[0] == 10.0 and tuple(tr.pos_m[0]) == (1.0, 2.0)
    assert abs(tr.heading_rad[0] - h) < 1e-12


def test_smooth_reads_and_writes_tum(tmp_path, capsys):
    from carttrack.io import read_trajectory, read_tum, write_tum
    from carttrack.measurement import Trajectory
    n = 60
    t = np.arange(n) / 3.0
    tr = Trajectory(tuple(map(str, range(n))), t, np.stack([0.5 * t, np.zeros(n)], 1), np.zeros(n))
    write_tum(tmp_path / "in.tum", tr)
    assert main(["smooth", str(tmp_path / "in.tum"), "--out", str(tmp_path / "o.csv"), "--tracker", "none"]) == 0
    back = read_trajectory(tmp_path / "o.csv")
    np.testing.assert_array_equal(back.t_s, t)
    (tmp_path / "in.dat").write_text((tmp_path / "in.tum").read_text())
    assert main(["smooth", str(tmp_path / "in.dat"), "--format", "tum", "--out", str(tmp_path / "o.tum"),
                 "--tracker", "smoother"]) == 0
    sm = read_tum(tmp_path / "o.tum")
    assert len(sm) == n and np.abs(sm.pos_m - tr.pos_m).max() < 1.0
    assert "(TUM)" in capsys.readouterr().out


def test_run_format_tum(store, tmp_path):
    from carttrack.io import read_trajectory, read_tum
    common = ["--cache", str(store["cache"]), "--no-progress", "--tracker", "none"]
    assert main(["run", "3", "--data", str(store["ds"]), "--out", str(tmp_path / "a.csv")] + common) == 0
    assert main(["run", "3", "--data", str(store["ds"]), "--format", "tum", "--out", str(tmp_path / "a.tum")]
                + common) == 0
    a, b = read_trajectory(tmp_path / "a.csv"), read_tum(tmp_path / "a.tum")
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_allclose(a.pos_m, b.pos_m, atol=1e-6)


# --- batch --------------------------------------------------------------------------------

def _manifest(store, tmp_path, rows):
    m = tmp_path / "manifest.csv"
    m.write_text("id,frames,truth\n" + "".join(f"{a},{b},{c}\n" for a, b, c in rows))
    return m


def _truth_csv(store, tmp_path, video=1):
    from carttrack.data import load_dataset
    from carttrack.io import write_trajectory
    from carttrack.measurement import Trajectory
    v = load_dataset(store["ds"]).video(video)
    p = tmp_path / f"truth{video}.csv"
    write_trajectory(p, Trajectory(tuple(v.names), v.t_s, v.pos_m, v.heading_rad))
    return p


def test_batch_in_process_resume_and_failures(store, tmp_path, monkeypatch, capsys):
    import carttrack.batch as B
    monkeypatch.setattr(B, "ray_available", lambda: False)
    truth = _truth_csv(store, tmp_path, 1)  # video 1's poses: a valid labels file, but not of video 3's frames
    m = _manifest(store, tmp_path, [("v3", store["frames"], ""), ("gone", tmp_path / "nope", ""),
                                    ("v3b", store["frames"], "")])
    out = tmp_path / "out"
    argv = ["batch", str(m), "--map", str(store["map"]), "--out-dir", str(out), "--cache", str(store["cache"]),
            "--no-progress"]
    assert main(argv) == 1  # one video failed
    text = capsys.readouterr().out
    assert "ray is not installed: running the 2 video(s) one after another in this process" in text
    rows = {r["id"]: r for r in _rows(out / "summary.csv")}
    assert rows["v3"]["status"] == "ok" and rows["v3b"]["status"] == "ok" and rows["gone"]["status"] == "failed"
    assert "does not exist" in rows["gone"]["error"] and rows["v3"]["n_frames"] == "12"
    assert 0.0 <= float(rows["v3"]["off_map_share"]) <= 1.0 and rows["v3"]["fast_step_share"] != ""
    a = tmp_path / "a.csv"
    assert main(["run", "3", "--data", str(store["ds"]), "--out", str(a), "--cache", str(store["cache"]),
                 "--no-progress"]) == 0
    assert (out / "v3.csv").read_bytes() == a.read_bytes()
    assert main(argv) == 1
    rows = {r["id"]: r for r in _rows(out / "summary.csv")}
    assert rows["v3"]["status"] == "skipped" and rows["v3b"]["status"] == "skipped"
    # another tracker: not the same run, so not skipped; its output differs in format
    assert main(argv + ["--tracker", "none", "--format", "tum"]) == 1
    rows = {r["id"]: r for r in _rows(out / "summary.csv")}
    assert rows["v3"]["status"] == "ok" and (out / "v3.tum").is_file()
    # a damaged output is rerun
    (out / "v3.csv").write_text("name,t\n")
    assert main(argv) == 1
    rows = {r["id"]: r for r in _rows(out / "summary.csv")}
    assert rows["v3"]["status"] == "ok" and rows["v3b"]["status"] == "skipped"
    assert (out / "v3.csv").read_bytes() == a.read_bytes()
    # the tracker's own covariance: another run (not skipped), equal to run's with the same flag
    assert main(argv + ["--no-calibrate-covariance"]) == 1
    rows = {r["id"]: r for r in _rows(out / "summary.csv")}
    assert rows["v3"]["status"] == "ok" and rows["v3b"]["status"] == "ok"
    raw = tmp_path / "raw.csv"
    assert main(["run", "3", "--data", str(store["ds"]), "--out", str(raw), "--cache", str(store["cache"]),
                 "--no-progress", "--no-calibrate-covariance"]) == 0
    assert (out / "v3.csv").read_bytes() == raw.read_bytes()  # (this tiny map has too few frames to fit one)
    # labels: errors in the summary
    m2 = _manifest(store, tmp_path, [("v3", store["frames"], truth)])
    assert main(["batch", str(m2), "--map", str(store["map"]), "--out-dir", str(tmp_path / "o2"), "--cache",
                 str(store["cache"]), "--no-progress"]) == 1  # video 1's names are not video 3's frames
    r = _rows(tmp_path / "o2" / "summary.csv")[0]
    assert r["status"] == "failed" and "no true pose for frame 3L" in r["error"]


def test_batch_errors_in_truth_are_reported(store, tmp_path):
    """Labels given: the summary has the errors."""
    # video 1 is a reference video of the map: use a copy renamed as video 7 (same images, new names)
    frames7 = tmp_path / "frames7"
    frames7.mkdir()
    from carttrack.data import load_dataset
    from carttrack.io import write_trajectory
    from carttrack.measurement import Trajectory
    v = load_dataset(store["ds"]).video(1)
    names = [n.replace("1L", "7L") for n in v.names]
    for p, n in zip(v.image_paths, names):
        (frames7 / n).symlink_to(p)
    truth = tmp_path / "truth7.csv"
    write_trajectory(truth, Trajectory(tuple(names), v.t_s, v.pos_m, v.heading_rad))
    m = _manifest(store, tmp_path, [("v7", frames7, truth)])
    from carttrack.batch import Settings, read_manifest, run_batch
    res = run_batch(read_manifest(m), store["map"], tmp_path / "out", Settings(), store["cache"], in_process=True)
    r = res.rows[0]
    assert r["status"] == "ok"
    from carttrack.io import read_trajectory
    est = read_trajectory(tmp_path / "out" / "v7.csv")
    pe = np.hypot(*(est.pos_m - v.pos_m).T)
    assert abs(r["pos_err_mean_m"] - pe.mean()) < 1e-5 and abs(r["pos_err_median_m"] - np.median(pe)) < 1e-5
    assert 0.0 <= r["ori_err_mean_deg"] <= 180.0
    row = _rows(tmp_path / "out" / "summary.csv")[0]
    assert abs(float(row["pos_err_median_m"]) - np.median(pe)) < 1e-4 and row["status"] == "ok"


@pytest.mark.parametrize("text, message", [
    ("", "empty manifest"),
    ("id,path\na,b\n", "header must name id and frames"),
    ("id,frames\n", "no videos after its header"),
    ("id,frames\na/b,x\n", "id 'a/b' must be"),
    ("id,frames\na,x\na,y\n", "given twice (first on line 2)"),
    ("id,frames\na,x,y\n", "row has 3 fields"),
    ("id,frames\na,\n", "frames is empty"),
])
def test_manifest_errors(tmp_path, text, message):
    from carttrack.batch import read_manifest
    p = tmp_path / "m.csv"
    p.write_text(text)
    with pytest.raises(DataError) as e:
        read_manifest(p)
    assert message in str(e.value) and "m.csv" in str(e.value)


def test_batch_without_ray_refuses_workers(store, tmp_path, monkeypatch):
    import carttrack.batch as B
    from carttrack.errors import CarttrackError
    monkeypatch.setattr(B, "ray_available", lambda: False)
    m = _manifest(store, tmp_path, [("v3", store["frames"], "")])
    with pytest.raises(CarttrackError, match="need Ray"):
        B.run_batch(B.read_manifest(m), store["map"], tmp_path / "o", B.Settings(), store["cache"], workers=2)


def test_batch_on_local_ray(store, tmp_path):
    """A small batch on a local Ray (one CPU): same output as the in-process run, then skipped."""
    pytest.importorskip("ray")
    from carttrack.batch import Settings, read_manifest, run_batch
    m = _manifest(store, tmp_path, [("v3", store["frames"], ""), ("bad", tmp_path / "x.mp4", "")])
    (tmp_path / "x.mp4").write_bytes(b"garbage")
    items = read_manifest(m)
    res = run_batch(items, store["map"], tmp_path / "ray", Settings(), store["cache"], workers=1, threads=1)
    assert res.mode == "local ray" and res.workers == 1
    st = {r["id"]: r["status"] for r in res.rows}
    assert st == {"v3": "ok", "bad": "failed"}
    assert "not a video OpenCV can open" in [r for r in res.rows if r["id"] == "bad"][0]["error"]
    ref = run_batch(items[:1], store["map"], tmp_path / "inproc", Settings(), store["cache"], in_process=True)
    assert ref.rows[0]["status"] == "ok"
    assert (tmp_path / "ray" / "v3.csv").read_bytes() == (tmp_path / "inproc" / "v3.csv").read_bytes()
    again = run_batch(items, store["map"], tmp_path / "ray", Settings(), store["cache"], workers=1, threads=1)
    assert {r["id"]: r["status"] for r in again.rows} == {"v3": "skipped", "bad": "failed"}


def test_batch_damaged_map_one_line_error_before_work(store, tmp_path):
    bad = tmp_path / "bad.ctmap"
    with zipfile.ZipFile(store["map"]) as z:
        data = bytearray(z.read("index.npz"))
    data[100] ^= 0xFF
    _rewrite(store["map"], bad, replace={"index.npz": bytes(data)})
    m = _manifest(store, tmp_path, [("v3", store["frames"], "")])
    p = subprocess.run([sys.executable, "-m", "carttrack.cli", "batch", str(m), "--map", str(bad), "--out-dir",
                        str(tmp_path / "o"), "--in-process", "--cache", str(store["cache"]), "--no-progress"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "component 'index' fails its sha256" in lines[0]
    assert not (tmp_path / "o" / "v3.csv").exists()


def test_cli_run_map_on_a_video_file(store, tmp_path, capsys):
    """New footage as a video file: decoded (every 2nd frame), times from the stream, tracked, TUM out."""
    import cv2

    from carttrack.io import read_tum
    path = tmp_path / "cart.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 3.0, (256, 144))
    for p in sorted((store["ds"] / "images").glob("3L*.jpg")):
        w.write(cv2.imread(str(p)))
    w.release()
    out = tmp_path / "v.tum"
    assert main(["run", "--map", str(store["map"]), "--frames", str(path), "--every", "2", "--format", "tum",
                 "--out", str(out), "--cache", str(store["cache"]), "--no-progress"]) == 0
    tr = read_tum(out)
    assert len(tr) == 6
    np.testing.assert_allclose(tr.t_s, np.arange(6) * 2 / 3.0, atol=1e-3)
    assert "every 2 frame(s), times from the stream" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--videos", "1,3"], "video 3 is unlabelled"),
    (["--videos", "1,1"], "names a video twice"),
    (["--videos", "1,9"], "no video 9 in this dataset"),
    (["--videos", "1,x"], "--videos must be comma-separated numbers"),
])
def test_map_build_errors(store, tmp_path, extra, message):
    out = tmp_path / "m.ctmap"
    p = subprocess.run([sys.executable, "-m", "carttrack.cli", "map", "build", "--data", str(store["ds"]), "--out",
                        str(out), "--cache", str(store["cache"]), "--no-progress"] + extra,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], p.stderr
    assert not out.exists()


def test_map_visual_odometry_equals_the_dataset_references(tmp_path):
    """The map's odometry component gives a query the visual odometry a run on the dataset
    would (small synthetic store: rendered frames, so consecutive frames match)."""
    from carttrack.data import load_dataset
    from carttrack.geometry.odometry import VisualOdometry
    from carttrack.storemap import StoreMap, build_store_map, visual_odometry_from_map
    from carttrack.synthetic import SyntheticConfig, ensure_synthetic_store
    root = ensure_synthetic_store(tmp_path, SyntheticConfig(size="small"), progress=False)
    ds = load_dataset(root)
    # a camera calibrated on 40 frame pairs instead of 300 and sigmas on 200 steps (5 reference
    # sets to calibrate): the map must carry this non-default config to its odometry
    cfg = tmp_path / "odometry.toml"
    cfg.write_text("[odometry]\ncalibration_steps = 200\n[camera]\ncalibration_pairs = 40\n")
    build_store_map(ds, tmp_path / "m.ctmap", cache_dir=tmp_path, verify=False, odometry_config=cfg)
    m = StoreMap.load(tmp_path / "m.ctmap")
    refs = [ds.video(v) for v in ds.labelled_ids]
    query = ds.video(ds.blind_ids[0])
    assert m.component("odometry").meta["config"]["camera"]["calibration_pairs"] == 40
    a = VisualOdometry.from_file(cfg, tmp_path).estimate(query, refs)
    b = visual_odometry_from_map(m, tmp_path).estimate(query, m.reference)
    assert np.isfinite(a.dtheta_rad).sum() > len(query) // 2
    for f in ("dtheta_rad", "sigma_theta_rad", "dir_rad", "sigma_dir_rad"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_calibration_pairs_with_odometry_round_trip():
    from carttrack.data import Video
    from carttrack.measurement import Measurements
    from carttrack.odometry import Odometry
    from carttrack.storemap import Component, pairs_component, pairs_from_component
    n = 5
    v = Video(2, [f"2L{i:06d}.jpg" for i in range(n)], np.arange(n), [], np.zeros((n, 2)), np.zeros(n))
    od = Odometry.empty(n, "vo")
    od = Odometry(np.r_[np.nan, 0.1, 0.2, np.nan, 0.3], np.r_[np.nan, 0.01, 0.01, np.nan, 0.02],
                  od.dpos_m, od.sigma_xy_m, np.r_[np.nan, 0.0, 0.1, np.nan, np.nan],
                  np.r_[np.nan, 0.05, 0.05, np.nan, np.nan], "vo")
    m = Measurements(tuple(v.names), np.arange(n) / 3.0, np.zeros((n, 2, 2)), np.zeros((n, 2)), np.ones((n, 2)),
                     np.ones((n, 2), bool), None, np.zeros((n, 2), int), "retrieval:x", None, od)
    comp = pairs_component([(m, v)], verify=False)
    (back, bv), = pairs_from_component(Component(comp.meta, comp.arrays), [v])
    np.testing.assert_array_equal(back.odometry.dtheta_rad, od.dtheta_rad)
    np.testing.assert_array_equal(back.odometry.sigma_dir_rad, od.sigma_dir_rad)
    assert back.odometry.source == "vo" and bv is v
    assert not back.odometry.xy_sigma_holds_jitter


def test_calibration_pairs_keep_whether_the_odometry_sigma_holds_the_label_jitter():
    """The flag travels with the map; a map written before it was stored falls back to
    the rule then in force (only visual odometry's sigma was calibrated on labels)."""
    from carttrack.data import Video
    from carttrack.measurement import Measurements
    from carttrack.odometry import Odometry
    from carttrack.storemap import Component, pairs_component, pairs_from_component
    n = 3
    v = Video(2, [f"2L{i:06d}.jpg" for i in range(n)], np.arange(n), [], np.zeros((n, 2)), np.zeros(n))
    nan = np.full(n, np.nan)
    dpos = np.array([[np.nan, np.nan], [0.2, 0.0], [0.1, 0.0]])
    for source, held in (("visual", True), ("vo", True), ("visual", False), ("vo", False)):
        od = Odometry(nan, nan, dpos, np.r_[np.nan, 0.02, 0.02], nan, nan, source, xy_sigma_holds_jitter=held)
        m = Measurements(tuple(v.names), np.arange(n) / 3.0, np.zeros((n, 2, 2)), np.zeros((n, 2)),
                         np.ones((n, 2)), np.ones((n, 2), bool), None, np.zeros((n, 2), int), "retrieval:x", None, od)
        comp = pairs_component([(m, v)], verify=False)
        (back, _), = pairs_from_component(Component(comp.meta, comp.arrays), [v])
        assert back.odometry.xy_sigma_holds_jitter is held
        old = {**comp.meta, "pairs": [{k: x for k, x in comp.meta["pairs"][0].items()
                                        if k != "odometry_xy_sigma_holds_jitter"}]}
        (back, _), = pairs_from_component(Component(old, comp.arrays), [v])
        assert back.odometry.xy_sigma_holds_jitter is (source == "visual")


def test_batch_passes_the_covariance_setting_to_the_runner(monkeypatch):
    """--no-calibrate-covariance reaches the MapRunner of every worker and keys the record."""
    import carttrack.batch as B
    import carttrack.maprun as MR
    import carttrack.storemap as SM
    seen = {}

    class FakeRunner:
        def __init__(self, smap, cache_dir, seed, threads=None, calibrate_covariance=True):
            seen["calibrate_covariance"] = calibrate_covariance

        def warm_up(self, tracker, config_path):
            pass

    monkeypatch.setattr(MR, "MapRunner", FakeRunner)
    monkeypatch.setattr(SM.StoreMap, "load", staticmethod(lambda path: object()))
    B.BatchWorker("m.ctmap", "out", B.Settings(calibrate_covariance=False))
    assert seen == {"calibrate_covariance": False}
    assert B.Settings().key() != B.Settings(calibrate_covariance=False).key()
