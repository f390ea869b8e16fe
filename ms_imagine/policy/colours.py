"""Colour words grounded in a cloud's rgb, for instructions that name the goal by its colour ("put the plate between the
azure pillars") where no CLIP is at hand.

    name = named_colour("put the plate between the azure pillars")   # "azure" (None unless exactly one colour word)
    mask = colour_mask(cloud[:, 3:], name)                            # the points rendered in that colour

The names and values are RLBench's 20 variation colours (rlbench/const.py). A point takes the name of the nearest of
them in linear rgb (the sRGB decoding of the rendered colour), each allowed any brightness from 0.3 to 1.5 times its
own, since shading scales a surface's colour but keeps its hue. Names that differ only in brightness by more than
that range (red and maroon, blue and navy) stay apart; grey, silver and white differ by less, so their surfaces
label alike (silver, the first of them), and so does the dish rack's frame.
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["COLOURS", "named_colour", "colour_mask"]

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0), "maroon": (0.5, 0.0, 0.0), "lime": (0.0, 1.0, 0.0), "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0), "navy": (0.0, 0.0, 0.5), "yellow": (1.0, 1.0, 0.0), "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0), "silver": (0.75, 0.75, 0.75), "gray": (0.5, 0.5, 0.5), "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0), "purple": (0.5, 0.0, 0.5), "teal": (0.0, 0.5, 0.5), "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0), "rose": (1.0, 0.0, 0.5), "black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0),
}
_NAMES = tuple(COLOURS)
_LINEAR = np.asarray([COLOURS[n] for n in _NAMES]) ** 2.2  # the names' linear rgb (sRGB's gamma)
_BRIGHTNESS = (0.3, 1.5)


def named_colour(instruction: str) -> str | None:
    """The colour the instruction names, if it names exactly one (two, as in "the green chair on the red one", say
    nothing about a single goal)."""
    words = {w for w in re.findall(r"[a-z]+", instruction.lower()) if w in COLOURS}
    return next(iter(words)) if len(words) == 1 else None


def colour_mask(rgb, name: str) -> np.ndarray:
    """(n,) bool: the points of (n, 3) rendered rgb in [0, 1] whose nearest colour name is ``name``."""
    if name not in COLOURS:
        raise ValueError(f"unknown colour {name!r}: one of {', '.join(_NAMES)}")
    linear = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0) ** 2.2
    norms = (_LINEAR**2).sum(1)
    scale = np.clip(linear @ _LINEAR.T / np.maximum(norms, 1e-12), *_BRIGHTNESS)  # (n, 20) best brightness per name
    dist = np.linalg.norm(linear[:, None, :] - scale[..., None] * _LINEAR[None], axis=-1)
    return dist.argmin(1) == _NAMES.index(name)
