"""Minari datasets in and out: `imitate import minari` and `imitate export minari`.

Minari (Gymnasium's offline-data format) keeps an episode as its observations (one more
than its steps: the last is the one the last step led to), actions, rewards,
terminations, truncations and infos. An imitate dataset keeps rows (a step each: the
observation acted in, the expert's label, the executed action's reward and flags) and
each ended episode's final observation, so the two map onto each other episode for
episode. Both directions read and write through `minari` itself (and `h5py`, its
storage): what `minari.load_dataset` opens is what was written.
"""

from __future__ import annotations

import os
import shutil
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np

from . import _imitate
from ._data import EXPERT_ACTED, TERMINATED, TRUNCATED, load_dataset, save_dataset

DatasetError = _imitate.DatasetError


def _minari():
    try:
        import minari
        import minari.dataset.minari_storage  # noqa: F401  (its storage backends)
    except ImportError as e:
        raise DatasetError(
            f"Minari datasets need the `minari` package with its HDF5 storage in this "
            f"interpreter ({sys.executable}): pip install 'minari[hdf5]' ({e})"
        ) from None
    return minari


def _say(text: str) -> None:
    print(text, flush=True)


def _data_folder(source: str, root: str | None) -> Path:
    """The `data/` folder of a Minari dataset given as its folder (or that folder's
    data/) or as its id in the local root."""
    p = Path(source)
    for d in (p / "data", p):
        if (d / "metadata.json").is_file():
            return d.resolve()
    if root is None:
        root = os.environ.get("MINARI_DATASETS_PATH") or os.path.join(
            os.path.expanduser("~"), ".minari", "datasets"
        )
    d = Path(root) / source / "data"
    if (d / "metadata.json").is_file():
        return d.resolve()
    raise DatasetError(
        f"{source}: no Minari dataset there (no data/metadata.json in that folder, nor in "
        f"{d.parent} of the local Minari root {root})"
    )


def _env_of(env_spec, where: str) -> str:
    """The imitate env id of a Minari dataset's env spec: `imitate/<id>` is ours, any
    other id the Gymnasium-hosted env `gymnasium:<id>`; refused if imitate cannot make
    it (the rows are trained on and evaluated in that env)."""
    if env_spec is None:
        raise DatasetError(
            f"{where}: the dataset records no env (its env_spec is empty): imitate trains "
            "and evaluates in an env, and cannot tell which"
        )
    gym_id = env_spec.id
    env = gym_id[len("imitate/") :] if gym_id.startswith("imitate/") else f"gymnasium:{gym_id}"
    try:
        _imitate.env_spec(env)
    except Exception as e:  # noqa: BLE001 (an env that cannot be made, for any reason)
        raise DatasetError(
            f"{where}: its env {gym_id} cannot be made here ({e}): imitate cannot train "
            "or evaluate on its rows"
        ) from None
    if env_spec.kwargs and not gym_id.startswith("imitate/"):
        extra = {k: v for k, v in env_spec.kwargs.items() if k != "render_mode"}
        if extra:
            _say(
                f"note: {gym_id} was recorded with make() arguments {extra}; a run on this "
                f"dataset needs the same ([env] gymnasium = \"{gym_id}\" and kwargs)"
            )
    return env


def _check_spaces(ds, where: str) -> None:
    """Refuses what imitate's rows cannot hold: dict, tuple or image observations and
    discrete actions."""
    import gymnasium as gym

    obs_space, act_space = ds.observation_space, ds.action_space
    if isinstance(obs_space, (gym.spaces.Dict, gym.spaces.Tuple)):
        raise DatasetError(
            f"{where}: its observations are a {type(obs_space).__name__} space; imitate's "
            "rows are flat vectors (flatten them, e.g. gymnasium.wrappers.FlattenObservation, "
            "and record again)"
        )
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        what = "image" if isinstance(obs_space, gym.spaces.Box) else type(obs_space).__name__
        raise DatasetError(
            f"{where}: its observations are {what} observations ({obs_space}); imitate's "
            "rows are flat vectors of numbers"
        )
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise DatasetError(
            f"{where}: its actions are {act_space}, not continuous vectors (discrete actions "
            "are not supported: imitate's policies act in a Box)"
        )


