"""Store maps: everything a run needs from a store's reference videos, built once.

``carttrack map build`` writes a store map (``STORE.ctmap``); ``carttrack run --map``
and ``carttrack batch`` localize new footage against it without the dataset.

File format (version 1)
=======================

A ``.ctmap`` is one ZIP archive (members stored uncompressed, except
``local_features.npz``, deflated) holding a JSON manifest and one ``.npz`` (numpy
arrays, no pickled objects) per *component*::

    manifest.json          {"format": "carttrack-storemap", "version": 1,
                            "carttrack_version", "created_utc", "map_id",
                            "provenance": {...},
                            "components": {NAME: {"file": "NAME.npz", "sha256": hex,
                                                  "bytes": n, "required": bool,
                                                  "meta": {...}}}}
    reference.npz          the reference frames, in index order: video_id (V,),
                           offsets (V+1,), names (M,), frame (M,), pos_m (M, 2),
                           heading_rad (M,); meta: images_sha256 (the reference images'
                           names and bytes), dataset
    index.npz              the global retrieval index (IndexSpec ``spec``, default sq6):
                           codes (M, ...), and as the spec needs sq_trained (faiss
                           ScalarQuantizer ranges), pq_centroids, pca_mean,
                           pca_components, and exact (M, D) float32: the exact
                           descriptors whose best ``rescore`` candidates of every
                           search are re-scored (the compact index's default);
                           meta: localizer, spec, k, source, dim, rescore,
                           extractor (name, params of the CNN descriptor)
    local_features.npz     SIFT of every reference image (the verification's):
                           names (M,), offsets (M+1,), keypoints_px (P, 2) float32,
                           descriptors (P, 128) uint8; meta: extractor params
    camera.npz             (no arrays) meta: the calibrated pinhole camera
    calibration.npz        the tracker calibration data: each reference video localized
                           (and verified) against the other reference videos, arrays
                           ``p<i>_<field>`` of the measurements of pair i (t_s, pos_m,
                           heading_rad, score, valid, ref_index, evidence_*); meta:
                           pairs [{video, source, evidence}], verify. The trackers fit
                           their measurement model from it at run time, for the
                           tracker and config of that run, exactly as a run on the
                           dataset does; a pair's visual odometry, when it has one,
                           as ``p<i>_odometry_<field>``.
    odometry.npz           (optional; no arrays) meta: the visual odometry's camera,
                           its sigma calibration on the reference videos and its config
                           (:func:`visual_odometry_from_map` estimates a query's
                           odometry from it without the reference images).

``provenance`` records the command's settings (videos, localizer, index, k, seed,
verification on/off and its config and hash, the CNN and SIFT parameter hashes) and
the reference images' hash. ``map_id`` is a hash of every component's checksum:
two maps with the same id hold the same data.

Reading a map checks, in order: a ZIP archive, a manifest of this format, a version
this carttrack reads (a newer one is refused with the version numbers), every
required component present, every component's sha256, and the shapes agreeing
across components. Each failure is one :class:`~carttrack.errors.DataError` naming
the file and the rule. A component this version does not know is kept (see
:meth:`StoreMap.component`) and ignored, unless it is marked ``required`` (then the map
needs a newer carttrack): adding a component later (e.g. an odometry calibration) is
one more manifest entry, not a new format; a change that old readers would
misread raises ``version``.
"""
from __future__ import annotations

import datetime
import hashlib
import io
import json
import logging
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .cache import atomic_write_bytes, hash_files, stable_hash
from .data import Dataset, Video
from .errors import CarttrackError, DataError
from .measurement import GeometricEvidence, Measurements

log = logging.getLogger(__name__)

FORMAT = "carttrack-storemap"
VERSION = 1
MANIFEST = "manifest.json"
REQUIRED = ("reference", "index", "local_features", "camera", "calibration")
DEFLATED = ("local_features",)  # members worth compressing (SIFT descriptors); the rest is stored
MAP_LOCALIZERS = ("cnn",)


# --- the container ------------------------------------------------------------------------

