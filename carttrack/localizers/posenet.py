"""POSENET 3-DOF: pose regression from the image, and 1-NN on its internal features.

**The default** (since 2026-12-17, ``evaluation/results_posenet_cosine25.md``) fine-tunes
EfficientNet-Lite0's last stage: ``finetune_from=15``, ``hidden=512``, ``epochs=25`` with
the cosine learning-rate decay, ``betas=(62.5,)`` (below). Pooled over the five
leave-one-video-out folds it beat the 15-epoch constant-rate configuration before it
(:data:`FINETUNED_E15`, ``evaluation/results_posenet_e15.md``; that one beat the frozen
head on every fold): PoseNet 2.66 -> 2.22 m, 8.3 -> 7.5 deg (better on every fold), SVR
POSENET 1.99 -> 1.90 m (better on four folds of five).

The frozen head (:data:`FROZEN_HEAD`, the default until 2026-12-16; pass those options, e.g.
``--option finetune_from=null --option hidden=1024 --option epochs=30 --option
'betas=[500,250,125,62.5]' --option 'lr_schedule="constant"'``, for its cached models): EfficientNet-Lite0 stays **frozen
entirely** (through its last stage and head conv) and only a regression head is trained,
on the cached global 1280-D descriptors of :class:`carttrack.features.FeatureStore`:

    standardise(1280) -> Linear(1280, hidden) -> ReLU -> Dropout -> Linear(hidden, 4)
    p = mean_p + scale_p * out[:2]  (metres),  q = out[2:]  (heading (u, v))

Loss ``||p - p_hat|| + beta * ||q - q_hat||`` (PoseNet's), Adam with lr 1e-3. The
predicted (u, v) is renormalised at test time. ``beta`` is chosen from
{500, 250, 125, 62.5} on a validation video (the last reference video, held out from
training): for each beta the head is trained on the other reference videos and
scored on the validation video every epoch by ``pe_mean_m + oe_mean_deg / 10``
(10 degrees weigh as much as one metre); the best (beta, epoch) wins. The final head
is retrained on *all* reference videos with that beta for that many epochs. The
covariance of the measurements is calibrated from the validation residuals of the
selected validation model (trained without the validation video, so it is honest).

``finetune_from=15`` (or 11) instead trains EfficientNet-Lite0's top from the images:
block 15 (or blocks 11-15) and the head conv, on cached stage inputs of the image and of
``aug_variants`` augmented copies (see :mod:`carttrack.localizers.finetune`), with a
spatial head on the (1280, 4, 8) maps (1x1 conv to ``reduce_ch`` + ReLU, flattened,
dropout, ``hidden`` + ReLU, dropout, 4); the same loss, beta / epoch selection and final
retrain. Adam lr ``lr`` for the head and ``finetune_lr`` for the blocks.

``lr_schedule`` (both paths): ``constant`` (every epoch at ``lr`` / ``finetune_lr``) or
``cosine`` (the default; ``torch.optim.lr_scheduler.CosineAnnealingLR`` stepped per
epoch over ``epochs``: epoch ``e`` (0-based) runs at ``lr * (1 + cos(pi e / epochs)) / 2``,
both parameter groups). The horizon is always ``epochs`` (the validation run's length), so
the final retrain for the selected ``best_epoch`` epochs follows the same rates as the
validation model it copies, truncated. ``constant`` stays out of the cache key, so the
models cached before the option existed keep their keys.

``cov_method`` picks how the validation residuals (kept with the model) become the
covariance (:func:`carttrack.localizers.training.calibrate_cov`); it names the source,
not the model. ``cov_scale`` (``"nn-disagreement"``, the default, or ``"constant"``) scales
that covariance per frame by the disagreement between the regressed position and the 1-NN
reference frame in the internal features (:mod:`carttrack.localizers.disagreement`,
fitted on the same validation video); it names the source too.

The penultimate activations (``hidden``-D, after ReLU, L2-normalised) are the
"internal features": :class:`PoseNetNNLocalizer` retrieves on them (1-NN POSENET)
and the SVR localizer regresses on them (SVR POSENET).
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..cache import stable_hash
from ..data import Video
from ..errors import ConfigError
from ..features import FeatureStore
from ..measurement import Measurements
from .training import (COV_METHODS, DEFAULT_COV_METHOD, ModelCache, calibrate_cov, labels_xyuv, pick_validation,
                      regression_measurements, residuals, seed_everything, state_dict_nbytes, validation_measurements,
                      xyuv_to_pose)
from ..metrics import orientation_error_deg, position_error_m
from .disagreement import DEFAULT_COV_SCALE, DisagreementCov, check_cov_scale
from .retrieval import RetrievalIndex, RetrievalSearch

log = logging.getLogger(__name__)

BETAS = (500.0, 250.0, 125.0, 62.5)
LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class PoseNetConfig:
    hidden: int = 512
    dropout: float = 0.3
    epochs: int = 25
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    betas: tuple = (62.5,)            # the beta every fold picked (frozen head: from BETAS; fine-tuned: from 125, 62.5)
    val_deg_per_m: float = 10.0
    # fine-tuning (None: EfficientNet-Lite0 frozen, the head eats the global descriptor)
    finetune_from: int | None = 15    # 15: train the last stage + head conv; 11: the last two stages
    finetune_lr: float = 1e-4         # Adam lr of the fine-tuned blocks (the head uses ``lr``)
    reduce_ch: int = 32               # 1x1 conv channels of the spatial head
    aug_variants: int = 3             # cached augmented variants per image (besides the plain one)
    aug_scale: float = 0.85
    aug_jitter: float = 0.2
    threads: int = 2                  # torch threads while training
    lr_schedule: str = "cosine"       # or "constant": cosine decays to ~0 at epoch ``epochs`` (see the module doc)

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"posenet option lr_schedule must be one of {', '.join(LR_SCHEDULES)} "
                             f"(got {self.lr_schedule!r})")


# The frozen head, the default PoseNet before 2026-12-16: these options give its cache keys.
FROZEN_HEAD = {"finetune_from": None, "hidden": 1024, "epochs": 30, "betas": BETAS, "lr_schedule": "constant"}
# The fine-tuned default of 2026-12-16 (15 epochs at a constant rate): these options give its cache keys.
FINETUNED_E15 = {"finetune_from": 15, "hidden": 512, "epochs": 15, "betas": (62.5,), "lr_schedule": "constant"}

FINETUNE_KEYS = ("finetune_from", "finetune_lr", "reduce_ch", "aug_variants", "aug_scale", "aug_jitter", "threads")


def cfg_key(cfg: PoseNetConfig) -> dict:
    """The config's part of the cache key: the fine-tuning fields only when fine-tuning
    (so the frozen-head models keep their keys)."""
    d = asdict(cfg)
    if cfg.finetune_from is None:
        for k in FINETUNE_KEYS:
            d.pop(k)
    if cfg.lr_schedule == "constant":  # the rate before the option existed: the old keys
        d.pop("lr_schedule")
    return d


def lr_scheduler(opt, cfg: PoseNetConfig):
    """The per-epoch scheduler of ``cfg.lr_schedule`` on ``opt`` (None: constant rate).
    The horizon is ``cfg.epochs`` whatever the run's length, so a shorter run (the final
    retrain for ``best_epoch`` epochs) sees the first rates of the full one."""
    if cfg.lr_schedule == "constant":
        return None
    import torch
    return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=int(cfg.epochs))


def val_score(pe_m: np.ndarray, oe_deg: np.ndarray, deg_per_m: float = 10.0) -> float:
    return float(np.mean(pe_m) + np.mean(oe_deg) / deg_per_m)


def make_net(in_dim: int, cfg: PoseNetConfig, x_mean, x_std, p_mean, p_scale):
    import torch
    from torch import nn

    class PoseHead(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("x_mean", torch.as_tensor(np.asarray(x_mean, np.float32)))
            self.register_buffer("x_std", torch.as_tensor(np.asarray(x_std, np.float32)))
            self.register_buffer("p_mean", torch.as_tensor(np.asarray(p_mean, np.float32)))
            self.register_buffer("p_scale", torch.as_tensor(np.asarray(p_scale, np.float32)))
            self.fc1 = nn.Linear(in_dim, cfg.hidden)
            self.drop = nn.Dropout(cfg.dropout)
            self.fc2 = nn.Linear(cfg.hidden, 4)

        def internal(self, x):
            return torch.relu(self.fc1((x - self.x_mean) / self.x_std))

        def from_internal(self, h):
            o = self.fc2(self.drop(h))
            return torch.cat([self.p_mean + self.p_scale * o[:, :2], o[:, 2:]], dim=1)

        def forward(self, x):
            return self.from_internal(self.internal(x))

    return PoseHead()


def _predict(net, X: np.ndarray, chunk: int = 1024) -> np.ndarray:
    import torch
    net.eval()
    with torch.no_grad():
        return np.concatenate([net(torch.from_numpy(np.ascontiguousarray(X[s:s + chunk])).float()).numpy()
                               for s in range(0, len(X), chunk)]) if len(X) else np.empty((0, 4), np.float32)


def _l2n(f: np.ndarray) -> np.ndarray:
    return (f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _predict_internal(net, X: np.ndarray, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_predict` and :func:`_internal` from one pass of the network (the same values)."""
    import torch
    net.eval()
    preds, feats = [], []
    with torch.no_grad():
        for s in range(0, len(X), chunk):
            h = net.internal(torch.from_numpy(np.ascontiguousarray(X[s:s + chunk])).float())
            preds.append(net.from_internal(h).numpy())
            feats.append(h.numpy())
    if not preds:
        return np.empty((0, 4), np.float32), np.empty((0, 0), np.float32)
    return np.concatenate(preds), _l2n(np.concatenate(feats))


