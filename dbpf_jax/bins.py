"""Bin geometry shared by the simulator and the controller: five cuboids and the marker's place.

The bin frame has its origin at the centre of the floor's underside, x along the length, y along the width,
z up. Sizes are outer dimensions (length, width, height) in metres, as the paper gives them.
"""

from __future__ import annotations

import numpy as np

BIN_SIZES = {
    "small": (0.30, 0.20, 0.12),
    "middle": (0.41, 0.30, 0.15),
    "large": (0.48, 0.35, 0.22),
}
WALL = 0.01  # wall and floor thickness (m)
MARKER_SIZE = 0.08  # ArUco marker side (m), black border included
MARKER_ID = 7
MARKER_DICT = "DICT_4X4_50"


def resolve_bin(bin_spec) -> tuple[float, float, float]:
    """'small' | 'middle' | 'large' or (length, width, height) in metres -> (l, w, h)."""
    if isinstance(bin_spec, str):
        if bin_spec not in BIN_SIZES:
            raise ValueError(f"bin must be one of {sorted(BIN_SIZES)} or [length, width, height] in metres, "
                             f"got {bin_spec!r}")
        return BIN_SIZES[bin_spec]
    try:
        l, w, h = (float(v) for v in bin_spec)
    except (TypeError, ValueError):
        raise ValueError(f"bin must be one of {sorted(BIN_SIZES)} or [length, width, height] in metres, "
                         f"got {bin_spec!r}") from None
    if not (0.1 <= l <= 1.0 and 0.1 <= w <= 1.0 and 0.04 <= h <= 0.5):
        raise ValueError(f"bin size [length, width, height] must lie in [0.1, 1.0] x [0.1, 1.0] x [0.04, 0.5] m, "
                         f"got {[l, w, h]}")
    return (l, w, h)


def bin_cuboids(size, wall: float = WALL) -> tuple[np.ndarray, np.ndarray]:
    """The five cuboids of a bin in the bin frame.

    Returns:
        centres (5, 3) and half sizes (5, 3): floor, wall -x, wall +x, wall -y, wall +y (axis-aligned).
    """
    l, w, h = resolve_bin(size)
    c = np.array([
        [0.0, 0.0, wall / 2],
        [-(l - wall) / 2, 0.0, h / 2],
        [(l - wall) / 2, 0.0, h / 2],
        [0.0, -(w - wall) / 2, h / 2],
        [0.0, (w - wall) / 2, h / 2],
    ])
    half = np.array([
        [l / 2, w / 2, wall / 2],
        [wall / 2, w / 2, h / 2],
        [wall / 2, w / 2, h / 2],
        [l / 2 - wall, wall / 2, h / 2],
        [l / 2 - wall, wall / 2, h / 2],
    ])
    return c, half


def bin_interior(size, wall: float = WALL) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned interior box of the bin in the bin frame: (lower corner (3,), upper corner (3,))."""
    l, w, h = resolve_bin(size)
    return np.array([-l / 2 + wall, -w / 2 + wall, wall]), np.array([l / 2 - wall, w / 2 - wall, h])


def T_bin_marker(size, wall: float = WALL) -> np.ndarray:
    """Pose (4, 4) of the marker centre on the outer face of the bin's -y wall, in the bin frame.

    Marker axes follow OpenCV's ArUco object points (-L/2, L/2, 0) .. (-L/2, -L/2, 0): z out of the marker
    (here -y of the bin), x to the right as seen from the front (+x of the bin), y up the marker (+z of the bin).
    """
    l, w, h = resolve_bin(size)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [0.0, -w / 2 - 1e-4, h / 2]
    return T
