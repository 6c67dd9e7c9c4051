"""The data pipeline: a nuScenes / Occ3D / OpenScene root -> a clip index -> clips in the ``driveworld.keys`` layout.

``prepare`` builds the index (``driveworld prepare``), ``dataset.ClipDataset`` reads clips of T observed and L
future keyframes from it, ``collate.make_loader`` batches them. Readers live one concept per file:
``occupancy`` (Occ3D / OpenScene labels and their grids), ``actions`` (CAN bus or ego poses), ``transforms``
(image augmentation that keeps the camera model consistent), ``maps`` (BEV map rasters).
"""

from __future__ import annotations


class DataError(ValueError):
    """Bad input data: the message names the file or field and what was expected."""
