"""Tests of the procedural synthetic store (carttrack.synthetic)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from carttrack import synthetic as S
from carttrack.synthetic import dataset as synthetic_dataset
from carttrack.synthetic.render import _Store, _store
from carttrack.synthetic.tours import _poses_cached

SMALL = S.SyntheticConfig(size="small", seed=0)
NAME_V0 = re.compile(r"^(\d{6})\.jpg$")
NAME_V = re.compile(r"^([1-9]\d*)L(\d{6})\.jpg$")
FLOAT = re.compile(r"^-?\d+\.\d{6}$")


def parse_name(name: str) -> tuple[int, int]:
    m = NAME_V0.match(name)
    if m:
        return 0, int(m.group(1))
    m = NAME_V.match(name)
    assert m, f"bad image name {name!r}"
    return int(m.group(1)), int(m.group(2))


def read_training(path: Path) -> list[list[str]]:
    return [line.split(", ") for line in path.read_text(encoding="ascii").splitlines() if line]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def store(cache_dir) -> Path:
    return S.ensure_synthetic_store(cache_dir, SMALL, progress=False)


@pytest.fixture(scope="module")
def rows(store) -> list[list[str]]:
    return read_training(store / "training_list.csv")


@pytest.fixture(scope="module")
def blind(store) -> list[str]:
    return [n for n in (store / "testing_list_blind.csv").read_text(encoding="ascii").splitlines() if n]


# --------------------------------------------------------------------------- config


def test_unknown_size_rejected():
    with pytest.raises(ValueError) as e:
        S.SyntheticConfig(size="huge")
    assert "small" in str(e.value) and "default" in str(e.value)
    assert S.SyntheticConfig().size == "default" and S.SyntheticConfig().seed == 0


def test_config_is_frozen():
    with pytest.raises(Exception):
        SMALL.seed = 3  # type: ignore[misc]


# --------------------------------------------------------------------------- layout


def test_layout(store, cache_dir):
    assert store == cache_dir / "synthetic" / f"store-v{S.GENERATOR_VERSION}-small-seed0"
    assert (store / "images").is_dir()
    for f in ("training_list.csv", "testing_list_blind.csv", "README.md", ".complete"):
        assert (store / f).is_file(), f
    # nothing temporary left next to it
    assert sorted(p.name for p in store.parent.iterdir()) == [store.name]
    readme = (store / "README.md").read_text(encoding="utf-8")
    assert "ynthetic" in readme and "seed: 0" in readme and "size: small" in readme
    assert f"generator version: {S.GENERATOR_VERSION}" in readme


def test_names_and_split(store, rows, blind):
    spec = SMALL.spec
    train_names = [r[0] for r in rows]
    images = sorted(p.name for p in (store / "images").iterdir())
    assert sorted(train_names + blind) == images
    assert not set(train_names) & set(blind)
    videos_train = {parse_name(n)[0] for n in train_names}
    videos_blind = {parse_name(n)[0] for n in blind}
    assert videos_blind == set(spec.unlabelled) == {3}
    assert videos_train == set(spec.videos) - set(spec.unlabelled)
    assert 0 in videos_train
    for n in images:
        v, frame = parse_name(n)
        assert frame % 20 == 0
        assert n == S.frame_name(v, frame)
    assert S.frame_name(0, 18020) == "018020.jpg" and S.frame_name(4, 12340) == "4L012340.jpg"
    per_video = {v: sum(parse_name(n)[0] == v for n in images) for v in spec.videos}
    assert all(60 <= k <= 140 for k in per_video.values()), per_video


def test_list_format(store, rows):
    raw = (store / "training_list.csv").read_bytes()
    assert raw.endswith(b"\r\n") and raw.count(b"\r\n") == len(rows)  # CRLF, as the real lists
    assert not raw.startswith(b"NAME")  # no header
    blind_raw = (store / "testing_list_blind.csv").read_bytes()
    assert blind_raw.endswith(b"\r\n")
    for r in rows:
        assert len(r) == 6, r
        assert all(FLOAT.match(f) for f in r[1:5]), r
        x, y, u, v = (float(f) for f in r[1:5])
        assert abs(math.hypot(u, v) - 1.0) < 1e-6
        c = int(r[5])
        assert str(c) == r[5] and 0 <= c < S.NUM_ZONES
        assert c == S.zone_of(x, y)


def test_lists_match_store_poses(rows, blind):
    poses = S.store_poses(SMALL)
    lab = [p for p in poses if p.labelled]
    assert [r[0] for r in rows] == [p.name for p in lab]
    assert blind == [p.name for p in poses if not p.labelled]
    for r, p in zip(rows, lab):
        assert float(r[1]) == pytest.approx(p.x, abs=1e-6)
        assert float(r[2]) == pytest.approx(p.y, abs=1e-6)
        assert float(r[3]) == pytest.approx(math.cos(p.heading), abs=1e-6)
        assert float(r[4]) == pytest.approx(math.sin(p.heading), abs=1e-6)


def test_images_decode(store):
    files = sorted((store / "images").iterdir())
    assert files
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_COLOR)
        assert im is not None, f
        assert im.shape == (144, 256, 3)
        assert im.std() > 5  # not blank


# --------------------------------------------------------------------------- determinism


def test_deterministic(store, tmp_path):
    _store.cache_clear()
    _poses_cached.cache_clear()
    other = S.generate_store(tmp_path / "again", SMALL, progress=False)
    for f in ("training_list.csv", "testing_list_blind.csv"):
        assert (store / f).read_bytes() == (other / f).read_bytes(), f
    names = sorted(p.name for p in (store / "images").iterdir())
    for n in names[:: max(1, len(names) // 6)]:
        a = cv2.imread(str(store / "images" / n))
        b = cv2.imread(str(other / "images" / n))
        assert np.array_equal(a, b), n
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again"]


def test_different_seed_differs():
    p0 = S.store_poses(SMALL)
    p1 = S.store_poses(S.SyntheticConfig(size="small", seed=1))
    assert [(p.x, p.y) for p in p0] != [(p.x, p.y) for p in p1]
    a = S.render_view(SMALL, S.aisle_centres()[0], 0.0, math.pi / 2)
    b = S.render_view(S.SyntheticConfig(size="small", seed=1), S.aisle_centres()[0], 0.0, math.pi / 2)
    assert np.abs(a.astype(float) - b.astype(float)).mean() > 5


# --------------------------------------------------------------------------- trajectories


def _by_video(poses):
    out: dict[int, list] = {}
    for p in poses:
        out.setdefault(p.video, []).append(p)
    return out


def test_trajectories_plausible():
    x0, x1, y0, y1 = S.STORE_BOUNDS
    obstacles = S.store_map(SMALL)
    assert sum(o.kind == "shelf" for o in obstacles) >= 6
    n_gaps = n_stops = n_turns = 0
    for video, ps in _by_video(S.store_poses(SMALL)).items():
        frames = [p.frame for p in ps]
        assert frames == sorted(set(frames))
        for p in ps:
            assert x0 < p.x < x1 and y0 < p.y < y1
            assert not any(o.contains(p.x, p.y, margin=0.2) for o in obstacles), p
            assert S.is_free(p.x, p.y, margin=0.2)
        for a, b in zip(ps[:-1], ps[1:]):
            dt = (b.frame - a.frame) / 60.0
            dist = math.hypot(b.x - a.x, b.y - a.y)
            if b.frame - a.frame == 20:
                assert dist / dt < 2.0, (a, b)
            else:
                n_gaps += 1
                assert dt <= 25.0
            if (a.x, a.y, a.heading) == (b.x, b.y, b.heading):
                n_stops += 1
            elif dist < 1e-9:
                n_turns += 1
    assert n_gaps >= 1  # time gaps exist
    assert n_stops >= 3  # identical poses while the cart stands
    assert n_turns >= 1  # turns on the spot


def test_default_size_trajectories():
    poses = S.store_poses(S.SyntheticConfig())
    vids = _by_video(poses)
    assert sorted(vids) == [0, 1, 2, 3, 4, 6]
    assert all(400 <= len(v) <= 750 for v in vids.values()), {k: len(v) for k, v in vids.items()}
    assert 2500 <= len(poses) <= 3600  # generation + features of the first `carttrack run` stay short
    gaps = [
        (b.frame - a.frame) / 60.0 for ps in vids.values() for a, b in zip(ps[:-1], ps[1:]) if b.frame != a.frame + 20
    ]
    assert gaps and max(gaps) <= 13.0
    speeds = [
        math.hypot(b.x - a.x, b.y - a.y) * 3.0
        for ps in vids.values()
        for a, b in zip(ps[:-1], ps[1:])
        if b.frame == a.frame + 20
    ]
    assert max(speeds) <= 1.01
    moving = [s for s in speeds if s > 1e-9]
    assert 0.6 <= float(np.median(moving)) <= 1.0  # walking speed: 0.2-0.33 m per kept frame
    assert all(S.is_free(p.x, p.y, 0.2) for p in poses)


def _lovo_nearest(config, max_dist=0.6, max_angle_deg=45.0):
    """For every video, the fraction of its frames that have a frame of another
    labelled video within ``max_dist`` metres and ``max_angle_deg`` degrees."""
    vids = _by_video(S.store_poses(config))
    labelled = [v for v in vids if v not in config.spec.unlabelled]
    arr = {v: (np.array([[p.x, p.y] for p in ps]), np.array([p.heading for p in ps])) for v, ps in vids.items()}
    out = {}
    for v in vids:
        refs = [r for r in labelled if r != v]
        rp = np.concatenate([arr[r][0] for r in refs])
        rh = np.concatenate([arr[r][1] for r in refs])
        d = np.hypot(*(arr[v][0][:, None, :] - rp[None]).transpose(2, 0, 1))
        dh = np.abs((arr[v][1][:, None] - rh[None] + np.pi) % (2 * np.pi) - np.pi)
        out[v] = float(((d < max_dist) & (dh < math.radians(max_angle_deg))).any(1).mean())
    return out


def test_small_videos_overlap():
    """Every video walks the same loop, so a held-out video has reference frames
    near (position and heading) nearly all of its poses."""
    cover = _lovo_nearest(SMALL)
    assert cover[1] >= 0.9, cover
    assert min(cover.values()) >= 0.85, cover


def test_default_videos_cover_the_store():
    from carttrack.metrics import lower_bound_errors

    cfg = S.SyntheticConfig()
    vids = _by_video(S.store_poses(cfg))
    labelled = [v for v in vids if v not in cfg.spec.unlabelled]
    # every video is a tour of (nearly) the whole store: the aisles end to end (a time gap
    # may swallow one), and the special areas
    for v, ps in vids.items():
        zones = {p.zone for p in ps}
        assert len(zones) >= S.NUM_ZONES - 2, (v, sorted(zones))
        walked = 0
        for a, ax in enumerate(S.aisle_centres()):
            ys = [p.y for p in ps if p.zone == a and abs(p.x - ax) < 0.5]
            walked += bool(ys) and max(ys) - min(ys) > 4.0
        assert walked >= len(S.aisle_centres()) - 1, v
    assert set.union(*({p.zone for p in ps} for ps in vids.values())) == set(range(S.NUM_ZONES))
    # both directions of travel in every aisle, among the labelled videos
    for a, ax in enumerate(S.aisle_centres()):
        in_aisle = [p for v in labelled for p in vids[v] if p.zone == a and abs(p.x - ax) < 0.5]
        north = {p.video for p in in_aisle if math.sin(p.heading) > 0.9}
        south = {p.video for p in in_aisle if math.sin(p.heading) < -0.9}
        assert len(north) >= 2 and len(south) >= 2, a
    # leave-one-video-out optimal nearest neighbour (EgoCart's Table I), all labelled frames pooled
    pos, ori = {1.0: [], 0.5: []}, {1.0: [], 0.5: []}
    for v in labelled:
        refs = [r for r in labelled if r != v]
        lb = lower_bound_errors(
            np.array([[p.x, p.y] for p in vids[v]]),
            np.array([p.heading for p in vids[v]]),
            np.array([[p.x, p.y] for r in refs for p in vids[r]]),
            np.array([p.heading for r in refs for p in vids[r]]),
            alphas=(0.5, 1.0),
        )
        for a in (0.5, 1.0):
            pos[a].append(lb[a][0])
            ori[a].append(lb[a][1])
    assert np.concatenate(pos[1.0]).mean() < 0.3
    assert np.concatenate(ori[0.5]).mean() < 5.0
    assert np.concatenate(pos[0.5]).mean() < 1.0
    cover = _lovo_nearest(cfg)
    assert min(cover.values()) >= 0.8, cover
    assert np.mean(list(cover.values())) >= 0.9, cover


def test_zone_of_covers_free_space():
    x0, x1, y0, y1 = S.STORE_BOUNDS
    seen = set()
    for x in np.arange(x0 + 0.25, x1, 0.5):
        for y in np.arange(y0 + 0.25, y1, 0.5):
            z = S.zone_of(float(x), float(y))
            assert 0 <= z < S.NUM_ZONES
            if S.is_free(float(x), float(y)):
                seen.add(z)
    assert seen == set(range(S.NUM_ZONES))


# --------------------------------------------------------------------------- caching / atomicity


def test_ensure_reuses_existing(store, cache_dir, monkeypatch):
    mtime = (store / "training_list.csv").stat().st_mtime_ns

    def boom(*a, **k):
        raise AssertionError("must not regenerate")

    monkeypatch.setattr(synthetic_dataset, "_write", boom)
    again = S.ensure_synthetic_store(cache_dir, SMALL, progress=False)
    assert again == store
    assert (store / "training_list.csv").stat().st_mtime_ns == mtime


def _fake_write(calls):
    def fake(out_dir, config, progress):
        calls.append(config)
        (out_dir / "images").mkdir()
        (out_dir / "training_list.csv").write_text("")
        (out_dir / "testing_list_blind.csv").write_text("")
        (out_dir / ".complete").write_text("{}\n")

    return fake


def test_ensure_regenerates_incomplete(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(synthetic_dataset, "_write", _fake_write(calls))
    cfg = S.SyntheticConfig(size="small", seed=7)
    path = S.synthetic_store_path(tmp_path, cfg)
    path.mkdir(parents=True)
    (path / "junk.txt").write_text("half-written")  # no .complete marker
    got = S.ensure_synthetic_store(tmp_path, cfg, progress=False)
    assert got == path and calls == [cfg]
    assert (path / ".complete").is_file() and not (path / "junk.txt").exists()
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]
    S.ensure_synthetic_store(tmp_path, cfg, progress=False)
    assert calls == [cfg]  # second call reuses


def test_generate_replaces_existing(tmp_path, monkeypatch):
    monkeypatch.setattr(synthetic_dataset, "_write", _fake_write([]))
    out = tmp_path / "store"
    out.mkdir()
    (out / "old.txt").write_text("old")
    assert S.generate_store(out, SMALL, progress=False) == out
    assert (out / ".complete").is_file() and not (out / "old.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_generate_is_atomic_on_crash(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = _Store.render

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("crash in the middle")
        return real(self, *a, **k)

    monkeypatch.setattr(_Store, "render", flaky)
    out = tmp_path / "crashy"
    with pytest.raises(RuntimeError):
        S.generate_store(out, SMALL, progress=False)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- appearance


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


def test_render_view_shape():
    im = S.render_view(SMALL, S.aisle_centres()[2], 1.0, math.pi / 2)
    assert im.shape == (144, 256, 3) and im.dtype == np.uint8
    # ceiling on top, floor at the bottom, shelves on both sides
    assert im[:8, 100:156].mean() > 180 and im[-8:, 100:156].mean() > 170
    assert im[40:100, :30].std() > 20 and im[40:100, -30:].std() > 20


def test_places_differ_and_twin_aisles_alias():
    xs = S.aisle_centres()
    twins = S.twin_aisles()
    assert twins
    twin_d, other_d = [], []
    for y in (-1.5, 0.0, 1.5, 2.5):
        for a, b in twins:
            va = S.render_view(SMALL, xs[a], y, math.pi / 2)
            vb = S.render_view(SMALL, xs[b], y, math.pi / 2)
            c = next(i for i in range(len(xs)) if i != a and (min(a, i), max(a, i)) not in twins)
            vc = S.render_view(SMALL, xs[c], y, math.pi / 2)
            twin_d.append(_diff(va, vb))
            other_d.append(_diff(va, vc))
    assert min(other_d) > 10  # different places look different
    assert np.median(twin_d) < 0.5 * np.median(other_d)  # twin aisles look alike
    # distinct areas: checkout lane vs aisle vs produce lane
    views = [
        S.render_view(SMALL, -6.25, -4.4, -math.pi / 2),
        S.render_view(SMALL, xs[2], 1.0, math.pi / 2),
        S.render_view(SMALL, 4.7, -3.4, math.pi / 2),
    ]
    for i in range(3):
        for j in range(i + 1, 3):
            assert _diff(views[i], views[j]) > 15


def test_videos_differ_slightly():
    x, y, h = S.aisle_centres()[3], 1.0, -math.pi / 2
    a = S.render_view(SMALL, x, y, h, video=0)
    b = S.render_view(SMALL, x, y, h, video=1)
    c = S.render_view(SMALL, x, y + 0.0, h, video=0, frame=100)
    assert 0.5 < _diff(a, b) < 40  # lighting / products change, same place
    assert 0.2 < _diff(a, c) < 4  # noise only
