"""Fine-tuning EfficientNet-Lite0's last stage(s) on cached activations (for PoseNet).

Training a CNN end to end on 10k images is out of reach on 2 CPU cores, but most of
EfficientNet-Lite0 can stay frozen: the activations *below* the trained blocks are
computed once per image and cached, and every epoch runs only the trained top.

* :class:`StageInputExtractor` (a :class:`carttrack.features.FeatureExtractor`): the
  input of block ``block`` (15 = the last stage, (192, 4, 8) maps for 256x144 frames;
  11 = the last two stages, (112, 9, 16)), float16, flattened. The frozen bottom runs
  on ONNX Runtime (exported once per key into ``CACHE/models/onnx``, verified against
  PyTorch, written atomically; about 10x faster than eager PyTorch here). Cached by
  :class:`carttrack.features.FeatureStore`: content-keyed on the images, atomic.
* **augmentation**: ``variant`` 0 is the plain image; variant ``k >= 1`` is a
  deterministic random small crop (side ``scale`` in [aug_scale, 1] of the frame,
  anywhere in it: a zoom of at most ``1/aug_scale`` and a shift of at most
  ``1 - aug_scale`` of the frame), resized back, with colour jitter (brightness,
  contrast and saturation each scaled by a factor in [1 - aug_jitter, 1 + aug_jitter]);
  never a flip (it would mirror the store). The draw depends only on (seed, variant,
  frame name), so it is the same in every run and every batch layout. Each variant is
  its own cache entry; training draws one variant per image per epoch.
* :class:`FineTuneNet`: a trainable copy of blocks ``block..15`` + head conv (BatchNorm
  statistics frozen and folded into the convolutions, no drop-connect), then a *spatial* regression head on the
  (1280, 4, 8) maps: 1x1 conv to ``reduce_ch`` channels + ReLU, flattened (the layout of
  the image is kept, not pooled away), dropout, ``hidden``-unit FC + ReLU (PoseNet's
  internal features), dropout, FC to (x, y, u, v).
"""
from __future__ import annotations

import contextlib
import io
import logging
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..cache import atomic_write_bytes, stable_hash

log = logging.getLogger(__name__)

BLOCKS = (11, 15)  # where the trained top may start: the last two stages, or the last one
VERIFY_ATOL_REL = 1e-3  # max |ORT - torch| / max |torch| over the verification batch


@dataclass(frozen=True)
class AugmentSpec:
    scale: float = 0.85   # smallest crop side, as a fraction of the frame
    jitter: float = 0.2   # brightness / contrast / saturation factors in [1 - j, 1 + j]

    def __post_init__(self):
        if not 0.5 <= self.scale <= 1.0:
            raise ValueError(f"aug_scale must be in [0.5, 1] (got {self.scale})")
        if not 0.0 <= self.jitter < 1.0:
            raise ValueError(f"aug_jitter must be in [0, 1) (got {self.jitter})")


