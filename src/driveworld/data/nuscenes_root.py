"""Reading a nuScenes-format root (v1.0-trainval / v1.0-test / v1.0-mini, + Occ3D-nuScenes ``gts/``) for ``prepare``.

The tables are opened with the official devkit (``NuScenes``); the reader then walks every scene's keyframes
(``scene.first_sample_token``, then ``sample.next``) and turns each into a ``SampleRecord`` (see
``driveworld.data.prepare`` for the frames and conventions).

Checks, each a ``DataError`` of one line naming the table, the record's token and the field:

* the version folder: ``--version`` names it, or it is the only folder of the root holding ``scene.json``
  (:func:`resolve_version`); several and no ``--version`` lists them;
* a missing or unreadable table, a basemap PNG named in ``map.json`` that is not on disk (the devkit opens
  every one);
* every foreign key prepare or the devkit follows (:data:`REFERENCES`: scene -> log / first sample, sample ->
  next, sample_data -> sample / ego_pose / calibrated_sensor, calibrated_sensor -> sensor, sample_annotation ->
  sample / instance / attributes / prev / next, instance -> category, map -> logs, every log in a map's
  ``log_tokens``). The devkit's constructor raises a bare KeyError on the first dangling token it indexes; the
  tables are then re-read and the same check names the record;
* a ``sample.next`` chain that comes back to a sample already walked (a cycle), a keyframe without a LIDAR_TOP
  sample_data (its ego pose is the sample's reference frame), an annotation with more than one attribute (the
  devkit's evaluation refuses those too) or non-integer point counts.

Per GT box the index keeps ``num_lidar_pts``, ``num_radar_pts`` and the attribute name (``attribute_tokens``
through attribute.json, '' for none), which the devkit's evaluation reads.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from driveworld.classes import CAMERAS, LIDAR, NUSC_DETECTION_CLASSES
from driveworld.data import DataError
from driveworld.data.index import RIGID_TOL, SampleRecord, SceneSamples, inside_root

log = logging.getLogger(__name__)
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
ONE, OPTIONAL, MANY = "one", "optional", "many"  # a token, a token or '', a list of tokens
# (table, field, referenced table, kind); the devkit's constructor follows the first seven in this order.
# sample_data -> sample is checked on keyframes only, as the devkit follows it (a sweep names the sample after it).
REFERENCES = (
    ("sample_annotation", "instance_token", "instance", ONE),
    ("instance", "category_token", "category", ONE),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", ONE),
    ("calibrated_sensor", "sensor_token", "sensor", ONE),
    ("sample_data", "sample_token", "sample", ONE),
    ("sample_annotation", "sample_token", "sample", ONE),
    ("map", "log_tokens", "log", MANY),
    ("scene", "log_token", "log", ONE),
    ("scene", "first_sample_token", "sample", OPTIONAL),  # '' is an empty scene, reported as such
    ("sample", "next", "sample", OPTIONAL),
    ("sample_data", "ego_pose_token", "ego_pose", ONE),
    ("sample_annotation", "attribute_tokens", "attribute", MANY),
    ("sample_annotation", "prev", "sample_annotation", OPTIONAL),
    ("sample_annotation", "next", "sample_annotation", OPTIONAL),
)


def version_folders(root: Path) -> list[str]:
    """The folders of ``root`` that hold nuScenes tables (a ``scene.json``), sorted."""
    return sorted(p.name for p in Path(root).iterdir() if (p / "scene.json").is_file()) if Path(root).is_dir() else []


def resolve_version(root: Path, version: str | None) -> str | None:
    """The version folder to read: ``version`` if ``root`` has it, the only table folder if ``version`` is None,
    None where there is none (the root may be OpenScene's); DataError for several and no ``version``."""
    if version is not None:
        return version if (Path(root) / version).is_dir() else None
    found = version_folders(root)
    if len(found) > 1:
        raise DataError(f"{root}: several nuScenes versions ({', '.join(found)}): pass --version with one of them")
    return found[0] if found else None


def read_json(path: Path) -> object:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise DataError(f"{path}: not readable JSON ({type(err).__name__}: {err})") from None


def check_references(tables: Mapping[str, list], where: str) -> None:
    """DataError for the first record of :data:`REFERENCES` whose token names no record (or that lacks the field),
    and for a log no map record lists. ``tables``: table name -> records (the devkit's, or the raw JSON)."""
    tokens: dict[str, set] = {}
    for name in TABLES:
        records = tables[name]
        if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r for r in records):
            raise DataError(f"{where}: {name}.json: expected a list of records, each an object with a 'token'")
        tokens[name] = {r["token"] for r in records}
    for table, field, target, kind in REFERENCES:
        for record in tables[table]:
            if table == "sample_data" and field == "sample_token" and not record.get("is_key_frame", True):
                continue
            if field not in record:
                raise DataError(f"{where}: {table}.json record {record['token']} has no field {field!r}")
            value = record[field]
            values = value if kind == MANY and isinstance(value, list) else [value]
            if kind == MANY and not isinstance(value, list):
                raise DataError(f"{where}: {table}.json record {record['token']} has {field} {value!r}, expected a "
                                f"list of {target}.json tokens")
            for v in values:
                if (kind == OPTIONAL and v == "") or (isinstance(v, str) and v in tokens[target]):
                    continue
                raise DataError(f"{where}: {table}.json record {record['token']} has {field} {v!r}, but "
                                f"{target}.json holds no record with that token")
    mapped = {t for m in tables["map"] for t in m["log_tokens"]}
    for record in tables["log"]:
        if record["token"] not in mapped:
            raise DataError(f"{where}: log.json record {record['token']} is in no map.json record's log_tokens "
                            "(the devkit gives every log a map)")


