"""The checks of an index's ``index.json`` against the schema ``driveworld.data.index`` documents: every field of
its JSON type, and the scene / sample records consistent with the arrays, so that a damaged or hand-edited index
is refused with a DataError naming the file and the field before any of it is used."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from driveworld.core import GRIDS, Vehicle
from driveworld.data import DataError

META_MEMBER = "index.json"
META_KEYS = ("dataroot", "occ", "occ_grid", "cameras", "scenes", "samples")


def _expect(value: object, kind: type | tuple[type, ...], where: str, expected: str) -> None:
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple)
                                                                               else (kind,))):
        raise DataError(f"{where}: {value!r:.80}, expected {expected}")


def check_meta(path: Path, m: dict, a: dict[str, np.ndarray]) -> None:
    """index.json's fields of the right JSON types, and its scenes / samples records consistent with the
    arrays: what a damaged or hand-edited index gets wrong before any of it is used."""
    missing = [k for k in META_KEYS if k not in m]
    if missing:
        raise DataError(f"{path}: {META_MEMBER} lacks {missing}, expected the keys {list(META_KEYS)}")
    where = f"{path}: {META_MEMBER}"
    _expect(m["dataroot"], str, f"{where} dataroot", "a path")
    _expect(m["occ"], str, f"{where} occ", "a label kind")
    _expect(m.get("dataroot_from_index"), (str, type(None)), f"{where} dataroot_from_index", "a relative path")
    _expect(m["cameras"], list, f"{where} cameras", "a list of camera channels")
    if not m["cameras"] or not all(isinstance(c, str) for c in m["cameras"]) or len(set(m["cameras"])) < len(
            m["cameras"]):
        raise DataError(f"{where} cameras {m['cameras']!r}, expected distinct channel names")
    _expect(m.get("attribute_names", []), list, f"{where} attribute_names", "a list of names")
    _expect(m.get("maps", {}), dict, f"{where} maps", "an object of location -> map source")
    for location, source in m.get("maps", {}).items():
        if source is not None and not (isinstance(source, dict) and all(isinstance(source.get(k), str)
                                                                         for k in ("kind", "path"))):
            raise DataError(f"{where} maps[{location!r}]: {source!r:.80}, expected null or an object with the "
                            "strings 'kind' and 'path'")
    if m["occ"] in GRIDS and m["occ_grid"] != GRIDS[m["occ"]].to_json():
        raise DataError(f"{where} occ_grid {m['occ_grid']!r}, expected the {m['occ']} grid "
                        f"{GRIDS[m['occ']].to_json()}")
    if "vehicle" in m:
        try:
            Vehicle.from_json(m["vehicle"])
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{where} vehicle {m['vehicle']!r} is not a vehicle record ({err!r})") from None
    s = len(a["timestamps"])
    _expect(m["scenes"], list, f"{where} scenes", "a list of scene records")
    _expect(m["samples"], list, f"{where} samples", "a list of sample records")
    for i, scene in enumerate(m["scenes"]):
        at = f"{where} scenes[{i}]"
        _expect(scene, dict, at, "an object")
        for key, kind in (("name", str), ("split", str), ("location", str), ("start", int), ("stop", int)):
            _expect(scene.get(key), kind, f"{at}.{key}", kind.__name__)
        if not 0 <= scene["start"] <= scene["stop"] <= s:
            raise DataError(f"{at}: samples {scene['start']}:{scene['stop']} are not rows of the {s} samples")
    for i, sample in enumerate(m["samples"]):
        at = f"{where} samples[{i}]"
        _expect(sample, dict, at, "an object")
        _expect(sample.get("token"), str, f"{at}.token", "a token")
        _expect(sample.get("cams"), list, f"{at}.cams", "a list of image paths")
        for key in ("occ", "flow"):
            _expect(sample.get(key), (str, type(None)), f"{at}.{key}", "a path or null")
        for key in ("problems", "image_problems"):
            if not isinstance(sample.get(key), list) or not all(isinstance(v, str) for v in sample[key]):
                raise DataError(f"{at}.{key}: {sample.get(key)!r}, expected a list of strings")
        sizes = sample.get("sizes")
        if sizes is not None and (not isinstance(sizes, list) or len(sizes) != len(m["cameras"]) or not all(
                v is None or (isinstance(v, list) and len(v) == 2 and all(
                    isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)) for v in sizes)):
            raise DataError(f"{at}.sizes: {sizes!r}, expected one [width, height] (or null) per camera")
    offsets = a["box_offsets"]
    if len(offsets) and (offsets[0] != 0 or (np.diff(offsets) < 0).any()):
        raise DataError(f"{path}: array box_offsets is not a non-decreasing run from 0")
    n_classes = len(m.get("detection_classes") or ()) or 10
    if a["box_labels"].size and (a["box_labels"].min() < 0 or a["box_labels"].max() >= n_classes):
        raise DataError(f"{path}: array box_labels holds {int(a['box_labels'].min())}.."
                        f"{int(a['box_labels'].max())}, expected detection class indices 0..{n_classes - 1}")
    if a["command"].size and (a["command"].min() < 0 or a["command"].max() > 2):
        raise DataError(f"{path}: array command holds {int(a['command'].min())}..{int(a['command'].max())},"
                        " expected 0 (right), 1 (left) or 2 (straight)")