def augment_image(rgb: np.ndarray, name: str, variant: int, seed: int, spec: AugmentSpec) -> np.ndarray:
    """Variant ``variant`` of a uint8 RGB frame (0: unchanged); deterministic in
    (seed, variant, name). Crop + resize back (no flip), then colour jitter."""
    if variant == 0:
        return rgb
    rng = np.random.default_rng([int(seed), int(variant), zlib.crc32(name.encode())])
    h, w = rgb.shape[:2]
    s = rng.uniform(spec.scale, 1.0)
    cw, ch = max(1, int(round(w * s))), max(1, int(round(h * s)))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    img = cv2.resize(rgb[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    b, c, sat = rng.uniform(1 - spec.jitter, 1 + spec.jitter, 3)
    gray = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = (img - gray.mean()) * c + gray.mean()                       # contrast
    gray = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = gray[..., None] + (img - gray[..., None]) * sat             # saturation
    img = img * b                                                     # brightness
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _bottom(m, block: int):
    """(B, 3, H, W) normalised -> input of block ``block``."""
    def run(x):
        x = m._swish(m._bn0(m._conv_stem(x)))
        for b in m._blocks[:block]:
            x = b(x)
        return x
    return run


class StageInputExtractor:
    """The cached input of EfficientNet-Lite0's block ``block`` (float16, flattened),
    of augmentation variant ``variant`` (0: the plain image)."""

    def __init__(self, block: int = 15, variant: int = 0, aug: AugmentSpec = AugmentSpec(), seed: int = 0,
                 base=None, cache_dir: Path | None = None, threads: int | None = 2, batch_size: int = 16):
        from ..features import EfficientNetLite0
        if block not in BLOCKS:
            raise ValueError(f"finetune_from must be one of {BLOCKS} (got {block})")
        if variant < 0:
            raise ValueError("variant must be >= 0")
        self.block, self.variant, self.aug, self.seed = int(block), int(variant), aug, int(seed)
        self.base = base if base is not None else EfficientNetLite0(backend="torch", cache_dir=cache_dir)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.threads, self.batch_size = threads, int(batch_size)
        self.name = f"effnet-lite0-b{self.block}-in"
        self._session = None
        self._shape = None

    @property
    def params(self) -> dict:
        p = {**self.base.params, "pool": None, "l2": False, "layer": f"blocks[{self.block}].input",
             "dtype": "float16", "variant": self.variant, "v": 1}
        if self.variant:
            p["aug"] = {"scale": self.aug.scale, "jitter": self.aug.jitter, "seed": self.seed}
        return p

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, h, w) of the cached maps."""
        if self._shape is None:
            import torch
            w, h = self.base.size_wh
            with torch.inference_mode():
                self._shape = tuple(_bottom(self.base.model(), self.block)(torch.zeros(1, 3, h, w)).shape[1:])
        return self._shape

    @property
    def dim(self) -> int:
        return int(np.prod(self.shape))

    def torch_maps(self, batch_rgb: np.ndarray) -> np.ndarray:
        import torch
        x = torch.from_numpy(np.ascontiguousarray(batch_rgb)).permute(0, 3, 1, 2).float().div_(255.0)
        mean = torch.tensor(self.base.MEAN).view(1, 3, 1, 1)
        std = torch.tensor(self.base.STD).view(1, 3, 1, 1)
        with torch.inference_mode():
            return _bottom(self.base.model(), self.block)((x - mean) / std).numpy()

    def _export(self) -> bytes:
        import torch
        m = self.base.model()
        bottom = _bottom(m, self.block)
        mean = torch.tensor(self.base.MEAN).view(1, 3, 1, 1) * 255.0
        std = torch.tensor(self.base.STD).view(1, 3, 1, 1) * 255.0

        class Bottom(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.net = m
                self.register_buffer("mean", mean)
                self.register_buffer("std", std)

            def forward(self, images):
                return bottom((images.permute(0, 3, 1, 2).float() - self.mean) / self.std)

        from ..inference import OPSET
        w, h = self.base.size_wh
        buf = io.BytesIO()
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), torch.inference_mode():
            warnings.simplefilter("ignore")
            torch.onnx.export(Bottom().eval(), (torch.zeros((2, h, w, 3), dtype=torch.uint8),), buf, dynamo=False,
                              opset_version=OPSET, input_names=["images"], output_names=["maps"],
                              dynamic_axes={"images": {0: "batch"}, "maps": {0: "batch"}})
        return buf.getvalue()

    def session(self):
        """ONNX Runtime session of the frozen bottom: from the cache, else exported,
        verified against PyTorch and written atomically."""
        if self._session is not None:
            return self._session
        from ..inference import OPSET, ModelExportError, make_session, model_key, verification_batch
        key = f"{self.name}-" + stable_hash({"base": model_key(self.base.params), "block": self.block,
                                             "opset": OPSET, "graph": "uint8-nhwc-stage-input", "v": 1})
        path = self.cache_dir / "models" / "onnx" / f"{key}.onnx" if self.cache_dir is not None else None
        if path is not None and path.is_file():
            try:
                self._session = make_session(path, self.threads)
                return self._session
            except Exception as e:  # noqa: BLE001 - a damaged file: export again
                log.warning("unreadable ONNX model %s (%s): exporting again", path, type(e).__name__)
        data = self._export()
        sess = make_session(data, self.threads)
        batch = verification_batch(self.base.size_wh)
        ref = self.torch_maps(batch)
        got = sess.run(None, {"images": batch})[0]
        diff = float(np.max(np.abs(got - ref)) / max(float(np.max(np.abs(ref))), 1e-12)) \
            if got.shape == ref.shape else float("inf")
        if not diff <= VERIFY_ATOL_REL:
            raise ModelExportError(f"ONNX Runtime output of {self.name} differs from PyTorch by {diff:.3g} "
                                   f"(relative, > {VERIFY_ATOL_REL:g}) on the verification batch: export rejected")
        if path is not None:
            atomic_write_bytes(path, data)
        self._session = sess
        return sess

    def extract(self, image_paths, names=None, progress=False) -> np.ndarray:
        from tqdm.auto import tqdm

        from ..features import read_image_rgb
        names = list(names) if names is not None else [Path(p).name for p in image_paths]
        out = np.empty((len(image_paths), self.dim), np.float16)
        sess = self.session()
        bs = self.batch_size
        with tqdm(total=len(image_paths), desc=f"features {self.name} v{self.variant}", unit="img",
                  disable=not progress, leave=False) as bar:
            for s in range(0, len(image_paths), bs):
                batch = np.stack([augment_image(read_image_rgb(p, n, self.base.size_wh), n, self.variant,
                                                self.seed, self.aug)
                                  for p, n in zip(image_paths[s:s + bs], names[s:s + bs])])
                f = sess.run(None, {"images": batch})[0]
                out[s:s + len(batch)] = f.reshape(len(batch), -1).astype(np.float16)
                bar.update(len(batch))
        return out


def _fold_bn(weight, bn):
    """(weight, bias) of a bias-free conv followed by an eval-mode BatchNorm, folded into one."""
    import torch
    with torch.no_grad():
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        w = weight * scale.view(-1, *([1] * (weight.dim() - 1)))
        b = bn.bias - bn.running_mean * scale
    return w.clone(), b.clone()


def _top_modules():
    """The trainable top, built from the pretrained EfficientNet-Lite0 modules with every
    BatchNorm folded into its convolution (BN statistics are frozen in fine-tuning, so
    this is the same function; it trains about twice as fast on a CPU). The 1x1
    convolutions run as matrix products on channels-last tensors (B, H, W, C)."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    class PointwiseBN(nn.Module):
        def __init__(self, conv, bn):
            super().__init__()
            w, b = _fold_bn(conv.weight, bn)
            self.weight = nn.Parameter(w.flatten(1))
            self.bias = nn.Parameter(b)

        def forward(self, x):  # (B, H, W, Cin) -> (B, H, W, Cout)
            return F.linear(x, self.weight, self.bias)

    class FoldedMBConv(nn.Module):
        def __init__(self, blk):
            super().__init__()
            a = blk._block_args
            self.expand = PointwiseBN(blk._expand_conv, blk._bn0) if a.expand_ratio != 1 else None
            w, b = _fold_bn(blk._depthwise_conv.weight, blk._bn1)
            self.dw_weight, self.dw_bias = nn.Parameter(w), nn.Parameter(b)
            self.dw_pad = blk._depthwise_conv.static_padding
            stride = a.stride if isinstance(a.stride, int) else a.stride[0]
            self.stride = int(stride)
            self.project = PointwiseBN(blk._project_conv, blk._bn2)
            self.skip = bool(blk.id_skip and self.stride == 1 and a.input_filters == a.output_filters)
            if getattr(blk, "has_se", False):
                raise ValueError("squeeze-and-excitation blocks are not supported (EfficientNet-Lite has none)")

        def forward(self, x):  # (B, H, W, C)
            h = torch.clamp(self.expand(x), 0.0, 6.0) if self.expand is not None else x
            h = self.dw_pad(h.permute(0, 3, 1, 2))
            h = F.conv2d(h, self.dw_weight, self.dw_bias, self.stride, groups=h.shape[1])
            h = torch.clamp(h, 0.0, 6.0).permute(0, 2, 3, 1)
            h = self.project(h)
            return h + x if self.skip else h

    return PointwiseBN, FoldedMBConv


def make_finetune_net(base_model, block: int, shape: tuple[int, int, int], reduce_ch: int, hidden: int,
                      dropout: float, p_mean, p_scale):
    """The trainable top (blocks ``block..15`` + head conv, initialised from the
    pretrained ones, BatchNorm folded) and the spatial regression head; eats flattened
    stage inputs (C, h, w)."""
    import torch
    from torch import nn

    PointwiseBN, FoldedMBConv = _top_modules()

    class FineTuneNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.in_shape = tuple(int(s) for s in shape)
            self.blocks = nn.ModuleList(FoldedMBConv(b) for b in base_model._blocks[block:])
            self.conv_head = PointwiseBN(base_model._conv_head, base_model._bn1)
            with torch.no_grad():
                h, w = self.backbone(torch.zeros(1, *self.in_shape)).shape[2:]
            self.register_buffer("p_mean", torch.as_tensor(np.asarray(p_mean, np.float32)))
            self.register_buffer("p_scale", torch.as_tensor(np.asarray(p_scale, np.float32)))
            self.reduce = nn.Linear(1280, reduce_ch)  # a 1x1 conv on the channels-last maps
            self.drop = nn.Dropout(dropout)
            self.fc1 = nn.Linear(reduce_ch * h * w, hidden)
            self.fc2 = nn.Linear(hidden, 4)

        def backbone_parameters(self):
            return [p for mod in (*self.blocks, self.conv_head) for p in mod.parameters()]

        def head_parameters(self):
            return [p for mod in (self.reduce, self.fc1, self.fc2) for p in mod.parameters()]

        def _top(self, x):  # flattened (C, h, w) -> (B, h, w, 1280)
            x = x.view(len(x), *self.in_shape).permute(0, 2, 3, 1)
            for b in self.blocks:
                x = b(x)
            return torch.clamp(self.conv_head(x), 0.0, 6.0)

        def backbone(self, x):
            """(B, 1280, h, w) maps: EfficientNet-Lite0's last feature maps."""
            return self._top(x).permute(0, 3, 1, 2)

        def internal(self, x):
            z = torch.relu(self.reduce(self._top(x))).flatten(1)
            return torch.relu(self.fc1(self.drop(z)))

        def from_internal(self, h):
            o = self.fc2(self.drop(h))
            return torch.cat([self.p_mean + self.p_scale * o[:, :2], o[:, 2:]], dim=1)

        def forward(self, x):
            return self.from_internal(self.internal(x))

    return FineTuneNet()


@contextlib.contextmanager
def torch_compute(threads: int | None):
    """Fixed torch threads and deterministic algorithms for a block; restored after."""
    import torch
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    if threads:
        torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.use_deterministic_algorithms(old_det)