def _check_dims(ds, where: str, od: int, ad: int, env: str) -> None:
    obs_space, act_space = ds.observation_space, ds.action_space
    if obs_space.shape[0] != od or act_space.shape[0] != ad:
        raise DatasetError(
            f"{where}: its observations have {obs_space.shape[0]} numbers and its actions "
            f"{act_space.shape[0]}; the env {env} has {od} and {ad}"
        )


def import_minari(source: str, out: str, root: str | None = None) -> None:
    """`imitate import minari SOURCE --out DIR [--root ROOT]`."""
    minari = _minari()
    data = _data_folder(source, root)
    where = str(data.parent)
    try:
        ds = minari.MinariDataset(data)
    except Exception as e:  # noqa: BLE001 (minari and h5py raise many kinds)
        raise DatasetError(f"{where}: not a readable Minari dataset ({type(e).__name__}: {e})") from None
    _check_spaces(ds, where)
    env = _env_of(ds.env_spec, where)
    spec = _imitate.env_spec(env)
    od, ad = spec["obs_dim"], spec["act_dim"]
    _check_dims(ds, where, od, ad, env)
    obs, actions, episode, step, reward, flags = [], [], [], [], [], []
    final_obs, final_episode = [], []
    total = len(ds)
    try:
        for i, ep in enumerate(ds.iterate_episodes()):
            o = np.asarray(ep.observations, dtype=np.float32)
            a = np.asarray(ep.actions, dtype=np.float32)
            t = len(a)
            if o.shape != (t + 1, od) or a.shape != (t, ad):
                raise DatasetError(
                    f"{where}: episode {ep.id} has observations {o.shape} and actions "
                    f"{a.shape}; a Minari episode of {t} steps has {t + 1} observations"
                )
            term = np.asarray(ep.terminations, dtype=bool).reshape(-1)
            trunc = np.asarray(ep.truncations, dtype=bool).reshape(-1)
            rew = np.asarray(ep.rewards, dtype=np.float32).reshape(-1)
            if not (len(term) == len(trunc) == len(rew) == t):
                raise DatasetError(
                    f"{where}: episode {ep.id} has {t} actions but {len(rew)} rewards, "
                    f"{len(term)} terminations and {len(trunc)} truncations"
                )
            obs.append(o[:-1])
            actions.append(a)
            episode.append(np.full(t, i, dtype=np.uint32))
            step.append(np.arange(t, dtype=np.uint32))
            reward.append(rew)
            # A demonstration's executed action is the demonstrator's: the label.
            flags.append(
                EXPERT_ACTED
                | np.where(term, TERMINATED, 0).astype(np.uint32)
                | np.where(trunc, TRUNCATED, 0).astype(np.uint32)
            )
            final_obs.append(o[-1])
            final_episode.append(i)
            if total >= 1000 and (i + 1) % 1000 == 0:
                _say(f"read {i + 1} of {total} episodes")
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 (a torn or corrupt HDF5 file)
        raise DatasetError(
            f"{where}: its episodes cannot be read ({type(e).__name__}: {e}); the file is "
            "torn or corrupt"
        ) from None
    if not obs:
        raise DatasetError(f"{where}: the dataset holds no episode")
    rows = sum(len(x) for x in obs)
    save_dataset(
        out,
        env,
        np.concatenate(obs),
        np.concatenate(actions),
        np.concatenate(episode),
        np.concatenate(step),
        reward=np.concatenate(reward),
        flags=np.concatenate(flags),
        final_obs=np.stack(final_obs),
        final_episode=np.asarray(final_episode, dtype=np.uint32),
    )
    _say(
        f"imported {len(obs)} episodes ({rows} rows) of {env} from {where} into {out}; "
        f"train on it with: imitate run CONFIG --dataset {out}"
    )


def _algorithm(dataset_folder: Path) -> str | None:
    """The algorithm of the run the dataset belongs to (its config.toml), if any."""
    for config in (dataset_folder.parent / "config.toml", dataset_folder / "config.toml"):
        if config.is_file():
            try:
                kind = tomllib.loads(config.read_text()).get("algorithm", {}).get("kind")
            except (OSError, tomllib.TOMLDecodeError):
                return None
            return f"imitate {kind}" if kind else None
    return None


