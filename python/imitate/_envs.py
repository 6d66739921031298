"""imitate's envs as Gymnasium environments (`imitate/<id>`) and vector environments.

Seeds: `reset(seed=s)` starts the Rust env's episode `s` exactly (`Env::reset(s)` in
Rust, so the same seed gives the same trajectory as a Rust rollout), and each reset after
it without a seed starts episode `episode_seed(s, k)` for k = 1, 2, ... A first reset
without any seed draws `s` from the env's `np_random`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _imitate

NAMESPACE = "imitate"
SEED_LIMIT = 2**63


def env_ids() -> list[str]:
    """Every env id, as `imitate envs` lists them."""
    return list(_imitate.env_ids())


def env_spec(env_id: str) -> dict[str, Any]:
    """The spec of an env: dims, action bounds, step time, step limit, success rule, and
    what the env is modelled on. Raises ValueError listing the known ids."""
    return dict(_imitate.env_spec(env_id))


def _spaces(spec: dict[str, Any]) -> tuple[spaces.Box, spaces.Box]:
    obs = spaces.Box(-np.inf, np.inf, shape=(spec["obs_dim"],), dtype=np.float32)
    act = spaces.Box(
        np.asarray(spec["action_low"], dtype=np.float32),
        np.asarray(spec["action_high"], dtype=np.float32),
        dtype=np.float32,
    )
    return obs, act


def _seed_of(seed: Any) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, not {type(seed).__name__}")
    if not 0 <= int(seed) < 2**64:
        raise ValueError(f"seed {seed} is outside 0 .. 2**64 - 1")
    return int(seed)


class ImitateEnv(gym.Env):
    """One imitate env through Gymnasium's API, stepped by the Rust env.

    `info` after every step: `distance` (to the goal; not for the legged robots),
    `success` (the distance is within the success radius now; the legged robots: the
    episode reached its step limit standing), `is_success` (the same, under the name
    Stable-Baselines3 reads), `clipped` (action
    components outside the bounds, clipped), `blocked` (the env's own meaning, see
    `imitate envs`). The step limit is the env's own (it reports `truncated`); the
    registration names it too, so `gym.make`'s TimeLimit agrees with it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, env_id: str = "reacher", render_mode: str | None = None, width: int = 400):
        self._env = _imitate.Env(env_id)
        spec = self._env.spec
        self.env_id = env_id
        self.imitate_spec = spec
        self.observation_space, self.action_space = _spaces(spec)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported: {self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        if render_mode == "rgb_array":
            self._env.keep_trail()
        self.metadata = {**self.metadata, "render_fps": max(1, round(1.0 / spec["step_dt"]))}
        self._width = width
        self._obs = np.zeros(spec["obs_dim"], dtype=np.float32)
        self._base: int | None = None
        self._next = 1
        self._uses_distance = spec["uses_distance"]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._base, self._next = _seed_of(seed), 1
            episode = self._base
        elif self._base is None:
            self._base, self._next = int(self.np_random.integers(SEED_LIMIT)), 1
            episode = self._base
        else:
            episode = _imitate.episode_seed(self._base, self._next)
            self._next += 1
        self._env.reset(episode, self._obs)
        return self._obs.copy(), {"seed": episode}

    def step(self, action):
        a = np.ascontiguousarray(action, dtype=np.float32)
        reward, terminated, truncated, distance, success, clipped, blocked = self._env.step(
            a.reshape(-1), self._obs
        )
        info = {"success": success, "is_success": success, "clipped": clipped, "blocked": blocked}
        if self._uses_distance:
            info["distance"] = distance
        return self._obs.copy(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        h, w, rgb = self._env.render(self._width)
        return np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3).copy()


class ImitateVectorEnv(VectorEnv):
    """`num_envs` envs of one id stepped together by Rust in one call (no Python loop),
    with Gymnasium's next-step autoreset (`metadata["autoreset_mode"]`): the step after a
    sub-env's episode ended resets it, ignores its action and reports reward 0.

    `reset(seed=s)` seeds sub-env i with `s + i` (as `SyncVectorEnv` does), so sub-env i
    runs exactly what `gym.make("imitate/<id>")` does after `reset(seed=s + i)`, autoresets
    and later `reset()`s without a seed included (each goes on with its chain,
    `episode_seed(s + i, k)`); a first unseeded reset draws the seeds from `np_random`.
    `infos` hold `distance` and `success` (with Gymnasium's
    `_distance` / `_success` masks: false for a sub-env reset in that step).

    `threads` > 1 steps contiguous groups of sub-envs on that many threads (a pool of its
    own; the GIL is released meanwhile); the numbers do not depend on it.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        env_id: str = "reacher",
        num_envs: int = 1,
        seed: int | None = None,
        copy: bool = True,
        max_episode_steps: int | None = None,
        threads: int = 1,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, not {num_envs}")
        self._envs = _imitate.VecEnv(env_id, int(num_envs), int(threads))
        spec = self._envs.spec
        if max_episode_steps is not None and int(max_episode_steps) != spec["max_episode_steps"]:
            raise ValueError(
                f"{env_id} episodes are {spec['max_episode_steps']} steps (the env's own "
                f"limit); max_episode_steps={max_episode_steps} cannot change it"
            )
        self.env_id = env_id
        self.imitate_spec = spec
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = _spaces(spec)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self.copy = copy
        self._first_seed = seed
        k, od, ad = self.num_envs, spec["obs_dim"], spec["act_dim"]
        self._act_dim = ad
        self._obs = np.zeros((k, od), dtype=np.float32)
        self._rewards = np.zeros(k, dtype=np.float64)
        self._terminated = np.zeros(k, dtype=np.bool_)
        self._truncated = np.zeros(k, dtype=np.bool_)
        self._success = np.zeros(k, dtype=np.bool_)
        self._distance = np.zeros(k, dtype=np.float32)
        # The Rust side writes bools as bytes through these views of the same memory.
        self._terminated_u8 = self._terminated.view(np.uint8)
        self._truncated_u8 = self._truncated.view(np.uint8)
        self._success_u8 = self._success.view(np.uint8)
        self._was_done = np.zeros(k, dtype=np.bool_)
        self._seeded = False

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        self._first_seed = None
        if isinstance(seed, (list, tuple, np.ndarray)):
            if len(seed) != self.num_envs:
                raise ValueError(f"{len(seed)} seeds for {self.num_envs} envs")
            seeds = [_seed_of(s) for s in seed]
        elif seed is not None:
            super().reset(seed=_seed_of(seed))
            base = _seed_of(seed)
            seeds = [(base + i) % 2**64 for i in range(self.num_envs)]
        elif self._seeded:
            # Each sub-env goes on with its own chain, as the single env does.
            seeds = None
        else:
            seeds = [int(s) for s in self.np_random.integers(SEED_LIMIT, size=self.num_envs)]
        used = self._envs.reset(seeds, self._obs)
        self._seeded = True
        self._was_done[:] = False
        obs = self._obs.copy() if self.copy else self._obs
        return obs, {"seed": np.asarray(used, dtype=np.uint64)}

    def step(self, actions):
        a = np.ascontiguousarray(actions, dtype=np.float32)
        if a.shape != (self.num_envs, self._act_dim):
            a = a.reshape(self.num_envs, self._act_dim)
        self._envs.step(
            a,
            self._obs,
            self._rewards,
            self._terminated_u8,
            self._truncated_u8,
            self._distance,
            self._success_u8,
        )
        stepped = ~self._was_done
        np.logical_or(self._terminated, self._truncated, out=self._was_done)
        infos = {
            "distance": self._distance.copy(),
            "_distance": stepped,
            "success": self._success.copy(),
            "_success": stepped.copy(),
        }
        if self.copy:
            return (
                self._obs.copy(),
                self._rewards.copy(),
                self._terminated.copy(),
                self._truncated.copy(),
                infos,
            )
        return self._obs, self._rewards, self._terminated, self._truncated, infos


def make(env_id: str, **kwargs) -> gym.Env:
    """`gymnasium.make("imitate/<env_id>", **kwargs)`; an unknown id raises ValueError
    listing the known ones."""
    _imitate.env_spec(env_id)
    return gym.make(f"{NAMESPACE}/{env_id}", **kwargs)


def make_vec(
    env_id: str, num_envs: int = 1, seed: int | None = None, copy: bool = True, threads: int = 1
) -> ImitateVectorEnv:
    """`num_envs` envs of `env_id` as one Gymnasium VectorEnv stepped in Rust; `seed` is
    the seed of the first `reset()` (sub-env i: seed + i); `threads` steps them on that
    many threads (the same numbers)."""
    return ImitateVectorEnv(env_id, num_envs=num_envs, seed=seed, copy=copy, threads=threads)


def register_envs() -> None:
    """Registers every env with Gymnasium as `imitate/<id>` (done on `import imitate`),
    with a vector entry point: `gym.make_vec("imitate/<id>", num_envs,
    vectorization_mode="vector_entry_point")` gives an ImitateVectorEnv."""
    for env_id in _imitate.env_ids():
        name = f"{NAMESPACE}/{env_id}"
        if name in gym.registry:
            continue
        gym.register(
            id=name,
            entry_point="imitate._envs:ImitateEnv",
            vector_entry_point="imitate._envs:ImitateVectorEnv",
            kwargs={"env_id": env_id},
            max_episode_steps=int(_imitate.env_spec(env_id)["max_episode_steps"]),
            disable_env_checker=False,
        )
