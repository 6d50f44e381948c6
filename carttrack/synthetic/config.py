"""Settings of the synthetic store: the generator version (part of the cache path), image
and camera constants, the dataset sizes, :class:`SyntheticConfig` and its random streams."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bump when the generated content changes (it is part of the cache path).
GENERATOR_VERSION = 2

HFOV_DEG = 70.0
CAMERA_HEIGHT = 1.0
CEILING_HEIGHT = 4.0
SHELF_HEIGHT = 2.0
JPEG_QUALITY = 90
NUM_ZONES = 16

#: (x_min, x_max, y_min, y_max) of the store walls, metres.
STORE_BOUNDS = (-11.8, 9.7, -9.5, 6.0)
_X0, _X1, _Y0, _Y1 = STORE_BOUNDS

_PPM = 100  # texels per metre
_MIP_LEVELS = 4
_SUPERSAMPLE = 1  # render at this multiple of the image size (mip-mapped textures do most anti-aliasing)
_LENS_BLUR_SIGMA = 0.6  # a slightly soft lens, as in the real frames
_LINE_END = "\r\n"  # the real EgoCart lists use CRLF line endings

# ----------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _SizeSpec:
    videos: tuple[int, ...]
    unlabelled: tuple[int, ...]
    tour: str  # which loop every video walks once (see _tour); it sets the number of frames
    n_gaps: tuple[int, int]  # min, max number of gaps per video
    gap_seconds: tuple[float, float]  # min, max duration of one gap
    speed: tuple[float, float]  # min, max walking speed (m/s) of one stretch


#: Dataset sizes: "small" for tests (a few seconds: ~85 frames per video, each a
#: lap of a loop through two aisles), "default" for the demo (~550 frames per
#: video, each a tour of the whole store, ~120 m at 0.6-1.0 m/s).
SIZES: dict[str, _SizeSpec] = {
    "small": _SizeSpec(
        videos=(0, 1, 2, 3, 4), unlabelled=(3,), tour="west", n_gaps=(1, 1), gap_seconds=(1.0, 2.5),
        speed=(0.8, 1.2),
    ),
    "default": _SizeSpec(
        videos=(0, 1, 2, 3, 4, 6), unlabelled=(3,), tour="full", n_gaps=(1, 3), gap_seconds=(2.0, 12.0),
        speed=(0.6, 1.0),
    ),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """Which synthetic store to generate: ``size`` in :data:`SIZES`, and a ``seed``."""

    size: str = "default"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            allowed = ", ".join(repr(s) for s in SIZES)
            raise ValueError(f"unknown synthetic store size {self.size!r}; allowed sizes: {allowed}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def spec(self) -> _SizeSpec:
        return SIZES[self.size]


def _rng(config: SyntheticConfig, *stream: int) -> np.random.Generator:
    return np.random.default_rng([int(config.seed), GENERATOR_VERSION, *stream])


# stream ids
_S_TEX, _S_VIDEO_TEX, _S_TRAJ, _S_NOISE, _S_LIGHT = 1, 2, 3, 4, 5
