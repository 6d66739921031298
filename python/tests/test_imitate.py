"""The Python package against the Rust code it wraps: Gymnasium's own env checker on
every env, trajectories and actions compared bit for bit with what the `imitate` command
line writes (`imitate eval --trace`), a real run started from Python, datasets and logs
read back, and the errors a user meets.

Needs only numpy, gymnasium and pytest (`.ci/run` makes that venv and builds the package
with maturin)."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import imitate
from _helpers import TINY_DAGGER, small_config

REPO = Path(__file__).resolve().parents[2]
LEGGED = ("hopper", "walker", "cheetah")


def trace_of(path: Path):
    """`imitate eval --trace` rows per episode: [(step, obs, action, reward, terminated,
    truncated)], in step order."""
    with open(path) as f:
        rows = list(csv.reader(f))
    header = rows[0]
    nobs = sum(h.startswith("obs") for h in header)
    nact = sum(h.startswith("act") for h in header)
    episodes: dict[int, list] = {}
    for r in rows[1:]:
        episode, step = int(r[0]), int(r[1])
        obs = np.array(r[2 : 2 + nobs], dtype=np.float32)
        act = np.array(r[2 + nobs : 2 + nobs + nact], dtype=np.float32)
        reward = np.float32(r[2 + nobs + nact])
        terminated, truncated = r[-2] == "1", r[-1] == "1"
        episodes.setdefault(episode, []).append((step, obs, act, reward, terminated, truncated))
    for steps in episodes.values():
        steps.sort(key=lambda s: s[0])
    return episodes


def eval_trace(tmp_path: Path, subject: list[str], episodes: int, seed: int = 0):
    out = tmp_path / "trace.csv"
    status = imitate.cli(
        ["eval", *subject, "--episodes", str(episodes), "--seed", str(seed), "--trace", str(out)]
    )
    assert status == 0, f"imitate eval {subject} exited {status}"
    return trace_of(out)


def subject_of(env_id: str) -> list[str]:
    if env_id in LEGGED:
        return [str(REPO / "assets" / "experts" / f"{env_id}.safetensors")]
    return ["--expert", env_id]


@pytest.mark.parametrize("env_id", imitate.env_ids())
def test_gymnasium_env_checker_passes(env_id):
    env = gym.make(f"imitate/{env_id}", render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=1)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[1] == 400 and frame.std() > 0, "the frame shows something"
    for _ in range(5):
        env.step(np.asarray(env.action_space.high))
    assert (env.render() != frame).any(), "the picture follows the env"
    spec = imitate.env_spec(env_id)
    assert env.observation_space.shape == (spec["obs_dim"],)
    assert env.action_space.shape == (spec["act_dim"],)
    np.testing.assert_array_equal(env.action_space.low, np.float32(spec["action_low"]))
    assert env.spec.max_episode_steps == spec["max_episode_steps"]


@pytest.mark.parametrize("env_id", imitate.env_ids())
def test_steps_match_the_rust_env_bit_for_bit(env_id, tmp_path):
    # `imitate eval` (Rust) resets episode j with episode_seed(eval_seed(seed), j) and
    # writes every observation, action, reward and flag; the Gymnasium env, reset with
    # that seed and given those actions, must give the same numbers exactly.
    episodes = eval_trace(tmp_path, subject_of(env_id), episodes=3, seed=7)
    assert len(episodes) == 3
    env = gym.make(f"imitate/{env_id}")
    base = imitate.seeds.eval_seed(7)
    for j, steps in episodes.items():
        obs, info = env.reset(seed=imitate.seeds.episode_seed(base, j))
        assert info["seed"] == imitate.seeds.episode_seed(base, j)
        for k, (step, t_obs, t_act, t_rew, t_term, t_trunc) in enumerate(steps):
            assert step == k
            assert obs.dtype == np.float32
            np.testing.assert_array_equal(obs, t_obs, err_msg=f"{env_id} episode {j} step {k}")
            obs, reward, terminated, truncated, info = env.step(t_act)
            assert np.float32(reward) == t_rew, (env_id, j, k)
            assert (terminated, truncated) == (t_term, t_trunc), (env_id, j, k)
        assert terminated or truncated, "the trace ends where the episode ends"


@pytest.mark.parametrize("env_id", LEGGED)
def test_policy_act_equals_eval_trace_actions(env_id, tmp_path):
    episodes = eval_trace(tmp_path, subject_of(env_id), episodes=2)
    policy = imitate.load_policy(REPO / "assets" / "experts" / f"{env_id}.safetensors", env=env_id)
    assert policy.env_id == env_id and policy.kind == "gaussian"
    obs = np.stack([s[1] for steps in episodes.values() for s in steps])
    actions = np.stack([s[2] for steps in episodes.values() for s in steps])
    np.testing.assert_array_equal(policy.act(obs), actions)
    # One observation at a time acts the same as the batch.
    np.testing.assert_array_equal(policy.act(obs[5]), actions[5])


def test_vector_env_is_the_single_env_per_slot_with_next_step_autoreset():
    k, seed, steps = 3, 11, 130  # reacher episodes are 50 steps: two resets per slot
    envs = imitate.make_vec("reacher", num_envs=k, seed=seed)
    singles = [gym.make("imitate/reacher") for _ in range(k)]
    obs, _ = envs.reset()
    single_obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack(single_obs))
    rng = np.random.default_rng(0)
    done = [False] * k
    resets = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, size=(k, 2)).astype(np.float32)
        obs, rewards, terminated, truncated, infos = envs.step(actions)
        for i, e in enumerate(singles):
            if done[i]:
                o, _ = e.reset()
                r, te, tr = 0.0, False, False
                resets += 1
                assert not infos["_distance"][i]
            else:
                o, r, te, tr, info = e.step(actions[i])
                assert infos["_distance"][i] and infos["_success"][i]
                assert infos["distance"][i] == np.float32(info["distance"])
                assert infos["success"][i] == info["success"]
            np.testing.assert_array_equal(obs[i], o)
            assert (rewards[i], terminated[i], truncated[i]) == (np.float32(r), te, tr)
            done[i] = te or tr
    assert resets == 2 * k
    # Threads step groups of slots; the numbers are the same.
    runs = []
    for threads in (1, 2, 3):
        v = imitate.make_vec("pointmaze-fork", num_envs=7, seed=5, threads=threads)
        assert v.unwrapped._envs.threads == threads
        out = [v.reset()[0]]
        acts = np.random.default_rng(1).uniform(-1, 1, size=(400, 7, 2)).astype(np.float32)
        for a in acts:
            o, r, te, tr, _ = v.step(a)
            out += [o, r, te, tr]
        runs.append(out)
    assert sum(int(tr.sum()) for tr in runs[0][4::4]) >= 7, "every slot crossed an episode end"
    for other in runs[1:]:
        for x, y in zip(runs[0], other):
            np.testing.assert_array_equal(x, y)
    # A NaN action is refused before any sub-env steps: the others go on.
    before = v.step(np.zeros((7, 2), np.float32))[0]
    bad = np.zeros((7, 2), np.float32)
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="env 4: .*NaN.*no env was stepped"):
        v.step(bad)
    after = v.step(np.zeros((7, 2), np.float32))[0]
    assert after.shape == before.shape
    # Output arrays that share memory are refused (each becomes a Rust &mut slice).
    u = v.unwrapped
    with pytest.raises(ValueError, match="share memory"):
        u._envs.step(np.zeros((7, 2), np.float32), u._obs, u._rewards, u._terminated_u8, u._terminated_u8, u._distance, u._success_u8)
    # A reset without a seed goes on with each sub-env's chain, as the single env does.
    w = imitate.make_vec("reacher", num_envs=3)
    w.reset(seed=20)
    obs, info = w.reset()
    for i in range(3):
        e = gym.make("imitate/reacher")
        e.reset(seed=20 + i)
        o, single = e.reset()
        assert info["seed"][i] == single["seed"] == imitate.seeds.episode_seed(20 + i, 1)
        np.testing.assert_array_equal(obs[i], o)
    # gym.make_vec reaches the same class through the registered vector entry point.
    v = gym.make_vec("imitate/reacher", num_envs=2, vectorization_mode="vector_entry_point")
    assert isinstance(v.unwrapped, imitate.ImitateVectorEnv) and v.num_envs == 2


def test_a_run_from_python_and_its_dataset_log_and_policy(tmp_path):
    path = small_config(tmp_path, "reacher-dagger.toml", TINY_DAGGER)
    # Roles as processes: this interpreter loading the native module.
    run = imitate.run(path, actors=1, out=tmp_path / "runs")
    assert run == tmp_path / "runs" / "reacher-dagger"
    log = imitate.read_log(run)
    assert list(log["round"]) == [0, 1, 2]
    data = imitate.load_dataset(run)
    assert data.env == "reacher" and data["obs"].shape == (log["rows_stored"][-1], 10)
    assert data["actions"].shape == (len(data["obs"]), 2)
    assert sorted(set(data["round"])) == [0, 1, 2]
    # Round trip: saved from Python, read back by the Rust reader, equal.
    saved = imitate.save_dataset(
        tmp_path / "copy", "reacher", data["obs"], data["actions"], data["episode"], data["step"], data["round"]
    )
    again = imitate.load_dataset(saved)
    for key in ("obs", "actions", "episode", "step", "round"):
        np.testing.assert_array_equal(again[key], data[key], err_msg=key)
    with pytest.raises(imitate.DatasetError, match="already holds a dataset"):
        imitate.save_dataset(saved, "reacher", data["obs"], data["actions"], data["episode"], data["step"])
    # The run's policy acts in Python as `imitate eval` acts with it.
    episodes = eval_trace(tmp_path, [str(run / "policy.safetensors")], episodes=2)
    policy = imitate.load_policy(run / "policy.safetensors")
    for steps in episodes.values():
        obs = np.stack([s[1] for s in steps])
        np.testing.assert_array_equal(policy.act(obs), np.stack([s[2] for s in steps]))
    # A BC run trains on the dataset Python wrote.
    bc = imitate.run(
        REPO / "configs" / "reacher-bc.toml", dataset=saved, in_process=True,
        name="bc-from-python", out=tmp_path / "runs",
    )
    assert imitate.read_log(bc)["rows_loaded"][0] == len(data["obs"])


def test_a_corrupt_dataset_is_refused(tmp_path):
    obs = np.zeros((4, 10), np.float32)
    act = np.zeros((4, 2), np.float32)
    d = imitate.save_dataset(tmp_path / "d", "reacher", obs, act, [0, 0, 1, 1], [0, 1, 0, 1])
    shard = next(d.glob("round-*.safetensors"))
    raw = bytearray(shard.read_bytes())
    raw[-1] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(imitate.DatasetError, match="CRC-32"):
        imitate.load_dataset(d)
    with pytest.raises(imitate.DatasetError, match="manifest"):
        imitate.load_dataset(tmp_path)
    with pytest.raises(imitate.DatasetError, match="twice"):
        imitate.save_dataset(tmp_path / "e", "reacher", obs, act, [0, 0, 0, 1], [0, 0, 1, 1])
    bad = obs.copy()
    bad[2, 3] = np.nan
    with pytest.raises(imitate.DatasetError, match="not finite"):
        imitate.save_dataset(tmp_path / "f", "reacher", bad, act, [0, 0, 1, 1], [0, 1, 0, 1])


def test_errors_are_python_exceptions_with_the_rust_message(tmp_path):
    for call in (
        lambda: imitate.make_vec("no-such-env", 2),
        lambda: imitate.env_spec("no-such-env"),
        lambda: imitate.make("no-such-env"),
    ):
        with pytest.raises(ValueError, match="known envs: reacher, pointmaze-umaze"):
            call()
    corrupt = tmp_path / "corrupt.safetensors"
    raw = bytearray((REPO / "assets" / "experts" / "hopper.safetensors").read_bytes())
    raw[len(raw) // 2] ^= 0x01
    corrupt.write_bytes(bytes(raw))
    with pytest.raises(imitate.CheckpointError, match="CRC"):
        imitate.load_policy(corrupt)
    with pytest.raises(imitate.CheckpointError) as other:
        imitate.load_policy(REPO / "assets" / "experts" / "hopper.safetensors", env="walker")
    assert "hopper" in str(other.value) and "walker" in str(other.value)
    with pytest.raises(imitate.CheckpointError, match="missing.safetensors"):
        imitate.load_policy(tmp_path / "missing.safetensors")
    env = gym.make("imitate/reacher")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or infinite actions are refused"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="3 values where 2 were expected"):
        env.unwrapped.step(np.zeros(3, np.float32))
    with pytest.raises(FileNotFoundError, match="no log.csv"):
        imitate.read_log(tmp_path)
    with pytest.raises(ValueError, match="--actors"):
        imitate.run(REPO / "configs" / "reacher-dagger.toml", actors=-1)
    with pytest.raises(imitate.RunError, match="--in-process"):
        imitate.run(REPO / "configs" / "reacher-dagger.toml", listen="tcp/127.0.0.1:7447", in_process=True)
    with pytest.raises(imitate.RunError, match="no-such.toml"):
        imitate.run(tmp_path / "no-such.toml")


def test_the_command_line_from_the_package():
    # `python -m imitate` is the same command line as the Rust binary.
    out = subprocess.run(
        [sys.executable, "-m", "imitate", "envs"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    for env_id in imitate.env_ids():
        assert env_id in out.stdout
    script = Path(sys.executable).with_name("imitate")
    if script.exists():
        out = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "imitate" in out.stdout


def test_ctrl_c_stops_a_second_run_and_python_keeps_its_own_afterwards(tmp_path):
    # The command line's signal handlers are installed once per process; each run gets
    # them back, and Python gets its own back after each.
    import signal
    import threading
    import time

    # Python's own handler to get back: a process started in the background (`cmd &`,
    # nohup) inherits SIGINT ignored, and Python then installs none (that is what the
    # package restored when this test failed under a backgrounded .ci/run).
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _ctrl_c_twice(tmp_path)
    finally:
        signal.signal(signal.SIGINT, before)


def _ctrl_c_twice(tmp_path):
    import signal
    import threading
    import time

    config = (REPO / "configs" / "reacher-bc.toml").read_text()
    assert "episodes = 100 " in config, "configs/reacher-bc.toml changed shape"
    path = tmp_path / "bc.toml"
    path.write_text(config.replace("episodes = 100 ", "episodes = 5 "))
    imitate.run(path, in_process=True, out=tmp_path / "runs")
    long = (REPO / "configs" / "reacher-dagger.toml").read_text()
    assert "rounds = 5 " in long, "configs/reacher-dagger.toml changed shape"
    long_path = tmp_path / "long.toml"
    long_path.write_text(long.replace("rounds = 5 ", "rounds = 400 "))
    timer = threading.Timer(1.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    start = time.monotonic()
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        imitate.run(long_path, in_process=True, out=tmp_path / "runs")
    timer.join()
    assert time.monotonic() - start < 30, "the Ctrl-C stopped the run, not its end"
    assert len(imitate.read_log(tmp_path / "runs" / "reacher-dagger")["round"]) < 400
    timer = threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        time.sleep(10)
        # Say where the signal went (each thread's pending, blocked, ignored, caught).
        pytest.fail(f"SIGINT did not reach Python; each thread's masks: {_thread_masks()}")
    timer.join()


def _thread_masks() -> dict[str, dict[str, str]]:
    """Every thread's pending, blocked, ignored and caught signals (/proc)."""
    out = {}
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/status") as f:
                fields = dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)
        except OSError:
            continue
        out[f"{task} {fields.get('Name', '')}"] = {
            k: fields.get(k, "") for k in ("SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt")
        }
    return out


