"""What the run tests share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import imitate

REPO = Path(__file__).resolve().parents[2]
# A reacher DAgger run of seconds: 2 rounds of 200 steps, 10 evaluation episodes.
TINY_DAGGER = [
    ("rounds = 5 ", "rounds = 2 "),
    ("steps_per_round = 1000 ", "steps_per_round = 200 "),
    ("episodes = 100 ", "episodes = 10 "),
]


def small_config(tmp_path: Path, shipped: str, changes, name: str = "tiny.toml") -> Path:
    """`configs/<shipped>` with each (old, new) replaced (old must be there), written to
    tmp_path/name."""
    text = (REPO / "configs" / shipped).read_text()
    for old, new in changes:
        assert old in text, f"configs/{shipped} changed shape: {old!r}"
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def same_data(a: Path, b: Path) -> None:
    """Two runs stored the same rows, in the same order."""
    da, db = imitate.load_dataset(a), imitate.load_dataset(b)
    assert len(da["obs"]) > 0
    for key in ("obs", "actions", "episode", "step", "round"):
        np.testing.assert_array_equal(da[key], db[key], err_msg=key)
