"""INT8 static quantization of an ONNX model with ``onnxruntime.quantization``.

EfficientNet-Lite0 was designed to quantize (ReLU6, no squeeze-excitation, no swish).
The float model is first run through ``quant_pre_process`` (shape inference and
ONNX Runtime's graph optimisation, so BatchNorm is folded into the convolutions), then
``quantize_static`` with the settings of :data:`QUANT`: the QOperator format
(``QLinearConv`` etc.), per-channel int8 weights, uint8 activations whose ranges are the
min / max over the calibration images (measured the fastest and the most accurate of the
variants tried in ``evaluation/results_speed.md``).

The result is deterministic for the same float model, calibration images and versions
(``MinMax`` calibration has no randomness), so it is cached by those
(:func:`carttrack.inference.load_or_quantize`). Its descriptors differ from the float
model's beyond float tolerance (cosine ~0.995 on real frames), so the features it
gives carry their own cache key (``EfficientNetLite0(precision="int8")``).
"""
from __future__ import annotations

import contextlib
import io
import logging
import tempfile
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .errors import CarttrackError

log = logging.getLogger(__name__)

# every setting that changes the quantized model (it keys the cached model and the features)
QUANT = {"format": "QOperator", "per_channel": True, "activations": "QUInt8", "weights": "QInt8",
         "calibration": "MinMax", "pre_process": True, "v": 1}
CALIBRATION_BATCH = 8


class QuantizationError(CarttrackError):
    """The model could not be quantized (or the quantized one cannot be loaded)."""


def quantize_model(float_model: bytes, calibration: Sequence[np.ndarray] | np.ndarray, input_name: str = "images",
                   batch: int = CALIBRATION_BATCH) -> bytes:
    """``float_model`` (ONNX bytes) statically quantized to int8 (:data:`QUANT`), the
    activation ranges calibrated on ``calibration``: the model's inputs, stacked along
    the first axis (e.g. uint8 images (N, H, W, 3)); fed ``batch`` at a time."""
    try:
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                              quantize_static)
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as e:
        raise QuantizationError(f"onnxruntime.quantization is not available ({e}): use precision float32") from None
    data = np.asarray(calibration)
    if len(data) == 0:
        raise QuantizationError("no calibration images for the int8 model")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.i = 0

        def get_next(self):
            if self.i >= len(data):
                return None
            b = {input_name: np.ascontiguousarray(data[self.i:self.i + batch])}
            self.i += batch
            return b

    with tempfile.TemporaryDirectory(prefix="carttrack_quant_") as tmp:
        src, pre, out = Path(tmp) / "float.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(float_model)
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                quant_pre_process(str(src), str(pre), skip_symbolic_shape=False)
                quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QOperator,
                                per_channel=QUANT["per_channel"], activation_type=QuantType.QUInt8,
                                weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax)
        except Exception as e:  # the quantizer raises many types; one line names the cause
            raise QuantizationError(f"cannot quantize the model to int8: {type(e).__name__}: "
                                    f"{str(e).splitlines()[0] if str(e) else ''}") from None
        return out.read_bytes()


def calibration_sample(image_paths: Sequence[Path], n: int = 160) -> list[Path]:
    """``n`` images evenly spaced over ``image_paths`` (all of them when fewer): a
    deterministic calibration set."""
    paths = list(image_paths)
    if len(paths) <= n:
        return paths
    return [paths[i] for i in np.linspace(0, len(paths) - 1, n).round().astype(int)]


def quantized_ops(model: bytes) -> dict[str, int]:
    """Operator counts of an ONNX model (e.g. how many ``QLinearConv``)."""
    import onnx
    counts: dict[str, int] = {}
    for node in onnx.load_from_string(model).graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts


def calibration_images(paths: Iterable[Path], size_wh) -> np.ndarray:
    """The calibration images decoded like the extractor's input (RGB uint8, resized)."""
    from .features import read_image_rgb
    return np.stack([read_image_rgb(p, size_wh=size_wh) for p in paths])