def _signal_masks() -> dict[str, int]:
    """This process's caught and ignored signals, as the kernel reports them."""
    masks = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("SigCgt", "SigIgn"):
                masks[key] = int(value.strip(), 16)
    return masks


def _short_run_config(tmp_path: Path) -> Path:
    config = (REPO / "configs" / "reacher-bc.toml").read_text()
    assert "episodes = 100 " in config, "configs/reacher-bc.toml changed shape"
    path = tmp_path / "short.toml"
    path.write_text(config.replace("episodes = 100 ", "episodes = 5 "))
    return path


def test_a_run_leaves_every_signal_as_it_found_it(tmp_path):
    # iceoryx2 catches a dozen signals when it first runs (SIGTSTP, SIGQUIT, SIGCONT,
    # SIGUSR1, SIGPROF, ...); a call must hand every one back as it was, and a Python
    # handler of any of them must still run afterwards.
    import signal

    hits = []
    previous = signal.signal(signal.SIGUSR1, lambda *_: hits.append(1))
    try:
        before = _signal_masks()
        imitate.run(_short_run_config(tmp_path), in_process=True, out=tmp_path / "a")
        imitate.run(_short_run_config(tmp_path), out=tmp_path / "b")
        assert _signal_masks() == before, "a call left signals caught or ignored"
        os.kill(os.getpid(), signal.SIGUSR1)
        assert hits == [1], "Python's SIGUSR1 handler no longer runs"
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_two_threads_calling_at_once_are_serialised(tmp_path):
    import threading

    before = _signal_masks()
    path = _short_run_config(tmp_path)
    results, errors = {}, []

    def run(name):
        try:
            results[name] = imitate.run(path, in_process=True, name=name, out=tmp_path / "runs")
        except Exception as e:  # noqa: BLE001 - the test reports any failure
            errors.append(e)

    threads = [threading.Thread(target=run, args=(f"t{i}",)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert sorted(results) == ["t0", "t1"]
    for name in results:
        assert len(imitate.read_log(results[name])["round"]) == 1
    # Interleaved calls would each put back what the other had installed.
    assert _signal_masks() == before


def test_another_thread_cannot_corrupt_a_threaded_vector_step():
    # The threaded step runs with the GIL released; the caller's arrays are written only
    # after, with the GIL held. A thread filling the observation array with NaN as fast as
    # it can therefore sees each step's observations land whole: after a step the array
    # is the step's (the same as a reference stepped alone) or all NaN (filled after it),
    # never a mix. 7 cheetahs on 2 threads: shards of 4 and 3 envs, so one finishes tens
    # of microseconds before the other (a window the other thread's fill would land in);
    # 7 x 17 floats, small enough that numpy's fill keeps the GIL.
    import threading

    from imitate import _imitate

    k = 7
    envs = _imitate.VecEnv("cheetah", k, 2)
    reference = _imitate.VecEnv("cheetah", k, 1)
    spec = envs.spec
    od, ad = spec["obs_dim"], spec["act_dim"]

    def arrays():
        return (
            np.zeros((k, od), np.float32),
            np.zeros(k, np.float64),
            np.zeros(k, np.uint8),
            np.zeros(k, np.uint8),
            np.zeros(k, np.float32),
            np.zeros(k, np.uint8),
        )

    out, ref = arrays(), arrays()
    seeds = list(range(k))
    envs.reset(seeds, out[0])
    reference.reset(seeds, ref[0])
    stop = threading.Event()

    def vandal():
        while not stop.is_set():
            out[0].fill(np.nan)

    rng = np.random.default_rng(0)
    t = threading.Thread(target=vandal)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    t.start()
    try:
        mixed = 0
        for _ in range(2000):
            actions = rng.uniform(-1, 1, size=(k, ad)).astype(np.float32)
            envs.step(actions, *out)
            snapshot = out[0].copy()
            reference.step(actions, *ref)
            nan = np.isnan(snapshot)
            if nan.any() and not nan.all():
                mixed += 1
            elif not nan.any():
                np.testing.assert_array_equal(snapshot, ref[0])
    finally:
        stop.set()
        t.join()
        sys.setswitchinterval(old)
    assert mixed == 0, f"{mixed} steps left a mix of the step's numbers and another thread's"


def test_an_env_made_on_one_thread_may_be_dropped_on_another():
    # Python's garbage collector drops objects on whichever thread runs it (a role thread
    # of an in-process run, say): an env class that pyo3 pinned to its thread raised
    # "RuntimeError: _imitate::Env is unsendable, but is being dropped on another thread"
    # there, as an unraisable exception, and leaked the env.
    import threading

    from imitate import _imitate

    held = [_imitate.Env("reacher"), _imitate.VecEnv("cheetah", 3, 2)]
    raised = []
    before = sys.unraisablehook
    sys.unraisablehook = lambda u: raised.append(u.exc_value)
    try:
        t = threading.Thread(target=held.clear)
        t.start()
        t.join()
    finally:
        sys.unraisablehook = before
    assert not held
    assert raised == []
