"""The clip index written by ``driveworld prepare``: one safe, self-describing file per dataset.

The index is a zip archive (``.npz``-compatible) holding ``index.json`` plus one ``.npy`` per array, written with
``allow_pickle=False`` and read back the same way: loading an index never runs code. It is written to a
temporary sibling and renamed into place, so a reader sees the old index or the new one, never half of one.

``index.json``: ``schema_version`` (:data:`SCHEMA_VERSION`), ``format`` ("nuscenes" | "openscene"),
``dataroot`` (absolute; every path below is relative to it), ``version``, ``occ`` ("occ3d" | "openscene" |
"none": indexed without occupancy labels), ``occ_grid`` (the labels' native grid, see ``core.VoxelGrid``; null
for "none"), ``cameras`` (the channels, in the order of the camera axis: nuScenes' ``classes.CAMERAS``, or the
nuPlan channels ``prepare --cameras`` picked), ``vehicle`` (the ego's geometry, ``core.Vehicle``: it turns the
steering action into motion), ``detection_classes``, ``attribute_names`` (what
``box_attributes`` indexes: the devkit's attribute names, e.g. "vehicle.moving"), ``maps`` {location: {"kind",
"path"} or null}, ``scenes`` [{name, location, split, start, stop, commands}] (samples ``start:stop`` in time
order, ``commands`` says where the driving commands came from), ``samples`` [{token, cams (N paths), occ, flow
(path or null), problems, image_problems (lists of str: what is wrong with the sample / with its camera
images), optionally ``sizes`` (N x [width, height] or null: each image's size as the source's tables record it,
the size its intrinsics are for; the loader refuses an image of another size)}].

Arrays (S samples, B boxes in all, N cameras):

================= ================= =======================================================================
name              shape, dtype      content
================= ================= =======================================================================
timestamps        (S,) int64        sample timestamp, microseconds
scene             (S,) int64        index into ``scenes``
ego2global        (S, 4, 4) f64     ego pose at the sample (nuScenes: the LIDAR_TOP sample_data's ego pose)
intrinsics        (S, N, 3, 3) f64  camera matrices of the stored images
cam2ego           (S, N, 4, 4) f64  OpenCV camera axes -> the sample's ego frame (ego motion folded in)
actions           (S, 2) f64        speed m/s, steering-wheel angle rad (positive left)
action_from_can   (S,) bool         True where the action was read from the CAN bus
command           (S,) int64        0 right, 1 left, 2 straight
box_offsets       (S + 1,) int64    boxes of sample i are rows box_offsets[i]:box_offsets[i + 1]
boxes             (B, 9) f64        x, y, z, w, l, h, yaw, vx, vy in the sample's ego frame
box_labels        (B,) int64        index into ``classes.NUSC_DETECTION_CLASSES``
box_ids           (B,) int64        track id: one per instance token, stable over the whole index
box_num_lidar_pts (B,) int64        sample_annotation.num_lidar_pts (-1: the source has no count)
box_num_radar_pts (B,) int64        sample_annotation.num_radar_pts (-1: the source has no count)
box_attributes    (B,) int64        index into ``attribute_names`` of the box's attribute, -1 for none
================= ================= =======================================================================

The point counts are what the devkit's detection / tracking evaluation filters GT boxes on (boxes with 0
lidar + radar points are not scored; -1, the devkit's own default, is kept). Schema-1 indices (written before
the counts and attributes existed) still load, with -1 counts and no attributes.
"""

from __future__ import annotations

