"""Localizers by name, for the CLI and the evaluation.

=============  ==========  ==========================================================
name           kind        what
=============  ==========  ==========================================================
cnn            retrieval   1-NN on frozen EfficientNet-Lite0 global descriptors
fisher         retrieval   1-NN on improved Fisher vectors of dense SIFT
triplet        retrieval   1-NN on a triplet-trained embedding of the CNN descriptors
posenet        regression  PoseNet-style (x, y, u, v) regression head, K=1 + covariance
posenet-nn     retrieval   1-NN on PoseNet's internal (penultimate) features
svr-triplet    regression  RBF SVRs on the triplet embedding, K=1 + covariance
svr-posenet    regression  RBF SVRs on PoseNet's internal features, K=1 + covariance
=============  ==========  ==========================================================

Trained localizers are fitted on the reference videos only and cache their models
under ``cache_dir/models``. Extra keyword options go to the localizer's config (for
``svr-*``: keys of :class:`carttrack.localizers.svr.SVRConfig` go to the SVRs, the
rest to the feature model; ``svr-triplet`` starts from :data:`carttrack.localizers.svr.ROW_DEFAULTS`,
the grouped-CV selection, ``svr-posenet`` from ``SVRConfig``'s, the validation-video
selection; an option given here wins either way). Every localizer but ``fisher`` takes ``backend``
(``onnx`` or ``torch``: how the EfficientNet-Lite0 forward runs) and ``precision``
(``float32``, or ``int8`` with ``calibration``: image paths, see
:class:`carttrack.features.EfficientNetLite0`); ``cnn`` also takes
``index`` (:class:`carttrack.localizers.retrieval.IndexSpec`).
"""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from ..features import EfficientNetLite0, FeatureStore

LOCALIZER_NAMES = ("cnn", "fisher", "triplet", "posenet", "posenet-nn", "svr-triplet", "svr-posenet")
RETRIEVAL_NAMES = ("cnn", "fisher", "triplet", "posenet-nn")
REGRESSION_NAMES = ("posenet", "svr-triplet", "svr-posenet")


def make_localizer(name: str, cache_dir: Path | None, k: int = 10, progress: bool = False, seed: int = 0,
                   **options):
    """A fresh, unfitted localizer. ``cache_dir`` holds features and trained models."""
    if name not in LOCALIZER_NAMES:
        raise ValueError(f"unknown localizer {name!r}; choose from {', '.join(LOCALIZER_NAMES)}")
    if name == "fisher":
        from .fisher import FisherLocalizer
        return FisherLocalizer(cache_dir, k=k, name=name, seed=seed, progress=progress, **options)
    # backend: "onnx" (default) or "torch" for the CNN forward; same descriptors, same cache key.
    # precision "int8" (with calibration: image paths): the quantized model, features under their own key
    store = FeatureStore(EfficientNetLite0(backend=options.pop("backend", "onnx"), cache_dir=cache_dir,
                                           precision=options.pop("precision", "float32"),
                                           calibration=options.pop("calibration", None)),
                         cache_dir, progress)
    if name == "cnn":
        from .retrieval import DEFAULT_INDEX, RetrievalLocalizer
        index = options.pop("index", DEFAULT_INDEX)  # "exact" or a compact IndexSpec name
        if options:
            raise ValueError("localizer cnn takes only the options backend, precision, calibration and index "
                             f"(got {', '.join(options)})")
        return RetrievalLocalizer(store, k=k, name="cnn", index=index, seed=seed)
    if name == "triplet":
        from .triplet import TripletLocalizer
        return TripletLocalizer(store, k=k, name=name, seed=seed, cache_dir=cache_dir, progress=progress, **options)
    if name in ("posenet", "posenet-nn"):
        from .posenet import PoseNetLocalizer, PoseNetNNLocalizer
        pn = PoseNetLocalizer(store, seed=seed, cache_dir=cache_dir, progress=progress, **options)
        return pn if name == "posenet" else PoseNetNNLocalizer(pn, k=k, name=name)
    from .svr import SVRConfig, SVRLocalizer
    svr_keys = {f.name for f in fields(SVRConfig)}
    svr_opts = {a: b for a, b in options.items() if a in svr_keys}
    feat_opts = {a: b for a, b in options.items() if a not in svr_keys}
    if name == "svr-triplet":
        from .triplet import TripletLocalizer
        provider = TripletLocalizer(store, k=k, name="triplet", seed=seed, cache_dir=cache_dir, progress=progress,
                                    **feat_opts)
    else:
        from .posenet import PoseNetLocalizer
        provider = PoseNetLocalizer(store, seed=seed, cache_dir=cache_dir, progress=progress, **feat_opts)
    return SVRLocalizer(provider, name, seed=seed, cache_dir=cache_dir, progress=progress, **svr_opts)
