"""What a reader returns: the values as stored plus the grid the file declares."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.grid import Grid


@dataclass
class RawField:
    """A field as read from the file: (Z, Y, X, 3) values plus the grid the file declares
    (None when the format carries no geometry, e.g. NPY)."""
    values: np.ndarray
    grid: Grid | None
    format: str
