"""`imitate export lerobot`, read back by LeRobot's own reader (`LeRobotDataset`): every
frame equals the run's shards, episode for episode.

Needs `lerobot` or the standalone `lerobot-dataset` with torch and torchvision: the
benchmark venv (bench/python/setup.sh) has them, CI's venv does not (skipped there, as
test_sb3.py is)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import imitate
from imitate._data import EXPERT_ACTED, TERMINATED, TRUNCATED

from _helpers import TINY_DAGGER, small_config

try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    LeRobotDataset = pytest.importorskip(
        "ledataset.datasets.lerobot_dataset",
        reason="neither lerobot nor lerobot-dataset is installed (the benchmark venv has them)",
    ).LeRobotDataset


def test_an_exported_run_is_read_by_lerobot_frame_for_frame(tmp_path):
    config = small_config(tmp_path, "reacher-dagger.toml", TINY_DAGGER)
    run = imitate.run(config, in_process=True, out=tmp_path / "runs")
    out = tmp_path / "lerobot"
    assert imitate.cli(["export", "lerobot", str(run), "--out", str(out), "--repo-id", "imitate/tiny"]) == 0
    ds = LeRobotDataset("imitate/tiny", root=out)
    d = imitate.load_dataset(run)
    rows = len(d["step"])
    episodes = len(np.unique(d["round"].astype(np.uint64) << np.uint64(32) | d["episode"]))
    assert (len(ds), ds.num_frames, ds.num_episodes) == (rows, rows, episodes)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"].startswith("v3") and info["fps"] == 50
    assert list(info["features"]["observation.state"]["shape"]) == [10]
    # Frame by frame, in round then episode order.
    episode_index = -1
    last = None
    for i in range(rows):
        frame = ds[i]
        key = (d["round"][i], d["episode"][i])
        if key != last:
            episode_index, last = episode_index + 1, key
        assert int(frame["episode_index"]) == episode_index
        assert int(frame["frame_index"]) == d["step"][i]
        np.testing.assert_array_equal(frame["observation.state"].numpy(), d["obs"][i])
        np.testing.assert_array_equal(frame["action"].numpy(), d["actions"][i])
        np.testing.assert_array_equal(frame["next.reward"].numpy(), [d["reward"][i]])
        f = int(d["flags"][i])
        assert bool(frame["next.done"]) == bool(f & (TERMINATED | TRUNCATED))
        assert bool(frame["next.truncated"]) == bool(f & TRUNCATED)
        assert bool(frame["expert_acted"]) == bool(f & EXPERT_ACTED)
        assert int(frame["round"]) == d["round"][i]
    # An existing folder is refused, not overwritten.
    assert imitate.cli(["export", "lerobot", str(run), "--out", str(out)]) == 1
