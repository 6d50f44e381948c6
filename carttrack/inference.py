"""EfficientNet-Lite0's global descriptor on ONNX Runtime.

The PyTorch model (:class:`carttrack.features.EfficientNetLite0`, which also serves
everything that trains) is exported once per (weights hash, image size, opset, torch
and onnxruntime versions) with ``torch.onnx.export`` (the TorchScript exporter,
``dynamo=False``: it needs only the ``onnx`` package) into
``CACHE/models/onnx/<key>.onnx``, written atomically. The exported graph takes the
uint8 RGB batch (B, H, W, 3) and returns the average-pooled 1280-D descriptor (before
the L2 normalisation, which the extractor does for both backends).

An export is accepted only if ONNX Runtime reproduces the PyTorch descriptors on a
seeded verification batch within :data:`VERIFY_ATOL` (on the L2-normalised
descriptors); only then is it written to the cache, and only then do the cached
features keep the extractor's key (the key does not name the backend). Anything else
is a :class:`ModelExportError`, one line.
"""
from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np

from .cache import atomic_write_bytes, stable_hash
from .errors import CarttrackError

log = logging.getLogger(__name__)

OPSET = 17
VERIFY_ATOL = 1e-4  # max |ORT - torch| over the L2-normalised descriptors of the verification batch
VERIFY_IMAGES = 6
_VERIFIED: dict[str, bytes] = {}  # model key -> verified ONNX bytes: one export per process (a run without a cache, or a new cache)


class ModelExportError(CarttrackError):
    """The ONNX model could not be exported, loaded or verified against PyTorch."""


def model_key(extractor_params: dict) -> str:
    """Cache key of the exported model: the extractor's params (weights hash, size,
    normalisation), the opset and the exporter / runtime versions."""
    # torch's version without importing torch (a cached model needs no torch at all)
    from importlib.metadata import version
    try:
        import onnxruntime
    except ImportError:
        raise ModelExportError("onnxruntime is not installed (pip install onnxruntime), "
                               "or use the torch backend") from None
    return stable_hash({"extractor": extractor_params, "opset": OPSET, "torch": version("torch"),
                        "onnxruntime": onnxruntime.__version__, "graph": "uint8-nhwc-avgpool", "v": 1})