def _raw_tables(tables: Path) -> dict[str, list]:
    return {name: read_json(tables / f"{name}.json") for name in TABLES}


def open_devkit(root: Path, version: str):
    """The devkit's ``NuScenes`` of ``root / version``, every problem of its tables a one-line DataError."""
    from nuscenes.nuscenes import NuScenes

    tables = root / version
    prefix = f"{root}: the nuScenes devkit cannot open version {version!r}"
    for name in TABLES:
        if (tables / f"{name}.json").is_dir():
            raise DataError(f"{tables / name}.json: is a directory, expected the JSON table {name}.json (a list of "
                            "records)")
        if not (tables / f"{name}.json").is_file():
            raise DataError(f"{tables / name}.json: missing; a nuScenes version folder holds the tables "
                            f"{', '.join(TABLES)}")
    try:
        nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    except (KeyError, TypeError, IndexError, ValueError) as err:  # a dangling token, a missing field, bad JSON
        check_references(_raw_tables(tables), prefix)
        raise DataError(f"{prefix} ({type(err).__name__}: {err})") from None
    except AssertionError as err:  # the devkit asserts that every basemap of map.json exists
        for record in _raw_tables(tables)["map"]:
            if isinstance(record, dict) and not (root / str(record.get("filename", ""))).is_file():
                raise DataError(f"{prefix}: map.json record {record.get('token', '?')} has filename "
                                f"{record.get('filename')!r}, which is not under the root (the basemaps come with "
                                "the tables, in the metadata archive)") from None
        raise DataError(f"{prefix} ({err})") from None
    except FileNotFoundError as err:
        raise DataError(f"{prefix} ({type(err).__name__}: {err})") from None
    except Exception as err:  # the devkit raises bare Exceptions, e.g. for a map table without log_tokens
        raise DataError(f"{prefix} ({err})") from None
    check_references({name: getattr(nusc, name) for name in TABLES}, str(tables))
    return nusc


def _pose(record: dict) -> np.ndarray:
    """A nuScenes record's (rotation w, x, y, z; translation) as a 4x4 transform.

    pyquaternion would silently normalise a quaternion that is not unit; its matrix is scaled by |q|^2 instead,
    so that the pose is not rigid and prepare's sample check reports it (a zero quaternion gives a zero rotation)."""
    q = np.asarray(record["rotation"], dtype=np.float64)
    pose = np.eye(4)
    norm = float(np.linalg.norm(q))
    pose[:3, :3] = Quaternion(q).rotation_matrix
    if not abs(norm - 1.0) <= RIGID_TOL:
        pose[:3, :3] *= norm ** 2
    pose[:3, 3] = record["translation"]
    return pose


def _intrinsic(calib: dict, channel: str, where: str) -> tuple[np.ndarray, str | None]:
    """A calibrated_sensor record's 3 x 3 camera matrix, or NaNs and the problem."""
    value = calib.get("camera_intrinsic")
    k = np.asarray(value if value is not None else [], dtype=np.float64)
    if k.shape == (3, 3):
        return k, None
    found = "no camera_intrinsic" if value is None else f"camera_intrinsic {value!r}"
    return np.full((3, 3), np.nan), (f"{where}: {channel} calibrated_sensor {calib.get('token', '?')} has {found}, "
                                     "expected a 3 x 3 camera matrix (calibrated_sensor.json)")


