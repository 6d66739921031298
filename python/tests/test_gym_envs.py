"""Gymnasium envs in a run's actors (`[env] gymnasium = ...` or `factory = ...`): a DAgger
run of role processes on a factory's env and on MuJoCo's HalfCheetah-v5, the same dataset
with 1 and 2 actors; spaces imitate cannot carry refused before anything starts; an env
that raises stops the run with a message naming it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import imitate
from _helpers import same_data

REPO = Path(__file__).resolve().parents[2]

# Written beside the configs: a deterministic 1-D point env (a factory's), its PD expert,
# and envs that fail.
MODULE = '''
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit


class Point(gym.Env):
    """x' = x + 0.1 a; the goal is the origin; success within 0.05 at the end."""

    def __init__(self, fail_at=None):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.fail_at = fail_at

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-2.0, 2.0))
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return np.array([self.x, self.t / 50.0], dtype=np.float32)

    def step(self, action):
        self.t += 1
        if self.fail_at is not None and self.t == self.fail_at:
            raise RuntimeError("the point left the plane")
        self.x += 0.1 * float(action[0])
        done = abs(self.x) < 0.05
        return self._obs(), -abs(self.x), done, False, {"is_success": done, "distance": abs(self.x)}


def point():
    return TimeLimit(Point(), max_episode_steps=50)


def failing_point():
    return TimeLimit(Point(fail_at=7), max_episode_steps=50)


class NanStart(Point):
    def reset(self, seed=None, options=None):
        _, info = super().reset(seed=seed)
        return np.array([np.nan, 0.0], dtype=np.float32), info


def nan_start():
    return TimeLimit(NanStart(), max_episode_steps=50)


def dict_space():
    env = point()
    env.unwrapped.observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (1,))})
    return env


def pd(obs):
    return np.clip(-5.0 * obs[:, :1], -1.0, 1.0)


def cheetah_expert(obs):
    # Deterministic and state dependent: enough to check the plumbing, not to run well.
    return np.tanh(obs[:, 2:8] * 0.5)
