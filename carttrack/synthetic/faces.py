"""The textured vertical faces (segments) of the floor plan that the renderer ray casts."""

from __future__ import annotations

from dataclasses import dataclass

from .config import _X0, _X1, _Y0, _Y1, CEILING_HEIGHT
from .floorplan import _GONDOLA_Y, _N_AISLES, Obstacle, _obstacles


@dataclass
class _Face:
    p0: tuple[float, float]
    p1: tuple[float, float]  # the visible side is to the right of p0 -> p1
    height: float
    tex: str  # texture key
    u_off: float  # texture u (metres) at p0


def _u_global(normal: tuple[int, int], x: float, y: float) -> float:
    """Shared texture coordinate for faces with the given axis normal (so twins align).

    Shelf faces (normals along x) measure u from the gondolas' start, so every
    gondola face has texture coordinates 0.._GONDOLA_LEN.
    """
    if normal == (0, 1):
        return _X1 - x
    if normal == (0, -1):
        return x - _X0
    if normal == (1, 0):
        return y - _GONDOLA_Y[0]
    return _GONDOLA_Y[1] - y


def _rect_faces(o: Obstacle, keys: dict[tuple[int, int], str], global_u: bool) -> list[_Face]:
    """The four outward faces of an obstacle; ``keys`` maps outward normal -> texture key."""
    x0, y0, x1, y1 = o.x0, o.y0, o.x1, o.y1
    spec = [
        ((0, 1), (x1, y1), (x0, y1)),
        ((0, -1), (x0, y0), (x1, y0)),
        ((1, 0), (x1, y0), (x1, y1)),
        ((-1, 0), (x0, y1), (x0, y0)),
    ]
    faces = []
    for n, p0, p1 in spec:
        if n not in keys:
            continue
        u = _u_global(n, *p0) if global_u else 0.0
        faces.append(_Face(p0, p1, o.height, keys[n], u))
    return faces


def _faces() -> list[_Face]:
    faces: list[_Face] = []
    # outer walls (visible side inwards)
    faces.append(_Face((_X1, _Y0), (_X0, _Y0), CEILING_HEIGHT, "wall_s", 0.0))
    faces.append(_Face((_X0, _Y1), (_X1, _Y1), CEILING_HEIGHT, "wall_n", 0.0))
    faces.append(_Face((_X0, _Y0), (_X0, _Y1), CEILING_HEIGHT, "wall_w", 0.0))
    faces.append(_Face((_X1, _Y1), (_X1, _Y0), CEILING_HEIGHT, "wall_e", 0.0))
    obs = _obstacles()
    n_produce = 0
    gondolas = [o for o in obs if o.kind == "shelf"]
    for g, o in enumerate(gondolas):
        # gondola g: west face belongs to aisle g-1 (east side), east face to aisle g (west side)
        west = "face_west_corridor" if g == 0 else f"aisle{g - 1}_east"
        east = f"aisle{g}_west" if g < _N_AISLES else "face_produce"
        faces += _rect_faces(o, {(-1, 0): west, (1, 0): east}, True)
        faces += _rect_faces(o, {(0, 1): f"endcap_n{g}", (0, -1): f"endcap_s{g}"}, False)
    for o in obs:
        if o.kind == "checkout":
            faces += _rect_faces(o, {(0, 1): "checkout", (0, -1): "checkout", (1, 0): "checkout", (-1, 0): "checkout"}, False)
        elif o.kind == "produce":
            k = f"produce{n_produce}"
            n_produce += 1
            faces += _rect_faces(o, {(0, 1): k, (0, -1): k, (1, 0): k, (-1, 0): k}, False)
        elif o.kind == "fridge":
            faces += _rect_faces(o, {(0, 1): "fridge_run", (0, -1): "fridge_run", (1, 0): "fridge_end", (-1, 0): "fridge_end"}, False)
        elif o.kind == "deli":
            faces += _rect_faces(o, {(0, 1): "deli", (1, 0): "deli_side", (-1, 0): "deli_side"}, False)
    return faces
