"""The legend's swatches are exactly the documented Occ3D colours."""

from __future__ import annotations

import numpy as np

from driveworld.classes import OCC3D_COLORS
from driveworld.viz.legend import class_legend


def test_legend_has_every_class_colour() -> None:
    swatch = 14
    image = class_legend(width=800, swatch=swatch)
    assert image.shape[1] == 800 and image.dtype == np.uint8
    for color in OCC3D_COLORS:
        assert (image == np.array(color, np.uint8)).all(-1).sum() >= swatch * swatch


def test_legend_wraps_to_the_width() -> None:
    narrow, wide = class_legend(width=300), class_legend(width=1600)
    assert narrow.shape[0] > wide.shape[0]
    assert class_legend(width=400, classes=[4, 7]).shape[1] == 400
