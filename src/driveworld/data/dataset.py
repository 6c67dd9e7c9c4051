"""Clips of T observed + L future keyframes (paper Sec. 4.1: T = 4, L = 4 at 2 Hz) in the ``driveworld.keys`` layout.

``ClipDataset(index)`` serves every window of T + L consecutive keyframes of one scene (clips never cross a
scene boundary), window starts ``stride`` keyframes apart. One clip (shapes without the batch dimension)::

    IMAGES (T, N, 3, H, W) float32 normalised      INTRINSICS (T, N, 3, 3), CAM2EGO (T, N, 4, 4) float32
    EGO2GLOBAL (T+L, 4, 4) float64                 TIMESTAMPS (T+L,) int64, ACTIONS (T+L, 2) float32
    COMMAND (T+L,) int64                           OCC (T+L, X, Y, Z) int64, OCC_MASK_* (T+L, X, Y, Z) bool
    FLOW (T+L, X, Y, Z, 2) float32, HAS_FLOW ()    BOXES (T+L, M, 9), BOX_LABELS / BOX_IDS (T+L, M), BOX_COUNT
    BOX_NUM_PTS / BOX_ATTRIBUTES (T+L, M) int64
    MAP (T, 4, Y, X) uint8 (if map_size)           EGO_FUTURE (6, 2) + mask, AGENT_FUTURE (M, 6, 2) + mask
    SCENE str, SAMPLE_TOKENS list[str]

Boxes beyond ``max_boxes`` are dropped farthest first. EGO_FUTURE and AGENT_FUTURE are the next 6 keyframes
after the last observed one (they may reach past the clip, never past the scene), in that frame's ego frame;
agent futures follow the current frame's boxes (row m of AGENT_FUTURE is row m of BOXES[T - 1]) by track id.
``dataset.grid`` is the occupancy grid of OCC (the index's grid, resampled to ``occ_size``; None without
occupancy). ``occupancy``: None loads OCC where the index has labels (not for one built with ``--occ none``),
False never (fine-tuning: no downstream task reads them), True requires them; without occupancy a clip has no
OCC, OCC_MASK_*, FLOW or HAS_FLOW. Maps are read only with ``map_size``.

Errors (``DataError``, a ValueError; each message names the file or field and what was expected):

==================================  ===========  ==============================================================
bad input                           detected     message names
==================================  ===========  ==============================================================
scene shorter than T + L            __init__     scene, its keyframes, T + L
non-finite pose / calibration       __init__     scene, sample token, field (ego2global, cam2ego, ...)
non-rigid pose / cam2ego            __init__     scene, sample token, field, its deviation from a rotation
non-finite action                   __init__     scene, sample token
problem recorded by prepare         __init__     the recorded problem (missing file, NaN pose, ...)
actions not from CAN, require_can   __init__     scene, sample token, the CAN files expected
no map for the location, map_size   __init__     location, the map files expected (``maps.MapMissing``)
occupancy=True, index without       __init__     the index, --occ none
missing / undecodable image         __getitem__  image path, camera, sample token
missing / truncated label npz/npy   __getitem__  label path and the decoder's complaint
wrong occupancy grid shape          __getitem__  label path, array, shape found and expected
sample without occupancy path       __getitem__  sample token
==================================  ===========  ==============================================================

``on_error="raise"`` raises them; ``"skip"`` logs a warning, counts the clip in ``skipped`` (per process: a
DataLoader worker counts its own) and serves the next loadable clip in its place.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch.utils.data import Dataset

from driveworld import keys
from driveworld.data import DataError
from driveworld.data.cache import DEFAULT_MB, LabelCache
from driveworld.data.index import RIGID_TOL, ClipIndex, rigid_deviation
from driveworld.data.maps import DEFAULT_RANGE, map_source, rasterizer
from driveworld.data.occupancy import OCC_READERS, OccLabels, resample
from driveworld.data.transforms import ImageAug, apply, normalise

log = logging.getLogger(__name__)
FUTURE_STEPS = 6  # 3 s at 2 Hz, the planning / motion-forecasting horizon


def _check_size(image: Image.Image, expected: list[int] | None, path: Path, channel: str, token: str) -> None:
    """DataError where an image is not of the size its table records (``sizes`` of the index): its intrinsics
    are for that size, and scaled to another one (another aspect above all) they would be silently wrong."""
    if expected is not None and tuple(image.size) != tuple(expected):
        (w, h), (ew, eh) = image.size, expected
        raise DataError(f"{path}: image is {w}x{h} (width x height), but the tables record {ew}x{eh} for it "
                        f"({channel} of sample {token}; sample_data.json width / height), the size its "
                        "camera_intrinsic is for; re-export the image at that size or fix the table")


class ClipDataset(Dataset):
    """Clips from a ``driveworld prepare`` index (see the module docstring for the keys and the errors).

    image_size: (H, W) of the returned images, None for the stored size. occ_size: (X, Y, Z), None for the
    labels' native grid. map_size: (Y, X) BEV map rasters over ``map_range`` (x_min, y_min, x_max, y_max) m
    in the ego frame, None for no MAP. augment: random resize / crop / flip / colour jitter per camera (one
    draw per clip, shared by its T frames), seeded by (seed, epoch, clip index) whatever process loads it;
    the epoch comes with the key (``dataset[(epoch, i)]``, see ``collate.EpochSampler``). require_can: refuse clips
    whose actions were derived from poses. split: only scenes of this split. dataroot: overrides the index's.
    label_cache_mb: per-process budget of the ``cache.LabelCache`` of resampled occupancy labels (overlapping
    clips share keyframes; 0 turns it off). Values are the same with or without it. cameras: the channels to load
    (of the index's ``cameras``, in this order), None or empty for all of them; ``self.cameras`` says which.
    occupancy: load OCC (see the module docstring).
    """

    def __init__(self, index_path: Path, T: int = 4, L: int = 4, stride: int = 1,
                 image_size: tuple[int, int] | None = None, occ_size: tuple[int, int, int] | None = None,
                 augment: bool = False, on_error: str = "raise", map_size: tuple[int, int] | None = None,
                 map_range: tuple[float, float, float, float] = DEFAULT_RANGE, max_boxes: int = 128,
                 flow: bool = True, require_can: bool = False, split: str | None = None, seed: int = 0,
                 dataroot: Path | None = None, label_cache_mb: float = DEFAULT_MB,
                 cameras: Sequence[str] | None = None, occupancy: bool | None = None) -> None:
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error {on_error!r} must be 'raise' or 'skip'")
        if T < 1 or L < 0 or stride < 1 or max_boxes < 1:
            raise ValueError(f"need T >= 1, L >= 0, stride >= 1, max_boxes >= 1 (got {T}, {L}, {stride}, {max_boxes})")
        self.index = ClipIndex.load(index_path)
        self.root = Path(dataroot) if dataroot is not None else self.index.dataroot
        self.T, self.L, self.stride = T, L, stride
        self.image_size, self.occ_size, self.map_size, self.map_range = image_size, occ_size, map_size, map_range
        self.augment, self.on_error, self.max_boxes, self.flow = augment, on_error, max_boxes, flow
        self.require_can, self.seed = require_can, seed
        self.occupancy = self.index.has_occupancy if occupancy is None else occupancy
        if self.occupancy and not self.index.has_occupancy:
            raise DataError(f"{self.index.path}: no occupancy labels (prepared with --occ none); pass "
                            "occupancy=False to load clips without OCC")
        grid = self.index.grid if self.occupancy else None
        self.grid = grid if grid is None or occ_size is None else grid.resampled(occ_size)
        self.cameras = list(cameras) if cameras else list(self.index.cameras)
        missing = [c for c in self.cameras if c not in self.index.cameras]
        if missing:
            raise DataError(f"{self.index.path}: no camera {', '.join(missing)}; the index has "
                            f"{', '.join(self.index.cameras)}")
        self._columns = [self.index.cameras.index(c) for c in self.cameras]  # into the index's camera axis
        a = self.index.arrays  # how far each pose is from a rigid transform (NaN where it is not finite)
        self._pose_dev = rigid_deviation(a["ego2global"])
        self._cam_dev = rigid_deviation(a["cam2ego"]).max(axis=1, initial=0.0)
        self.skipped = 0
        self.label_cache = LabelCache(label_cache_mb)
        self._bad: set[int] = set()
        self._maps: dict[str, object] = {}
        self.clips: list[int] = []
        for scene in self.index.scenes:
            if split is None or scene["split"] == split:
                self._add_scene(scene)
        if not self.clips:
            raise DataError(f"{self.index.path}: no clip of {T} + {L} keyframes"
                            + (f" in split {split!r}" if split else "") + f" ({self.skipped} skipped)")
        if map_size is not None:  # fail now, not in a worker, if a location has no map
            for location in sorted({self.index.scenes[self.index.arrays["scene"][s]]["location"] for s in self.clips}):
                self._rasterizer(location)

    # ------------------------------------------------------------------------------------------ clip selection
    def _refuse(self, message: str) -> None:
        if self.on_error == "raise":
            raise DataError(message)
        self.skipped += 1
        log.warning("skipping: %s", message)

    def _add_scene(self, scene: dict) -> None:
        n, need = scene["stop"] - scene["start"], self.T + self.L
        if n < need:
            self._refuse(f"scene {scene['name']} has {n} keyframes, a clip needs T + L = {need}")
            return
        for start in range(scene["start"], scene["stop"] - need + 1, self.stride):
            problem = self._clip_problem(scene["name"], start)
            if problem:
                self._refuse(problem)
            else:
                self.clips.append(start)

    def _clip_problem(self, scene: str, start: int) -> str | None:
        a = self.index.arrays
        for f in range(start, start + self.T + self.L):
            sample = self.index.samples[f]
            where = f"scene {scene} sample {sample['token']}"
            observed = f < start + self.T
            problems = sample["problems"] + (sample["image_problems"] if observed else [])
            if problems:
                return problems[0]
            checks = [("ego2global", a["ego2global"][f]), ("actions", a["actions"][f])]
            if observed:
                checks += [("intrinsics", a["intrinsics"][f]), ("cam2ego", a["cam2ego"][f])]
            for name, value in checks:
                if not np.isfinite(value).all():
                    return f"{where}: {name} is not finite in {self.index.path}"
            rigid = [("ego2global", self._pose_dev[f])] + ([("cam2ego", self._cam_dev[f])] if observed else [])
            for name, dev in rigid:
                if dev > RIGID_TOL:
                    return (f"{where}: {name} is not a rigid transform in {self.index.path} (deviates by {dev:.3g} "
                            f"from an orthonormal rotation with det 1 and last row 0 0 0 1; tolerance {RIGID_TOL})")
            if self.require_can and not a["action_from_can"][f]:
                return (f"{where}: no CAN message at or before the sample (actions come from ego poses); "
                        f"require_can needs {self.root}/can_bus/{scene}_pose.json and _steeranglefeedback.json")
        return None

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Clip ``key``, or ``(epoch, clip)`` as ``collate.EpochSampler`` yields: the epoch seeds augmentation."""
        epoch, i = key if isinstance(key, tuple) else (0, key)
        if self.on_error == "raise":
            return self._load(i, epoch)
        for k in range(len(self.clips)):
            j = (i + k) % len(self.clips)
            if j in self._bad:
                continue
            try:
                return self._load(j, epoch)
            except DataError as err:
                self._bad.add(j)
                self.skipped += 1
                log.warning("skipping clip %d: %s", j, err)
        raise DataError(f"{self.index.path}: no clip could be loaded ({self.skipped} skipped)")

    # ---------------------------------------------------------------------------------------------- loading
    def _load(self, i: int, epoch: int) -> dict:
        start = self.clips[i]
        frames = np.arange(start, start + self.T + self.L)
        a, samples = self.index.arrays, self.index.samples
        scene = self.index.scenes[int(a["scene"][start])]
        rng = np.random.default_rng([self.seed, epoch, i])
        n_cam = len(self.cameras)
        augs = [ImageAug.sample(rng) if self.augment else ImageAug() for _ in range(n_cam)]
        images, intrinsics, cam2ego = self._images(frames[:self.T], augs)
        boxes, box_labels, box_ids, box_points, box_attributes, counts = self._boxes(frames)
        out = {
            keys.IMAGES: torch.from_numpy(images),
            keys.INTRINSICS: torch.from_numpy(intrinsics.astype(np.float32)),
            keys.CAM2EGO: torch.from_numpy(cam2ego.astype(np.float32)),
            keys.EGO2GLOBAL: torch.from_numpy(a["ego2global"][frames].copy()),
            keys.TIMESTAMPS: torch.from_numpy(a["timestamps"][frames].copy()),
            keys.ACTIONS: torch.from_numpy(a["actions"][frames].astype(np.float32)),
            keys.COMMAND: torch.from_numpy(a["command"][frames].copy()),
            keys.BOXES: torch.from_numpy(boxes),
            keys.BOX_LABELS: torch.from_numpy(box_labels),
            keys.BOX_IDS: torch.from_numpy(box_ids),
            keys.BOX_COUNT: torch.from_numpy(counts),
            keys.BOX_NUM_PTS: torch.from_numpy(box_points),
            keys.BOX_ATTRIBUTES: torch.from_numpy(box_attributes),
            keys.SCENE: scene["name"],
            keys.SAMPLE_TOKENS: [samples[int(f)]["token"] for f in frames],
        }
        if self.occupancy:
            out.update(self._occupancy_keys(frames))
        out.update(self._futures(start + self.T - 1, int(scene["stop"]), boxes[self.T - 1], box_ids[self.T - 1]))
        if self.map_size is not None:
            raster = self._rasterizer(scene["location"])
            out[keys.MAP] = torch.from_numpy(np.stack([raster.rasterize(a["ego2global"][f], self.map_size,
                                                                        self.map_range) for f in frames[:self.T]]))
        return out

    def _occupancy_keys(self, frames: np.ndarray) -> dict:
        labels = [self._occupancy(int(f)) for f in frames]
        out = {keys.OCC: torch.from_numpy(np.stack([lab.semantics for lab in labels])),
               keys.OCC_MASK_CAMERA: torch.from_numpy(np.stack([lab.mask_camera for lab in labels])),
               keys.OCC_MASK_LIDAR: torch.from_numpy(np.stack([lab.mask_lidar for lab in labels]))}
        if self.flow:
            has_flow = all(lab.flow is not None for lab in labels)
            shape = (len(frames), *labels[0].semantics.shape, 2)
            flow = np.stack([lab.flow for lab in labels]) if has_flow else np.zeros(shape, dtype=np.float32)
            out[keys.FLOW], out[keys.HAS_FLOW] = torch.from_numpy(flow), torch.tensor(has_flow)
        return out

    def _images(self, frames: np.ndarray, augs: list[ImageAug]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T, N, 3, H, W) normalised images with their (T, N, 3, 3) intrinsics and (T, N, 4, 4) cam2ego."""
        a = self.index.arrays
        images: np.ndarray | None = None  # filled in place, image by image: no per-image temporaries, no stack copy
        ks, extrinsics = [], []
        for t, f in enumerate(frames):
            sample = self.index.samples[int(f)]
            row_k, row_e = [], []
            for n, (aug, c, channel) in enumerate(zip(augs, self._columns, self.cameras, strict=True)):
                image = self._read_image(self.root / sample["cams"][c], channel, sample["token"])
                _check_size(image, (sample.get("sizes") or [None] * (c + 1))[c], self.root / sample["cams"][c],
                            channel, sample["token"])
                size = self.image_size or (image.size[1], image.size[0])
                pixels, k, e = apply(image, a["intrinsics"][f, c], a["cam2ego"][f, c], size, aug)
                if images is None:
                    images = np.empty((len(frames), len(augs), 3, *pixels.shape[:2]), dtype=np.float32)
                elif pixels.shape[:2] != images.shape[-2:]:
                    raise DataError(f"clip at sample {self.index.samples[int(frames[0])]['token']}: camera images "
                                    "differ in size; pass image_size=(H, W)")
                normalise(pixels, out=images[t, n])
                row_k.append(k)
                row_e.append(e)
            ks.append(row_k)
            extrinsics.append(row_e)
        assert images is not None  # T >= 1 and at least one camera (checked in __init__)
        return images, np.asarray(ks), np.asarray(extrinsics)

    @staticmethod
    def _read_image(path: Path, channel: str, token: str) -> Image.Image:
        try:
            with Image.open(path) as image:
                image.load()
                return image.convert("RGB")
        except FileNotFoundError:
            raise DataError(f"{path}: image file missing ({channel} of sample {token})") from None
        except (UnidentifiedImageError, OSError, SyntaxError) as err:
            raise DataError(f"{path}: cannot decode the image ({channel} of sample {token}): {err}") from None

    def class_frequencies(self, num_classes: int, every: int = 4, visibility: str = "mask_camera") -> np.ndarray:
        """(num_classes,) voxel counts per class over every ``every``-th keyframe the clips cover, at the
        returned grid, counting only voxels of ``visibility`` ("mask_camera", "mask_lidar" or "ignore"), as the
        loss does. Reads labels only (no images): the input of ``losses.enet_class_weights``."""
        if visibility not in ("ignore", "mask_camera", "mask_lidar"):
            raise ValueError(f"visibility must be 'ignore', 'mask_camera' or 'mask_lidar', got {visibility!r}")
        frames = sorted({int(f) for s in self.clips for f in range(s, s + self.T + self.L)})[::max(every, 1)]
        counts = np.zeros(num_classes, np.int64)
        for f in frames:
            labels = self._occupancy(f)
            sem = labels.semantics if visibility == "ignore" else labels.semantics[getattr(labels, visibility)]
            counts += np.bincount(sem.ravel().astype(np.int64), minlength=num_classes)[:num_classes]
        return counts

    def _occupancy(self, f: int) -> OccLabels:
        cached = self.label_cache.get(f)
        if cached is not None:
            return cached
        labels = self._read_occupancy(f)
        self.label_cache.put(f, labels)
        return labels

    def _read_occupancy(self, f: int) -> OccLabels:
        sample = self.index.samples[f]
        if not sample["occ"]:
            raise DataError(f"sample {sample['token']}: no occupancy label path in {self.index.path}")
        flow = self.root / sample["flow"] if self.flow and sample["flow"] else None
        labels = OCC_READERS[self.index.meta["occ"]](self.root / sample["occ"], flow)
        return resample(labels, self.occ_size) if self.occ_size is not None else labels

    def _boxes(self, frames: np.ndarray) -> tuple[np.ndarray, ...]:
        """Per frame the nearest ``max_boxes`` boxes, padded: boxes (F, M, 9), labels, ids, lidar + radar point
        counts (-1 unknown), attribute indices (-1 none) (F, M) each, and counts (F,)."""
        n, m = len(frames), self.max_boxes
        boxes = np.zeros((n, m, 9), dtype=np.float32)
        labels, ids, points, attributes = (np.full((n, m), -1, dtype=np.int64) for _ in range(4))
        counts = np.zeros(n, dtype=np.int64)
        for t, f in enumerate(frames):
            b, lab, tid = self.index.boxes(int(f))
            extras = self.index.box_extras(int(f))
            lidar, radar = extras["box_num_lidar_pts"], extras["box_num_radar_pts"]
            total = np.where((lidar < 0) & (radar < 0), -1, np.maximum(lidar, 0) + np.maximum(radar, 0))
            keep = np.argsort(np.hypot(b[:, 0], b[:, 1]), kind="stable")[:m]
            k = len(keep)
            counts[t] = k
            boxes[t, :k], labels[t, :k], ids[t, :k] = b[keep], lab[keep], tid[keep]
            points[t, :k], attributes[t, :k] = total[keep], extras["box_attributes"][keep]
        return boxes, labels, ids, points, attributes, counts

    def _futures(self, current: int, stop: int, boxes: np.ndarray, ids: np.ndarray) -> dict:
        """Ego and agent waypoints of the next FUTURE_STEPS keyframes in the ``current`` sample's ego frame."""
        a = self.index.arrays
        global2current = np.linalg.inv(a["ego2global"][current])
        ego = np.zeros((FUTURE_STEPS, 2), dtype=np.float32)
        ego_mask = np.zeros(FUTURE_STEPS, dtype=bool)
        agents = np.zeros((len(ids), FUTURE_STEPS, 2), dtype=np.float32)
        agent_mask = np.zeros((len(ids), FUTURE_STEPS), dtype=bool)
        row_of = {int(t): m for m, t in enumerate(ids) if t >= 0}
        for k in range(FUTURE_STEPS):
            f = current + 1 + k
            if f >= stop or not np.isfinite(a["ego2global"][f]).all():
                break
            to_current = global2current @ a["ego2global"][f]
            ego[k], ego_mask[k] = to_current[:2, 3], True
            b, _, tid = self.index.boxes(f)
            rows = [(row_of[int(t)], j) for j, t in enumerate(tid) if int(t) in row_of]
            if rows:
                m_idx, j_idx = np.array(rows).T
                centres = np.c_[b[j_idx, :3], np.ones(len(j_idx))] @ to_current.T
                agents[m_idx, k], agent_mask[m_idx, k] = centres[:, :2], True
        return {keys.EGO_FUTURE: torch.from_numpy(ego), keys.EGO_FUTURE_MASK: torch.from_numpy(ego_mask),
                keys.AGENT_FUTURE: torch.from_numpy(agents), keys.AGENT_FUTURE_MASK: torch.from_numpy(agent_mask)}

    def _rasterizer(self, location: str):
        if location not in self._maps:  # built lazily per process: DataLoader workers each hold their own
            # A map added to the root after `driveworld prepare` (e.g. the nuScenes map expansion) counts too.
            source = self.index.meta["maps"].get(location) or map_source(self.root, location)
            self._maps[location] = rasterizer(self.root, location, source)
        return self._maps[location]


class ClipConcat(Dataset):
    """Several ``ClipDataset``s read as one, in order: a pre-training root plus the train splits of other
    worlds or datasets (``data.extra_train``). Keys are those of ``ClipDataset`` (``i`` or ``(epoch, i)``).

    The parts must agree on what a clip is: the window (T, L), the occupancy grid and the number of cameras;
    a mismatch is a ``DataError`` naming both indices. ``index`` is the first part's (its dataroot, its grid).
    """

    def __init__(self, parts: list[ClipDataset]) -> None:
        if not parts:
            raise ValueError("ClipConcat needs at least one ClipDataset")
        first = parts[0]
        for part in parts[1:]:
            for what, a, b in (("the window (T, L)", (first.T, first.L), (part.T, part.L)),
                               ("the occupancy grid", first.grid, part.grid),
                               ("the number of cameras", len(first.cameras), len(part.cameras))):
                if a != b:
                    raise DataError(f"{part.index.path} differs from {first.index.path} in {what}: {b} against "
                                    f"{a}; clips of both cannot share a batch")
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    @property
    def index(self) -> ClipIndex:
        return self.parts[0].index

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        if not 0 <= i < len(self):
            raise IndexError(f"clip {i} of {len(self)}")
        k = int(np.searchsorted(self.offsets, i, side="right")) - 1
        return self.parts[k][(epoch, i - int(self.offsets[k]))]

    def class_frequencies(self, num_classes: int, every: int = 4, visibility: str = "mask_camera") -> np.ndarray:
        """The parts' ``ClipDataset.class_frequencies``, summed."""
        return sum(p.class_frequencies(num_classes, every, visibility) for p in self.parts)
