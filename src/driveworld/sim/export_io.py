"""Deterministic, atomic file writing shared by the exporters (:mod:`.export`, :mod:`.export_openscene`).

Every writer here produces the same bytes for the same input, so two exports of the same scenes can be
compared by hash: tokens are md5 digests of names, JSON is written with sorted keys, ``.npz`` archives carry
a fixed zip timestamp (``numpy.savez`` stamps the wall clock), JPEGs use a fixed quality and PNGs carry no
time chunk. :func:`atomic_root` builds an export in a temporary sibling directory and renames it into place,
so a reader never sees a half-written dataset root; :class:`StreamingExport` wraps it for exporters that are
fed one scene at a time.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import zipfile
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

from ..files import temp_sibling
from .record import CanSample, SceneRecord

JPEG_QUALITY = 90
# Fixed member timestamp for .npz archives: the earliest date a zip entry can carry.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_Export = TypeVar("_Export", bound="StreamingExport")


def token(*parts: object) -> str:
    """Deterministic 32-hex token for a record, e.g. ``token("scene-0001", "sample", 3)``.

    nuScenes tokens are opaque 32-character hex strings; deriving them from names (instead of uuid4) makes
    exports reproducible and lets both exporters refer to the same frame by the same token.
    """
    return hashlib.md5("/".join(["driveworld", *map(str, parts)]).encode()).hexdigest()


@contextmanager
def atomic_root(out: Path, overwrite: bool) -> Iterator[Path]:
    """Yield a fresh temporary directory next to ``out``; on success it replaces ``out`` by rename.

    Raises FileExistsError up front when ``out`` exists, is not an empty directory and ``overwrite`` is
    False. On any exception the temporary directory is removed and ``out`` is left as it was.
    """
    out = Path(out)
    if out.exists() and not overwrite and not (out.is_dir() and not any(out.iterdir())):
        raise FileExistsError(f"export root {out} already exists and is not empty (pass overwrite=True)")
    out.parent.mkdir(parents=True, exist_ok=True)
    # A sibling (one file system: the final rename is atomic) under driveworld's temporary name, which the next
    # run sweeps if this one is killed. mkdir gives it the permissions of a folder the user creates.
    tmp = temp_sibling(out)
    tmp.mkdir()
    try:
        yield tmp
        _replace(tmp, out)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError) and err.errno is not None and not isinstance(err, FileExistsError):
            # A full disk, a quota: name the export and the file (not the temporary root's long name).
            where = Path(err.filename).relative_to(tmp) if err.filename and Path(err.filename).is_relative_to(tmp) \
                else err.filename
            raise OSError(err.errno, f"{out}: the export failed writing {where} ({err.strerror}); the partial "
                                     f"export was removed and {out} is as it was") from err
        raise


class StreamingExport:
    """An export fed one scene at a time, built in :func:`atomic_root`'s temporary sibling of ``out``::

        with Exporter(out) as export:
            for scene in scenes:
                export.add(scene)   # validates the scene and writes its per-scene files at once

    Leaving the block without an exception writes the end-of-export files (subclasses' ``_finish``) and renames
    the root into place; any exception inside the block (a bad record, the scene generator failing,
    KeyboardInterrupt) removes the temporary directory and leaves ``out`` as it was. After a failed ``add`` the
    root may hold part of that scene's files, so the export refuses to finish even if the caller caught the
    error. Entering raises FileExistsError for a non-empty ``out`` unless ``overwrite``.
    """

    def __init__(self, out: Path, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.overwrite = overwrite
        self.root: Path | None = None  # the temporary directory while the block runs
        self._atomic: AbstractContextManager[Path] | None = None
        self._failed = False

    def __enter__(self: _Export) -> _Export:
        if self._atomic is not None:
            raise RuntimeError("this export is already open")
        atomic = atomic_root(self.out, self.overwrite)
        self.root = atomic.__enter__()
        self._atomic = atomic
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> bool:
        atomic, root = self._atomic, self.root
        assert atomic is not None and root is not None
        self._atomic, self.root = None, None  # a closed export takes no more scenes
        if exc_type is None:
            try:
                if self._failed:
                    raise RuntimeError(f"export to {self.out} abandoned: an earlier add() failed")
                self._finish(root)
            except BaseException as err:
                atomic.__exit__(type(err), err, err.__traceback__)  # removes the temporary root
                raise
        # atomic_root never suppresses an exception: it cleans up and lets it propagate.
        return bool(atomic.__exit__(exc_type, exc, tb))

    def add(self, scene: SceneRecord) -> None:
        """Validate ``scene`` and write its per-scene files; the caller may drop ``scene`` afterwards."""
        if self.root is None or self._atomic is None:
            raise RuntimeError("add() needs an open export: use `with Exporter(out) as export: export.add(...)`")
        if self._failed:
            raise RuntimeError(f"export to {self.out} abandoned: an earlier add() failed")
        try:
            self._add(self.root, scene)
        except BaseException:
            self._failed = True
            raise

    def _add(self, root: Path, scene: SceneRecord) -> None:
        raise NotImplementedError

    def _finish(self, root: Path) -> None:
        raise NotImplementedError


def _replace(tmp: Path, out: Path) -> None:
    """Move ``tmp`` to ``out``, displacing whatever is there; restore the old ``out`` if the move fails."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = temp_sibling(out, old=True)  # renamed back by the next run's sweep if a kill lands between the renames
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    if old.is_dir():
        shutil.rmtree(old)
    else:
        old.unlink()


def write_json(path: Path, obj: Any) -> None:
    """Stable JSON: sorted keys, fixed indentation, NaN/inf refused (the devkit's json.load accepts them)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, sort_keys=True, indent=1, allow_nan=False) + "\n")


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Deflate-compressed ``.npz`` readable by ``np.load``, byte-identical across runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def write_npy(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)


def write_jpg(path: Path, image: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> baseline JPEG at :data:`JPEG_QUALITY`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
    image.save(path, format="JPEG", quality=JPEG_QUALITY)


def write_png(path: Path, mask: np.ndarray) -> None:
    """(H, W) uint8 -> 8-bit greyscale PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(mask, dtype=np.uint8)).save(path, format="PNG")