import io
import json
import logging
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from driveworld.core import GRIDS, NUSCENES_VEHICLE, Vehicle, VoxelGrid
from driveworld.data import DataError
from driveworld.data.index_schema import META_MEMBER, check_meta
from driveworld.files import fsync_dir, temp_sibling

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
OCC_NONE = "none"  # --occ none: an index without occupancy labels (fine-tuning, not pre-training)
OCC_KINDS = (*sorted(GRIDS), OCC_NONE)
RIGID_TOL = 1e-3  # max deviation of R^T R from I, of det R from 1 and of the last row from (0, 0, 0, 1)
ARRAYS: dict[str, tuple[str, int]] = {  # name -> (dtype, ndim)
    "timestamps": ("int64", 1),
    "scene": ("int64", 1),
    "ego2global": ("float64", 3),
    "intrinsics": ("float64", 4),
    "cam2ego": ("float64", 4),
    "actions": ("float64", 2),
    "action_from_can": ("bool", 1),
    "command": ("int64", 1),
    "box_offsets": ("int64", 1),
    "boxes": ("float64", 2),
    "box_labels": ("int64", 1),
    "box_ids": ("int64", 1),
    "box_num_lidar_pts": ("int64", 1),
    "box_num_radar_pts": ("int64", 1),
    "box_attributes": ("int64", 1),
}
BOX_EXTRAS = ("box_num_lidar_pts", "box_num_radar_pts", "box_attributes")  # schema 2; -1 in a schema-1 index


