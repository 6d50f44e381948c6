"""INT8 static quantization (ONNX Runtime): close to the float model, deterministic,
cached by its inputs, and the int8 features carry their own cache key."""
import io

import numpy as np
import pytest

from carttrack import inference
from carttrack.features import EfficientNetLite0, FeatureStore
from carttrack.quantize import QuantizationError, calibration_sample, quantize_model, quantized_ops


def _cpu_lacks_vnni() -> bool:
    """An x86 CPU without VNNI (AVX2 only, e.g. some AMD EPYC VMs): ONNX Runtime's uint8 x int8
    kernels saturate their 16-bit sums there (its documented limitation), and the quantized
    EfficientNet-Lite0 falls below carttrack's gate (least cosine 0.95 to the float model on
    the calibration images: 0.88 on the tiny set, 0.92 on EgoCart frames on such a VM), so
    ``--cnn-precision int8`` stops there with a one-line ModelExportError."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return " avx2" in flags and not any(f in flags for f in ("avx512_vnni", "avx_vnni", "amx_int8"))


NO_VNNI = pytest.mark.skipif(_cpu_lacks_vnni(), reason="skipped: this CPU has no VNNI, where ONNX Runtime's "
                             "uint8 x int8 kernels saturate and carttrack rejects the int8 EfficientNet-Lite0 "
                             "(least cosine to float32 < 0.95; see _cpu_lacks_vnni)")


def _tiny_model() -> bytes:
    """A small seeded conv net (uint8 NHWC in, pooled features out), like the extractor's graph."""
    import torch
    torch.manual_seed(0)

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.body = torch.nn.Sequential(
                torch.nn.Conv2d(3, 16, 3, stride=2, padding=1), torch.nn.BatchNorm2d(16), torch.nn.ReLU6(),
                torch.nn.Conv2d(16, 16, 3, padding=1, groups=16), torch.nn.ReLU6(),
                torch.nn.Conv2d(16, 32, 1), torch.nn.ReLU6())

        def forward(self, images):
            x = images.permute(0, 3, 1, 2).float() / 255.0
            return self.body(x).mean(dim=(2, 3))

    net = Net().eval()
    buf = io.BytesIO()
    torch.onnx.export(net, (torch.zeros((2, 32, 48, 3), dtype=torch.uint8),), buf, dynamo=False, opset_version=17,
                      input_names=["images"], output_names=["descriptor"],
                      dynamic_axes={"images": {0: "batch"}, "descriptor": {0: "batch"}})
    return buf.getvalue()


def _images(seed, n=24):
    rng = np.random.default_rng(seed)
    # smooth random images (not white noise): low-resolution noise upsampled
    small = rng.integers(0, 256, (n, 8, 12, 3)).astype(np.float32)
    return np.kron(small, np.ones((1, 4, 4, 1))).astype(np.uint8)


def _run(model: bytes, x: np.ndarray) -> np.ndarray:
    s = inference.make_session(model, 1)
    return inference.run_session(s, x)


def test_int8_model_is_close_to_float_and_deterministic():
    fm = _tiny_model()
    cal = _images(1)
    q1, q2 = quantize_model(fm, cal), quantize_model(fm, cal)
    assert q1 == q2  # MinMax calibration: the same bytes for the same inputs
    ops = quantized_ops(q1)
    assert ops.get("QLinearConv", 0) == 3 and "Conv" not in ops
    x = _images(2, 10)
    a, b = _run(fm, x), _run(q1, x)
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.98
    assert not np.allclose(a, b, atol=1e-6)  # it really is another model
    # other calibration images: another model
    assert quantize_model(fm, _images(3)) != q1


def test_quantization_errors_are_one_line():
    with pytest.raises(QuantizationError, match="no calibration images"):
        quantize_model(_tiny_model(), np.zeros((0, 32, 48, 3), np.uint8))
    with pytest.raises(QuantizationError, match="cannot quantize"):
        quantize_model(b"not an onnx model", _images(1))


def test_calibration_sample_is_even_and_deterministic():
    paths = [f"f{i:04d}.jpg" for i in range(1000)]
    s = calibration_sample(paths, 5)
    assert s == ["f0000.jpg", "f0250.jpg", "f0500.jpg", "f0749.jpg", "f0999.jpg"]
    assert s == calibration_sample(paths, 5)
    assert calibration_sample(paths[:3], 5) == paths[:3]


