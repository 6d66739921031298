"""Stable-Baselines3 models as a run's expert (`[expert] kind = "sb3"`): the labels of a
run are the model's own deterministic `predict` on the stored observations, for PPO (with
and without VecNormalize statistics), SAC and TD3; a file that is not a model is refused
before anything starts.

These need stable-baselines3 and torch, which CI's venv does not install (torch is
several GB): they run in the benchmark venv (`bench/python/setup.sh VENV`, then
`python/test.sh VENV`) and are skipped elsewhere, with that reason."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import imitate

sb3 = pytest.importorskip(
    "stable_baselines3",
    reason="stable-baselines3 is not installed: run python/test.sh in the benchmark venv "
    "(bench/python/setup.sh VENV) for the SB3 expert's tests",
)
import gymnasium as gym  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402

CONFIG = """
[run]
name = "{name}"
seed = 3
actors = 2
restarts = 0

[env]
id = "reacher"

[policy]
hidden = [16, 16]

[algorithm]
kind = "dagger"
rounds = 1
expert_episodes = 4
episodes_per_round = 4
beta = "zero"

[expert]
kind = "sb3"
checkpoint = "{checkpoint}"
{extra}

[train]
steps_per_round = 20
batch_size = 32

[eval]
episodes = 2

[actor]
envs_per_actor = 2
batch_rows = 64
"""


def _run(tmp_path: Path, name: str, checkpoint: Path, extra: str = "") -> Path:
    config = tmp_path / f"{name}.toml"
    config.write_text(CONFIG.format(name=name, checkpoint=checkpoint, extra=extra))
    return imitate.run(config, out=tmp_path / "runs")


def _labels_are_predict(run: Path, model, normalise=None) -> None:
    data = imitate.load_dataset(run)
    obs = data["obs"]
    assert len(obs) == 8 * 50  # 4 expert episodes and 4 DAgger rollouts of reacher
    want, _ = model.predict(normalise(obs) if normalise else obs, deterministic=True)
    # Torch's matrix products may round differently for another batch size.
    np.testing.assert_allclose(data["actions"], np.clip(want, -1, 1), rtol=0, atol=1e-5)
    # Round 1's rows are the clone's own rollouts: the labels are not its actions.
    assert (data["round"] == 1).sum() == 200


@pytest.mark.parametrize("algorithm", ["PPO", "SAC", "TD3"])
def test_an_sb3_model_labels_as_its_own_predict(tmp_path, algorithm):
    env = gym.make("imitate/reacher")
    cls = getattr(sb3, algorithm)
    if algorithm == "PPO":
        model = cls("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
        model.learn(256)
    else:
        model = cls("MlpPolicy", env, learning_starts=64, buffer_size=1000, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [32, 32]})
        model.learn(128)
    model.save(tmp_path / "model.zip")
    run = _run(tmp_path, algorithm.lower(), tmp_path / "model.zip")
    _labels_are_predict(run, model)


def test_vecnormalize_statistics_normalise_the_observations_first(tmp_path):
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("imitate/reacher")]), norm_reward=False)
    model = sb3.PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    model.save(tmp_path / "model.zip")
    venv.save(tmp_path / "vecnormalize.pkl")
    stats = VecNormalize.load(tmp_path / "vecnormalize.pkl", DummyVecEnv([lambda: gym.make("imitate/reacher")]))
    assert np.abs(stats.obs_rms.mean).max() > 1e-3  # the statistics are not the identity
    run = _run(tmp_path, "normalised", tmp_path / "model.zip",
               f'vecnormalize = "{tmp_path / "vecnormalize.pkl"}"')
    _labels_are_predict(run, model, stats.normalize_obs)
    # Without them the same model labels otherwise.
    plain = _run(tmp_path, "plain", tmp_path / "model.zip")
    assert not np.allclose(imitate.load_dataset(plain)["actions"][:50], imitate.load_dataset(run)["actions"][:50])


def test_a_file_that_is_not_a_model_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(imitate.RunError, match=r"model.zip.*not a Stable-Baselines3 model"):
        _run(tmp_path, "bad", bad)
    assert not (tmp_path / "runs" / "bad").exists()