def rigid_deviation(poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) transforms -> (...) float64: how far each is from a rigid transform (rotation + translation).

    The largest of |R^T R - I|, |det R - 1| and |last row - (0, 0, 0, 1)|; NaN where the pose is not finite.
    A non-unit quaternion, a scaled, sheared or reflected rotation shows here; more than :data:`RIGID_TOL` is
    not a pose.
    """
    poses = np.asarray(poses, dtype=np.float64)
    rot = poses[..., :3, :3]
    gram = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max(axis=(-2, -1))
    with np.errstate(invalid="ignore"):  # NaN poses (recorded as not finite elsewhere) give NaN
        det = np.abs(np.linalg.det(rot) - 1.0)
    row = np.abs(poses[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    return np.maximum(np.maximum(gram, det), row)


def is_index_file(path: Path) -> bool:
    """Whether ``path`` is a file ``write_index`` wrote (a zip holding index.json with a schema version): what
    ``driveworld prepare --out`` may replace without --overwrite."""
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read(META_MEMBER))
        return isinstance(meta, dict) and "schema_version" in meta
    except (zipfile.BadZipFile, KeyError, OSError, ValueError):
        return False


def write_index(path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``meta`` (JSON-able) and ``arrays`` (exactly :data:`ARRAYS`) atomically to ``path``, with the
    permissions of a file the user creates (0o666 less the umask)."""
    path = Path(path)
    if set(arrays) != set(ARRAYS):
        raise ValueError(f"index arrays {sorted(arrays)} != {sorted(ARRAYS)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)  # swept by the next run if this one is killed; open() applies the umask
    try:
        with open(tmp, "xb") as f:
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
                zf.writestr(META_MEMBER, json.dumps({**meta, "schema_version": SCHEMA_VERSION}, indent=1,
                                                    sort_keys=True, allow_nan=False))
                for name, (dtype, _) in ARRAYS.items():
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name], dtype=dtype),
                                              allow_pickle=False)
                    zf.writestr(f"{name}.npy", buf.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno is not None:  # a full disk, a quota: say what stands
            raise OSError(err.errno, f"{path}: writing the index failed ({err.strerror}); the temporary was "
                                     f"removed and {path} is as it was") from err
        raise
    fsync_dir(path.parent)
    return path


def inside_root(path: str, where: str, beside: Path | None = None) -> str:
    """``path``, a file named by a table or an index relative to the dataset root, if it stays inside the root.

    DataError naming ``where`` (the table record or index sample) for an absolute path or one with a ``..``
    component: no nuScenes / OpenScene file name holds either, and joined to the root they would read outside it.
    The check is by name: symlinks inside the root (a samples/ folder on another disk) are followed as set up.
    "" (a camera the sample lacks) passes. ``beside``: a folder outside the root an absolute path may also lie in
    (OpenScene's labels side by side with the root, ``<root>/../openscene-v1.0/occupancy``, see ``openscene``).
    """
    if not isinstance(path, str):
        raise DataError(f"{where}: path {path!r} is not a string, expected a path relative to the dataset root")
    posix = path.replace("\\", "/")
    if ".." not in posix.split("/") and beside is not None and Path(path).is_relative_to(beside):
        return path
    if posix.startswith(("/", "~")) or os.path.isabs(path) or ".." in posix.split("/"):
        raise DataError(f"{where}: path {path!r} leads outside the dataset root (absolute or through '..'); paths "
                        "from the tables are relative to the root")
    return path


def _read_member(zf: zipfile.ZipFile, name: str, dtype: str, ndim: int, path: Path) -> np.ndarray:
    """Array ``name`` of an index, checked against its (dtype, ndim) and against the member's size before numpy
    allocates what a damaged header declares."""
    size = zf.getinfo(f"{name}.npy").file_size
    with zf.open(f"{name}.npy") as f:
        major, _ = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, fortran, found = read_header(f)
        if found != np.dtype(dtype) or len(shape) != ndim:
            raise DataError(f"{path}: array {name} is {found} with {len(shape)} dims, expected {dtype} with {ndim}")
        count = int(np.prod(shape, dtype=object))
        if count * found.itemsize != size - f.tell():
            raise DataError(f"{path}: array {name} declares shape {shape} ({count * found.itemsize} bytes), but its "
                            f"member holds {size - f.tell()}: truncated or corrupt")
    with zf.open(f"{name}.npy") as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _is_root(root: Path, meta: dict) -> bool:
    """Whether ``root`` holds the dataset an index describes: its version folder (nuScenes) or meta_datas/."""
    marker = "meta_datas" if meta.get("format") == "openscene" else str(meta.get("version") or "")
    return bool(marker) and (root / marker).is_dir()


@dataclass
class ClipIndex:
    """A loaded index: ``meta`` (index.json) and ``arrays`` (see the module docstring)."""

    path: Path
    meta: dict
    arrays: dict[str, np.ndarray]

    @classmethod
    def load(cls, path: Path) -> ClipIndex:
        """Read and validate an index; DataError naming the file and the problem otherwise."""
        path = Path(path)
        try:
            with zipfile.ZipFile(path) as zf:
                meta = json.loads(zf.read(META_MEMBER))
                if not isinstance(meta, dict):
                    raise DataError(f"{path}: {META_MEMBER} holds a {type(meta).__name__}, expected an object")
                version = meta.get("schema_version")
                if version not in READABLE_SCHEMAS:
                    raise DataError(f"{path}: index schema version {version!r}, this driveworld reads versions "
                                    f"{list(READABLE_SCHEMAS)}: rebuild it with `driveworld prepare`")
                arrays = {}
                members = set(zf.namelist())
                for name, (dtype, ndim) in ARRAYS.items():
                    if version == 1 and name in BOX_EXTRAS:
                        continue
                    if f"{name}.npy" not in members:
                        raise DataError(f"{path}: array {name} is missing (no member {name}.npy), expected {dtype} "
                                        f"with {ndim} dims: rebuild the index with `driveworld prepare`")
                    arrays[name] = _read_member(zf, name, dtype, ndim, path)
        except FileNotFoundError:
            raise DataError(f"{path}: index file not found (build one with `driveworld prepare`)") from None
        except (zipfile.BadZipFile, zlib.error, KeyError, EOFError, OSError, ValueError) as err:
            if isinstance(err, DataError):
                raise
            raise DataError(f"{path}: not a driveworld index or truncated ({type(err).__name__}: {err})") from None
        if version == 1:  # no counts, no attributes: -1 as the devkit's own "unknown"
            for name in BOX_EXTRAS:
                arrays[name] = np.full(len(arrays["box_labels"]), -1, dtype=np.int64)
            meta.setdefault("attribute_names", [])
        index = cls(path, meta, arrays)
        index._check_meta()
        index._check()
        index._locate_root()
        return index

    def _check_meta(self) -> None:
        check_meta(self.path, self.meta, self.arrays)

    def _locate_root(self) -> None:
        """The dataset root to read: an index that ``prepare`` wrote inside its root records the way there
        (``dataroot_from_index``), so an index copied or moved with its root reads the copy, not the root it was
        built from; an index outside its root reads the absolute ``dataroot``."""
        rel, built = self.meta.get("dataroot_from_index"), Path(self.meta["dataroot"])
        if rel is None:
            return
        here = (self.path.resolve().parent / rel).resolve()
        if here == built:
            return
        if _is_root(here, self.meta):
            log.info("%s was moved or copied with its dataset: reading %s (it was built from %s)", self.path, here,
                     built)
            self.meta["dataroot_built"], self.meta["dataroot"] = str(built), str(here)
        elif not _is_root(built, self.meta):
            raise DataError(f"{self.path}: no dataset root at {here} (where the index lay inside its root, "
                            f"{rel!r} from it) nor at {built} (where it was built); copy the index together with "
                            "its root, or rebuild it with `driveworld prepare`")

    def _check(self) -> None:
        if self.meta["occ"] not in OCC_KINDS:
            raise DataError(f"{self.path}: occ {self.meta['occ']!r}, expected one of {list(OCC_KINDS)}")
        s, a = len(self.samples), self.arrays
        per_sample = ("timestamps", "scene", "ego2global", "intrinsics", "cam2ego", "actions", "action_from_can",
                      "command")
        bad = [n for n in per_sample if len(a[n]) != s]
        b = int(a["box_offsets"][-1]) if len(a["box_offsets"]) else -1
        per_box = ("boxes", "box_labels", "box_ids", *BOX_EXTRAS)
        if bad or len(a["box_offsets"]) != s + 1 or any(len(a[n]) != b for n in per_box):
            raise DataError(f"{self.path}: inconsistent index: {s} samples, arrays {bad or 'box_*'} disagree")
        n = len(self.cameras)
        shapes = {"ego2global": (s, 4, 4), "intrinsics": (s, n, 3, 3), "cam2ego": (s, n, 4, 4), "actions": (s, 2),
                  "boxes": (b, 9)}
        for name, shape in shapes.items():
            if a[name].shape != shape:
                raise DataError(f"{self.path}: array {name} has shape {a[name].shape}, expected {shape} ({s} samples, "
                                f"{n} cameras {self.cameras})")
        beside = self.dataroot.parent / "openscene-v1.0" / "occupancy" if self.meta["occ"] == "openscene" else None
        for sample in self.samples:
            if len(sample.get("cams", ())) != n:
                raise DataError(f"{self.path}: sample {sample.get('token', '?')} lists {len(sample.get('cams', ()))} "
                                f"camera images, expected {n} (one per camera of {META_MEMBER}: {self.cameras})")
            where = f"{self.path}: sample {sample.get('token', '?')}"
            for path in sample["cams"]:
                inside_root(path, where)
            for path in (sample.get("occ") or "", sample.get("flow") or ""):
                inside_root(path, where, beside)
        for location, source in (self.meta.get("maps") or {}).items():
            if isinstance(source, dict) and source.get("path"):
                inside_root(source["path"], f"{self.path}: map of {location}")
        if a["scene"].size and (a["scene"].min() < 0 or a["scene"].max() >= len(self.scenes)):
            raise DataError(f"{self.path}: array scene holds {int(a['scene'].min())}..{int(a['scene'].max())}, "
                            f"expected indices into the {len(self.scenes)} scenes")
        for i, scene in enumerate(self.scenes):
            if (a["scene"][scene["start"]:scene["stop"]] != i).any():
                raise DataError(f"{self.path}: {META_MEMBER} scenes[{i}]: samples {scene['start']}:{scene['stop']} "
                                f"are not the scene's rows (array scene disagrees)")
        names, attrs = self.meta.get("attribute_names", []), a["box_attributes"]
        if attrs.size and (attrs.min() < -1 or attrs.max() >= len(names)):
            raise DataError(f"{self.path}: array box_attributes holds {int(attrs.min())}..{int(attrs.max())}, "
                            f"expected -1 or indices into the {len(names)} attribute_names of {META_MEMBER}")

    @property
    def dataroot(self) -> Path:
        return Path(self.meta["dataroot"])

    @property
    def scenes(self) -> list[dict]:
        return self.meta["scenes"]

    @property
    def samples(self) -> list[dict]:
        return self.meta["samples"]

    @property
    def cameras(self) -> list[str]:
        return self.meta["cameras"]

    @property
    def grid(self) -> VoxelGrid | None:
        """The occupancy labels' grid; None for an index without occupancy (``occ`` "none")."""
        return None if self.meta.get("occ_grid") is None else VoxelGrid.from_json(self.meta["occ_grid"])

    @property
    def has_occupancy(self) -> bool:
        return self.meta["occ"] != OCC_NONE

    @property
    def vehicle(self) -> Vehicle:
        """The ego vehicle of the source (``core.Vehicle``); nuScenes' for an index written before it was recorded."""
        return Vehicle.from_json(self.meta["vehicle"]) if "vehicle" in self.meta else NUSCENES_VEHICLE

    @property
    def attribute_names(self) -> list[str]:
        return self.meta.get("attribute_names", [])

    def boxes(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample ``i``'s boxes (B_i, 9), labels (B_i,) and track ids (B_i,)."""
        lo, hi = self.arrays["box_offsets"][i], self.arrays["box_offsets"][i + 1]
        return self.arrays["boxes"][lo:hi], self.arrays["box_labels"][lo:hi], self.arrays["box_ids"][lo:hi]

    def box_extras(self, i: int) -> dict[str, np.ndarray]:
        """Sample ``i``'s per-box ``box_num_lidar_pts``, ``box_num_radar_pts`` and ``box_attributes`` (each (B_i,)
        int64, rows as in :meth:`boxes`; -1 where unknown / no attribute) and ``attribute``, the (B_i,) attribute
        names ('' for none)."""
        lo, hi = self.arrays["box_offsets"][i], self.arrays["box_offsets"][i + 1]
        out = {name: self.arrays[name][lo:hi] for name in BOX_EXTRAS}
        names = self.attribute_names
        out["attribute"] = np.array([names[k] if k >= 0 else "" for k in out["box_attributes"]], dtype=object)
        return out


@dataclass
class SampleRecord:
    """One keyframe as a source reader sees it, before it becomes rows of the index arrays.

    ego2global (4, 4); intrinsics (N, 3, 3); cam2ego (N, 4, 4); boxes (B, 9) in the ego frame (x, y, z, w, l, h,
    yaw, vx, vy); labels (B,) detection-class indices; instances (B,) instance tokens. ``command`` and
    ``can_action`` are set where the source itself records them; ``camera_problems`` lists what the reader found
    wrong with the sample's cameras (the index builder adds its own checks). ``num_lidar_pts`` /
    ``num_radar_pts`` (B,) and ``attributes`` (B names, '' for none) are set where the source records them.
    """

    token: str
    timestamp: int
    ego2global: np.ndarray
    cams: list[str]
    intrinsics: np.ndarray
    cam2ego: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    instances: list[str]
    occ: str | None
    flow: str | None
    command: int | None = None
    can_action: tuple[float, float] | None = None
    camera_problems: list[str] = field(default_factory=list)
    num_lidar_pts: np.ndarray | None = None
    num_radar_pts: np.ndarray | None = None
    attributes: list[str] | None = None
    image_sizes: list[list[int] | None] | None = None  # N x [width, height] the intrinsics are for, None: unknown


@dataclass
class SceneSamples:
    """One scene's samples in time order; ``can`` holds its (pose, steeranglefeedback) messages if any."""

    name: str
    location: str
    split: str
    samples: list[SampleRecord]
    can: tuple[list[dict], list[dict]] | None = None