def _count(ann: dict, field: str) -> int:
    value = ann.get(field)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise DataError(f"sample_annotation.json record {ann['token']} has {field} {value!r}, expected a count >= 0")
    return value


def _attribute(nusc, ann: dict) -> str:
    tokens = ann["attribute_tokens"]
    if len(tokens) > 1:
        raise DataError(f"sample_annotation.json record {ann['token']} has {len(tokens)} attribute_tokens, expected "
                        "at most one (the devkit's evaluation refuses GT boxes with several)")
    return nusc.get("attribute", tokens[0])["name"] if tokens else ""


def _image_size(sd: dict) -> list[int] | None:
    """[width, height] of a camera image as sample_data.json records it (what its camera_intrinsic is for), or
    None where the record does not say (0 or missing, as for non-image sample data)."""
    w, h = sd.get("width"), sd.get("height")
    ok = all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h))
    return [w, h] if ok else None


def _nusc_sample(nusc, sample: dict, scene: str, root: Path, occ: str) -> SampleRecord:
    from nuscenes.eval.detection.utils import category_to_detection_name

    where = f"scene {scene} sample {sample['token']}"
    timestamp = sample.get("timestamp")
    if not isinstance(timestamp, int) or isinstance(timestamp, bool) or not 0 <= timestamp < 2**63:
        raise DataError(f"sample.json record {sample['token']} ({where}): timestamp {timestamp!r:.40}, expected "
                        "microseconds since the epoch (an integer)")
    if LIDAR not in sample["data"]:
        raise DataError(f"sample.json record {sample['token']} (scene {scene}) has no {LIDAR} keyframe: "
                        "sample_data.json needs one with is_key_frame true and this sample_token (its ego pose is "
                        "the sample's frame)")
    lidar = nusc.get("sample_data", sample["data"][LIDAR])
    ego2global = _pose(nusc.get("ego_pose", lidar["ego_pose_token"]))
    global2ego = np.linalg.inv(ego2global)
    cams, intrinsics, cam2ego, camera_problems, sizes = [], [], [], [], []
    for ch in CAMERAS:
        if ch not in sample["data"]:
            camera_problems.append(f"{where}: no {ch} sample_data")
            cams.append("")
            sizes.append(None)
            intrinsics.append(np.full((3, 3), np.nan))
            cam2ego.append(np.full((4, 4), np.nan))
            continue
        sd = nusc.get("sample_data", sample["data"][ch])
        calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cam_ego2global = _pose(nusc.get("ego_pose", sd["ego_pose_token"]))
        cams.append(inside_root(sd["filename"], f"sample_data.json record {sd['token']} ({ch} of {where})"))
        sizes.append(_image_size(sd))
        k, problem = _intrinsic(calib, ch, where)
        camera_problems += [problem] if problem else []
        intrinsics.append(k)
        cam2ego.append(global2ego @ cam_ego2global @ _pose(calib))
    rows, labels, instances, lidar_pts, radar_pts, attributes = [], [], [], [], [], []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        name = category_to_detection_name(ann["category_name"])
        if name is None:
            continue
        local = global2ego @ _pose(ann)
        velocity = np.nan_to_num(np.asarray(nusc.box_velocity(token), dtype=np.float64), nan=0.0)
        v_ego = global2ego[:3, :3] @ velocity
        w, length, h = ann["size"]
        rows.append([*local[:3, 3], w, length, h, np.arctan2(local[1, 0], local[0, 0]), v_ego[0], v_ego[1]])
        labels.append(NUSC_DETECTION_CLASSES.index(name))
        instances.append(ann["instance_token"])
        lidar_pts.append(_count(ann, "num_lidar_pts"))
        radar_pts.append(_count(ann, "num_radar_pts"))
        attributes.append(_attribute(nusc, ann))
    folder = inside_root(f"gts/{scene}/{sample['token']}", f"scene.json name {scene!r} / sample.json token "
                                                           f"{sample['token']!r} (the Occ3D label folder)")
    flow = f"{folder}/flow.npz" if occ == "occ3d" and (root / folder / "flow.npz").is_file() else None
    return SampleRecord(sample["token"], int(sample["timestamp"]), ego2global, cams, np.stack(intrinsics),
                        np.stack(cam2ego), np.asarray(rows, dtype=np.float64).reshape(-1, 9),
                        np.asarray(labels, dtype=np.int64), instances,
                        f"{folder}/labels.npz" if occ == "occ3d" else None, flow, camera_problems=camera_problems,
                        num_lidar_pts=np.asarray(lidar_pts, dtype=np.int64),
                        num_radar_pts=np.asarray(radar_pts, dtype=np.int64), attributes=attributes,
                        image_sizes=sizes)


