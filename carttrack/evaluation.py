"""Error statistics and the leave-one-video-out protocol."""
from __future__ import annotations

import numpy as np

from .data import Dataset, Video
from .errors import DataError
from .measurement import Trajectory
from .pose import orientation_error_deg, position_error_m

STAT_KEYS = ("frames", "pe_mean", "pe_median", "pe_p95", "pe_max", "oe_mean", "oe_median", "frac_pe_over_2m")


def frame_errors(traj: Trajectory, video: Video) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame position (m) and orientation (deg) errors; frames matched by name."""
    if not video.labelled:
        raise DataError(f"video {video.video_id}", "has no labels to evaluate against")
    if list(traj.names) != list(video.names):
        raise ValueError("trajectory frames differ from the video's frames")
    return (position_error_m(traj.pos_m, video.pos_m),
            orientation_error_deg(traj.heading_rad, video.heading_rad))


def stats_from_errors(pe: np.ndarray, oe: np.ndarray) -> dict:
    return {"frames": int(len(pe)), "pe_mean": float(pe.mean()), "pe_median": float(np.median(pe)),
            "pe_p95": float(np.percentile(pe, 95)), "pe_max": float(pe.max()),
            "oe_mean": float(oe.mean()), "oe_median": float(np.median(oe)),
            "frac_pe_over_2m": float(np.mean(pe > 2.0))}


def error_stats(traj: Trajectory, video: Video) -> dict:
    return stats_from_errors(*frame_errors(traj, video))


def lovo_folds(dataset: Dataset, videos: list[int] | None = None):
    """Yield (test video, reference videos): each labelled video against all the others."""
    ids = dataset.labelled_ids
    if len(ids) < 2:
        raise DataError(dataset.root, "leave-one-video-out needs at least two labelled videos")
    for v in videos or ():  # every test video checked before the first fold runs
        if v not in dataset.videos:
            dataset.video(v)  # raises: no such video
        if not dataset.videos[v].labelled:
            raise DataError(dataset.root, f"video {v} is unlabelled: leave-one-video-out tests labelled videos "
                            f"only (labelled: {', '.join(map(str, ids))})")
    for v in (videos or ids):
        yield dataset.video(v), [dataset.video(r) for r in ids if r != v]


def reference_for(dataset: Dataset, video_id: int) -> list[Video]:
    """The reference set of ``carttrack run``: every labelled video except the query."""
    refs = [dataset.video(r) for r in dataset.labelled_ids if r != video_id]
    if not refs:
        raise DataError(dataset.root, f"no labelled video other than {video_id} to use as reference")
    return refs


def format_stats(s: dict) -> str:
    return (f"frames={s['frames']} pos err mean={s['pe_mean']:.3f} m median={s['pe_median']:.3f} m "
            f"p95={s['pe_p95']:.3f} m max={s['pe_max']:.3f} m | ori err mean={s['oe_mean']:.2f} deg "
            f"median={s['oe_median']:.2f} deg | >2 m: {100 * s['frac_pe_over_2m']:.2f}%")
