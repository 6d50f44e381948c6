"""1-NN TRIPLET: retrieval on a metric-learned embedding.

Pair rule (pose space): two frames are a *positive* pair when their positions are
closer than 30 cm **and** their headings differ by less than 45 degrees; every other
pair is a *negative*.

Default model: a projection head (1280 -> 512 -> ReLU -> 256, L2-normalised) on the
frozen EfficientNet-Lite0 global descriptors of :class:`carttrack.features.FeatureStore`,
trained with a triplet margin loss on the fold's reference videos only:

* anchors: reference frames with a positive in *another* reference video (what
  leave-one-video-out asks for: match across videos); frames without one are not
  anchors (``cross_video_positives=False`` allows same-video positives instead);
* negatives: for each anchor, ``n_hard`` hard negatives drawn from its ``mine_top``
  nearest neighbours that are negatives - in the frozen base feature space (the
  look-alike places, mined once) and in the current embedding (re-mined every
  epoch) - plus ``n_rand`` random negatives; the loss averages
  ``relu(margin + d(a, p) - d(a, n))`` over them (Euclidean distances of unit vectors).

``finetune_last_block=True`` also fine-tunes EfficientNet-Lite0's last stage (block
15 + head conv, BatchNorm statistics frozen) on cached stage inputs (see
:class:`carttrack.localizers.training.EffnetStageInput`); it is much slower on a CPU.

Everything is seeded; the trained weights are cached under ``CACHE/models``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..angles import angle_diff_rad
from ..cache import stable_hash
from ..data import Video
from ..features import FeatureStore
from .training import ModelCache, seed_everything, state_dict_nbytes
from .retrieval import RetrievalIndex, RetrievalSearch

log = logging.getLogger(__name__)

POS_RADIUS_M = 0.30
POS_ANGLE_DEG = 45.0


def positive_mask(pos_a, head_a, pos_b, head_b, radius_m: float = POS_RADIUS_M,
                  angle_deg: float = POS_ANGLE_DEG) -> np.ndarray:
    """Pairwise positive-pair mask (len(a), len(b)): distance < radius and heading
    difference < angle (both strict)."""
    pa, pb = np.asarray(pos_a, float), np.asarray(pos_b, float)
    d2 = ((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)
    dh = np.abs(angle_diff_rad(np.asarray(head_a, float)[:, None], np.asarray(head_b, float)[None, :]))
    return (d2 < radius_m ** 2) & (dh < np.radians(angle_deg))


def negative_mask(pos_a, head_a, pos_b, head_b, radius_m: float = POS_RADIUS_M,
                  angle_deg: float = POS_ANGLE_DEG) -> np.ndarray:
    """Every pair that is not positive is negative."""
    return ~positive_mask(pos_a, head_a, pos_b, head_b, radius_m, angle_deg)


@dataclass(frozen=True)
class TripletConfig:
    arch: str = "pca-residual"  # or "mlp"
    hidden: int = 512
    dim: int = 256
    pca_power: float = 0.5
    epochs: int = 5
    batch: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-4
    margin: float = 0.2
    n_hard: int = 8
    n_rand: int = 4
    mine_top: int = 50
    cross_video_positives: bool = True
    radius_m: float = POS_RADIUS_M
    angle_deg: float = POS_ANGLE_DEG
    finetune_last_block: bool = False
    finetune_lr: float = 1e-4


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


def pair_lists(pos: np.ndarray, head: np.ndarray, vid: np.ndarray, cfg: TripletConfig
               ) -> list[np.ndarray]:
    """Positive partners of every frame (excluding itself; other videos only when
    ``cfg.cross_video_positives``)."""
    out = []
    for sl in _chunks(len(pos), 1024):
        m = positive_mask(pos[sl], head[sl], pos, head, cfg.radius_m, cfg.angle_deg)
        rows = np.arange(sl.start, sl.stop)
        m[np.arange(len(rows)), rows] = False
        if cfg.cross_video_positives:
            m &= vid[sl][:, None] != vid[None, :]
        out.extend(np.nonzero(r)[0] for r in m)
    return out


def mine_negatives(emb: np.ndarray, pos: np.ndarray, head: np.ndarray, top: int, cfg: TripletConfig,
                   rows: np.ndarray | None = None) -> np.ndarray:
    """(len(rows), top) indices of each row's most similar frames (cosine) that are
    negatives of it under the pair rule; -1 pads rows with fewer."""
    rows = np.arange(len(emb)) if rows is None else rows
    out = np.full((len(rows), top), -1, np.int64)
    e = np.asarray(emb, np.float32)
    for sl in _chunks(len(rows), 1024):
        r = rows[sl]
        S = e[r] @ e.T
        S[negative_mask(pos[r], head[r], pos, head, cfg.radius_m, cfg.angle_deg) == False] = -np.inf  # noqa: E712
        kk = min(top, S.shape[1])
        part = np.argpartition(-S, kk - 1, axis=1)[:, :kk]
        ps = np.take_along_axis(S, part, 1)
        order = np.argsort(-ps, axis=1, kind="stable")
        idx = np.take_along_axis(part, order, 1)
        ok = np.isfinite(np.take_along_axis(ps, order, 1))
        out[sl, :kk] = np.where(ok, idx, -1)
    return out


def make_head(in_dim: int, cfg: TripletConfig):
    """``mlp``: in -> hidden -> ReLU -> dim. ``pca-residual``: a linear map to ``dim``
    (initialised by :func:`init_pca` to PCA whitening) plus the same MLP as a residual
    branch whose last layer starts at zero, so training starts from PCA-whitened
    base features instead of a random projection."""
    import torch
    from torch import nn
    if cfg.arch == "mlp":
        return nn.Sequential(nn.Linear(in_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.dim))
    if cfg.arch != "pca-residual":
        raise ValueError(f"unknown triplet head arch {cfg.arch!r}: choose mlp or pca-residual")

    class PcaResidual(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(in_dim, cfg.dim)
            self.mlp = nn.Sequential(nn.Linear(in_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.dim))
            with torch.no_grad():
                self.mlp[2].weight.zero_()
                self.mlp[2].bias.zero_()

        def forward(self, x):
            return self.lin(x) + self.mlp(x)

    return PcaResidual()


def init_pca(head, X: np.ndarray, cfg: TripletConfig) -> None:
    """Set the linear branch to PCA whitening (singular values ** -pca_power) of X,
    scaled so the mean output norm is 1."""
    import torch
    if cfg.arch != "pca-residual":
        return
    X = np.asarray(X, np.float64)
    mu = X.mean(0)
    _, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    dim = min(cfg.dim, len(S))
    W = np.zeros((X.shape[1], cfg.dim))
    W[:, :dim] = Vt[:dim].T / np.maximum(S[:dim], 1e-9) ** cfg.pca_power
    Y = (X - mu) @ W
    W /= max(float(np.linalg.norm(Y, axis=1).mean()), 1e-12)
    with torch.no_grad():
        head.lin.weight.copy_(torch.from_numpy(W.T.astype(np.float32)))
        head.lin.bias.copy_(torch.from_numpy((-mu @ W).astype(np.float32)))


class _Net:
    """Head (+ optional last stage) with an embed() that L2-normalises."""

    def __init__(self, in_dim: int, cfg: TripletConfig, stage=None):
        self.head = make_head(in_dim, cfg)
        self.stage = stage

    def modules(self):
        return [m for m in (self.stage, self.head) if m is not None]

    def __call__(self, x):
        import torch
        if self.stage is not None:
            x = self.stage(x)
        return torch.nn.functional.normalize(self.head(x), dim=1)

    def train(self, mode=True):
        for m in self.modules():
            m.train(mode)

    def state_dict(self) -> dict:
        d = {f"head.{k}": v for k, v in self.head.state_dict().items()}
        if self.stage is not None:
            d.update({f"stage.{k}": v for k, v in self.stage.state_dict().items()})
        return d

    def load_state_dict(self, d: dict):
        self.head.load_state_dict({k[5:]: v for k, v in d.items() if k.startswith("head.")})
        if self.stage is not None:
            self.stage.load_state_dict({k[6:]: v for k, v in d.items() if k.startswith("stage.")})


def train_triplet(base: np.ndarray, inputs: np.ndarray, pos: np.ndarray, head: np.ndarray, vid: np.ndarray,
                  cfg: TripletConfig, seed: int = 0, stage=None, input_shape=None, progress: bool = False) -> dict:
    """Train the embedding; returns its state dict. ``base`` (N, D) are the frozen
    descriptors used for the initial mining, ``inputs`` what the network eats (the
    same array, or flattened stage inputs when fine-tuning)."""
    import torch
    rng = seed_everything(seed)
    net = _Net(base.shape[1], cfg, stage)
    init_pca(net.head, base, cfg)
    params = [{"params": net.head.parameters(), "lr": cfg.lr}]
    if stage is not None:
        params.append({"params": stage.parameters(), "lr": cfg.finetune_lr})
    opt = torch.optim.Adam(params, weight_decay=cfg.weight_decay)
    positives = pair_lists(pos, head, vid, cfg)
    anchors = np.array([i for i, p in enumerate(positives) if len(p)], np.int64)
    if len(anchors) == 0:
        raise ValueError("no positive pairs in the reference set: cannot train a triplet embedding")
    n = len(base)
    base_hard = mine_negatives(base, pos, head, cfg.mine_top, cfg, anchors)
    X = torch.from_numpy(np.ascontiguousarray(inputs))

    def feed(idx):
        x = X[torch.from_numpy(idx)].float()
        if input_shape is not None:
            x = x.view(len(idx), *input_shape)
        return x

    def embed_all():
        net.train(False)
        with torch.no_grad():
            e = np.concatenate([net(feed(np.arange(sl.start, sl.stop))).numpy() for sl in _chunks(n, 512)])
        net.train(True)
        return e

    log.info("triplet: %d frames, %d anchors, %d epochs", n, len(anchors), cfg.epochs)
    hard = base_hard
    t0 = time.process_time()
    for ep in range(cfg.epochs):
        if ep > 0:
            hard = np.concatenate([base_hard, mine_negatives(embed_all(), pos, head, cfg.mine_top, cfg, anchors)], 1)
        order = rng.permutation(len(anchors))
        tot, nb = 0.0, 0
        net.train(True)
        for sl in _chunks(len(order), cfg.batch):
            ai = order[sl]
            a = anchors[ai]
            p = np.array([positives[i][rng.integers(len(positives[i]))] for i in a], np.int64)
            h = hard[ai]
            r = rng.random(h.shape)
            r[h < 0] = -1.0
            cols = np.argsort(-r, axis=1, kind="stable")[:, :cfg.n_hard]  # random valid ones first
            pick = np.take_along_axis(h, cols, 1)
            valid_h = pick >= 0
            rnd = rng.integers(n, size=(len(a), cfg.n_rand))
            d2 = ((pos[a][:, None, :] - pos[rnd]) ** 2).sum(-1)
            dh = np.abs(angle_diff_rad(head[a][:, None], head[rnd]))
            rnd_ok = ~((d2 < cfg.radius_m ** 2) & (dh < np.radians(cfg.angle_deg))) & (rnd != a[:, None])
            neg = np.concatenate([np.where(valid_h, pick, 0), rnd], 1)
            nok = np.concatenate([valid_h, rnd_ok], 1)
            uniq, inv = np.unique(np.concatenate([a, p, neg.ravel()]), return_inverse=True)
            E = net(feed(uniq))
            ea, ep_, en = E[inv[:len(a)]], E[inv[len(a):2 * len(a)]], E[inv[2 * len(a):]].view(len(a), -1, E.shape[1])
            d_ap = (ea - ep_).norm(dim=1)
            d_an = (ea[:, None, :] - en).norm(dim=2)
            w = torch.from_numpy(nok.astype(np.float32))
            loss = (torch.relu(cfg.margin + d_ap[:, None] - d_an) * w).sum() / w.sum().clamp(min=1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach())
            nb += 1
        log.info("triplet epoch %d/%d loss %.4f (cpu %.1fs)", ep + 1, cfg.epochs, tot / max(nb, 1),
                 time.process_time() - t0)
        if progress:
            print(f"  triplet epoch {ep + 1}/{cfg.epochs} loss {tot / max(nb, 1):.4f}", flush=True)
    return net.state_dict()


class TripletLocalizer(RetrievalSearch):
    """Nearest-neighbour retrieval on the learned embedding (the paper's 1-NN TRIPLET)."""

    def __init__(self, store: FeatureStore, k: int = 10, name: str = "triplet", seed: int = 0,
                 cache_dir=None, progress: bool = False, stage_store: FeatureStore | None = None, **cfg):
        if k < 1:
            raise ValueError("k must be at least 1")
        self.store = store
        self.k = int(k)
        self.name = name
        self.seed = int(seed)
        self.cfg = TripletConfig(**cfg)
        self.models = ModelCache(cache_dir if cache_dir is not None else store.cache_dir)
        self.progress = progress
        self.stage_store = stage_store
        if self.cfg.finetune_last_block and stage_store is None:
            from .training import EffnetStageInput
            self.stage_store = FeatureStore(EffnetStageInput(), store.cache_dir, progress)
        self.net: _Net | None = None
        self.index: RetrievalIndex | None = None
        self.train_cpu_s: float = 0.0
        self.trained = False  # True when the last fit() trained (not loaded from the cache)

    # -- identity -----------------------------------------------------------------
    def train_params(self) -> dict:
        p = {"cfg": asdict(self.cfg), "seed": self.seed, "features": self.store.extractor.name,
             "features_params": self.store.extractor.params, "v": 1}
        if self.cfg.finetune_last_block:
            p["stage_features"] = self.stage_store.extractor.params
        return p

    @property
    def source(self) -> str:
        return f"retrieval:triplet-{stable_hash(self.train_params())}"

    @property
    def model_nbytes(self) -> int:
        return state_dict_nbytes(self.net.state_dict()) if self.net is not None else 0

    # -- training -----------------------------------------------------------------
    def _inputs(self, video: Video) -> np.ndarray:
        if self.cfg.finetune_last_block:
            return self.stage_store.video_features(video)
        return self.store.video_features(video)

    def _make_net(self, in_dim: int) -> _Net:
        stage = None
        if self.cfg.finetune_last_block:
            from .training import last_stage_module
            stage = last_stage_module()
        return _Net(in_dim if stage is None else 1280, self.cfg, stage)

    def fit_model(self, reference: list[Video]) -> "TripletLocalizer":
        """Train (or load) the embedding on ``reference``; does not build an index."""
        for v in reference:
            if not v.labelled:
                raise ValueError(f"reference video {v.video_id} has no labels")
        base = [self.store.video_features(v) for v in reference]
        ins = [self._inputs(v) for v in reference] if self.cfg.finetune_last_block else base
        self.net = self._make_net(base[0].shape[1])
        path = self.models.path("triplet", self.train_params(), self.models.reference_key(reference), "pt")
        blob = self.models.load_torch(path)
        self.trained = blob is None
        if blob is None:
            import torch
            t0 = time.process_time()
            shape = (192, ins[0].shape[1] // (192 * 8), 8) if self.cfg.finetune_last_block else None
            state = train_triplet(np.concatenate(base), np.concatenate(ins),
                                  np.concatenate([v.pos_m for v in reference]),
                                  np.concatenate([v.heading_rad for v in reference]),
                                  np.concatenate([np.full(len(v), v.video_id) for v in reference]),
                                  self.cfg, self.seed, self.net.stage, shape, self.progress)
            blob = {"state": state, "train_cpu_s": torch.tensor(time.process_time() - t0, dtype=torch.float64)}
            self.models.save_torch(path, blob)
        self.train_cpu_s = float(blob["train_cpu_s"])
        state = blob["state"]
        self.net.load_state_dict(state)
        self.net.train(False)
        return self

    def fit(self, reference: list[Video]) -> "TripletLocalizer":
        self.fit_model(reference)
        self.index = RetrievalIndex.from_videos(reference, [self.embed(v) for v in reference])
        return self

    def fit_split(self, reference: list[Video], val_video: int | None = None):
        """Feature provider for SVR: (validation-model embed, final-model embed, training
        videos, validation video); the validation model is trained without the
        validation video (the last reference video by default)."""
        from .training import pick_validation
        train_v, val_v = pick_validation(reference, val_video)
        val_model = TripletLocalizer(self.store, self.k, self.name, self.seed, self.models.cache_dir,
                                     self.progress, self.stage_store, **asdict(self.cfg)).fit_model(train_v)
        self.fit_model(reference)
        self.train_cpu_s += val_model.train_cpu_s
        self.trained = self.trained or val_model.trained
        return val_model.embed, self.embed, train_v, val_v

    # -- inference ----------------------------------------------------------------
    def embed(self, video: Video) -> np.ndarray:
        return self.embed_array(self._inputs(video))

    def embed_array(self, x: np.ndarray) -> np.ndarray:
        import torch
        if self.net is None:
            raise RuntimeError("call fit() before localize()")
        out = []
        with torch.no_grad():
            for sl in _chunks(len(x), 512):
                t = torch.from_numpy(np.ascontiguousarray(x[sl])).float()
                if self.cfg.finetune_last_block:
                    t = t.view(len(t), 192, -1, 8)
                out.append(self.net(t).numpy())
        return np.concatenate(out).astype(np.float32) if out else np.empty((0, self.cfg.dim), np.float32)

    def query_features(self, video: Video) -> np.ndarray:
        return self.embed(video)