def verification_batch(size_wh) -> np.ndarray:
    """Seeded uint8 RGB images: noise, smooth gradients and flat frames (B, H, W, 3)."""
    w, h = size_wh
    rng = np.random.default_rng(20181)
    noise = rng.integers(0, 256, (2, h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    grad = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), (xx + yy) % 256], -1)
    blocks = np.kron(rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3)), np.ones((8, 8, 1)))[:h, :w]
    flat = [np.full((h, w, 3), v) for v in (0, 128, 255)]
    imgs = np.stack([*noise, grad, blocks, *flat]).astype(np.uint8)
    return imgs[:VERIFY_IMAGES]


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def export_onnx(extractor) -> bytes:
    """The extractor's torch model as ONNX bytes (uint8 NHWC in, pooled 1280-D out)."""
    try:
        import torch

        model = extractor.model()
        mean = torch.tensor(extractor.MEAN).view(1, 3, 1, 1) * 255.0
        std = torch.tensor(extractor.STD).view(1, 3, 1, 1) * 255.0

        class Descriptor(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.net = model
                self.register_buffer("mean", mean)
                self.register_buffer("std", std)

            def forward(self, images):
                x = images.permute(0, 3, 1, 2).float()
                return self.net.extract_features((x - self.mean) / self.std).mean(dim=(2, 3))

        w, h = extractor.size_wh
        dummy = torch.zeros((2, h, w, 3), dtype=torch.uint8)
        buf = io.BytesIO()
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), torch.inference_mode():
            warnings.simplefilter("ignore")
            torch.onnx.export(Descriptor().eval(), (dummy,), buf, dynamo=False, opset_version=OPSET,
                              input_names=["images"], output_names=["descriptor"],
                              dynamic_axes={"images": {0: "batch"}, "descriptor": {0: "batch"}})
        return buf.getvalue()
    except ModelExportError:
        raise
    except Exception as e:  # the exporter raises many types; one line names the cause
        raise ModelExportError(f"cannot export {extractor.name} to ONNX (opset {OPSET}): "
                               f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None


def make_session(model: bytes | str | Path, threads: int | None, spinning: bool = True):
    """A CPU session. By default its intra-op worker threads spin briefly between ops
    (ONNX Runtime's default) instead of blocking: on 2 idle cores `run 4 --no-verify
    --no-odometry` took 23.6 s against 29.6 s with blocking threads (medians of 6
    alternating rounds, the same trajectory; ``results_speed.md``, 2026-12-16 18:41);
    ``spinning=False`` leaves the cores to other work between ops."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = 3
    src = str(model) if isinstance(model, (str, Path)) else model
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def run_session(session, batch_rgb: np.ndarray) -> np.ndarray:
    return session.run(None, {"images": np.ascontiguousarray(batch_rgb, np.uint8)})[0]


def verify(session, extractor, atol: float = VERIFY_ATOL) -> float:
    """Max |ORT - torch| over the L2-normalised descriptors of the verification batch;
    :class:`ModelExportError` if it exceeds ``atol``."""
    batch = verification_batch(extractor.size_wh)
    ref = _l2(extractor.feature_maps(batch).mean(dim=(2, 3)).numpy())
    got = _l2(run_session(session, batch))
    diff = float(np.max(np.abs(got - ref))) if got.shape == ref.shape else float("inf")
    if not diff <= atol:
        raise ModelExportError(f"ONNX Runtime output of {extractor.name} differs from PyTorch by {diff:.3g} "
                               f"(> {atol:g}) on the verification batch: export rejected")
    return diff


def load_or_export(extractor, cache_dir: Path | None, threads: int | None):
    """An ONNX Runtime session for ``extractor``: the verified model from the cache,
    else the one this process exported and verified before (same key: same weights and
    versions), else exported and verified; with a cache, written there atomically."""
    key = f"{extractor.name}-{model_key(extractor.params)}"
    path = None
    if key in _VERIFIED and cache_dir is None:
        return make_session(_VERIFIED[key], threads)
    if cache_dir is not None:
        path = Path(cache_dir) / "models" / "onnx" / f"{key}.onnx"
        if path.is_file():
            try:
                return make_session(path, threads)
            except Exception as e:  # a damaged file: replaced by this process's verified model, else exported again
                log.warning("unreadable ONNX model %s (%s): %s", path, type(e).__name__,
                            "replacing it with the one this process verified" if key in _VERIFIED else "exporting again")
        if key in _VERIFIED:  # exported and verified by this process already (same weights): no second export
            atomic_write_bytes(path, _VERIFIED[key])
            log.info("ONNX model of this process written to %s", path)
            return make_session(_VERIFIED[key], threads)
    log.info("exporting %s to ONNX (opset %d)", extractor.name, OPSET)
    data = export_onnx(extractor)
    try:
        session = make_session(data, threads)
    except Exception as e:
        raise ModelExportError(f"ONNX Runtime cannot load the exported {extractor.name}: "
                               f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    diff = verify(session, extractor)
    log.info("ONNX export verified: max |ORT - torch| = %.2g", diff)
    _VERIFIED[key] = data
    if path is not None:
        atomic_write_bytes(path, data)
        log.info("ONNX model written to %s", path)
    return session


INT8_MIN_COS = 0.95  # least cosine between int8 and float descriptors on the calibration images
_QUANTIZED: dict[str, bytes] = {}  # int8 model key -> model bytes, for runs without a cache


def _float_model_bytes(extractor, cache_dir: Path | None, threads: int | None) -> bytes:
    """The verified float ONNX model of ``extractor`` (exported first if needed)."""
    load_or_export(extractor, cache_dir, threads)
    key = f"{extractor.name}-{model_key(extractor.params)}"
    if cache_dir is not None:
        path = Path(cache_dir) / "models" / "onnx" / f"{key}.onnx"
        if path.is_file():
            return path.read_bytes()
    return _VERIFIED[key]


def load_or_quantize(extractor, cache_dir: Path | None, threads: int | None):
    """An ONNX Runtime session of ``extractor``'s int8 model (``precision="int8"``): from
    the cache, else the verified float model quantized (:func:`carttrack.quantize.quantize_model`)
    on the extractor's calibration images, checked (every calibration image's int8
    descriptor within cosine :data:`INT8_MIN_COS` of the float one) and written
    atomically. Keyed by the float model's key, the calibration images' content and
    :data:`carttrack.quantize.QUANT`."""
    from . import quantize
    twin = extractor.float_twin()
    key = f"{extractor.name}-int8-{stable_hash({'float': model_key(twin.params), 'params': extractor.params})}"
    path = Path(cache_dir) / "models" / "onnx" / f"{key}.onnx" if cache_dir is not None else None
    if path is None and key in _QUANTIZED:
        return make_session(_QUANTIZED[key], threads)
    if path is not None and path.is_file():
        try:
            return make_session(path, threads)
        except Exception as e:  # a damaged file: quantize again
            log.warning("unreadable int8 model %s (%s): quantizing again", path, type(e).__name__)
    images = quantize.calibration_images(extractor.calibration, extractor.size_wh)
    log.info("quantizing %s to int8 on %d calibration images", extractor.name, len(images))
    data = quantize.quantize_model(_float_model_bytes(twin, cache_dir, threads), images)
    try:
        session = make_session(data, threads)
    except Exception as e:
        raise ModelExportError(f"ONNX Runtime cannot load the int8 {extractor.name}: "
                               f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    ref = np.concatenate([_l2(run_session(twin.session(), images[i:i + 8])) for i in range(0, len(images), 8)])
    got = np.concatenate([_l2(run_session(session, images[i:i + 8])) for i in range(0, len(images), 8)])
    cos = float(np.min(np.sum(ref * got, axis=1)))
    if not cos >= INT8_MIN_COS:
        raise ModelExportError(f"int8 {extractor.name} is off the float model on its calibration images "
                               f"(least cosine {cos:.3f} < {INT8_MIN_COS}): rejected")
    log.info("int8 model checked: least cosine to float %.4f on %d calibration images", cos, len(images))
    _QUANTIZED[key] = data
    if path is not None:
        atomic_write_bytes(path, data)
        log.info("int8 model written to %s", path)
    return session
