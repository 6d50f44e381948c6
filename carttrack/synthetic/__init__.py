"""Procedural synthetic store: an EgoCart-shaped dataset generated from a seed.

The real EgoCart dataset (Spera et al., ICPR 2018) is not redistributable in
every setting, so carttrack can run end to end on a *synthetic* store that is
written in exactly the same folder layout::

    images/NAME.jpg          256x144 RGB JPEGs
    training_list.csv        "NAME, x, y, u, v, c" per labelled frame (no header)
    testing_list_blind.csv   "NAME" per unlabelled frame
    README.md                says it is synthetic (seed, size, generator version)

The store is a 21.5 m x 15.5 m floor plan (x in -11.8..9.7, y in -9.5..6.0
metres) with five parallel aisles of shelving that run along y, corridors
around them, a produce section with two islands, a fridge wall and a fridge
run, a deli counter, and checkouts with the exit.  Shelf faces carry
procedurally generated products (coloured boxes, stripes, labels, price tags)
from a catalogue of product categories (each with its own colours, package
sizes and print styles): each side of an aisle holds one category, so
different aisles look different as a whole, except that two pairs of aisles
are *twins* -- (0, 4) and (1, 3) reuse the same shelf designs (up to one
re-stocked bay), so a view in one is nearly identical to the corresponding
view in its twin.  Distinctive places make retrieval possible: the deli, the
checkouts with windows and an entrance, the produce islands, the fridges, a
few brightly coloured end-caps, wall posters and the perimeter shelving
(sections of different categories along the walls).

Every video is one lap of the same tour, like the real EgoCart videos that
each cover nearly the whole store: up the west corridor, a serpentine through
every aisle, through the produce section, down the fridge wall, past the deli
and the checkouts (into a checkout lane to the exit and back) -- about 120 m
for the default size.  Each video starts at a random point of the loop; the
labelled videos alternate between the two directions of travel (the others
pick one at random), so every place is seen both ways.  Carts walk at 0.6-1.0
m/s (0.2-0.33 m per kept frame), stop for a few seconds now and then
(identical poses), and turn on the spot at the waypoints (a U-turn at the
exit).  The frame number runs on a 60 Hz clock and every 20th frame is kept
(3 fps); a few runs of frames are missing (time gaps).  The small size (for
tests) tours a ~21 m loop through the two westmost aisles instead.  Images are
ray cast (numpy, all columns at once) from a camera 1.0 m above the floor
looking along the heading with a 70 degree horizontal field of view.  Each
video gets a small exposure and white-balance change, a few
moved/recoloured/sold-out products and a little image noise.

Everything is deterministic for a seed (``numpy.random.default_rng`` streams
keyed by the seed, the video and the frame); nothing is downloaded.

Modules, one concern each: :mod:`.config` (generator version, image and camera
constants, sizes, :class:`SyntheticConfig`, random streams), :mod:`.floorplan` (the
obstacles, free space, zones), :mod:`.textures` (procedural shelf, poster, fridge,
produce, checkout, deli and end-cap textures), :mod:`.faces` (the textured segments of
the floor plan), :mod:`.render` (texture atlases, the ray caster, :func:`render_view`),
:mod:`.tours` (the ground-truth poses of every frame), :mod:`.dataset` (the dataset
writer and its cache).

Public API (re-exported here): :class:`SyntheticConfig`, :func:`generate_store`,
:func:`ensure_synthetic_store`, :func:`synthetic_store_path`, :func:`ground_truth_video`,
:func:`store_map`, :func:`store_poses`, :func:`render_view`, :func:`zone_of`,
:func:`is_free`, :data:`STORE_BOUNDS`, :data:`GENERATOR_VERSION`.
"""

from ..data import frame_name
from .config import CAMERA_HEIGHT, GENERATOR_VERSION, HFOV_DEG, NUM_ZONES, SIZES, STORE_BOUNDS, SyntheticConfig
from .dataset import ensure_synthetic_store, generate_store, ground_truth_video, synthetic_store_path
from .floorplan import Obstacle, aisle_centres, is_free, store_map, twin_aisles, zone_of
from .render import render_view
from .tours import FramePose, store_poses

__all__ = [
    "GENERATOR_VERSION",
    "SIZES",
    "STORE_BOUNDS",
    "HFOV_DEG",
    "CAMERA_HEIGHT",
    "NUM_ZONES",
    "SyntheticConfig",
    "Obstacle",
    "FramePose",
    "generate_store",
    "ensure_synthetic_store",
    "synthetic_store_path",
    "store_map",
    "store_poses",
    "render_view",
    "zone_of",
    "is_free",
    "aisle_centres",
    "twin_aisles",
    "frame_name",
    "ground_truth_video",
]
