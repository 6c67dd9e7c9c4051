"""The Occ3D class colour legend: one swatch per class, filled with exactly ``classes.OCC3D_COLORS``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from driveworld.classes import OCC3D_CLASSES, OCC3D_COLORS
from driveworld.viz.canvas import BACKGROUND, TEXT_COLOR, font, text_size

OCC3D_PALETTE = np.array(OCC3D_COLORS, np.uint8)  # (18, 3): class id -> RGB
OUTLINE = (120, 120, 120)  # swatch border, so the white 'free' swatch stays visible on the background


def class_legend(width: int = 960, classes: Sequence[int] | None = None, swatch: int = 14,
                 text: int = 12) -> np.ndarray:
    """(H, width, 3) uint8 legend strip: swatches and names laid out in as many columns as fit.

    Args:
        width: image width in pixels; the strip wraps onto more rows when the classes do not fit.
        classes: class ids to show, in order; all 18 Occ3D classes by default.
        swatch: swatch side in pixels. The swatch interior is the exact class colour.
        text: font size of the class names.
    """
    ids = list(range(len(OCC3D_CLASSES))) if classes is None else list(classes)
    cell_w = swatch + 6 + max(text_size(OCC3D_CLASSES[i], text)[0] for i in ids) + 14
    cell_h = max(swatch, text_size("Ag", text)[1]) + 8
    columns = max(1, min(len(ids), (width - 8) // cell_w))
    rows = -(-len(ids) // columns)
    pil = Image.new("RGB", (width, rows * cell_h + 8), BACKGROUND)
    draw = ImageDraw.Draw(pil)
    for n, cls in enumerate(ids):
        x = 6 + (n % columns) * cell_w
        y = 4 + (n // columns) * cell_h + (cell_h - swatch) // 2
        draw.rectangle((x - 1, y - 1, x + swatch, y + swatch), outline=OUTLINE)
        draw.rectangle((x, y, x + swatch - 1, y + swatch - 1), fill=OCC3D_COLORS[cls])
        draw.text((x + swatch + 6, y + swatch // 2), OCC3D_CLASSES[cls], fill=TEXT_COLOR, font=font(text),
                  anchor="lm")
    return np.asarray(pil).copy()
