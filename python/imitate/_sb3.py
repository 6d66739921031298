"""Stable-Baselines3 models as a run's expert: `[expert] kind = "sb3"`,
`checkpoint = "model.zip"` (and `vecnormalize = "vecnormalize.pkl"` when the model was
trained on normalised observations).

The labeller calls the function `load` returns once per batch: observations (float32
`[n, obs_dim]`) normalised with the VecNormalize statistics when given, then the model's
deterministic `predict`, which for SAC and TD3 rescales the squashed action into the
action space and for PPO and A2C clips the Gaussian's mean into it. The model is loaded on
the CPU. `stable-baselines3` (and its torch) must be installed in the interpreter; the
algorithm is read from the zip (the policy class it saved).
"""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np

def algorithm_of(checkpoint: str | Path) -> str:
    """The algorithm class that saved `checkpoint` ("PPO", "A2C", "SAC", "TD3" or "DDPG"),
    from its `data` entry: the policy class's module (SAC's and TD3's own; PPO and A2C
    share `common.policies`, told apart by PPO's `clip_range`; DDPG saves TD3's policy
    with `policy_delay = 1` and no target noise)."""
    try:
        with zipfile.ZipFile(checkpoint) as z:
            data = json.loads(z.read("data"))
    except (OSError, zipfile.BadZipFile, KeyError, ValueError) as e:
        raise ValueError(f"not a Stable-Baselines3 model ({type(e).__name__}: {e})") from None
    module = str(data.get("policy_class", {}).get("__module__", ""))
    if module == "stable_baselines3.sac.policies":
        return "SAC"
    if module == "stable_baselines3.td3.policies":
        ddpg = data.get("policy_delay") == 1 and data.get("target_policy_noise") == 0.0
        return "DDPG" if ddpg else "TD3"
    if module == "stable_baselines3.common.policies" and "vf_coef" in data:
        return "PPO" if "clip_range" in data else "A2C"
    raise ValueError(
        f"its policy class comes from `{module or 'nowhere'}`: imitate loads the PPO, A2C, SAC, "
        "TD3 and DDPG models of stable_baselines3 (continuous actions)"
    )


def load(checkpoint: str, vecnormalize: str | None = None):
    """The expert function of a saved model: float32 `[n, obs_dim]` -> `[n, act_dim]`."""
    name = algorithm_of(checkpoint)
    try:
        import stable_baselines3
    except ImportError as e:
        raise ImportError(
            f"a Stable-Baselines3 expert needs the stable-baselines3 package in this interpreter "
            f"(pip install stable-baselines3; it brings torch): {e}"
        ) from None
    model = getattr(stable_baselines3, name).load(checkpoint, device="cpu")
    normalise = None
    if vecnormalize is not None:
        with open(vecnormalize, "rb") as f:
            stats = pickle.load(f)
        if not hasattr(stats, "normalize_obs"):
            raise ValueError(f"{vecnormalize} is a {type(stats).__name__}, not VecNormalize statistics")
        normalise = stats.normalize_obs

    def act(obs: np.ndarray) -> np.ndarray:
        if normalise is not None:
            obs = normalise(obs)
        actions, _ = model.predict(obs, deterministic=True)
        return actions

    act.algorithm = name
    return act
