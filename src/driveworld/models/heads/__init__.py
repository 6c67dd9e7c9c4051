"""Downstream heads fine-tuned on the pre-trained BEV encoder (paper Sec. 3.6), one file per task:

* :mod:`~driveworld.models.heads.detection`: CenterPoint-style 3D detection (also the tracking detector).
* :mod:`~driveworld.models.heads.tracking`: CenterPoint's greedy velocity tracker (no parameters).
* :mod:`~driveworld.models.heads.mapping`: BEV map segmentation of the ``keys.MAP_LAYERS``.
* :mod:`~driveworld.models.heads.motion`: K-mode agent trajectories from BEV features at agent centres.
* :mod:`~driveworld.models.heads.occupancy`: future vehicle instance occupancy.
* :mod:`~driveworld.models.heads.planning`: command-conditioned ego waypoints.

``models.downstream`` composes them with the encoder and the Task Prompts.
"""
