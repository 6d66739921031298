"""Minari datasets in and out (`imitate import minari`, `imitate export minari`), each
read by Minari's own reader: a dataset recorded by `minari.DataCollector` on
`gym.make("imitate/reacher")` imports row for row and trains a run; an exported run opens
with `minari.load_dataset` and its episodes equal the run's shards row for row; torn,
corrupt and unsupported datasets are clear errors.

Needs `minari` with its HDF5 storage, and jax for `DataCollector` (python/ci-requirements.txt)."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest

import imitate
from imitate._data import EXPERT_ACTED, TERMINATED, TRUNCATED

from _helpers import TINY_DAGGER, small_config
# minari's advice on metadata a test dataset leaves out (author, description, ...).
pytestmark = [
    pytest.mark.filterwarnings("ignore:.*is set to None:UserWarning"),
    pytest.mark.filterwarnings("ignore:env_spec is None:UserWarning"),
]


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    """A Minari root of this test's own."""
    r = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(r))
    return r


def record(env_id: str, name: str, episodes: int, seed: int = 0, **kwargs):
    """A Minari dataset of `episodes` episodes of random actions, recorded by minari's
    DataCollector."""
    env = minari.DataCollector(gym.make(env_id, **kwargs))
    env.action_space.seed(seed)
    for i in range(episodes):
        env.reset(seed=seed + i)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    ds = env.create_dataset(dataset_id=name, algorithm_name="random")
    env.close()
    return ds


def test_a_datacollector_dataset_on_imitate_reacher_imports_row_for_row_and_trains(
    root, tmp_path
):
    record("imitate/reacher", "test/reacher-random-v0", episodes=12)
    out = tmp_path / "demos"
    assert imitate.cli(["import", "minari", "test/reacher-random-v0", "--out", str(out)]) == 0
    d = imitate.load_dataset(out)
    assert d.env == "reacher"
    ds = minari.load_dataset("test/reacher-random-v0")
    assert len(d["step"]) == ds.total_steps
    at = 0
    for i, ep in enumerate(ds.iterate_episodes()):
        t = len(ep.actions)
        rows = slice(at, at + t)
        np.testing.assert_array_equal(d["obs"][rows], ep.observations[:-1].astype(np.float32))
        np.testing.assert_array_equal(d["actions"][rows], ep.actions.astype(np.float32))
        np.testing.assert_array_equal(d["reward"][rows], ep.rewards.astype(np.float32))
        np.testing.assert_array_equal((d["flags"][rows] & TERMINATED) != 0, ep.terminations)
        np.testing.assert_array_equal((d["flags"][rows] & TRUNCATED) != 0, ep.truncations)
        assert ((d["flags"][rows] & EXPERT_ACTED) != 0).all()
        assert (d["episode"][rows] == i).all() and list(d["step"][rows]) == list(range(t))
        np.testing.assert_array_equal(d["final_obs"][i], ep.observations[-1].astype(np.float32))
        at += t
    assert at == len(d["step"]) and list(d["final_episode"]) == list(range(12))
    # The folder form of the source gives the same.
    again = tmp_path / "again"
    assert imitate.cli(["import", "minari", str(root / "test" / "reacher-random-v0"), "--out", str(again)]) == 0
    np.testing.assert_array_equal(imitate.load_dataset(again)["obs"], d["obs"])
    # A BC run trains on it.
    config = small_config(
        tmp_path,
        "reacher-bc.toml",
        [("steps_per_round = 6000 ", "steps_per_round = 200 "), ("episodes = 100 ", "episodes = 10 ")],
        "bc.toml",
    )
    bc = imitate.run(config, dataset=out, in_process=True, name="bc-minari", out=tmp_path / "runs")
    log = imitate.read_log(bc)
    assert log["rows_loaded"][0] == ds.total_steps
    assert np.isfinite(log["train_loss"]).all()