'''

TEMPLATE = """
[run]
name = "{name}"
seed = 3
actors = {actors}
restarts = 0

[env]
{env}

[expert]
kind = "python"
callable = "{expert}"

[policy]
kind = "gaussian"
hidden = [32, 32]

[algorithm]
kind = "dagger"
rounds = 2
expert_episodes = {episodes}
episodes_per_round = {episodes}
beta = "zero"

[train]
steps_per_round = 50
batch_size = 64

[eval]
episodes = 4

[actor]
envs_per_actor = 2
batch_rows = 64
"""


def _config(tmp_path: Path, name: str, env: str, expert: str, actors: int = 1, episodes: int = 6) -> Path:
    (tmp_path / "point_envs.py").write_text(MODULE)
    path = tmp_path / f"{name}.toml"
    path.write_text(TEMPLATE.format(name=name, env=env, expert=expert, actors=actors, episodes=episodes))
    return path


def test_a_factory_env_trains_and_its_data_do_not_depend_on_the_actor_count(tmp_path):
    out = tmp_path / "runs"
    env = 'factory = "point_envs:point"'
    one = imitate.run(_config(tmp_path, "point-1", env, "point_envs:pd", actors=1), out=out)
    two = imitate.run(_config(tmp_path, "point-2", env, "point_envs:pd", actors=2), out=out)
    same_data(one, two)
    log = imitate.read_log(one)
    assert list(log["round"]) == [0, 1, 2]
    assert log["rows_stored"][-1] == len(imitate.load_dataset(one)["obs"])
    assert (one / "config.toml").read_text().count('id = "factory:point_envs:point"') == 1
    # Success comes from info["is_success"], which this env gives: a rate, not NaN.
    assert np.isfinite(log["success_rate"]).all() and log["success_rate"][0] > 0


def test_halfcheetah_from_mujoco_same_data_with_one_and_two_actors(tmp_path):
    pytest.importorskip("mujoco")
    out = tmp_path / "runs"
    env = 'gymnasium = "HalfCheetah-v5"\nkwargs = { reset_noise_scale = 0.1 }'
    a = imitate.run(_config(tmp_path, "cheetah-1", env, "point_envs:cheetah_expert", 1, episodes=2), out=out)
    b = imitate.run(_config(tmp_path, "cheetah-2", env, "point_envs:cheetah_expert", 2, episodes=2), out=out)
    same_data(a, b)
    data = imitate.load_dataset(a)
    assert data["obs"].shape[1] == 17 and data["actions"].shape[1] == 6
    # 2 expert episodes + 2 per round for 2 rounds, 1000 steps each.
    assert len(data["obs"]) == 6 * 1000
    # HalfCheetah's info has no is_success: returns only, no success figure (NaN, not 0).
    log = imitate.read_log(a)
    assert np.isnan(log["success_rate"]).all() and np.isfinite(log["test_return_mean"]).all()


def test_a_distance_in_the_info_judges_success_as_our_goal_envs_do(tmp_path):
    env = ('factory = "point_envs:point"\ndistance_key = "distance"\nsuccess_radius = 0.05\n'
           'loose_success_radius = 0.5')
    run = imitate.run(_config(tmp_path, "judged", env, "point_envs:pd"), out=tmp_path / "runs")
    log = imitate.read_log(run)
    # Final distances are the env's; the loose radius passes at least what the tight one does.
    assert np.isfinite(log["final_distance_mean"]).all()
    assert (log["success_rate_loose"] >= log["success_rate"]).all()
    # A radius past any distance of the plane: every episode succeeds.
    wide = env.replace("success_radius = 0.05", "success_radius = 25.0").replace("0.5", "30.0")
    wide_run = imitate.run(_config(tmp_path, "wide", wide, "point_envs:pd"), out=tmp_path / "runs")
    assert (imitate.read_log(wide_run)["success_rate"] == 1.0).all()
    # `eval` of its checkpoint finds the factory through the run's config.toml; a copy
    # without its run cannot, and a GIF of a Python env is refused.
    imitate_cmd = [sys.executable, "-m", "imitate", "eval"]
    done = subprocess.run(imitate_cmd + [str(run / "policy.safetensors"), "--episodes", "3"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "episodes               3" in done.stdout and "final distance to goal" in done.stdout
    alone = tmp_path / "alone.safetensors"
    alone.write_bytes((run / "policy.safetensors").read_bytes())
    done = subprocess.run(imitate_cmd + [str(alone)], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "no config.toml of its run" in done.stderr, done.stderr
    done = subprocess.run(imitate_cmd + [str(run / "policy.safetensors"), "--gif", str(tmp_path / "x.gif")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "is a Python env" in done.stderr, done.stderr
    wrong = env.replace('distance_key = "distance"', 'distance_key = "nope"')
    with pytest.raises(imitate.RunError, match=r"its info has no number under `nope` \(env.distance_key\)"):
        imitate.run(_config(tmp_path, "wrong-key", wrong, "point_envs:pd"), out=tmp_path / "runs")


@pytest.mark.parametrize(
    "env, message",
    [
        ('gymnasium = "CartPole-v1"', r"action_space is Discrete\(2\).*1-D Box spaces"),
        ('factory = "point_envs:dict_space"', r"observation_space is Dict"),
        ('gymnasium = "NoSuchEnv-v0"', r"gymnasium:NoSuchEnv-v0: cannot make it: .*NoSuchEnv"),
        ('factory = "point_envs:no_such_factory"', r"has no attribute 'no_such_factory'"),
    ],
)
def test_spaces_and_envs_imitate_cannot_use_are_refused_before_anything_starts(tmp_path, env, message):
    config = _config(tmp_path, "refused", env, "point_envs:pd")
    with pytest.raises(imitate.RunError, match=message):
        imitate.run(config, out=tmp_path / "runs")
    assert not (tmp_path / "runs" / "refused").exists()


def test_an_env_that_raises_stops_the_run_naming_it_and_the_episode(tmp_path):
    config = _config(tmp_path, "failing", 'factory = "point_envs:failing_point"', "point_envs:pd")
    with pytest.raises(
        imitate.RunError,
        match=r"factory:point_envs:failing_point: step 6: raised RuntimeError: the point left the plane",
    ):
        imitate.run(config, out=tmp_path / "runs")


def test_an_env_whose_first_observation_is_not_finite_stops_the_run_naming_it(tmp_path):
    config = _config(tmp_path, "nan-start", 'factory = "point_envs:nan_start"', "point_envs:pd")
    with pytest.raises(imitate.RunError, match=r"factory:point_envs:nan_start: its reset returned an observation that is not finite"):
        imitate.run(config, out=tmp_path / "runs")


def test_the_binary_hands_a_python_run_to_the_package(tmp_path):
    binary = REPO / "target" / "debug" / "imitate"
    if not binary.exists():
        pytest.skip("no target/debug/imitate: `cargo test --workspace` builds it")
    config = _config(tmp_path, "from-binary", 'factory = "point_envs:point"', "point_envs:pd")
    done = subprocess.run(
        [str(binary), "run", str(config), "--out", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=300,
        env={**os.environ, "IMITATE_PYTHON": sys.executable},
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"handing this command to {sys.executable} -m imitate" in done.stdout
    assert list(imitate.read_log(tmp_path / "runs" / "from-binary")["round"]) == [0, 1, 2]
    # --python names the interpreter instead (over IMITATE_PYTHON).
    done = subprocess.run(
        [str(binary), "run", str(config), "--name", "flag", "--out", str(tmp_path / "runs"),
         "--python", sys.executable],
        capture_output=True, text=True, timeout=300,
        env={**os.environ, "IMITATE_PYTHON": "/nonexistent/python3"},
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert list(imitate.read_log(tmp_path / "runs" / "flag")["round"]) == [0, 1, 2]
    # `envs --gymnasium` is handed over the same way.
    done = subprocess.run(
        [str(binary), "envs", "--gymnasium", "CartPole-v1", "--python", sys.executable],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "CartPole-v1\n  not usable  its action_space is Discrete(2)" in done.stdout
    # And `prepare`, and a command on a prepared run's directory (`clean`).
    py_env = {**os.environ, "IMITATE_PYTHON": sys.executable}
    done = subprocess.run(
        [str(binary), "prepare", str(config), "--name", "prepared", "--out", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=120, env=py_env,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / "runs" / "prepared" / "config.toml").exists()
    done = subprocess.run([str(binary), "clean", "--run", str(tmp_path / "runs" / "prepared")],
                          capture_output=True, text=True, timeout=120, env=py_env)
    assert done.returncode == 0 and "removed" in done.stdout, done.stdout + done.stderr
    # So is `eval` of a Python env's checkpoint.
    done = subprocess.run(
        [str(binary), "eval", str(tmp_path / "runs" / "flag" / "policy.safetensors"), "--episodes", "2"],
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "IMITATE_PYTHON": sys.executable},
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "needs Python: handing this command to" in done.stdout
    assert "episodes               2" in done.stdout


def test_envs_gymnasium_lists_what_the_interpreter_can_make():
    pytest.importorskip("mujoco")
    done = subprocess.run(
        [sys.executable, "-m", "imitate", "envs", "--gymnasium", "v5"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    text = done.stdout
    assert "HalfCheetah-v5\n  observation 17, action 6 in [-1, 1], 1000 steps per episode" in text
    assert "Reacher-v5\n  observation 10, action 2 in [-1, 1], 50 steps per episode" in text
    assert "returns only" in text and "CartPole" not in text
    assert text.rstrip().endswith('usable as [env] gymnasium = "ID"')
    done = subprocess.run(
        [sys.executable, "-m", "imitate", "envs", "--gymnasium", "NoSuchThing"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode != 0 and "contains `NoSuchThing`" in done.stderr


PPO = """
[run]
name = "{name}"
seed = 1
actors = {actors}
restarts = 0

[env]
factory = "point_envs:point"

[policy]
kind = "gaussian"
hidden = [16, 16]
init_log_std = 0.0

[algorithm]
kind = "ppo"
rounds = 4
episodes_per_round = 8

[ppo]
epochs = 2
minibatches = 4

[train]
lr = 3e-3

[eval]
episodes = 4

[actor]
envs_per_actor = 2
"""


def test_ppo_on_a_factory_env_and_its_data_do_not_depend_on_the_actor_count(tmp_path):
    (tmp_path / "point_envs.py").write_text(MODULE)
    runs = []
    for actors in (1, 2):
        path = tmp_path / f"ppo-{actors}.toml"
        path.write_text(PPO.format(name=f"ppo-{actors}", actors=actors))
        runs.append(imitate.run(path, out=tmp_path / "runs"))
    logs = [imitate.read_log(r) for r in runs]
    assert list(logs[0]["round"]) == [0, 1, 2, 3, 4]
    # On-policy: the updates and their evaluations are the same whatever the actor count.
    np.testing.assert_array_equal(logs[0]["test_return_mean"], logs[1]["test_return_mean"])
    assert (runs[0] / "policy.safetensors").read_bytes() == (runs[1] / "policy.safetensors").read_bytes()
