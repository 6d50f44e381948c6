"""Shared fixtures: small EgoCart-style datasets built on the fly (no ../shared needed)."""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from carttrack.cache import CACHE_ENV
from carttrack.data import FRAME_STEP, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, frame_name

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "egocart"


@pytest.fixture(autouse=True, scope="session")
def _session_cache(tmp_path_factory):
    """Every test that gives no ``--cache`` uses one cache of this session, never the user's
    (whose real-data features would make the tests depend on what was run before)."""
    before = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.mktemp("carttrack-cache"))
    yield
    if before is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = before


def write_image(path: Path, seed: int, h: int = IMAGE_HEIGHT_PX, w: int = IMAGE_WIDTH_PX) -> None:
    rng = np.random.default_rng(seed)
    img = (rng.random((h // 8, w // 8, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(path), cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST))


def make_dataset(root: Path, videos=(0, 1, 2), blind=(3,), frames: int = 12, seed: int = 0) -> Path:
    """Videos on a loop around a rectangle; one image per pose (the same pose gets
    the same texture across videos, so retrieval can work)."""
    (root / "images").mkdir(parents=True)
    lab, bl = [], []
    for vid in list(videos) + list(blind):
        for i in range(frames):
            f = FRAME_STEP * (i + 1) + (10 * FRAME_STEP if i >= frames // 2 else 0)  # a time gap in the middle
            name = frame_name(vid, f)
            s = (i * 7919 + seed) % 100003
            write_image(root / "images" / name, s)
            x, y, h = -5.0 + i * 0.8, 2.0 * math.sin(i), 0.3 * i
            if vid in videos:
                lab.append(f"{name}, {x + 0.01 * vid:.6f}, {y:.6f}, {math.cos(h):.6f}, {math.sin(h):.6f}, {i % 16}")
            else:
                bl.append(name)
    (root / "training_list.csv").write_text("\n".join(lab) + "\n")
    if bl:
        (root / "testing_list_blind.csv").write_text("\n".join(bl) + "\n")
    return root


@pytest.fixture
def tiny_dataset(tmp_path) -> Path:
    return make_dataset(tmp_path / "ds")


class FakeExtractor:
    """A deterministic stand-in for the CNN: an RGB thumbnail, centred, L2-normalised.

    ``center="row"`` subtracts each descriptor's own mean; ``center="mid"`` subtracts 127.
    """

    name = "fake"

    def __init__(self, thumb_wh=(4, 4), center: str = "row"):
        self.thumb_wh = tuple(thumb_wh)
        self.center = center
        self.calls = 0

    @property
    def params(self) -> dict:
        return {"thumb": list(self.thumb_wh), "center": self.center}

    def extract(self, image_paths, names=None, progress=False):
        from carttrack.features import read_image_rgb
        self.calls += 1
        names = list(names) if names is not None else [Path(p).name for p in image_paths]
        out = np.stack([cv2.resize(read_image_rgb(p, n), self.thumb_wh, interpolation=cv2.INTER_AREA).ravel()
                        for p, n in zip(image_paths, names)]).astype(np.float32)
        out -= out.mean(axis=1, keepdims=True) if self.center == "row" else 127.0
        return (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)