def test_an_exported_run_opens_with_minari_and_equals_its_shards(root, tmp_path, monkeypatch):
    tiny = small_config(tmp_path, "reacher-dagger.toml", TINY_DAGGER)
    run = imitate.run(tiny, in_process=True, out=tmp_path / "runs")
    assert imitate.cli(["export", "minari", str(run), "--name", "imitate/tiny-dagger-v0", "--out", str(root)]) == 0
    ds = minari.load_dataset("imitate/tiny-dagger-v0")
    d = imitate.load_dataset(run)
    log = imitate.read_log(run)
    assert ds.total_steps == len(d["step"]) == log["rows_stored"][-1]
    assert ds.env_spec.id == "imitate/reacher"
    assert ds.storage.metadata["algorithm_name"] == "imitate dagger"
    episodes = list(ds.iterate_episodes())
    assert len(episodes) == len(d["final_episode"]) == ds.total_episodes
    at = 0
    for i, ep in enumerate(episodes):
        t = len(ep.actions)
        rows = slice(at, at + t)
        r, e = d["round"][at], d["episode"][at]
        assert (d["round"][rows] == r).all() and (d["episode"][rows] == e).all()
        assert (d["final_round"][i], d["final_episode"][i]) == (r, e)
        np.testing.assert_array_equal(ep.observations[:-1], d["obs"][rows])
        np.testing.assert_array_equal(ep.observations[-1], d["final_obs"][i])
        np.testing.assert_array_equal(ep.actions, d["actions"][rows])
        np.testing.assert_array_equal(ep.rewards, d["reward"][rows].astype(np.float64))
        np.testing.assert_array_equal(ep.terminations, (d["flags"][rows] & TERMINATED) != 0)
        np.testing.assert_array_equal(ep.truncations, (d["flags"][rows] & TRUNCATED) != 0)
        np.testing.assert_array_equal(ep.infos["round"], np.full(t + 1, r))
        np.testing.assert_array_equal(ep.infos["expert_acted"][1:], (d["flags"][rows] & EXPERT_ACTED) != 0)
        at += t
    assert at == len(d["step"])
    # Round 0 is the expert's; the DAgger rounds' rows were the policy's (beta zero).
    assert ((d["flags"][d["round"] == 0] & EXPERT_ACTED) != 0).all()
    assert ((d["flags"][d["round"] > 0] & EXPERT_ACTED) == 0).all()
    assert np.isfinite(d["reward"]).all() and ((d["flags"] & TRUNCATED) != 0).sum() == len(episodes)
    # The env recovers from the spec and steps.
    env = ds.recover_environment()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (10,)
    # The same name again is refused, not overwritten.
    assert imitate.cli(["export", "minari", str(run), "--name", "imitate/tiny-dagger-v0", "--out", str(root)]) == 1
    # A relative root, from this session: written there, and this session's root kept.
    monkeypatch.chdir(tmp_path)
    assert imitate.cli(["export", "minari", str(run), "--name", "imitate/rel-v0", "--out", "rel"]) == 0
    assert os.environ["MINARI_DATASETS_PATH"] == str(root)
    assert minari.MinariDataset(tmp_path / "rel" / "imitate" / "rel-v0" / "data").total_steps == ds.total_steps


def test_torn_corrupt_and_unsupported_datasets_are_clear_errors(root, tmp_path, capfd):
    record("imitate/reacher", "test/torn-v0", episodes=4)
    data = root / "test" / "torn-v0" / "data" / "main_data.hdf5"
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])
    capfd.readouterr()
    assert imitate.cli(["import", "minari", "test/torn-v0", "--out", str(tmp_path / "a")]) == 1
    err = capfd.readouterr().err
    assert "test/torn-v0" in err and ("torn or corrupt" in err or "not a readable" in err), err
    assert not (tmp_path / "a").exists()
    # Bytes changed inside the file (its HDF5 superblock).
    record("imitate/reacher", "test/corrupt-v0", episodes=4)
    data = root / "test" / "corrupt-v0" / "data" / "main_data.hdf5"
    raw = bytearray(data.read_bytes())
    raw[0:64] = bytes(64)
    data.write_bytes(bytes(raw))
    assert imitate.cli(["import", "minari", "test/corrupt-v0", "--out", str(tmp_path / "b")]) == 1
    err = capfd.readouterr().err
    assert "torn or corrupt" in err or "not a readable" in err, err
    # Discrete actions.
    record("CartPole-v1", "test/cartpole-v0", episodes=2)
    assert imitate.cli(["import", "minari", "test/cartpole-v0", "--out", str(tmp_path / "c")]) == 1
    assert "discrete actions" in capfd.readouterr().err
    # Dict observations, and a dataset that records no env (spaces only).
    from minari.data_collector import EpisodeBuffer

    def buffers(obs):
        return [EpisodeBuffer(id=0, observations=obs, actions=np.zeros((2, 2), np.float32),
                              rewards=[0.0, 0.0], terminations=[False, False], truncations=[False, True])]

    box = gym.spaces.Box(-1, 1, (2,), np.float32)
    minari.create_dataset_from_buffers(
        "test/dict-v0", buffers({"a": np.zeros((3, 2), np.float32)}),
        observation_space=gym.spaces.Dict({"a": box}), action_space=box,
    )
    assert imitate.cli(["import", "minari", "test/dict-v0", "--out", str(tmp_path / "e")]) == 1
    assert "Dict space" in capfd.readouterr().err
    minari.create_dataset_from_buffers(
        "test/noenv-v0", buffers(np.zeros((3, 2), np.float32)), observation_space=box, action_space=box
    )
    assert imitate.cli(["import", "minari", "test/noenv-v0", "--out", str(tmp_path / "f")]) == 1
    assert "records no env" in capfd.readouterr().err
    # No such dataset.
    assert imitate.cli(["import", "minari", "test/nothing-v0", "--out", str(tmp_path / "d")]) == 1
    assert "no Minari dataset there" in capfd.readouterr().err
