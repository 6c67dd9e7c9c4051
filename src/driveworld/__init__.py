"""driveworld: DriveWorld (CVPR 2024) 4D pre-training via world models, with an embedded 4D driving world."""

__version__ = "0.1.0"
