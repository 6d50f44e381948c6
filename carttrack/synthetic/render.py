"""The store renderer: per-video texture atlases and the ray caster (:class:`_Store`),
the per-video finish (exposure, white balance, noise) and :func:`render_view`."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import cv2
import numpy as np

from ..data import IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX
from .config import (
    _LENS_BLUR_SIGMA,
    _MIP_LEVELS,
    _PPM,
    _S_LIGHT,
    _S_NOISE,
    _S_TEX,
    _S_VIDEO_TEX,
    _SUPERSAMPLE,
    _X0,
    _X1,
    _Y0,
    _Y1,
    CAMERA_HEIGHT,
    CEILING_HEIGHT,
    HFOV_DEG,
    SHELF_HEIGHT,
    SyntheticConfig,
    _rng,
)
from .faces import _faces
from .floorplan import _AISLE_TYPES, _DELI, _FRIDGE_RUN, _GONDOLA_LEN, _GONDOLA_X, _N_AISLES, _PRODUCE, _ZONE_SPLIT_X
from .textures import (
    _BOARD_TOPS,
    _N_CATEGORIES,
    _WALL,
    _checkout_tex,
    _deli_tex,
    _endcap_tex,
    _face_design,
    _FaceDesign,
    _fridges,
    _make_catalogue,
    _paint_bay,
    _poster,
    _produce,
    _random_bay,
    _rect,
    _render_face,
)

_SHELF_LEN = _GONDOLA_LEN  # gondola faces use u from the gondolas' south (east-facing) or north end


def _mip_chain(tex: np.ndarray) -> list[np.ndarray]:
    levels = [np.ascontiguousarray(tex)]
    for _ in range(1, _MIP_LEVELS):
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], (max(w // 2, 1), max(h // 2, 1)), interpolation=cv2.INTER_AREA))
    return levels


class _TextureAtlas:
    """All textures of one video, flattened with their mip levels for one gather."""

    def __init__(self, chains: dict[str, list[np.ndarray]], keys: Sequence[str]):
        chunks = []
        base = np.zeros((len(keys), _MIP_LEVELS), np.int64)
        width = np.zeros((len(keys), _MIP_LEVELS), np.int64)
        height = np.zeros((len(keys), _MIP_LEVELS), np.int64)
        off = 0
        for i, k in enumerate(keys):
            for lv, level in enumerate(chains[k]):
                base[i, lv] = off
                height[i, lv], width[i, lv] = level.shape[:2]
                chunks.append(level.reshape(-1, 3))
                off += level.shape[0] * level.shape[1]
        self.data = np.concatenate(chunks)
        self.base, self.width, self.height = base, width, height
        self.tex_h = np.array([chains[k][0].shape[0] for k in keys], np.float64) / _PPM


class _Store:
    """Geometry, base textures and the ray caster for one config."""

    def __init__(self, config: SyntheticConfig):
        self.config = config
        rng = _rng(config, _S_TEX)
        self.cat = _make_catalogue(rng)
        faces = _faces()
        self.faces = faces
        self.keys = sorted({f.tex for f in faces})
        key_index = {k: i for i, k in enumerate(self.keys)}
        self.p0 = np.array([f.p0 for f in faces], np.float64)
        p1 = np.array([f.p1 for f in faces], np.float64)
        self.e = p1 - self.p0
        self.length = np.hypot(self.e[:, 0], self.e[:, 1])
        d = self.e / self.length[:, None]
        self.normal = np.stack([d[:, 1], -d[:, 0]], 1)  # right-hand side of p0 -> p1
        self.seg_h = np.array([f.height for f in faces], np.float64)
        self.seg_tex = np.array([key_index[f.tex] for f in faces], np.int64)
        self.u_off = np.array([f.u_off for f in faces], np.float64)
        n = self.normal
        self.seg_shade = np.where(
            n[:, 1] > 0.5, 1.0, np.where(n[:, 1] < -0.5, 0.9, np.where(n[:, 0] > 0.5, 0.96, 0.86))
        )

        # --- shelf face designs: twins share a base design, re-stocking 1-2 bays
        base_designs: dict[tuple[int, str], _FaceDesign] = {}
        self.designs: dict[str, _FaceDesign] = {}
        for a in range(_N_AISLES):
            t = _AISLE_TYPES[a]
            for side in ("west", "east"):
                origin = 0.0  # the bays start at the end of the gondola
                if (t, side) not in base_designs:
                    category = 2 * t + (side == "east")  # each side of an aisle type has its own category
                    base_designs[(t, side)] = _face_design(rng, self.cat, _SHELF_LEN, origin, (category,))
                    des = base_designs[(t, side)]
                else:
                    # the twin: same design, but one bay re-stocked on about half of the faces
                    des = base_designs[(t, side)].copy()
                    on_shelf = [
                        b
                        for b in range(len(des.bays))
                        if des.edges[b] >= origin - 1e-6 and des.edges[b + 1] <= origin + _GONDOLA_LEN + 1e-6
                    ]
                    if rng.random() < 0.5:
                        b = int(rng.choice(on_shelf))
                        des.bays[b] = _random_bay(rng, self.cat, des.edges[b], des.edges[b + 1], des.categories[b])
                self.designs[f"aisle{a}_{side}"] = des
        n_types = max(_AISLE_TYPES) + 1
        assert 2 * n_types + 6 <= _N_CATEGORIES
        c = 2 * n_types  # the first categories not used by the aisles
        self.designs["face_west_corridor"] = _face_design(rng, self.cat, _SHELF_LEN, 0.0, (c,))
        self.designs["face_produce"] = _face_design(rng, self.cat, _SHELF_LEN, 0.0, (c + 1,))
        self.designs["wall_w_shelf"] = _face_design(rng, self.cat, _Y1 - _Y0, 0.7, (c + 2, c + 3), section_bays=4)
        # the north wall: sections of three bays, so that a view of it tells where along the wall one is
        self.designs["wall_n_shelf"] = _face_design(rng, self.cat, _X1 - _X0, 0.5, (c + 4, c + 5, c + 3, c + 2, c + 1))

        # --- fixed textures (not changed between videos)
        fixed: dict[str, np.ndarray] = {}
        n_gondolas = len(_GONDOLA_X)
        # brightly coloured end-caps: seen from the corridors, they tell twin aisles apart at their ends
        special = {("n", 1): 0, ("s", 2): 1, ("n", 4): 2, ("s", 5): 3}
        for g in range(n_gondolas):
            for end in ("n", "s"):
                fixed[f"endcap_{end}{g}"] = _endcap_tex(rng, self.cat, special.get((end, g), -1))
        fixed["checkout"] = _checkout_tex()
        for i, (px0, py0, px1, py1) in enumerate(_PRODUCE):
            fixed[f"produce{i}"] = _produce(rng, max(px1 - px0, py1 - py0), 0.9)
        fr = np.empty((int(1.8 * _PPM), int((_FRIDGE_RUN[2] - _FRIDGE_RUN[0]) * _PPM), 3), np.uint8)
        _fridges(fr, 1.8, 0.0, _FRIDGE_RUN[2] - _FRIDGE_RUN[0], 1.8, rng)
        fixed["fridge_run"] = fr
        fe = np.empty((int(1.8 * _PPM), int(1.0 * _PPM), 3), np.uint8)
        fe[:] = (215, 218, 224)
        _rect(fe, 1.8, 0.1, 0.9, 0.8, 1.4, np.array([40, 110, 200], np.uint8))
        fixed["fridge_end"] = fe
        fixed["deli"] = _deli_tex(_DELI[2] - _DELI[0])
        fixed["deli_side"] = _deli_tex(_DELI[3] - _DELI[1])
        self.fixed = fixed
        self._atlas_cache: dict[int, _TextureAtlas] = {}
        self._base: dict[str, np.ndarray] | None = None
        self._base_chains: dict[str, list[np.ndarray]] = {}

        # camera intrinsics
        self.w = IMAGE_WIDTH_PX * _SUPERSAMPLE
        self.h = IMAGE_HEIGHT_PX * _SUPERSAMPLE
        self.fx = (self.w / 2) / math.tan(math.radians(HFOV_DEG / 2))
        self.a = (np.arange(self.w) + 0.5 - self.w / 2) / self.fx  # right offsets
        self.b = (np.arange(self.h) + 0.5 - self.h / 2) / self.fx  # down offsets

    # -- walls: they embed shelf designs, so are composed per video
    _WALL_SHELF = {"wall_n": "wall_n_shelf", "wall_w": "wall_w_shelf"}

    def _walls(self, faces_tex: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        top = CEILING_HEIGHT
        walls = {}
        sh = int(round(SHELF_HEIGHT * _PPM))
        # north wall: perimeter shelving along the whole wall, posters above (u = x - _X0)
        rng = _rng(self.config, _S_TEX, 99, 0)  # same posters for every video
        wn = np.empty((int(top * _PPM), int((_X1 - _X0) * _PPM), 3), np.uint8)
        wn[:] = _WALL
        wn[-sh:] = faces_tex["wall_n_shelf"]
        _poster(wn, top, -7.5 - _X0, -4.0 - _X0, 2.3, 3.5, rng, 0)
        _poster(wn, top, 2.0 - _X0, 5.0 - _X0, 2.4, 3.6, rng, 1)
        walls["wall_n"] = wn
        # west wall: shelving north of the checkouts, windows by them (u = y - _Y0)
        rng = _rng(self.config, _S_TEX, 99, 1)
        ww = np.empty((int(top * _PPM), int((_Y1 - _Y0) * _PPM), 3), np.uint8)
        ww[:] = _WALL
        ww[-sh:] = faces_tex["wall_w_shelf"]
        u_cut = -3.0 - _Y0
        _rect(ww, top, 0.0, u_cut, 0.0, top, _WALL)
        for u in np.arange(0.3, u_cut - 1.0, 1.6):
            _rect(ww, top, u, u + 1.45, 0.4, 3.2, np.array([222, 234, 246], np.uint8))
        _poster(ww, top, 0.0 - _Y0, 3.0 - _Y0, 2.3, 3.4, rng, 2)
        walls["wall_w"] = ww
        # south wall: windows and the entrance by the checkouts, posters in the east (u = _X1 - x)
        rng = _rng(self.config, _S_TEX, 99, 2)
        ws = np.empty((int(top * _PPM), int((_X1 - _X0) * _PPM), 3), np.uint8)
        ws[:] = _WALL
        _rect(ws, top, 0.0, _X1 - _X0, 0.0, 0.15, np.array([140, 140, 145], np.uint8))
        for x in np.arange(_X0 + 0.3, _ZONE_SPLIT_X - 1.4, 1.6):
            u = _X1 - x
            _rect(ws, top, u - 1.45, u, 0.4, 3.2, np.array([222, 234, 246], np.uint8))
        u = _X1 - (-8.2)
        _rect(ws, top, u - 2.4, u, 0.0, 2.6, np.array([200, 222, 240], np.uint8))  # entrance doors
        _rect(ws, top, u - 1.25, u - 1.15, 0.0, 2.6, np.array([60, 60, 66], np.uint8))
        _poster(ws, top, u - 2.6, u + 0.2, 2.8, 3.4, rng, 3)
        _poster(ws, top, _X1 - 8.5, _X1 - 5.5, 1.2, 3.0, rng, 1)
        _poster(ws, top, _X1 - 4.4, _X1 - 2.4, 1.5, 2.6, rng, 0)
        walls["wall_s"] = ws
        # east wall: glass-door fridges, banners above (u = _Y1 - y)
        rng = _rng(self.config, _S_TEX, 99, 3)
        we = np.empty((int(top * _PPM), int((_Y1 - _Y0) * _PPM), 3), np.uint8)
        we[:] = _WALL
        _fridges(we, top, 0.0, _Y1 - _Y0, 2.1, rng)
        _poster(we, top, _Y1 - 2.5, _Y1 + 1.0, 2.5, 3.6, rng, 0)
        _poster(we, top, _Y1 + 5.0, _Y1 + 7.0, 2.6, 3.4, rng, 2)
        walls["wall_e"] = we
        return walls

    def atlas(self, video: int) -> _TextureAtlas:
        """Textures for one video: base designs with a few products changed."""
        if video in self._atlas_cache:
            return self._atlas_cache[video]
        rng = _rng(self.config, _S_VIDEO_TEX, video)
        designs = {k: d.copy() for k, d in self.designs.items()}
        changed: dict[str, set[int]] = {k: set() for k in designs}
        shelf_keys = sorted(designs)
        n_changes = int(rng.integers(10, 18)) if video != 0 else int(rng.integers(3, 6))
        for _ in range(n_changes):
            k = shelf_keys[int(rng.integers(len(shelf_keys)))]
            d = designs[k]
            b = int(rng.integers(len(d.bays)))
            lvl = d.bays[b][int(rng.integers(len(_BOARD_TOPS)))]
            if not lvl:
                continue
            g = lvl[int(rng.integers(len(lvl)))]
            action = rng.random()
            if action < 0.55:  # recoloured / replaced product (of the same category)
                pool = self.cat.pool(int(self.cat.category[g[0]]) if g[0] >= 0 else d.categories[b])
                g[0] = int(pool[rng.integers(len(pool))])
            elif action < 0.75:  # sold out
                g[0] = -1
            else:  # moved: swap with a product of another bay of the same face
                b2 = int(rng.integers(len(d.bays)))
                lvl2 = d.bays[b2][int(rng.integers(len(_BOARD_TOPS)))]
                if lvl2:
                    g2 = lvl2[int(rng.integers(len(lvl2)))]
                    g[0], g2[0] = g2[0], g[0]
                    changed[k].add(b2)
            changed[k].add(b)
        base = self._base_textures()
        textures = dict(base)
        for k, d in designs.items():
            if changed[k]:
                tex = base[k].copy()
                for b in sorted(changed[k]):
                    _paint_bay(tex, d, b, self.cat)
                textures[k] = tex
        if any(textures[k] is not base[k] for k in self._WALL_SHELF.values()):
            walls = self._walls(textures)
            for w, k in self._WALL_SHELF.items():
                if textures[k] is not base[k]:
                    textures[w] = walls[w]
        chains = {k: self._base_chains[k] if textures[k] is base[k] else _mip_chain(textures[k]) for k in self.keys}
        atlas = _TextureAtlas(chains, self.keys)
        if len(self._atlas_cache) >= 2:
            self._atlas_cache.pop(next(iter(self._atlas_cache)))
        self._atlas_cache[video] = atlas
        return atlas

    def _base_textures(self) -> dict[str, np.ndarray]:
        """Every texture before the per-video changes (and their mip chains)."""
        if self._base is None:
            base = dict(self.fixed)
            base.update({k: _render_face(d, self.cat) for k, d in self.designs.items()})
            base.update(self._walls(base))
            self._base = base
            self._base_chains = {k: _mip_chain(base[k]) for k in self.keys}
        return self._base

    # -- the ray caster
    def render(self, x: float, y: float, heading: float, video: int = 0) -> np.ndarray:
        """Float RGB image (h, w, 3) in 0..255 at the supersampled resolution."""
        D = self._rays(heading)
        ts, ss, order = self._hits(D, x, y)
        choice = self._surfaces(ts, self.seg_h[order])
        img, depth = self._shelves(self.atlas(video), D, ts, ss, order, choice)
        self._floor(img, depth, choice, D, x, y)
        self._ceiling(img, depth, choice, D, x, y)
        # distance haze
        fog = np.exp(-depth / 45.0).astype(np.float32)[..., None]
        return img * fog + np.array([205.0, 205.0, 200.0], np.float32) * (1.0 - fog)

    def _rays(self, heading: float) -> np.ndarray:
        """(W, 2) ray direction of every image column, unit forward component."""
        ct, st = math.cos(heading), math.sin(heading)
        fwd = np.array([ct, st])
        right = np.array([st, -ct])
        return fwd[None, :] + self.a[:, None] * right[None, :]

    def _hits(self, D: np.ndarray, x: float, y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray-segment hits of every column, nearest first: distance ``ts`` (inf: none),
        position ``ss`` along the segment (0..1) and the segment index ``order``, each (W, K)."""
        O = np.array([x, y], np.float64)
        E = self.e
        w = self.p0 - O  # (S, 2)
        den = D[:, 0:1] * E[None, :, 1] - D[:, 1:2] * E[None, :, 0]  # D x E
        wxE = w[:, 0] * E[:, 1] - w[:, 1] * E[:, 0]
        wxD = w[None, :, 0] * D[:, 1:2] - w[None, :, 1] * D[:, 0:1]
        facing = (D @ self.normal.T) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = wxE[None, :] / den
            s = wxD / den
        valid = facing & (np.abs(den) > 1e-12) & (t > 1e-4) & (s >= 0.0) & (s <= 1.0)
        t = np.where(valid, t, np.inf)
        k_max = int(valid.sum(1).max())
        order = np.argsort(t, axis=1, kind="stable")[:, :k_max]
        return np.take_along_axis(t, order, 1), np.take_along_axis(s, order, 1), order

    def _surfaces(self, ts: np.ndarray, hs: np.ndarray) -> np.ndarray:
        """(H, W) what every pixel sees: hit k >= 0 of its column, -2 floor, -3 ceiling."""
        hc = CAMERA_HEIGHT
        bcol = self.b[:, None]  # (H, 1)
        choice = np.full((self.h, self.w), -1, np.int16)  # -1 undecided, -2 floor, -3 ceiling
        for k in range(ts.shape[1]):
            und = choice == -1
            if not und.any():
                break
            hk = hc - bcol * ts[None, :, k]
            choice[und & (hk < 0.0)] = -2
            choice[und & (hk > CEILING_HEIGHT)] = -3
            choice[und & (hk >= 0.0) & (hk <= hs[None, :, k])] = k
        und = choice == -1
        if und.any():
            choice[und & (bcol > 0)] = -2
            choice[und & (bcol <= 0)] = -3
        return choice

    def _shelves(self, atlas: "_TextureAtlas", D: np.ndarray, ts: np.ndarray, ss: np.ndarray, order: np.ndarray,
                 choice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Walls and shelves, dense over all pixels (floor and ceiling overwrite theirs):
        the mip-mapped texel of every pixel's hit, shaded, and its distance."""
        hc = CAMERA_HEIGHT
        k_max = ts.shape[1]
        bcol = self.b[:, None]
        # per (column, hit) quantities: texture column, mip level, ...
        seg = order  # (W, K)
        tex = self.seg_tex[seg]
        cos_in = np.abs(np.einsum("wd,wkd->wk", D, self.normal[seg])) / np.hypot(D[:, 0], D[:, 1])[:, None]
        with np.errstate(invalid="ignore", over="ignore"):
            foot = np.where(np.isfinite(ts), ts, 1.0) / self.fx / np.sqrt(np.maximum(cos_in, 0.08))
        lvl = np.clip(np.floor(np.log2(foot * _PPM) + 0.3), 0, _MIP_LEVELS - 1).astype(np.int64)
        u = np.where(np.isfinite(ts), ss, 0.0) * self.length[seg] + self.u_off[seg]
        width = atlas.width[tex, lvl]
        ui = np.clip((u * _PPM).astype(np.int64) >> lvl, 0, width - 1)
        tables = np.stack(
            [
                np.where(np.isfinite(ts), ts, 1e6),
                (atlas.base[tex, lvl] + ui).astype(np.float64),
                width.astype(np.float64),
                atlas.height[tex, lvl].astype(np.float64),
                lvl.astype(np.float64),
                atlas.tex_h[tex],
                self.seg_shade[seg],
            ],
            -1,
        ).reshape(-1, 7)
        kc = np.maximum(choice, 0).astype(np.int64)
        flat = np.arange(self.w, dtype=np.int64)[None, :] * k_max + kc  # (H, W)
        tab = tables[flat]  # (H, W, 7)
        tt = tab[..., 0]
        hh = hc - bcol * tt
        lv = tab[..., 4].astype(np.int64)
        vi = np.clip(((tab[..., 5] - hh) * _PPM).astype(np.int64) >> lv, 0, tab[..., 3].astype(np.int64) - 1)
        idx = tab[..., 1].astype(np.int64) + vi * tab[..., 2].astype(np.int64)
        shade = tab[..., 6] * (0.82 + 0.18 * np.clip(hh / SHELF_HEIGHT, 0.0, 1.0))
        img = atlas.data[idx].astype(np.float32) * shade[..., None].astype(np.float32)
        return img, tt

    def _floor(self, img: np.ndarray, depth: np.ndarray, choice: np.ndarray, D: np.ndarray, x: float,
               y: float) -> None:
        """Floor pixels (lower half), in place: white tiles with grey grout, anti-aliased by
        the pixel footprint."""
        hc = CAMERA_HEIGHT
        half = self.h // 2
        bl = self.b[half:, None]
        tf = hc / bl  # (H/2, 1)
        X = x + tf * D[None, :, 0]
        Y = y + tf * D[None, :, 1]
        ffoot = np.maximum(tf / self.fx, tf * tf / (self.fx * hc))
        grout = np.maximum(_band(X, 0.5, 0.02, ffoot), _band(Y, 0.5, 0.02, ffoot))
        ix = np.floor(X / 0.5).astype(np.int64)
        iy = np.floor(Y / 0.5).astype(np.int64)
        var = ((ix * 73856093) ^ (iy * 19349663)) % 13
        tile = (214.0 + var * 1.2) * (1.0 - 0.28 * grout)
        fcol = tile[..., None] * np.array([1.0, 0.995, 0.975])
        m = choice[half:] == -2
        img[half:][m] = fcol[m]
        depth[half:][m] = np.broadcast_to(tf, m.shape)[m]

    def _ceiling(self, img: np.ndarray, depth: np.ndarray, choice: np.ndarray, D: np.ndarray, x: float,
                 y: float) -> None:
        """Ceiling pixels (upper half), in place: light panels in a grid."""
        hc = CAMERA_HEIGHT
        half = self.h // 2
        bu = self.b[:half, None]
        tcz = (CEILING_HEIGHT - hc) / (-bu)
        X = x + tcz * D[None, :, 0]
        Y = y + tcz * D[None, :, 1]
        cfoot = np.maximum(tcz / self.fx, tcz * tcz / (self.fx * (CEILING_HEIGHT - hc)))
        lamp = _band(X, 2.5, 0.35, cfoot) * _band(Y, 3.0, 1.2, cfoot)
        ccol = np.minimum((205.0 + 50.0 * lamp)[..., None] * np.array([1.0, 1.0, 1.02]), 255.0)
        m = choice[:half] == -3
        img[:half][m] = ccol[m]
        depth[:half][m] = np.broadcast_to(tcz, m.shape)[m]


def _band(c: np.ndarray, period: float, width: float, foot: np.ndarray) -> np.ndarray:
    """Coverage (0..1) of periodic bands of ``width`` every ``period``, box-filtered by ``foot``."""
    m = np.mod(c, period)
    d = np.abs(m - width / 2)
    d = np.minimum(d, period - d)
    eff = np.maximum(width, foot)
    cov = np.clip((eff / 2 - d) / np.maximum(foot, 1e-6) + 0.5, 0.0, 1.0) * (width / eff)
    # far away the bands average out
    return np.where(foot > period, width / period, cov)


@lru_cache(maxsize=2)
def _store(config: SyntheticConfig) -> _Store:
    return _Store(config)


# Per-video exposure and white balance (the store's lights do not change; the camera's settings do a little).
_VIDEO_GAIN = (0.94, 1.06)
_VIDEO_CAST = 0.025


def _finish(img: np.ndarray, config: SyntheticConfig, video: int, frame: int | None) -> np.ndarray:
    """Downsample, apply the per-video lighting and the per-frame noise; uint8 RGB."""
    if img.shape[:2] != (IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX):
        img = cv2.resize(img, (IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(img, (3, 3), _LENS_BLUR_SIGMA)
    lr = _rng(config, _S_LIGHT, video)
    gain = 1.0 if video == 0 else float(lr.uniform(*_VIDEO_GAIN))
    cast = np.ones(3) if video == 0 else lr.uniform(1.0 - _VIDEO_CAST, 1.0 + _VIDEO_CAST, 3)
    small = small * (gain * cast).astype(np.float32)
    if frame is not None:
        nr = _rng(config, _S_NOISE, video, frame)
        small += 2.0 * nr.standard_normal(small.shape, dtype=np.float32)
    return np.clip(np.round(small), 0, 255).astype(np.uint8)


def render_view(
    config: SyntheticConfig,
    x: float,
    y: float,
    heading: float,
    video: int = 0,
    frame: int | None = None,
) -> np.ndarray:
    """Render the store seen from (x, y) looking along ``heading`` (radians, from +x).

    Returns a (144, 256, 3) uint8 RGB image with the lighting and product
    changes of ``video``; image noise is added only when ``frame`` is given
    (that is how dataset frames are rendered).
    """
    store = _store(config)
    return _finish(store.render(float(x), float(y), float(heading), video), config, video, frame)
