"""A method is a (localizer, search, tracker) combination, and the policies that go with it.

* localizer: a name of :mod:`carttrack.localizers.registry` (``cnn``, ``fisher``, ...);
* search: how the localizer searches its references for every frame: ``nn`` (the top-K
  nearest references, or the regression of a regressor) or ``tc`` (the paper's 4 m
  temporal constraint: every frame searched within 4 m of the previous estimate; a
  retrieval search, so not for regressors);
* tracker: a name of :mod:`carttrack.trackers` (``none``: the search's rank-0 candidate).

The command line keeps one ``--tracker`` option: ``--tracker tc`` is the method
``(localizer, tc, none)``, every other value ``(localizer, nn, tracker)``
(:meth:`Method.from_option`). Callers (``run``, ``evaluate``, the benchmarks) build a
:class:`Method` and never special-case ``tc``: :func:`search` runs the search,
:func:`carttrack.trackers.make_tracker` the tracker.
"""
from __future__ import annotations

from dataclasses import dataclass

from .localizers.registry import REGRESSION_NAMES, RETRIEVAL_NAMES
from .trackers import TRACKER_NAMES

SEARCH_NAMES = ("nn", "tc")
TC_OPTION = "tc"  # the --tracker value that selects the temporal-constraint search
# the values of --tracker / --trackers, in report order: a tracker, or the temporal constraint
TRACKER_OPTIONS = (TRACKER_NAMES[0], TC_OPTION) + TRACKER_NAMES[1:]
# trackers whose measurement scales are calibrated on the reference videos (cheap: cached features)
CALIBRATED_LOCALIZERS = ("cnn",)


@dataclass(frozen=True)
class Method:
    localizer: str
    search: str = "nn"
    tracker: str = "none"

    def __post_init__(self):
        if self.search not in SEARCH_NAMES:
            raise ValueError(f"unknown search {self.search!r}; choose from {', '.join(SEARCH_NAMES)}")
        if self.tracker not in TRACKER_NAMES:
            raise ValueError(f"unknown tracker {self.tracker!r}; choose from {', '.join(TRACKER_NAMES)}")

    @classmethod
    def from_option(cls, localizer: str, tracker_option: str) -> "Method":
        """The method of ``--localizer L --tracker T`` (``T`` from :data:`TRACKER_OPTIONS`)."""
        if tracker_option == TC_OPTION:
            return cls(localizer, "tc", "none")
        if tracker_option not in TRACKER_NAMES:
            raise ValueError(f"unknown tracker {tracker_option!r}; choose from {', '.join(TRACKER_OPTIONS)}")
        return cls(localizer, "nn", tracker_option)

    @property
    def tracks(self) -> bool:
        """Whether a tracker (with a store context and calibration) runs on the search's output."""
        return self.tracker != "none"

    def name(self, label: str | None = None) -> str:
        """``cnn``, ``cnn+tc``, ``cnn+pf`` (``label`` replaces the localizer's name, e.g. ``cnn+verify``)."""
        parts = [label or self.localizer] + (["tc"] if self.search == "tc" else []) + \
            ([self.tracker] if self.tracks else [])
        return "+".join(parts)

    def not_applicable(self) -> str | None:
        """Why this method cannot run (None when it can)."""
        if self.search == "tc" and self.localizer in REGRESSION_NAMES:
            return f"tc (the 4 m temporal constraint) searches a retrieval index; {self.localizer} is a regressor"
        return None


def search(localizer, video, how: str):
    """The measurements of ``video`` by a fitted ``localizer`` with search ``how``."""
    if how == "tc":
        return localizer.localize_tc(video)
    if how == "nn":
        return localizer.localize(video)
    raise ValueError(f"unknown search {how!r}; choose from {', '.join(SEARCH_NAMES)}")


def verify_default(localizer: str, verify: bool | None) -> bool:
    """Verification is on by default for the retrieval localizers, and only possible there."""
    if verify is None:
        return localizer in RETRIEVAL_NAMES
    if verify and localizer not in RETRIEVAL_NAMES:
        raise ValueError(f"geometric verification needs a retrieval localizer ({', '.join(RETRIEVAL_NAMES)}), "
                         f"not {localizer!r}")
    return bool(verify)


def calibrates(localizer: str, calibrate: bool | None = None) -> bool:
    """The one calibration policy of ``run`` and ``evaluate``: the trackers' measurement
    scales are calibrated from leave-one-video-out pairs inside the reference set for the
    localizers in ``CALIBRATED_LOCALIZERS`` (cheap: cached features); the trained
    localizers would need four extra trainings per fold, so their trackers use the
    config's default scales. ``calibrate`` True/False forces it for every localizer."""
    return localizer in CALIBRATED_LOCALIZERS if calibrate is None else bool(calibrate)


def calibration_note(localizer: str, calibrate: bool | None = None) -> str:
    """One line for the outputs: how the trackers on ``localizer`` got their scales."""
    if calibrates(localizer, calibrate):
        return (f"trackers on {localizer}: measurement scales calibrated on the reference videos "
                "(each localized against the others)")
    return (f"trackers on {localizer}: the config's default measurement scales (no calibration: "
            + ("it would retrain the localizer per reference video)" if calibrate is None else "calibration off)"))