def write_lidar_bin(path: Path, points: np.ndarray) -> None:
    """(P, 5) [x, y, z, intensity, ring] -> flat float32, the layout ``LidarPointCloud.from_file`` reads."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(points, dtype=np.float32).tofile(path)


def rotation_to_quaternion(rotation: np.ndarray) -> list[float]:
    """(w, x, y, z) of a 3x3 rotation, with w >= 0 so that equal rotations give equal numbers.

    The matrix is first projected onto SO(3) (SVD): poses assembled in float32 or by chained products drift
    past pyquaternion's 1e-8 orthogonality tolerance although they are rotations for every practical purpose.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-3 or np.linalg.det(rotation) <= 0:
        raise ValueError(f"not a rotation matrix: {rotation.tolist()}")
    u, _, vt = np.linalg.svd(rotation)
    q = Quaternion(matrix=u @ vt)
    wxyz = q.elements if q.w >= 0 else -q.elements
    return [float(v) for v in wxyz]


def check_finite(value: Any, where: str) -> None:
    """Raise ValueError("<where> is not finite") unless every element of ``value`` is a finite number."""
    if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
        raise ValueError(f"{where} is not finite: {np.asarray(value).tolist()}")


def to_jsonable(value: Any, where: str) -> Any:
    """Convert scene meta (numpy scalars / arrays, tuples, nested dicts) to plain JSON types, refusing NaN."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), where)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        check_finite(value, where)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{where}: {type(value).__name__} cannot be written as JSON")


def nearest_can(scene: SceneRecord, utime: int) -> CanSample:
    """The CAN sample closest in time to ``utime`` (scene.can is sorted by utime)."""
    times = np.array([c.utime for c in scene.can], dtype=np.int64)
    i = int(np.clip(np.searchsorted(times, utime), 1, len(times) - 1)) if len(times) > 1 else 0
    if i > 0 and abs(times[i - 1] - utime) <= abs(times[i] - utime):
        i -= 1
    return scene.can[i]
