"""Procedural textures of the synthetic store: the product catalogue, shelf bays and faces,
posters, fridges, produce, the checkouts, the deli and the end-caps."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .config import _PPM, SHELF_HEIGHT
from .floorplan import _GONDOLA_DEPTH

_BG = np.array([196, 197, 200], np.uint8)  # shelf back panel
_LIP = np.array([226, 227, 229], np.uint8)  # shelf board front
_UPRIGHT = np.array([168, 170, 174], np.uint8)
_KICK = np.array([120, 122, 126], np.uint8)
_HEADER = np.array([70, 74, 82], np.uint8)
_TAG = np.array([245, 150, 40], np.uint8)  # orange price tags (as in the real store)
_WALL = np.array([236, 234, 226], np.uint8)

_BOARD_TOPS = (0.14, 0.52, 0.90, 1.28, 1.66)
_LIP_H = 0.04
_PRODUCT_TOP = 1.95
_BAY = 1.25


def _hsv(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    hsv = np.stack([np.mod(h, 1.0) * 179.0, s * 255.0, v * 255.0], -1)
    hsv = np.clip(np.round(hsv), 0, 255).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


@dataclass
class _Catalogue:
    base: np.ndarray  # (n, 3) uint8
    accent: np.ndarray  # (n, 3) uint8
    style: np.ndarray  # (n,) int
    width: np.ndarray  # (n,) metres
    hfrac: np.ndarray  # (n,) fraction of the level height
    category: np.ndarray  # (n,) int: products of a category look alike (colours, sizes, packaging)

    @property
    def n(self) -> int:
        return len(self.style)

    def pool(self, category: int) -> np.ndarray:
        return np.flatnonzero(self.category == category)


_N_CATEGORIES = 12
_PER_CATEGORY = 10
_OFF_CATEGORY = 0.1  # fraction of shelf slots holding a product of any category


def _make_catalogue(rng: np.random.Generator) -> _Catalogue:
    """Product categories, like the aisles of a real store (drinks, cereals, ...):
    each has its own hue band, saturation and brightness, package sizes and
    print styles, so that different aisles look different as a whole."""
    parts: list[tuple[np.ndarray, ...]] = []
    for c in range(_N_CATEGORIES):
        k = _PER_CATEGORY
        hue0 = c * 5 / _N_CATEGORIES + rng.uniform(-0.02, 0.02)  # hop around the colour wheel
        hue = hue0 + rng.uniform(-1.0, 1.0, k) * rng.uniform(0.02, 0.06)
        s0, v0 = rng.uniform(0.3, 0.75), rng.uniform(0.45, 0.75)
        base = _hsv(hue, rng.uniform(s0, s0 + 0.25, k), rng.uniform(v0, v0 + 0.22, k))
        comp = _hsv(hue + rng.uniform(0.3, 0.7, k), rng.uniform(0.3, 1.0, k), rng.uniform(0.5, 1.0, k))
        kind = rng.choice(3, size=k, p=rng.dirichlet(np.ones(3)))  # white, black or colour prints
        accent = np.where(kind[:, None] == 0, np.array([240, 240, 236], np.uint8), comp)
        accent = np.where(kind[:, None] == 1, np.array([28, 28, 34], np.uint8), accent).astype(np.uint8)
        styles = rng.choice(5, size=2, replace=False)
        w0, h0 = rng.uniform(0.06, 0.22), rng.uniform(0.5, 0.83)
        parts.append((base, accent, rng.choice(styles, size=k), rng.uniform(w0, w0 + 0.08, k),
                      rng.uniform(h0, h0 + 0.12, k), np.full(k, c)))
    cols = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    return _Catalogue(base=cols[0], accent=cols[1], style=cols[2], width=cols[3], hfrac=cols[4], category=cols[5])


def _row(h: float, top: float) -> int:
    """Texture row of height h on a face whose texture top is at height ``top``."""
    return int(round((top - h) * _PPM))


def _paint_box(reg: np.ndarray, cat: _Catalogue, p: int) -> None:
    hgt, wid = reg.shape[:2]
    if hgt <= 0 or wid <= 0:
        return
    base, acc, st = cat.base[p], cat.accent[p], int(cat.style[p])
    reg[:] = base
    if st == 0:
        reg[: max(1, hgt * 18 // 100)] = acc
    elif st == 1:
        reg[hgt * 35 // 100 : max(hgt * 35 // 100 + 1, hgt * 62 // 100)] = acc
    elif st == 2:
        reg[:, (np.arange(wid) // 3) % 2 == 1] = acc
    elif st == 3:
        reg[hgt // 2 :] = acc
    else:
        reg[hgt * 25 // 100 : hgt * 60 // 100, wid * 25 // 100 : max(wid * 25 // 100 + 1, wid * 75 // 100)] = acc
    reg[:, 0] = (base.astype(np.uint16) * 5 // 8).astype(np.uint8)  # box edge
    reg[0] = (base.astype(np.uint16) * 6 // 8).astype(np.uint8)  # top edge


# A bay design: for each shelf level, a list of product groups (p, u0, u1, facings),
# u in metres along the face; p = -1 is an empty (sold out) slot.
_Group = list  # [p, u0, u1, facings]
_BayDesign = list  # list over levels of list of groups


def _random_bay(rng: np.random.Generator, cat: _Catalogue, u0: float, u1: float, category: int) -> _BayDesign:
    pool = cat.pool(category)
    levels = []
    for _ in _BOARD_TOPS:
        groups = []
        u = u0 + 0.03
        while u1 - 0.02 - u > 0.07:
            p = int(rng.integers(cat.n)) if rng.random() < _OFF_CATEGORY else int(pool[rng.integers(len(pool))])
            facings = int(rng.integers(1, 6))
            w = float(cat.width[p])
            n = max(1, min(facings, int((u1 - 0.02 - u) / w)))
            if n * w > u1 - 0.02 - u:
                w = (u1 - 0.02 - u) / n
            groups.append([p, u, u + n * w, n])
            u += n * w
        levels.append(groups)
    return levels


@dataclass
class _FaceDesign:
    length: float  # metres
    edges: list[float]  # bay boundaries along u
    bays: list[_BayDesign]
    categories: list[int]  # product category of each bay

    def copy(self) -> "_FaceDesign":
        bays = [[[list(g) for g in lvl] for lvl in bay] for bay in self.bays]
        return _FaceDesign(self.length, list(self.edges), bays, list(self.categories))


def _face_design(
    rng: np.random.Generator, cat: _Catalogue, length: float, origin: float, categories: Sequence[int],
    section_bays: int = 3,
) -> _FaceDesign:
    """Random shelf face; bay boundaries at origin + k * _BAY (so shelves start on a bay).

    The bays hold products of ``categories`` in turn, ``section_bays`` bays each.
    """
    k0 = math.floor((0.0 - origin) / _BAY)
    k1 = math.ceil((length - origin) / _BAY)
    edges = sorted({min(max(origin + k * _BAY, 0.0), length) for k in range(k0, k1 + 1)})
    cats = [int(categories[(b // section_bays) % len(categories)]) for b in range(len(edges) - 1)]
    bays = [_random_bay(rng, cat, a, b, c) for a, b, c in zip(edges[:-1], edges[1:], cats)]
    return _FaceDesign(length, edges, bays, cats)


def _paint_bay(tex: np.ndarray, design: _FaceDesign, b: int, cat: _Catalogue) -> None:
    """Paint bay ``b`` of a shelf texture (tex height = SHELF_HEIGHT)."""
    top = SHELF_HEIGHT
    c0 = int(round(design.edges[b] * _PPM))
    c1 = int(round(design.edges[b + 1] * _PPM))
    reg = tex[:, c0:c1]
    reg[:] = _BG
    reg[_row(0.10, top) :] = _KICK
    reg[: _row(_PRODUCT_TOP, top)] = _HEADER
    for li, groups in enumerate(design.bays[b]):
        bottom = _BOARD_TOPS[li]
        ceil_h = (_BOARD_TOPS[li + 1] - _LIP_H) if li + 1 < len(_BOARD_TOPS) else _PRODUCT_TOP
        r1 = _row(bottom, top)
        for p, u0, u1, n in groups:
            if p < 0:
                continue
            r0 = _row(bottom + float(cat.hfrac[p]) * (ceil_h - bottom), top)
            w = (u1 - u0) / n
            for f in range(int(n)):
                a = int(round((u0 + f * w) * _PPM))
                e = int(round((u0 + (f + 1) * w) * _PPM)) - 1
                _paint_box(tex[r0:r1, a:e], cat, int(p))
        # board lip with price tags
        tex[_row(bottom, top) : _row(bottom - _LIP_H, top), c0:c1] = _LIP
        for p, u0, u1, n in groups:
            a = int(round(u0 * _PPM)) + 1
            tex[_row(bottom - 0.006, top) : _row(bottom - 0.032, top), a : min(a + 5, c1)] = _TAG
    # uprights at the bay edges
    tex[: _row(0.10, top), c0 : c0 + 4] = _UPRIGHT
    tex[: _row(0.10, top), max(c1 - 2, c0) : c1] = _UPRIGHT


def _render_face(design: _FaceDesign, cat: _Catalogue) -> np.ndarray:
    tex = np.empty((int(round(SHELF_HEIGHT * _PPM)), int(round(design.length * _PPM)), 3), np.uint8)
    tex[:] = _BG
    for b in range(len(design.bays)):
        _paint_bay(tex, design, b, cat)
    return tex


def _rect(tex: np.ndarray, top: float, u0: float, u1: float, h0: float, h1: float, colour) -> None:
    """Fill the texture rectangle u0..u1 (metres), heights h0..h1."""
    r0, r1 = _row(h1, top), _row(h0, top)
    c0, c1 = int(round(u0 * _PPM)), int(round(u1 * _PPM))
    tex[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = colour


def _poster(tex: np.ndarray, top: float, u0: float, u1: float, h0: float, h1: float, rng, kind: int) -> None:
    """A distinctive wall poster / sign."""
    bg = _hsv(np.array([rng.random()]), np.array([0.85]), np.array([0.85]))[0]
    fg = np.array([250, 250, 245], np.uint8) if kind % 2 == 0 else _hsv(np.array([rng.random()]), np.array([0.9]), np.array([0.95]))[0]
    _rect(tex, top, u0, u1, h0, h1, bg)
    w, h = u1 - u0, h1 - h0
    if kind == 0:  # text-like blocks
        for i in range(5):
            _rect(tex, top, u0 + 0.1 * w + i * 0.17 * w, u0 + 0.1 * w + i * 0.17 * w + 0.12 * w, h0 + 0.35 * h, h0 + 0.7 * h, fg)
    elif kind == 1:  # big disc
        r0, r1 = _row(h1, top), _row(h0, top)
        c0, c1 = int(round(u0 * _PPM)), int(round(u1 * _PPM))
        yy, xx = np.mgrid[r0:r1, c0:c1]
        cy, cx, rad = (r0 + r1) / 2, (c0 + c1) / 2, 0.4 * (r1 - r0)
        m = (yy - cy) ** 2 + (xx - cx) ** 2 < rad**2
        tex[r0:r1, c0:c1][m] = fg
    elif kind == 2:  # diagonal stripes
        r0, r1 = _row(h1, top), _row(h0, top)
        c0, c1 = int(round(u0 * _PPM)), int(round(u1 * _PPM))
        yy, xx = np.mgrid[r0:r1, c0:c1]
        m = ((xx + yy) // 18) % 2 == 0
        tex[r0:r1, c0:c1][m] = fg
    else:  # horizontal bands
        for i in range(3):
            _rect(tex, top, u0, u1, h0 + (0.15 + 0.3 * i) * h, h0 + (0.27 + 0.3 * i) * h, fg)


def _fridges(tex: np.ndarray, top: float, u0: float, u1: float, height: float, rng) -> None:
    """Glass-door fridges with faint products behind the glass."""
    _rect(tex, top, u0, u1, 0.0, height, np.array([205, 208, 214], np.uint8))
    door = 0.75
    n = int((u1 - u0) / door)
    dairy = _hsv(rng.random(24) * 0.2 + 0.55, rng.uniform(0.0, 0.6, 24), rng.uniform(0.75, 1.0, 24))
    for i in range(n):
        a = u0 + i * door
        _rect(tex, top, a + 0.05, a + door - 0.05, 0.15, height - 0.08, np.array([172, 198, 218], np.uint8))
        for hb in np.arange(0.3, height - 0.2, 0.35):
            cols = rng.integers(0, len(dairy), 6)
            for j in range(6):
                col = ((dairy[cols[j]].astype(np.uint16) + np.array([172, 198, 218])) // 2).astype(np.uint8)
                _rect(tex, top, a + 0.08 + j * 0.1, a + 0.16 + j * 0.1, hb, hb + 0.22, col)
            _rect(tex, top, a + 0.05, a + door - 0.05, hb - 0.02, hb, np.array([225, 228, 232], np.uint8))


def _produce(rng, length: float, height: float) -> np.ndarray:
    """Wooden crates full of colourful fruit."""
    tex = np.empty((int(round(height * _PPM)), int(round(length * _PPM)), 3), np.uint8)
    tex[:] = (150, 104, 62)
    top = height
    for u in np.arange(0.0, length, 0.5):
        _rect(tex, top, u, u + 0.02, 0.0, height * 0.55, np.array([90, 60, 35], np.uint8))
    for hh in (0.12, 0.3):
        _rect(tex, top, 0.0, length, hh, hh + 0.015, np.array([110, 75, 45], np.uint8))
    fruit = _hsv(
        np.array([0.0, 0.05, 0.09, 0.14, 0.25, 0.33, 0.95]) + rng.uniform(-0.02, 0.02, 7),
        rng.uniform(0.7, 1.0, 7),
        rng.uniform(0.6, 0.95, 7),
    )
    r0 = _row(height, top)
    r1 = _row(height * 0.55, top)
    cell = 4
    nh, nw = (r1 - r0 + cell - 1) // cell, (tex.shape[1] + cell - 1) // cell
    # fruit kinds come in patches of 0.5 m crates, with per-cell variation
    crate_kind = rng.integers(0, len(fruit), int(length / 0.5) + 1)
    kinds = crate_kind[(np.arange(nw) * cell / (0.5 * _PPM)).astype(np.int64)]
    noise = rng.integers(-25, 26, (nh, nw, 1))
    colour = np.clip(fruit[kinds][None].astype(np.int16) + noise, 0, 255).astype(np.uint8)
    colour = np.repeat(np.repeat(colour, cell, 0), cell, 1)
    tex[r0:r1] = colour[: r1 - r0, : tex.shape[1]]
    return tex


def _checkout_tex() -> np.ndarray:
    h = 0.95
    tex = np.empty((int(round(h * _PPM)), int(round(2.0 * _PPM)), 3), np.uint8)
    tex[:] = (58, 62, 70)
    _rect(tex, h, 0.0, 2.0, 0.0, 0.08, np.array([25, 25, 28], np.uint8))
    _rect(tex, h, 0.0, 2.0, 0.55, 0.65, np.array([205, 32, 42], np.uint8))
    _rect(tex, h, 0.0, 2.0, 0.88, 0.95, np.array([190, 192, 196], np.uint8))
    for u in (0.3, 1.1):
        _rect(tex, h, u, u + 0.4, 0.2, 0.45, np.array([95, 100, 110], np.uint8))
    return tex


def _deli_tex(length: float, height: float = 2.6) -> np.ndarray:
    tex = np.empty((int(round(height * _PPM)), int(round(length * _PPM)), 3), np.uint8)
    tex[:] = (240, 240, 236)
    top = height
    # white tiles with grey grout
    tex[::15] = (200, 200, 198)
    tex[:, ::15] = (200, 200, 198)
    # glass counter with meat/cheese colours
    _rect(tex, top, 0.0, length, 0.0, 0.35, np.array([150, 30, 35], np.uint8))
    _rect(tex, top, 0.0, length, 0.35, 1.2, np.array([200, 215, 220], np.uint8))
    goods = [(200, 90, 90), (235, 200, 120), (230, 170, 150), (180, 60, 60), (245, 225, 170)]
    for i, u in enumerate(np.arange(0.1, length - 0.3, 0.45)):
        _rect(tex, top, u, u + 0.38, 0.45, 0.75, np.array(goods[i % len(goods)], np.uint8))
    _rect(tex, top, 0.0, length, 1.2, 1.25, np.array([160, 165, 170], np.uint8))
    # red band with a sign
    _rect(tex, top, 0.0, length, 2.0, 2.45, np.array([180, 25, 35], np.uint8))
    for u in np.arange(0.5, length - 1.0, 3.0):
        for k in range(4):
            _rect(tex, top, u + 0.25 * k, u + 0.25 * k + 0.18, 2.08, 2.37, np.array([250, 245, 235], np.uint8))
    return tex


def _endcap_tex(rng, cat: _Catalogue, special: int) -> np.ndarray:
    width = _GONDOLA_DEPTH
    tex = np.empty((int(round(SHELF_HEIGHT * _PPM)), int(round(width * _PPM)), 3), np.uint8)
    tex[:] = _BG
    top = SHELF_HEIGHT
    if special >= 0:
        colours = [(230, 40, 160), (30, 200, 220), (150, 220, 30), (250, 200, 20)]
        c = np.array(colours[special % len(colours)], np.uint8)
        tex[:] = c
        yy, xx = np.mgrid[0 : tex.shape[0], 0 : tex.shape[1]]
        if special % 2 == 0:
            tex[((xx + yy) // 12) % 2 == 0] = (250, 240, 60) if special == 0 else (250, 250, 250)
        else:
            m = (yy - 60) ** 2 + (xx - tex.shape[1] / 2) ** 2 < 30**2
            tex[m] = (20, 20, 30)
        _rect(tex, top, 0.0, width, 0.0, 0.1, _KICK)
        return tex
    p = int(rng.integers(cat.n))
    tex[: _row(_PRODUCT_TOP, top)] = _HEADER
    _rect(tex, top, 0.05, width - 0.05, 1.72, 1.92, cat.base[p])
    for li, bottom in enumerate(_BOARD_TOPS):
        ceil_h = (_BOARD_TOPS[li + 1] - _LIP_H) if li + 1 < len(_BOARD_TOPS) else 1.7
        r0 = _row(bottom + float(cat.hfrac[p]) * (ceil_h - bottom), top)
        r1 = _row(bottom, top)
        n = 4
        for f in range(n):
            a = int(round((0.03 + f * (width - 0.06) / n) * _PPM))
            e = int(round((0.03 + (f + 1) * (width - 0.06) / n) * _PPM)) - 1
            _paint_box(tex[r0:r1, a:e], cat, p)
        _rect(tex, top, 0.0, width, bottom - _LIP_H, bottom, _LIP)
    _rect(tex, top, 0.0, width, 0.0, 0.1, _KICK)
    return tex