def _internal(net, X: np.ndarray, chunk: int = 1024) -> np.ndarray:
    import torch
    net.eval()
    with torch.no_grad():
        f = np.concatenate([net.internal(torch.from_numpy(np.ascontiguousarray(X[s:s + chunk])).float()).numpy()
                            for s in range(0, len(X), chunk)])
    return _l2n(f)


def _pose_loss(out, y, beta: float):
    """PoseNet's loss: ||p - p^|| + beta ||q - q^|| (batch mean)."""
    return ((out[:, :2] - y[:, :2]).norm(dim=1) + beta * (out[:, 2:] - y[:, 2:]).norm(dim=1)).mean()


def train_finetune(Xs: list[np.ndarray], Y: np.ndarray, beta: float, cfg: PoseNetConfig, seed: int, epochs: int,
                   base_model, shape: tuple[int, int, int], val: tuple[np.ndarray, Video] | None = None,
                   progress: bool = False) -> tuple[dict, list[float]]:
    """Fine-tune the top of EfficientNet-Lite0 + the spatial head on cached stage inputs.
    ``Xs``: one (N, D) float16 array per cached variant (0: plain), rows aligned with
    ``Y``; each epoch draws one variant per image. With ``val`` returns the state of the
    best validation epoch and the per-epoch scores; else the last state."""
    import torch

    from .finetune import make_finetune_net, torch_compute
    with torch_compute(cfg.threads):
        rng = seed_everything(seed)
        p_mean, p_scale = Y[:, :2].mean(0), Y[:, :2].std(0) + 1e-6
        net = make_finetune_net(base_model, cfg.finetune_from, shape, cfg.reduce_ch, cfg.hidden, cfg.dropout,
                                p_mean, p_scale)
        opt = torch.optim.Adam([{"params": net.backbone_parameters(), "lr": cfg.finetune_lr},
                                {"params": net.head_parameters(), "lr": cfg.lr}], weight_decay=cfg.weight_decay)
        sched = lr_scheduler(opt, cfg)
        Yt = torch.from_numpy(np.ascontiguousarray(Y, np.float32))
        n = len(Y)
        scores: list[float] = []
        best_state, best = None, np.inf
        for ep in range(epochs):
            t0 = time.perf_counter()
            lrs = [g["lr"] for g in opt.param_groups]
            net.train()
            perm = rng.permutation(n)
            var = rng.integers(len(Xs), size=n)
            tot = 0.0
            for s in range(0, n, cfg.batch):
                b = perm[s:s + cfg.batch]
                x = np.empty((len(b), Xs[0].shape[1]), np.float32)
                for k in range(len(Xs)):
                    m = var[b] == k
                    if m.any():
                        x[m] = Xs[k][b[m]]
                loss = _pose_loss(net(torch.from_numpy(x)), Yt[torch.from_numpy(b)], beta)
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += float(loss.detach()) * len(b)
            if sched is not None:
                sched.step()
            msg = f"epoch {ep + 1}/{epochs} loss {tot / max(n, 1):.3f} ({time.perf_counter() - t0:.0f} s)"
            if sched is not None:
                msg += f" lr {lrs[0]:.3g}/{lrs[1]:.3g}"
            if val is not None:
                pos, head = xyuv_to_pose(_predict(net, val[0], 256))
                pe, oe = position_error_m(pos, val[1].pos_m), orientation_error_deg(head, val[1].heading_rad)
                sc = val_score(pe, oe, cfg.val_deg_per_m)
                scores.append(sc)
                msg += f", validation {np.mean(pe):.2f} m {np.mean(oe):.1f} deg score {sc:.3f}"
                if sc < best:
                    best = sc
                    best_state = {k: v.clone() for k, v in net.state_dict().items()}
            log.info("posenet finetune beta=%g %s", beta, msg)
            if progress:
                print(f"  posenet finetune beta={beta:g} {msg}", flush=True)
        state = best_state if best_state is not None else {k: v.clone() for k, v in net.state_dict().items()}
    return state, scores