def _keyframes(nusc, scene: dict, tables: Path) -> list[dict]:
    """A scene's samples from first_sample_token along ``next``; DataError where the chain comes back on itself."""
    samples, seen, token = [], set(), scene["first_sample_token"]
    while token:
        if token in seen:
            raise DataError(f"{tables}: sample.json record {samples[-1]['token']} has next {token!r}, a sample "
                            f"already earlier in scene {scene['name']} (a cycle in the next chain)")
        seen.add(token)
        samples.append(nusc.get("sample", token))
        token = samples[-1]["next"]
    return samples


def _can_messages(can_api, scene: str) -> tuple[list[dict], list[dict]] | None:
    """A scene's (pose, steeranglefeedback) messages, or None where the expansion has none for it."""
    if can_api is None:
        return None
    try:
        return can_api.get_messages(scene, "pose"), can_api.get_messages(scene, "steeranglefeedback")
    except AssertionError:
        log.warning("scene %s: NuScenesCanBus reads only scenes named scene-NNNN; actions come from the ego poses",
                    scene)
    except FileNotFoundError as err:
        log.warning("scene %s: no CAN bus data (%s); actions come from the ego poses", scene, err)
    except Exception as err:  # NuScenesCanBus raises a bare Exception for scenes it blacklists
        log.warning("scene %s: %s; actions come from the ego poses", scene, err)
    return None


def splits(root: Path, version: str) -> dict[str, str]:
    """scene name -> split, from ``splits.json`` or the devkit's official splits."""
    path = root / "splits.json"
    if path.is_file():
        table = read_json(path)
        if not isinstance(table, dict) or not all(isinstance(v, list) for v in table.values()):
            raise DataError(f"{path}: expected an object of split name -> list of scene names, e.g. "
                            '{"train": ["scene-0001"], "val": []}')
    else:
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes()
        names = ("mini_train", "mini_val") if "mini" in version else ("train", "val", "test")
        table = {name.removeprefix("mini_"): official[name] for name in names}
    return invert_splits(table, path if path.is_file() else "nuscenes.utils.splits")


def invert_splits(table: dict[str, list], where: Path | str) -> dict[str, str]:
    """{split: [scene or log names]} -> {name: split}; DataError naming the scene and both splits where a name is
    listed in two (a scene in train and val would be trained on and scored on). A name repeated within one
    split is not an error."""
    split_of: dict[str, str] = {}
    for split, members in table.items():
        for name in members:
            name = str(name)
            if split_of.setdefault(name, split) != split:
                raise DataError(f"{where}: scene {name!r} is listed in split {split_of[name]!r} and in split "
                                f"{split!r}; a scene belongs to one split (otherwise it is trained on and scored on)")
    return split_of


def read_nuscenes_root(root: Path, version: str, occ: str) -> list[SceneSamples]:
    """Every scene of a nuScenes-format root, through the devkit; ``occ`` "occ3d" points each sample at its
    ``gts/<scene>/<token>/labels.npz``, "none" at nothing."""
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    nusc, tables = open_devkit(root, version), root / version
    can_api = NuScenesCanBus(dataroot=str(root)) if (root / "can_bus").is_dir() else None
    split_of = splits(root, version)
    scenes = []
    for scene in nusc.scene:
        location = nusc.get("log", scene["log_token"])["location"]
        samples = []
        for sample in _keyframes(nusc, scene, tables):
            try:
                samples.append(_nusc_sample(nusc, sample, scene["name"], root, occ))
            except DataError as err:
                raise DataError(f"{tables}: {err}") from None
            except (KeyError, TypeError, ValueError) as err:  # a record without a field prepare reads, or garbled
                raise DataError(f"{tables}: scene {scene['name']} sample {sample['token']}: a record it refers to "
                                f"lacks or garbles a field ({type(err).__name__}: {err}); see the devkit's "
                                "schema_nuscenes.md") from None
        scenes.append(SceneSamples(scene["name"], location, split_of.get(scene["name"], "unknown"), samples,
                                   _can_messages(can_api, scene["name"])))
    return scenes
