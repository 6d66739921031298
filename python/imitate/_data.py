"""Datasets (`dataset/`: safetensors shards and a manifest) and run logs (`log.csv`) as
numpy arrays, read and written by the Rust code that runs use."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import _imitate


class Dataset(dict):
    """The rows of a dataset as numpy arrays: `obs` (rows, obs_dim) float32, `actions`
    (rows, act_dim) float32 (the expert's labels), `episode`, `step` and `round` (rows,)
    uint32, in round order and within a round by (episode, step); `reward` (rows,)
    float32 (the executed action's; NaN where it was not recorded) and `flags` (rows,)
    uint32 (1 terminated, 2 truncated, 4 the expert's action was executed); and the
    observation each ended episode ended in: `final_obs` (finals, obs_dim) float32,
    `final_episode` and `final_round` (finals,) uint32. `env`, `obs_dim`, `act_dim` and
    `path` say what it is."""

    env: str
    obs_dim: int
    act_dim: int
    path: Path

    def __repr__(self) -> str:
        return (
            f"imitate.Dataset({str(self.path)!r}: {len(self['step'])} rows of {self.env}, "
            f"obs {self.obs_dim}, actions {self.act_dim})"
        )


# Row flags (the wire's row_flags).
TERMINATED, TRUNCATED, EXPERT_ACTED = 1, 2, 4


def load_dataset(run: str | os.PathLike) -> Dataset:
    """Reads a dataset: a run directory or its `dataset/` folder. Every shard the
    manifest names is checked against the CRC-32 the manifest recorded (a changed byte
    is refused, not read). Raises DatasetError."""
    folder, env, od, ad, rows, finals = _imitate.dataset_info(os.fspath(run))
    d = Dataset(
        obs=np.empty((rows, od), dtype=np.float32),
        actions=np.empty((rows, ad), dtype=np.float32),
        episode=np.empty(rows, dtype=np.uint32),
        step=np.empty(rows, dtype=np.uint32),
        round=np.empty(rows, dtype=np.uint32),
        reward=np.empty(rows, dtype=np.float32),
        flags=np.empty(rows, dtype=np.uint32),
        final_obs=np.empty((finals, od), dtype=np.float32),
        final_episode=np.empty(finals, dtype=np.uint32),
        final_round=np.empty(finals, dtype=np.uint32),
    )
    _imitate.dataset_fill(
        os.fspath(run),
        (rows, finals),
        *(d[k] for k in ("obs", "actions", "episode", "step", "round", "reward", "flags")),
        (d["final_obs"], d["final_episode"], d["final_round"]),
    )
    d.env, d.obs_dim, d.act_dim, d.path = env, od, ad, Path(folder)
    return d


def save_dataset(
    path,
    env: str,
    obs,
    actions,
    episode,
    step,
    round=None,
    reward=None,
    flags=None,
    final_obs=None,
    final_episode=None,
    final_round=None,
) -> Path:
    """Writes rows as a dataset folder the way runs write theirs (a shard per round, the
    manifest last), so `imitate run CONFIG --dataset PATH` trains on it: demonstrations
    recorded anywhere, as long as they are of an imitate env (or a Gymnasium-hosted one,
    `gymnasium:ID`). `round` defaults to 0 for every row. `reward` and `flags` (per row)
    and `final_obs` with `final_episode` (and `final_round`, default 0) are optional:
    without them rewards are NaN, flags 0 and no final observations are kept. Refuses a
    folder that already holds a dataset, non-finite values and a repeated (round,
    episode, step). Returns the folder."""
    spec = _imitate.env_spec(env)
    od, ad = spec["obs_dim"], spec["act_dim"]
    o = np.ascontiguousarray(obs, dtype=np.float32)
    a = np.ascontiguousarray(actions, dtype=np.float32)
    n = o.shape[0] if o.ndim else 0
    if o.shape != (n, od) or a.shape != (n, ad):
        raise ValueError(
            f"{env} rows are obs (n, {od}) and actions (n, {ad}); got {o.shape} and {a.shape}"
        )

    def column(values, what, count=n):
        c = np.asarray(values)
        if c.shape != (count,) or (c.size and (c.min() < 0 or c.max() >= 2**32)):
            raise ValueError(f"{what} must be {count} integers in 0 .. 2**32 - 1")
        return np.ascontiguousarray(c, dtype=np.uint32)

    e, s = column(episode, "episode"), column(step, "step")
    r = column(np.zeros(n, dtype=np.uint32) if round is None else round, "round")
    steps = None
    if (reward is None) != (flags is None):
        raise ValueError("give reward and flags together, or neither")
    if reward is not None:
        w = np.ascontiguousarray(reward, dtype=np.float32)
        if w.shape != (n,):
            raise ValueError(f"reward must be {n} numbers, one per row; got {w.shape}")
        steps = (w, column(flags, "flags"))
    finals = None
    if (final_obs is None) != (final_episode is None):
        raise ValueError("give final_obs and final_episode together, or neither")
    if final_obs is not None:
        fo = np.ascontiguousarray(final_obs, dtype=np.float32)
        m = fo.shape[0] if fo.ndim == 2 else -1
        if fo.shape != (m, od):
            raise ValueError(f"final_obs must be (finals, {od}); got {fo.shape}")
        fe = column(final_episode, "final_episode", m)
        fr = column(
            np.zeros(m, dtype=np.uint32) if final_round is None else final_round,
            "final_round",
            m,
        )
        finals = (m, fo, fe, fr)
    _imitate.dataset_save(os.fspath(path), env, n, o, a, e, s, r, steps, finals)
    return Path(path)


def read_log(run: str | os.PathLike, pandas: bool = False):
    """A run's `log.csv` (a run directory or the file), read and checked as `imitate`
    reads it: a dict of column name -> float64 array, one value per round, or with
    `pandas=True` a pandas DataFrame (pandas must be installed)."""
    names, columns = _imitate.read_log(os.fspath(run))
    if pandas:
        try:
            import pandas as pd
        except ImportError as e:
            raise ImportError("read_log(..., pandas=True) needs pandas: pip install pandas") from e
        return pd.DataFrame({n: np.asarray(c, dtype=np.float64) for n, c in zip(names, columns)})
    return {n: np.asarray(c, dtype=np.float64) for n, c in zip(names, columns)}