@dataclass
class Component:
    """One named part of a map: JSON-able ``meta`` and numpy ``arrays``."""

    meta: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)
    required: bool = True


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def write_map(path: str | Path, components: dict[str, Component], provenance: dict) -> dict:
    """Write ``components`` as a store map at ``path`` atomically; returns the manifest."""
    entries, blobs = {}, {}
    for name, comp in components.items():
        data = _npz_bytes(comp.arrays)
        blobs[name] = data
        entries[name] = {"file": f"{name}.npz", "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                         "required": bool(comp.required), "meta": comp.meta}
    import carttrack
    manifest = {"format": FORMAT, "version": VERSION, "carttrack_version": carttrack.__version__,
                "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "map_id": map_id_of(entries), "provenance": provenance, "components": entries}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True, default=_json_default))
        for name, data in blobs.items():
            z.writestr(zipfile.ZipInfo(entries[name]["file"], date_time=(1980, 1, 1, 0, 0, 0)), data,
                       compress_type=zipfile.ZIP_DEFLATED if name in DEFLATED else zipfile.ZIP_STORED,
                       compresslevel=1 if name in DEFLATED else None)
    atomic_write_bytes(path, buf.getvalue())
    return manifest


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def map_id_of(entries: dict) -> str:
    return stable_hash(sorted((n, e["sha256"]) for n, e in entries.items()))


def _open_map(path: Path) -> zipfile.ZipFile:
    if not path.exists():
        raise DataError(path, "store map does not exist")
    if not path.is_file():
        raise DataError(path, "store map is not a file (a .ctmap written by `carttrack map build`)")
    try:
        return zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise DataError(path, "not a carttrack store map: not a ZIP archive (a .ctmap is written by "
                        "`carttrack map build`)") from None
    except OSError as e:
        raise DataError(path, f"cannot read store map: {e.strerror or e}") from None


def _checked_manifest(path: Path, z: zipfile.ZipFile) -> dict:
    """The manifest of an open map: format, version and component table checked."""
    try:
        raw = z.read(MANIFEST)
    except KeyError:
        raise DataError(path, f"not a carttrack store map: no {MANIFEST} in the archive") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise DataError(path, f"damaged store map: {MANIFEST} cannot be read ({e})") from None
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise DataError(path, f"damaged store map: {MANIFEST} is not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DataError(path, f"not a carttrack store map: {MANIFEST} does not say format {FORMAT!r}")
    ver = manifest.get("version")
    if not isinstance(ver, int) or isinstance(ver, bool) or ver < 1:
        raise DataError(path, f"damaged store map: format version {ver!r} is not a positive integer")
    if ver > VERSION:
        raise DataError(path, f"store map format version {ver} is newer than this carttrack reads "
                        f"({VERSION}); made by carttrack {manifest.get('carttrack_version', '?')}: upgrade "
                        "carttrack or rebuild the map")
    entries = manifest.get("components")
    if not isinstance(entries, dict):
        raise DataError(path, f"damaged store map: {MANIFEST} has no components table")
    for name in REQUIRED:
        if name not in entries:
            raise DataError(path, f"incomplete store map: component {name!r} is missing "
                            f"(a version-{VERSION} map has {', '.join(REQUIRED)})")
    for name, e in entries.items():
        if name not in REQUIRED and isinstance(e, dict) and e.get("required"):
            raise DataError(path, f"store map needs a newer carttrack: required component {name!r} is "
                            "unknown to this version")
        if not isinstance(e, dict) or not isinstance(e.get("file"), str) or not isinstance(e.get("sha256"), str):
            raise DataError(path, f"damaged store map: manifest entry of component {name!r} lacks file/sha256")
    if manifest.get("map_id") != map_id_of(entries):
        raise DataError(path, "damaged store map: map_id does not match the components' checksums")
    return manifest


def read_map_manifest(path: str | Path) -> dict:
    """Only the manifest (format, version, components table and map_id checked; the
    components themselves are not read: cheap, e.g. to see whether outputs are current)."""
    path = Path(path)
    with _open_map(path) as z:
        return _checked_manifest(path, z)


def read_map_components(path: str | Path) -> tuple[dict, dict[str, Component]]:
    """The manifest and the components of the store map at ``path``, every check of the
    module doc applied; a :class:`DataError` (file + rule) for the first that fails."""
    path = Path(path)
    z = _open_map(path)
    with z:
        manifest = _checked_manifest(path, z)
        entries = manifest["components"]
        comps = {}
        members = set(z.namelist())
        for name, e in entries.items():
            if e["file"] not in members:
                raise DataError(path, f"incomplete store map: file {e['file']} of component {name!r} is missing")
            try:
                data = z.read(e["file"])
            except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
                raise DataError(path, f"damaged store map: component {name!r} cannot be read ({err})") from None
            if hashlib.sha256(data).hexdigest() != e["sha256"]:
                raise DataError(path, f"damaged store map: component {name!r} fails its sha256 checksum")
            try:
                with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                    arrays = {k: npz[k] for k in npz.files}
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
                raise DataError(path, f"damaged store map: component {name!r} is not a numpy archive ({err})") \
                    from None
            comps[name] = Component(dict(e.get("meta") or {}), arrays, bool(e.get("required", name in REQUIRED)))
    return manifest, comps


# --- the typed view -------------------------------------------------------------------

def _need(path, comp: str, arrays: dict, keys) -> None:
    for k in keys:
        if k not in arrays:
            raise DataError(path, f"damaged store map: component {comp!r} lacks array {k!r}")


class StoreMap:
    """A loaded store map: the reference videos (poses, no images), the retrieval
    index, the reference local features, the camera and the calibration pairs."""

    def __init__(self, manifest: dict, components: dict[str, Component], path: Path | None = None):
        self.manifest = manifest
        self.components = components
        self.path = path
        where = path or "<store map>"
        ref = components["reference"].arrays
        _need(where, "reference", ref, ("video_id", "offsets", "names", "frame", "pos_m", "heading_rad"))
        m = len(ref["names"])
        off = ref["offsets"]
        if (off.ndim != 1 or len(off) != len(ref["video_id"]) + 1 or off[0] != 0 or off[-1] != m
                or np.any(np.diff(off) < 0) or ref["pos_m"].shape != (m, 2) or ref["heading_rad"].shape != (m,)
                or ref["frame"].shape != (m,)):
            raise DataError(where, "damaged store map: reference arrays disagree in length")
        self.reference = [Video(int(v), [str(n) for n in ref["names"][a:b]], ref["frame"][a:b].astype(np.int64), [],
                                ref["pos_m"][a:b].astype(float), ref["heading_rad"][a:b].astype(float))
                          for v, a, b in zip(ref["video_id"], off[:-1], off[1:])]
        self.n_frames = m
        lf = components["local_features"].arrays
        _need(where, "local_features", lf, ("names", "offsets", "keypoints_px", "descriptors"))
        if (len(lf["names"]) != m or lf["offsets"].shape != (m + 1,) or lf["offsets"][-1] != len(lf["keypoints_px"])
                or lf["descriptors"].shape != (len(lf["keypoints_px"]), 128)
                or [str(n) for n in lf["names"]] != [n for v in self.reference for n in v.names]):
            raise DataError(where, "damaged store map: local features do not match the reference frames")
        idx = components["index"]
        _need(where, "index", idx.arrays, ("codes",))
        if len(idx.arrays["codes"]) != m:
            raise DataError(where, "damaged store map: the index has "
                            f"{len(idx.arrays['codes'])} entries for {m} reference frames")
        for key in ("localizer", "spec", "k", "source", "extractor"):
            if key not in idx.meta:
                raise DataError(where, f"damaged store map: index meta lacks {key!r}")
        cal = components["calibration"]
        if not isinstance(cal.meta.get("pairs"), list):
            raise DataError(where, "damaged store map: calibration meta lacks its pairs")
        if "camera" not in components["camera"].meta:
            raise DataError(where, "damaged store map: camera meta lacks the camera")

    @classmethod
    def load(cls, path: str | Path) -> "StoreMap":
        manifest, comps = read_map_components(path)
        return cls(manifest, comps, Path(path))

    def component(self, name: str) -> Component | None:
        """Any component by name (also ones this version does not interpret)."""
        return self.components.get(name)

    @property
    def map_id(self) -> str:
        return str(self.manifest["map_id"])

    @property
    def provenance(self) -> dict:
        return dict(self.manifest.get("provenance") or {})

    @property
    def k(self) -> int:
        return int(self.components["index"].meta["k"])

    @property
    def verify(self) -> bool:
        return bool(self.components["calibration"].meta.get("verify"))

    @property
    def ref_pos_m(self) -> np.ndarray:
        return np.concatenate([v.pos_m for v in self.reference])

    @property
    def ref_heading_rad(self) -> np.ndarray:
        return np.concatenate([v.heading_rad for v in self.reference])

    def retrieval_index(self):
        """The index as the localizer built it (same codes, same quantizer)."""
        return index_from_component(self.components["index"], self.reference, self.path)

    def local_features(self):
        from .geometry.local_features import LocalFeatureSet
        lf = self.components["local_features"].arrays
        return LocalFeatureSet(tuple(str(n) for n in lf["names"]), lf["offsets"].astype(np.int64),
                               lf["keypoints_px"], lf["descriptors"])

    def camera(self):
        return _camera_from_meta(self.components["camera"].meta["camera"])

    def verify_config(self):
        from .config import parse_config
        return parse_config("verify", self.provenance.get("verify_config", {}), f"{self.path} (map's verify config)")

    def calibration_pairs(self) -> list[tuple[Measurements, Video]]:
        return pairs_from_component(self.components["calibration"], self.reference, self.path)

    def describe(self) -> str:
        p = self.provenance
        size = sum(int(e.get("bytes", 0)) for e in self.manifest["components"].values())
        return (f"store map {self.path} (format v{self.manifest['version']}, id {self.map_id}): "
                f"{self.n_frames} reference frames of videos {','.join(str(v.video_id) for v in self.reference)}, "
                f"localizer {p.get('localizer')} index {p.get('index')} k={self.k}, verification "
                f"{'on' if self.verify else 'off'}, {size / 2 ** 20:.1f} MiB")


# --- components from the pipeline's objects and back ------------------------------------

def index_component(index, localizer, k: int) -> Component:
    """The retrieval index of a fitted :class:`RetrievalLocalizer`."""
    from .localizers.retrieval import CompactIndex, faiss_vector
    spec = localizer.index_spec
    arrays = {"codes": index.features}
    meta = {"localizer": localizer.name, "spec": spec.name, "k": int(k), "source": localizer.source,
            "dim": int(index.features.shape[1]) if spec.exact else None,
            "extractor": {"name": localizer.store.extractor.name, "params": localizer.store.extractor.params}}
    if isinstance(index, CompactIndex):
        if index.mean is not None:
            arrays["pca_mean"], arrays["pca_components"] = index.mean, index.components
        if index.pq is not None:
            if hasattr(index.pq, "ksub"):
                arrays["pq_centroids"] = faiss_vector(index.pq.centroids)
                meta["pq"] = {"d": int(index.pq.d), "M": int(index.pq.M), "nbits": int(index.pq.nbits)}
            else:
                arrays["sq_trained"] = faiss_vector(index.pq.trained)
                meta["sq"] = {"d": int(index.pq.d), "bits": int(spec.sq_bits)}
        if index.rescore_n:  # the exact rows the localizer re-scores its best candidates with
            arrays["exact"] = index.exact_rows.take(np.arange(len(index.exact_rows)))
            meta["rescore"] = int(index.rescore_n)
    return Component(meta, arrays)


def index_from_component(comp: Component, reference: list[Video], where=None):
    from .localizers.retrieval import CompactIndex, ExactRows, IndexSpec, RetrievalIndex, _import_faiss
    a, meta = comp.arrays, comp.meta
    try:
        spec = IndexSpec(meta["spec"])
    except ValueError as e:
        raise DataError(where or "<store map>", f"damaged store map: index spec: {e}") from None
    pos = np.concatenate([v.pos_m for v in reference])
    head = np.concatenate([v.heading_rad for v in reference])
    names = [n for v in reference for n in v.names]
    vid = np.concatenate([np.full(len(v), v.video_id) for v in reference])
    if spec.exact:
        return RetrievalIndex(np.ascontiguousarray(a["codes"], np.float32), pos, head, names, vid)
    pq = None
    if spec.sq_bits is not None or spec.pq_m is not None:
        faiss = _import_faiss()
        if spec.sq_bits is not None:
            _need(where, "index", a, ("sq_trained",))
            qtype = {4: faiss.ScalarQuantizer.QT_4bit, 6: faiss.ScalarQuantizer.QT_6bit,
                     8: faiss.ScalarQuantizer.QT_8bit}[spec.sq_bits]
            pq = faiss.ScalarQuantizer(int(meta["sq"]["d"]), qtype)
            faiss.copy_array_to_vector(np.ascontiguousarray(a["sq_trained"], np.float32), pq.trained)
        else:
            _need(where, "index", a, ("pq_centroids",))
            p = meta["pq"]
            pq = faiss.ProductQuantizer(int(p["d"]), int(p["M"]), int(p["nbits"]))
            faiss.copy_array_to_vector(np.ascontiguousarray(a["pq_centroids"], np.float32), pq.centroids)
    index = CompactIndex(a["codes"], pos, head, names, vid, spec=spec, mean=a.get("pca_mean"),
                         components=a.get("pca_components"), pq=pq)
    rescore = int(meta.get("rescore") or 0)
    if rescore:
        _need(where, "index", a, ("exact",))
        exact = np.asarray(a["exact"], np.float32)
        if exact.shape[0] != len(names):
            raise DataError(where or "<store map>", f"damaged store map: the index's exact rows are {exact.shape[0]}, "
                            f"the references {len(names)}")
        index.with_exact(ExactRows([exact]), rescore)
    return index


_MEAS_FIELDS = ("t_s", "pos_m", "heading_rad", "score", "valid")
ODOMETRY_FIELDS = ("dtheta_rad", "sigma_theta_rad", "dpos_m", "sigma_xy_m", "dir_rad", "sigma_dir_rad")


def pairs_component(pairs: list[tuple[Measurements, Video]], verify: bool) -> Component:
    arrays, meta = {}, []
    for i, (m, v) in enumerate(pairs):
        for f in _MEAS_FIELDS:
            arrays[f"p{i}_{f}"] = getattr(m, f)
        if m.ref_index is not None:
            arrays[f"p{i}_ref_index"] = m.ref_index
        if m.cov is not None:
            arrays[f"p{i}_cov"] = m.cov
        ev = m.evidence
        if ev is not None:
            for f in ("inliers", "verified", "refined", "refined_cov"):
                arrays[f"p{i}_evidence_{f}"] = getattr(ev, f)
        od = m.odometry
        if od is not None:
            for f in ODOMETRY_FIELDS:
                arrays[f"p{i}_odometry_{f}"] = getattr(od, f)
        meta.append({"video": int(v.video_id), "source": m.source, "evidence": ev is not None,
                     "odometry": None if od is None else od.source,
                     "odometry_xy_sigma_holds_jitter": None if od is None else od.xy_sigma_holds_jitter})
    return Component({"pairs": meta, "verify": bool(verify)}, arrays)


def pairs_from_component(comp: Component, reference: list[Video], where=None) -> list[tuple[Measurements, Video]]:
    by_id = {v.video_id: v for v in reference}
    out = []
    a = comp.arrays
    for i, p in enumerate(comp.meta["pairs"]):
        v = by_id.get(int(p["video"]))
        if v is None:
            raise DataError(where or "<store map>", f"damaged store map: calibration pair {i} names video "
                            f"{p['video']}, not a reference video")
        _need(where, "calibration", a, [f"p{i}_{f}" for f in _MEAS_FIELDS])
        ev = None
        if p.get("evidence"):
            ev = GeometricEvidence(*(a[f"p{i}_evidence_{f}"] for f in ("inliers", "verified", "refined",
                                                                       "refined_cov")))
        od = None
        if p.get("odometry") is not None:
            from .odometry import Odometry
            _need(where, "calibration", a, [f"p{i}_odometry_{f}" for f in ODOMETRY_FIELDS])
            # maps written before the flag was stored: only visual odometry's sigma was calibrated on labels
            held = p.get("odometry_xy_sigma_holds_jitter")
            od = Odometry(*(a[f"p{i}_odometry_{f}"] for f in ODOMETRY_FIELDS), source=str(p["odometry"]),
                          xy_sigma_holds_jitter=(p["odometry"] == "visual") if held is None else bool(held))
        try:
            m = Measurements(tuple(v.names), *(a[f"p{i}_{f}"] for f in _MEAS_FIELDS), a.get(f"p{i}_cov"),
                             a.get(f"p{i}_ref_index"), str(p.get("source", "")), ev, od)
        except ValueError as e:
            raise DataError(where or "<store map>", f"damaged store map: calibration pair {i}: {e}") from None
        out.append((m, v))
    return out


def _camera_meta(cam) -> dict:
    d = {k: v for k, v in asdict(cam).items() if k != "info"}
    d["size_wh"] = list(cam.size_wh)
    return d


def _camera_from_meta(d: dict):
    from .geometry.camera import PinholeCamera
    d = dict(d)
    d["size_wh"] = tuple(d["size_wh"])
    return PinholeCamera(**d)


def odometry_component(reference: list[Video], cache_dir, odometry_config=None, progress: bool = False,
                       seed: int = 0) -> Component:
    """The visual odometry's camera and sigma calibration on ``reference`` (optional
    component: what a run needs to estimate a query's odometry without the reference
    images)."""
    from .geometry.odometry import VisualOdometry
    vo = VisualOdometry.from_file(odometry_config, cache_dir, progress, seed)
    cam = vo.camera(reference)
    cal = vo.calibration(reference, cam)
    return Component({"camera": _camera_meta(cam), "calibration": json.loads(cal.to_json()),
                      "config": asdict(vo.cfg)}, {}, required=False)


def visual_odometry_from_map(smap: "StoreMap", cache_dir=None, progress: bool = False, seed: int = 0):
    """A :class:`~carttrack.geometry.odometry.VisualOdometry` whose camera and sigmas for
    the map's reference set are the map's (None when the map has no odometry component):
    ``vo.estimate(video, smap.reference)`` then needs only the query's images."""
    comp = smap.component("odometry")
    if comp is None:
        return None
    from .config import parse_config
    from .geometry.odometry import OdometryCalibration, VisualOdometry

    class MapOdometry(VisualOdometry):
        """The map's camera and calibration for the map's reference set; anything else as usual."""

        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            self.map_key = self._set_key(smap.reference)
            self.map_camera = _camera_from_meta(comp.meta["camera"])
            self.map_calibration = OdometryCalibration.from_json(json.dumps(comp.meta["calibration"]))

        def camera(self, reference):
            return self.map_camera if self._set_key(reference) == self.map_key else super().camera(reference)

        def calibration(self, reference, camera=None):
            if self._set_key(reference) == self.map_key:
                return self.map_calibration
            return super().calibration(reference, camera)

    return MapOdometry(parse_config("odometry", comp.meta["config"], f"{smap.path} (map's odometry config)"),
                       cache_dir, progress, seed)


def concat_local_features(sets):
    """Several :class:`LocalFeatureSet` as one packed set (offsets shifted)."""
    from .geometry.local_features import LocalFeatureSet
    offs, base = [np.zeros(1, np.int64)], 0
    for s in sets:
        offs.append(np.asarray(s.offsets[1:], np.int64) - int(s.offsets[0]) + base)
        base += int(s.offsets[-1]) - int(s.offsets[0])
    return LocalFeatureSet(tuple(n for s in sets for n in s.names), np.concatenate(offs),
                           np.concatenate([s.keypoints_px for s in sets]).astype(np.float32),
                           np.concatenate([s.descriptors for s in sets]).astype(np.uint8))


def reference_component(reference: list[Video], dataset_root) -> Component:
    names = [n for v in reference for n in v.names]
    paths = [p for v in reference for p in v.image_paths]
    return Component({"images_sha256": hash_files(paths, names), "dataset": str(dataset_root)},
                     {"video_id": np.array([v.video_id for v in reference], np.int64),
                      "offsets": np.cumsum([0] + [len(v) for v in reference]).astype(np.int64),
                      "names": np.array(names), "frame": np.concatenate([v.frame for v in reference]).astype(np.int64),
                      "pos_m": np.concatenate([v.pos_m for v in reference]),
                      "heading_rad": np.concatenate([v.heading_rad for v in reference])})


# --- building -----------------------------------------------------------------------------

def build_store_map(dataset: Dataset, out: str | Path, videos: list[int] | None = None, localizer: str = "cnn",
                    k: int = 10, cache_dir: Path | None = None, seed: int = 0, verify: bool = True,
                    verify_config: Path | None = None, progress: bool = False, index: str | None = None,
                    odometry_config: Path | None = None, odometry: bool = True) -> dict:
    """Map the store from its labelled ``videos`` (default: every labelled video) and
    write it to ``out``; returns the manifest. The references, index, camera and
    calibration pairs are exactly those ``carttrack run`` builds for a query video
    outside ``videos``."""
    from .config import config_hash, load_config
    from .localizers.registry import make_localizer
    from .protocol import calibration_pairs, make_geometry

    if localizer not in MAP_LOCALIZERS:
        raise CarttrackError(f"a store map holds a retrieval index of the CNN descriptors: --localizer "
                             f"{localizer!r} is not supported (use {', '.join(MAP_LOCALIZERS)})")
    ids = list(videos) if videos else dataset.labelled_ids
    for v in ids:
        if not dataset.video(v).labelled:
            raise DataError(dataset.root, f"video {v} is unlabelled: a store map is built from labelled videos "
                            f"(labelled: {', '.join(map(str, dataset.labelled_ids))})")
    if len(set(ids)) != len(ids):
        raise CarttrackError(f"--videos names a video twice: {','.join(map(str, ids))}")
    if not ids:
        raise DataError(dataset.root, "no labelled video to build the store map from")
    reference = [dataset.video(v) for v in sorted(ids)]  # the order of reference_for (dataset.labelled_ids)
    vcfg = load_config("verify", verify_config)
    opts = {} if index is None else {"index": index}
    loc = make_localizer(localizer, cache_dir, k=k, progress=progress, seed=seed, **opts)
    loc.fit(reference)
    geometry = make_geometry(cache_dir, verify_config, progress, seed) if verify else None
    from .geometry.service import GeometricVerification
    geo_for_features = geometry or GeometricVerification(vcfg, cache_dir, progress, seed)
    cam = geo_for_features.camera(reference)
    sets = [geo_for_features.store.video_features(v) for v in reference]
    lf = concat_local_features(sets)
    from .protocol import make_odometry
    # the pairs carry their visual odometry, as run's calibration pairs do (a run against the
    # map with --no-odometry drops it, as a run on the dataset with --no-odometry never adds it)
    pairs = calibration_pairs(localizer, reference, cache_dir, k, seed, progress, geometry,
                              make_odometry(cache_dir, odometry_config, progress, seed) if odometry else None)
    camera_meta = _camera_meta(cam)
    comps = {
        "reference": reference_component(reference, dataset.root),
        "index": index_component(loc.index, loc, k),
        "local_features": Component({"extractor": geo_for_features.store.extractor.params},
                                    {"names": np.array(lf.names), "offsets": lf.offsets,
                                     "keypoints_px": lf.keypoints_px, "descriptors": lf.descriptors}),
        "camera": Component({"camera": camera_meta, "info": cam.info}),
        "calibration": pairs_component(pairs, verify),
    }
    if odometry:  # optional component: a map built with --no-odometry tracks without it
        comps["odometry"] = odometry_component(reference, cache_dir, odometry_config, progress, seed)
    provenance = {"videos": [v.video_id for v in reference], "localizer": localizer, "index": loc.index_spec.name,
                  "k": int(k), "seed": int(seed), "verify": bool(verify), "odometry": bool(odometry),
                  "verify_config": asdict(vcfg),
                  "verify_config_hash": config_hash(vcfg),
                  "cnn_params_hash": stable_hash(loc.store.extractor.params),
                  "sift_params_hash": stable_hash(geo_for_features.store.extractor.params),
                  "reference_images_sha256": comps["reference"].meta["images_sha256"],
                  "dataset": str(dataset.root)}
    return write_map(out, comps, provenance)
