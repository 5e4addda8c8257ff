"""A helper beside radiator.py: extension modules may import the files beside them."""

from __future__ import annotations

import math


def leg_offsets(legs: int, width: float, depth: float, inset: float = 0.05) -> list[tuple[float, float]]:
    """Leg positions in the desk's frame: four at the corners, or spread on an ellipse."""
    hx, hy = width / 2 - inset, depth / 2 - inset
    if legs == 4:
        return [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return [(hx * math.cos(2 * math.pi * k / legs), hy * math.sin(2 * math.pi * k / legs)) for k in range(legs)]
