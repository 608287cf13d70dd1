"""Figure checks shared by the tests: decode a PNG and check what it shows."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colors
from matplotlib import image as mpimg


def assert_png_figure(
    path: str | Path,
    *,
    size: tuple[int, int] | None = None,
    min_size: tuple[int, int] = (400, 300),
    series_colors: Sequence[str] = (),
) -> np.ndarray:
    """Decode the PNG at ``path`` and check it is a drawn figure; returns its RGB pixels.

    Args:
        size: exact ``(width, height)`` in pixels, if known (figsize x dpi).
        min_size: else at least this ``(width, height)``.
        series_colors: matplotlib colours (e.g. ``"C0"``) of which pixels must be drawn:
            one per plotted series, so a series that went missing fails.
    """
    pixels = mpimg.imread(str(path))  # raises on a file that is not a valid PNG
    assert pixels.ndim == 3 and pixels.shape[-1] in (3, 4), pixels.shape
    height, width = pixels.shape[:2]
    if size is not None:
        assert (width, height) == size, (path, (width, height), size)
    else:
        assert width >= min_size[0] and height >= min_size[1], (path, (width, height))
    rgb = pixels[..., :3].astype(np.float64)
    # not blank: a visible share of the pixels differs from the (corner) background
    background = rgb[0, 0]
    drawn = np.abs(rgb - background).sum(-1) > 0.1
    assert drawn.mean() > 0.02, (path, float(drawn.mean()))
    for name in series_colors:
        target = np.array(colors.to_rgb(name))
        share = (np.abs(rgb - target).max(-1) < 0.02).mean()
        assert share > 2e-4, (path, name, float(share))
    return rgb
