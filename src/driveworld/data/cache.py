"""A bounded, per-process cache of a keyframe's occupancy labels, as the model reads them.

Clips overlap: at stride 1 each keyframe belongs to T + L clips, so an epoch reads and resamples every label
file T + L times (8 for the cpu preset), and reading plus resampling is ~90 % of a clip's load time on the
small world (decompressing ``labels.npz`` and ``flow.npz``, then the majority / flow resampling). The cache
keeps the resampled labels of recently read keyframes, least recently used out first, within a byte budget.

It lives in each process that loads clips: a DataLoader worker fills its own (workers are persistent, so it
lasts across epochs), and labels read in the parent before the workers start (``class_frequencies``) are
inherited. A hit returns the same values a miss would: semantics are held as uint8 (Occ3D ids < 256) and
widened to int64 on the way out; masks and flow are held read-only and never handed out for writing.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from driveworld.data.occupancy import OccLabels

DEFAULT_MB = 512.0  # data.label_cache_mb's default; see config.DataConfig


def _freeze(array: np.ndarray | None) -> np.ndarray | None:
    if array is not None:
        array.setflags(write=False)
    return array


class LabelCache:
    """LRU of ``OccLabels`` per keyframe index, holding at most ``max_mb`` MB of arrays (0 disables it)."""

    def __init__(self, max_mb: float) -> None:
        if max_mb < 0:
            raise ValueError(f"label cache size must be >= 0 MB, got {max_mb}")
        self.max_bytes = int(max_mb * 2**20)
        self.bytes = 0
        self.hits = self.misses = 0
        self._entries: OrderedDict[int, tuple[OccLabels, int]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, frame: int) -> OccLabels | None:
        entry = self._entries.get(frame)
        if entry is None:
            self.misses += 1
            return None
        self._entries.move_to_end(frame)
        self.hits += 1
        held = entry[0]
        return OccLabels(held.semantics.astype(np.int64), held.mask_lidar, held.mask_camera, held.flow, held.grid)

    def put(self, frame: int, labels: OccLabels) -> None:
        """Keep ``labels`` of ``frame`` (a copy in compact form); evict the least recently used to fit."""
        if self.max_bytes == 0 or frame in self._entries:
            return
        sem = labels.semantics
        compact = sem.astype(np.uint8) if sem.size and sem.min() >= 0 and sem.max() < 256 else sem.copy()
        held = OccLabels(_freeze(compact), _freeze(labels.mask_lidar.copy()), _freeze(labels.mask_camera.copy()),
                         _freeze(None if labels.flow is None else labels.flow.copy()), labels.grid)
        size = sum(a.nbytes for a in (held.semantics, held.mask_lidar, held.mask_camera, held.flow) if a is not None)
        if size > self.max_bytes:
            return
        while self.bytes + size > self.max_bytes:
            _, (_, freed) = self._entries.popitem(last=False)
            self.bytes -= freed
        self._entries[frame] = (held, size)
        self.bytes += size
