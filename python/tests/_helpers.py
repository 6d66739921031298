"""What the run tests share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import imitate


def same_data(a: Path, b: Path) -> None:
    """Two runs stored the same rows, in the same order."""
    da, db = imitate.load_dataset(a), imitate.load_dataset(b)
    assert len(da["obs"]) > 0
    for key in ("obs", "actions", "episode", "step", "round"):
        np.testing.assert_array_equal(da[key], db[key], err_msg=key)
