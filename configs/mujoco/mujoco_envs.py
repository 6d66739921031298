"""Gymnasium's MuJoCo envs as the seed courses ran them, with what imitate's evaluation
reads: `reacher_v5` is `gymnasium.make("Reacher-v5")` whose step info also holds
`distance`, the fingertip's distance to the target after the step (Reacher-v5's own
`reward_dist` is the distance before it: its reward is computed before the simulation
step), so success within 0.02 and 0.1 is judged at the episode's last step as 579 grades
it and as our rapier reacher does.

The configs beside this file name it as `factory = "mujoco_envs:reacher_v5"` (the
launcher imports it from the config's folder)."""

import gymnasium as gym
import numpy as np


class FingertipDistance(gym.Wrapper):
    """Adds `info["distance"]`: |fingertip - target| in the plane, after the step."""

    def _distance(self) -> float:
        u = self.env.unwrapped
        d = u.get_body_com("fingertip")[:2] - u.get_body_com("target")[:2]
        return float(np.linalg.norm(d))

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["distance"] = self._distance()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["distance"] = self._distance()
        return obs, reward, terminated, truncated, info


def reacher_v5():
    return FingertipDistance(gym.make("Reacher-v5"))