def train_posenet(X: np.ndarray, Y: np.ndarray, beta: float, cfg: PoseNetConfig, seed: int, epochs: int,
                  val: tuple[np.ndarray, Video] | None = None) -> tuple[dict, list[float]]:
    """Train one head. With ``val`` = (features, video) returns the state of the best
    validation epoch and the per-epoch validation scores; else the last state."""
    import torch
    seed_everything(seed)
    x_mean, x_std = X.mean(0), X.std(0) + 1e-6
    p_mean, p_scale = Y[:, :2].mean(0), Y[:, :2].std(0) + 1e-6
    net = make_net(X.shape[1], cfg, x_mean, x_std, p_mean, p_scale)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = lr_scheduler(opt, cfg)
    Xt = torch.from_numpy(np.ascontiguousarray(X, np.float32))
    Yt = torch.from_numpy(np.ascontiguousarray(Y, np.float32))
    g = torch.Generator().manual_seed(seed)
    scores: list[float] = []
    best_state, best = None, np.inf
    for ep in range(epochs):
        net.train()
        perm = torch.randperm(len(Xt), generator=g)
        for s in range(0, len(perm), cfg.batch):
            b = perm[s:s + cfg.batch]
            out = net(Xt[b])
            y = Yt[b]
            loss = ((out[:, :2] - y[:, :2]).norm(dim=1) + beta * (out[:, 2:] - y[:, 2:]).norm(dim=1)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if sched is not None:
            sched.step()
        if val is not None:
            pos, head = xyuv_to_pose(_predict(net, val[0]))
            sc = val_score(position_error_m(pos, val[1].pos_m), orientation_error_deg(head, val[1].heading_rad),
                           cfg.val_deg_per_m)
            scores.append(sc)
            if sc < best:
                best = sc
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
    state = best_state if best_state is not None else {k: v.clone() for k, v in net.state_dict().items()}
    return state, scores


class PoseNetLocalizer:
    """Per-frame pose regression (K=1 with a calibrated covariance)."""

    kind = "regression"

    def __init__(self, store: FeatureStore, name: str = "posenet", seed: int = 0, cache_dir=None,
                 progress: bool = False, val_video: int | None = None, cov_method: str = DEFAULT_COV_METHOD,
                 cov_scale: str = DEFAULT_COV_SCALE, **cfg):
        if "betas" in cfg:
            cfg["betas"] = tuple(float(b) for b in cfg["betas"])
        self.store = store
        self.name = name
        self.seed = int(seed)
        self.cfg = PoseNetConfig(**cfg)
        self.val_video = val_video
        if cov_method not in COV_METHODS:
            raise ValueError(f"unknown cov_method {cov_method!r}; choose from {', '.join(COV_METHODS)}")
        self.cov_method = cov_method
        self.cov_scale = check_cov_scale(cov_scale)
        self.per_frame_cov: DisagreementCov | None = None
        self.models = ModelCache(cache_dir if cache_dir is not None else store.cache_dir)
        self.progress = progress
        self.net = None
        self.val_net = None
        self.cov: np.ndarray | None = None
        self.selection: dict = {}
        self.train_cpu_s = 0.0
        self.train_wall_s = 0.0
        self.trained = False
        self.stage_stores: list[FeatureStore] = []
        if self.cfg.finetune_from is not None:
            from .finetune import AugmentSpec, StageInputExtractor
            if self.cfg.aug_variants < 0:
                raise ValueError("aug_variants must be >= 0")
            aug = AugmentSpec(self.cfg.aug_scale, self.cfg.aug_jitter)
            self.stage_stores = [FeatureStore(StageInputExtractor(self.cfg.finetune_from, k, aug, self.seed,
                                                                  cache_dir=store.cache_dir, threads=self.cfg.threads),
                                              store.cache_dir, progress)
                                 for k in range(self.cfg.aug_variants + 1)]

    def train_params(self) -> dict:
        p = {"cfg": cfg_key(self.cfg), "seed": self.seed, "val_video": self.val_video,
             "features": self.store.extractor.name, "features_params": self.store.extractor.params, "v": 1}
        if self.stage_stores:
            p["stage_features"] = [st.extractor.params for st in self.stage_stores]
        return p

    def _inputs(self, video: Video, variant: int = 0) -> np.ndarray:
        if self.stage_stores:
            return self.stage_stores[variant].video_features(video)
        return self.store.video_features(video)

    @property
    def _chunk(self) -> int:
        return 256 if self.stage_stores else 1024

    @property
    def source(self) -> str:
        """Names the model and (when not the original ``mcd``, constant) the covariance calibration."""
        p = self.train_params() if self.cov_method == "mcd" else {**self.train_params(), "cov": self.cov_method}
        if self.cov_scale != "constant":
            p = {**p, "cov_scale": self.cov_scale}
        return f"regression:posenet-{stable_hash(p)}"

    @property
    def model_nbytes(self) -> int:
        return state_dict_nbytes(self.net.state_dict()) if self.net is not None else 0

    def _net_from(self, state: dict):
        if self.stage_stores:
            from .finetune import make_finetune_net
            ex = self.stage_stores[0].extractor
            net = make_finetune_net(ex.base.model(), self.cfg.finetune_from, ex.shape, self.cfg.reduce_ch,
                                    self.cfg.hidden, self.cfg.dropout, state["p_mean"], state["p_scale"])
            net.load_state_dict(state)
            net.eval()
            return net
        net = make_net(state["x_mean"].numel(), self.cfg, state["x_mean"], state["x_std"], state["p_mean"],
                       state["p_scale"])
        net.load_state_dict(state)
        net.eval()
        return net

    def fit(self, reference: list[Video]) -> "PoseNetLocalizer":
        for v in reference:
            if not v.labelled:
                raise ValueError(f"reference video {v.video_id} has no labels")
        train_v, val_v = pick_validation(reference, self.val_video)
        params = self.train_params()
        path = self.models.path("posenet", params, self.models.reference_key(reference), "pt")
        blob = self.models.load_torch(path)
        self.trained = blob is None
        if blob is None:
            blob = self._train(reference, train_v, val_v)
            self.models.save_torch(path, blob)
        self.net = self._net_from(blob["state"])
        self.val_net = self._net_from(blob["val_state"])
        if "val_res" not in blob:  # cached before the residuals were kept: recompute them
            pos, head = xyuv_to_pose(_predict(self.val_net, self._inputs(val_v), self._chunk))
            blob["val_res"] = residuals(pos, head, val_v)
        self.val_residuals = np.asarray(blob["val_res"], float)
        self.cov = calibrate_cov(self.val_residuals, seed=self.seed, method=self.cov_method)
        self.train_cpu_s = float(blob["train_cpu_s"])
        self.train_wall_s = float(blob["train_wall_s"]) if "train_wall_s" in blob else 0.0
        self.selection = {"beta": float(blob["beta"]), "best_epoch": int(blob["best_epoch"]),
                          "val_video": int(blob["val_video"]),
                          "val_scores": {b: [round(float(s), 4) for s in row]
                                         for b, row in zip(self.cfg.betas, blob["val_scores"].numpy())}}
        if self.train_wall_s:
            self.selection["train_wall_s"] = round(self.train_wall_s, 1)
        self._split = (train_v, val_v)
        self._reference = list(reference)
        self.per_frame_cov = None  # fitted on the first localize (a feature provider never needs it)
        return self

    def validation_run(self) -> tuple[Measurements, Video, list[Video]]:
        """(the validation model's measurements of the validation video, that video, the
        training videos): a run against references that exclude it, as a query's is."""
        if self.net is None:
            raise RuntimeError("call fit() first")
        train_v, val_v = self._split
        pfc = self._per_frame_cov()
        cov = self.cov if pfc is None else pfc.validation_covariances(self.cov)
        return validation_measurements(val_v, self.val_residuals, cov, self.source), val_v, list(train_v)

    def _per_frame_cov(self) -> DisagreementCov | None:
        if self.cov_scale == "nn-disagreement" and self.per_frame_cov is None:
            train_v, val_v = self._split
            self.per_frame_cov = DisagreementCov.fit(
                self.cov, val_v, self.val_residuals, self.internal_features(val_v, True),
                train_v, [self.internal_features(v, True) for v in train_v],
                self._reference, [self.internal_features(v) for v in self._reference])
        return self.per_frame_cov

    def _train(self, reference: list[Video], train_v: list[Video], val_v: Video) -> dict:
        """Beta (and epoch count) on the validation video, then the final model on every
        reference video; returns the blob that is cached."""
        import torch
        t0, w0 = time.process_time(), time.perf_counter()
        Ytr = labels_xyuv(train_v)
        Xval = self._inputs(val_v)
        if self.stage_stores:
            ex = self.stage_stores[0].extractor
            base_model, shape = ex.base.model(), ex.shape
            nvar = len(self.stage_stores)
            Xtr = [np.concatenate([self._inputs(v, k) for v in train_v]) for k in range(nvar)]

            def train(X, Y, beta, epochs, val=None):
                return train_finetune(X, Y, beta, self.cfg, self.seed, epochs, base_model, shape, val, self.progress)
        else:
            Xtr = np.concatenate([self._inputs(v) for v in train_v])

            def train(X, Y, beta, epochs, val=None):
                return train_posenet(X, Y, beta, self.cfg, self.seed, epochs, val)
        runs = {}
        for beta in self.cfg.betas:
            state, scores = train(Xtr, Ytr, beta, self.cfg.epochs, (Xval, val_v))
            runs[beta] = (state, scores)
            log.info("posenet beta=%g best val score %.3f at epoch %d", beta, min(scores),
                     int(np.argmin(scores)) + 1)
            if self.progress:
                print(f"  posenet beta={beta:g}: best val score {min(scores):.3f} at epoch "
                      f"{int(np.argmin(scores)) + 1}", flush=True)
        del Xtr
        beta = min(runs, key=lambda b: min(runs[b][1]))
        best_epoch = int(np.argmin(runs[beta][1])) + 1
        val_state = runs[beta][0]
        val_net = self._net_from(val_state)
        pos, head = xyuv_to_pose(_predict(val_net, Xval, self._chunk))
        val_res = residuals(pos, head, val_v)
        cov = calibrate_cov(val_res, seed=self.seed)
        if self.stage_stores:
            X = [np.concatenate([self._inputs(v, k) for v in reference]) for k in range(len(self.stage_stores))]
        else:
            X = np.concatenate([self._inputs(v) for v in reference])
        state, _ = train(X, labels_xyuv(reference), beta, best_epoch)
        return {"state": state, "val_state": val_state, "cov": torch.as_tensor(cov), "val_res": torch.as_tensor(val_res),
                "beta": torch.tensor(beta), "best_epoch": torch.tensor(best_epoch),
                "val_scores": torch.tensor([runs[b][1] for b in self.cfg.betas]),
                "val_video": torch.tensor(val_v.video_id),
                "train_cpu_s": torch.tensor(time.process_time() - t0, dtype=torch.float64),
                "train_wall_s": torch.tensor(time.perf_counter() - w0, dtype=torch.float64)}

    # -- inference ----------------------------------------------------------------
    def predict(self, video: Video) -> np.ndarray:
        if self.net is None:
            raise RuntimeError("call fit() before localize()")
        return _predict(self.net, self._inputs(video), self._chunk)

    def localize(self, video: Video) -> Measurements:
        if self.net is None:
            raise RuntimeError("call fit() before localize()")
        pfc = self._per_frame_cov()
        if pfc is None:
            return regression_measurements(video, self.predict(video), self.cov, self.source)
        pred, feat = _predict_internal(self.net, self._inputs(video), self._chunk)
        return regression_measurements(video, pred, pfc.covariances(self.cov, xyuv_to_pose(pred)[0], feat),
                                       self.source)

    def localize_tc(self, video: Video, radius_m: float = 4.0) -> Measurements:
        raise ConfigError(f"the temporal constraint searches a retrieval index; {self.name} is a regressor")

    def internal_features(self, video: Video, validation_model: bool = False) -> np.ndarray:
        net = self.val_net if validation_model else self.net
        if net is None:
            raise RuntimeError("call fit() first")
        return _internal(net, self._inputs(video), self._chunk)

    # -- feature provider for SVR --------------------------------------------------
    def fit_split(self, reference: list[Video]):
        """(validation-model features, final-model features, training videos, validation video)."""
        self.fit(reference)
        train_v, val_v = self._split
        return (lambda v: self.internal_features(v, True)), self.internal_features, train_v, val_v


class PoseNetNNLocalizer(RetrievalSearch):
    """1-NN POSENET: retrieval on PoseNet's internal (penultimate) features."""

    def __init__(self, posenet: PoseNetLocalizer, k: int = 10, name: str = "posenet-nn"):
        if k < 1:
            raise ValueError("k must be at least 1")
        self.posenet = posenet
        self.k = int(k)
        self.name = name
        self.index: RetrievalIndex | None = None

    @property
    def source(self) -> str:
        return f"retrieval:posenet-internal-{stable_hash(self.posenet.train_params())}"

    @property
    def train_cpu_s(self) -> float:
        return self.posenet.train_cpu_s

    @property
    def trained(self) -> bool:
        return self.posenet.trained

    @property
    def model_nbytes(self) -> int:
        return self.posenet.model_nbytes

    def fit(self, reference: list[Video]) -> "PoseNetNNLocalizer":
        self.posenet.fit(reference)
        self.index = RetrievalIndex.from_videos(reference, [self.posenet.internal_features(v) for v in reference])
        return self

    def query_features(self, video: Video) -> np.ndarray:
        return self.posenet.internal_features(video)