def test_int8_features_have_their_own_key(tmp_path, tiny_dataset):
    from carttrack.data import load_dataset
    v = load_dataset(tiny_dataset).video(0)
    f32 = EfficientNetLite0(cache_dir=tmp_path)
    q8 = EfficientNetLite0(cache_dir=tmp_path, precision="int8", calibration=v.image_paths[:4])
    q8b = EfficientNetLite0(cache_dir=tmp_path, precision="int8", calibration=v.image_paths[1:5])
    assert "precision" not in f32.params  # the float key is the one it always was
    assert q8.params["precision"] == "int8" and q8.params != f32.params and q8.params != q8b.params
    assert FeatureStore(q8, tmp_path).folder() != FeatureStore(f32, tmp_path).folder()
    with pytest.raises(ValueError, match="calibration"):
        EfficientNetLite0(precision="int8")
    with pytest.raises(ValueError, match="ONNX Runtime"):
        EfficientNetLite0(backend="torch", precision="int8", calibration=v.image_paths[:4])
    with pytest.raises(ValueError, match="precision"):
        EfficientNetLite0(precision="int4", calibration=v.image_paths[:4])
    with pytest.raises(ValueError, match="calibration"):
        EfficientNetLite0(calibration=v.image_paths[:4])  # accepted and ignored otherwise


@NO_VNNI
def test_int8_extractor_end_to_end(tmp_path, tiny_dataset, monkeypatch):
    """The real EfficientNet-Lite0 quantized once into the cache (atomically), then
    loaded from it; its descriptors close to the float ones."""
    from carttrack.data import load_dataset
    v = load_dataset(tiny_dataset).video(0)
    q8 = EfficientNetLite0(cache_dir=tmp_path, precision="int8", calibration=v.image_paths[:8])
    a = q8.extract(v.image_paths[:6], v.names[:6])
    b = EfficientNetLite0(cache_dir=tmp_path).extract(v.image_paths[:6], v.names[:6])
    assert a.shape == (6, 1280) and a.dtype == np.float32
    assert ((a * b).sum(1)).min() > 0.95
    files = sorted((tmp_path / "models" / "onnx").glob("*int8*.onnx"))
    assert len(files) == 1 and not list((tmp_path / "models" / "onnx").glob(".*.tmp"))
    import carttrack.quantize as quantize

    def no_quantize(*_a, **_k):
        raise AssertionError("quantized again although the model is cached")
    monkeypatch.setattr(quantize, "quantize_model", no_quantize)
    again = EfficientNetLite0(cache_dir=tmp_path, precision="int8", calibration=v.image_paths[:8])
    np.testing.assert_array_equal(again.extract(v.image_paths[:6], v.names[:6]), a)


@NO_VNNI
def test_run_video_int8_reaches_query_and_calibration_pairs(tmp_path, tiny_dataset):
    """``run_video(cnn_precision="int8")``: the query and every calibration pair on the
    int8 features (calibrated on the reference videos' frames); only for localizer cnn."""
    from carttrack.data import load_dataset
    from carttrack.protocol import calibration_pairs, reference_for
    from carttrack.quantize import calibration_sample
    from carttrack.run import run_video
    ds = load_dataset(tiny_dataset)
    vid = ds.labelled_ids[0]
    refs = reference_for(ds, vid)
    res = run_video(ds, vid, "cnn", "none", k=3, cache_dir=tmp_path, verify=False, odometry=False,
                    cnn_precision="int8")
    cal = calibration_sample([p for r in refs for p in r.image_paths])
    q8 = EfficientNetLite0(cache_dir=tmp_path, precision="int8", calibration=cal)
    assert FeatureStore(q8, tmp_path).folder().name in res.measurements.source
    pairs = calibration_pairs("cnn", refs, tmp_path, 3, localizer_options={"precision": "int8", "calibration": cal})
    assert pairs and all(FeatureStore(q8, tmp_path).folder().name in m.source for m, _ in pairs)
    float_pairs = calibration_pairs("cnn", refs, tmp_path, 3)
    assert all(FeatureStore(q8, tmp_path).folder().name not in m.source for m, _ in float_pairs)
    with pytest.raises(ValueError, match="localizer cnn only"):
        run_video(ds, vid, "fisher", "none", k=3, cache_dir=tmp_path, verify=False, cnn_precision="int8")