def export_minari(run: str, name: str, out: str | None = None) -> None:
    """`imitate export minari RUN --name NAMESPACE/NAME-v0 [--out ROOT]`."""
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(name)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    d = load_dataset(run)
    rows = len(d["step"])
    if rows and not len(d["final_episode"]):
        raise DatasetError(
            f"{d.path}: this dataset was written before final observations and rewards were "
            "kept (format 1): a Minari episode needs the observation its last step led to"
        )
    finals = {
        (int(r), int(e)): i
        for i, (r, e) in enumerate(zip(d["final_round"], d["final_episode"]))
    }
    buffers, skipped, steps = [], [], 0
    key = d["round"].astype(np.uint64) << np.uint64(32) | d["episode"].astype(np.uint64)
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], rows]
    for s, e in zip(starts, ends):
        r, ep = int(d["round"][s]), int(d["episode"][s])
        f = finals.get((r, ep))
        contiguous = np.array_equal(d["step"][s:e], np.arange(e - s, dtype=np.uint32))
        if f is None or not contiguous:
            skipped.append((r, ep, "no final observation" if f is None else "steps missing"))
            continue
        t = e - s
        fl = d["flags"][s:e]
        buffers.append(
            EpisodeBuffer(
                id=len(buffers),
                observations=np.concatenate([d["obs"][s:e], d["final_obs"][f : f + 1]]),
                actions=d["actions"][s:e],
                rewards=d["reward"][s:e].astype(np.float64),
                terminations=(fl & TERMINATED) != 0,
                truncations=(fl & TRUNCATED) != 0,
                # As minari's DataCollector records them: the reset's, then each step's.
                infos={
                    "round": np.full(t + 1, r, dtype=np.int64),
                    "expert_acted": np.r_[False, (fl & EXPERT_ACTED) != 0],
                },
            )
        )
        steps += t
    if not buffers:
        raise DatasetError(f"{d.path}: no whole episode to export ({rows} rows)")
    if d.env.startswith("gymnasium:"):
        env = d.env[len("gymnasium:") :]
    elif d.env.startswith("factory:"):
        env = None
    else:
        env = f"imitate/{d.env}"
    spaces = {}
    if env is None:
        spec = _imitate.env_spec(d.env)
        spaces = dict(
            observation_space=gym.spaces.Box(-np.inf, np.inf, (d.obs_dim,), np.float32),
            action_space=gym.spaces.Box(
                np.asarray(spec["action_low"], np.float32),
                np.asarray(spec["action_high"], np.float32),
            ),
        )
    # The root for this call only: a Python session calling this keeps its own.
    before = os.environ.get("MINARI_DATASETS_PATH")
    if out is not None:
        # Absolute: minari joins a relative root into its data path twice.
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(out)
    target = minari.storage.get_dataset_path(name)
    existed = target.exists()
    try:
        # (minari warns of every metadata field left out: author_email, eval_env, ...)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            ds = minari.create_dataset_from_buffers(
                dataset_id=name,
                buffer=buffers,
                env=env,
                algorithm_name=_algorithm(d.path),
                author="imitate",
                description=(
                    f"Exported by imitate from {d.path}. Actions are the expert's labels (what a "
                    "clone learns from); rewards, terminations and truncations are those of the "
                    "executed action, which infos['expert_acted'] says was the expert's or the "
                    "policy's; infos['round'] is the DAgger round."
                ),
                **spaces,
            )
    except BaseException as e:
        # (a refusal, a failure or Ctrl-C mid-way: no half-written dataset left under that
        # name; an existing name is refused before anything is written)
        if not existed:
            shutil.rmtree(target, ignore_errors=True)
        if isinstance(e, ValueError):
            raise DatasetError(f"{name}: {e}") from None
        raise
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before
    note = ""
    if skipped:
        note = f"; {len(skipped)} episodes left out (no final observation: an env error ended them, or steps the expert dropped): {skipped[:5]}"
    _say(
        f"exported {len(buffers)} episodes ({steps} steps of the {rows} rows stored) of "
        f"{d.env} as Minari dataset {name} in {ds.storage.data_path.parent}{note}"
    )
