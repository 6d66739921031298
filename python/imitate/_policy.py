"""Policy checkpoints (`policy.safetensors`, `assets/experts/*.safetensors`) for inference, with
the Rust code actors and `imitate eval` act with."""

from __future__ import annotations

import os

import numpy as np

from . import _imitate


class Policy:
    """A loaded checkpoint. `act(obs)` takes one observation (obs_dim,) or a batch
    (n, obs_dim) and returns env actions of the same shape with act_dim columns."""

    def __init__(self, native: _imitate.Policy, path: str):
        self._p = native
        self.path = path

    @property
    def env_id(self) -> str:
        return self._p.env_id

    @property
    def obs_dim(self) -> int:
        return self._p.obs_dim

    @property
    def act_dim(self) -> int:
        return self._p.act_dim

    @property
    def kind(self) -> str:
        """gaussian, deterministic, autoregressive or diffusion."""
        return self._p.kind

    @property
    def weights_version(self) -> int:
        return self._p.weights_version

    def describe(self) -> str:
        return self._p.describe()

    def seed(self, seed: int) -> None:
        """Reseeds the RNG that sampled actions (and diffusion plans) draw from."""
        self._p.seed(int(seed))

    def act(self, obs, sample: bool = False) -> np.ndarray:
        """Env actions for `obs`: deterministic by default (the Gaussian's mean, each
        discretised dimension's most likely bin, as `imitate eval` acts), or sampled from
        the policy's distribution. A diffusion policy always samples (from this policy's
        RNG; see `seed`)."""
        o = np.ascontiguousarray(obs, dtype=np.float32)
        single = o.ndim == 1
        if o.shape[-1] != self.obs_dim or o.ndim > 2:
            raise ValueError(
                f"obs has shape {o.shape}; this {self.env_id} policy takes ({self.obs_dim},) "
                f"or (n, {self.obs_dim})"
            )
        o = o.reshape(-1, self.obs_dim)
        out = np.empty((o.shape[0], self.act_dim), dtype=np.float32)
        self._p.act(o, out, o.shape[0], bool(sample))
        return out[0] if single else out

    __call__ = act

    def __repr__(self) -> str:
        return f"imitate.Policy({self.path!r}: {self.describe()})"


def load_policy(path: str | os.PathLike, env: str | None = None) -> Policy:
    """Loads a checkpoint (its CRC-32s checked). With `env`, a checkpoint recorded on
    another env is refused naming both. Raises CheckpointError."""
    p = os.fspath(path)
    return Policy(_imitate.Policy(p, env), p)
