"""`imitate export lerobot`: a run's dataset as a state-only LeRobot dataset.

LeRobot keeps a dataset as frames (parquet files of `observation.state`, `action`, ...,
with `episode_index`, `frame_index`, `timestamp` and a task) and its meta files
(`meta/info.json`, the episodes' and tasks' tables, the statistics). The dataset is
written through LeRobot's own `LeRobotDataset.create` / `add_frame` / `save_episode` /
`finalize` (from `lerobot`, or the standalone `lerobot-dataset` package), so its format is
the version that package writes (v3.0 for 0.4.x) and its reader opens what was written.
"""

from __future__ import annotations

import shutil
import sys
import warnings
from pathlib import Path

import numpy as np

from . import _imitate
from ._data import EXPERT_ACTED, TERMINATED, TRUNCATED, load_dataset

DatasetError = _imitate.DatasetError


def _lerobot_dataset():
    """LeRobot's dataset class: `lerobot`'s, else the standalone `lerobot-dataset`'s."""
    errors = []
    for module in ("lerobot.datasets.lerobot_dataset", "ledataset.datasets.lerobot_dataset"):
        try:
            m = __import__(module, fromlist=["LeRobotDataset"])
            return m.LeRobotDataset, m.CODEBASE_VERSION
        except ImportError as e:
            errors.append(f"{module}: {e}")
    raise DatasetError(
        f"LeRobot datasets are written by LeRobot's own writer, which this interpreter "
        f"({sys.executable}) cannot import ({'; '.join(errors)}): pip install lerobot (or the "
        "standalone lerobot-dataset, with torch and torchvision)"
    )


def export_lerobot(run: str, out: str, repo_id: str | None = None) -> None:
    """`imitate export lerobot RUN --out DIR [--repo-id ID]`."""
    LeRobotDataset, version = _lerobot_dataset()
    import datasets

    # Two progress bars an episode from datasets' Map; this prints its own every 100.
    datasets.disable_progress_bars()
    d = load_dataset(run)
    rows = len(d["step"])
    if not rows:
        raise DatasetError(f"{d.path}: the dataset holds no rows")
    if Path(out).exists():
        raise DatasetError(f"{out} exists: LeRobot writes a new folder; choose another")
    spec = _imitate.env_spec(d.env)
    fps = max(1, round(1.0 / spec["step_dt"])) if spec.get("step_dt") else 1
    od, ad = d.obs_dim, d.act_dim
    features = {
        "observation.state": {"dtype": "float32", "shape": (od,), "names": [f"obs_{i}" for i in range(od)]},
        "action": {"dtype": "float32", "shape": (ad,), "names": [f"act_{i}" for i in range(ad)]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.truncated": {"dtype": "bool", "shape": (1,), "names": None},
        "expert_acted": {"dtype": "bool", "shape": (1,), "names": None},
        "round": {"dtype": "int64", "shape": (1,), "names": None},
    }
    repo_id = repo_id or f"imitate/{Path(d.path).parent.name or 'dataset'}"
    ds = None
    try:
        try:
            ds = LeRobotDataset.create(repo_id, fps, features, root=out, robot_type=d.env, use_videos=False)
        except Exception as e:  # noqa: BLE001 (LeRobot's own refusals)
            raise DatasetError(
                f"{out}: LeRobot refused to create the dataset ({type(e).__name__}: {e})"
            ) from None
        task = f"{d.env} (imitate; actions are the expert's labels)"
        key = d["round"].astype(np.uint64) << np.uint64(32) | d["episode"].astype(np.uint64)
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        ends = np.r_[starts[1:], rows]
        for n, (s, e) in enumerate(zip(starts, ends)):
            # A whole episode at once (`save_episode(episode_data=...)`), its scalar features
            # as one number per frame, as LeRobot's own timestamps are: `add_frame` takes them
            # as arrays of shape (1,), which datasets 4.1 cannot convert under numpy 2.4.
            t = int(e - s)
            fl = d["flags"][s:e].astype(np.int64)
            ep = ds.create_episode_buffer()
            ep.update(
                {
                    "size": t,
                    "task": [task] * t,
                    "frame_index": list(range(t)),
                    "timestamp": [i / fps for i in range(t)],
                    "observation.state": list(d["obs"][s:e]),
                    "action": list(d["actions"][s:e]),
                    "next.reward": [float(r) for r in d["reward"][s:e]],  # NaN: not recorded
                    "next.done": [bool(f & (TERMINATED | TRUNCATED)) for f in fl],
                    "next.truncated": [bool(f & TRUNCATED) for f in fl],
                    "expert_acted": [bool(f & EXPERT_ACTED) for f in fl],
                    "round": [int(r) for r in d["round"][s:e]],
                }
            )
            with warnings.catch_warnings():
                # (its statistics histogram the bool features as uint8, and say so each time)
                warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
                ds.save_episode(episode_data=ep)
            if (n + 1) % 100 == 0:
                print(f"wrote {n + 1} of {len(starts)} episodes", flush=True)
        ds.finalize()
    except BaseException:
        # (a failure or Ctrl-C mid-way: no half-written dataset left to refuse the next try;
        # its parquet writers closed first, or their finalisers would write again)
        if ds is not None:
            try:
                ds.finalize()
            except Exception:  # noqa: BLE001 (the folder goes anyway)
                pass
        shutil.rmtree(out, ignore_errors=True)
        raise
    print(
        f"exported {len(starts)} episodes ({rows} frames) of {d.env} as LeRobot dataset "
        f"{repo_id} (format {version}, {fps} fps) in {out}",
        flush=True,
    )
