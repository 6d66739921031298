"""The `imitate` Python package against MuJoCo through Gymnasium, for `imitate bench python`;
run with a venv's python that has `gymnasium[mujoco]` and the package (`pip install ./python`).

Prints one `key value` line per figure (values are plain floats):
  loop.<env>.steps_per_s     env.step calls/s of `gym.make(ID)` (Gymnasium's default
                             wrappers: order enforcing, the passive env checker, TimeLimit)
                             in one plain Python loop with pre-generated random actions,
                             resetting on terminated/truncated (reset time counts); median
                             of 5 windows of 1 s, in 3 interleaved rounds (the median of their medians). <env>: imitate_reacher (`imitate/reacher`),
                             mujoco_reacher (`Reacher-v5`), noop (a registered env that does
                             nothing: same spaces as Reacher-v5, 50-step episodes, a
                             preallocated observation), all in this one process.
  loop.<env>.us_per_step     the same as microseconds per step.
  sim.imitate_reacher.us_per_step   the native step alone (`imitate._imitate.Env.step`, the
                             Rust env behind imitate/reacher) in a tight Python loop.
  sim.mujoco_reacher.us_per_step    `mujoco.mj_step(model, data, nstep=frame_skip)` alone on
                             Reacher-v5's model with random controls, in a tight Python loop.
  vec64.imitate_reacher.steps_per_s  env steps/s of `imitate.make_vec("reacher", 64)`, one
                             `step` call for the 64 envs (stepped in Rust), random actions.
  vec64.imitate_reacher_2threads.steps_per_s  the same with `threads=2`.
  vec64.mujoco_reacher.steps_per_s   env steps/s of `gymnasium.vector.SyncVectorEnv` over 64
                             `Reacher-v5` envs, the same loop.
  hosted.halfcheetah.loop.steps_per_s  env.step calls/s of gym.make("HalfCheetah-v5") in the
                             plain loop above; interleaved with the runs below, three times,
                             median of the three (each figure; --quick: once).
  hosted.halfcheetah.actors<N>.steps_per_s  env steps/s of a real PPO run (imitate.run) on
                             `[env] gymnasium = "HalfCheetah-v5"` with N = 1 and 2 actors
                             (one env per actor, as the plain loop steps one; 48 episodes
                             of 1000 steps a round; --quick 16): rows of a round / its
                             collect seconds, median over rounds 1..
  hosted.halfcheetah.<key>.lo / .hi   the lowest and highest of the three.
  sb3.ppo.imitate_reacher.steps_per_s  (with --sb3 N) Stable-Baselines3 PPO with its
                             defaults on `imitate/reacher`, unmodified: env steps/s over N steps.
  sb3.ppo.imitate_reacher.{return,success,distance}_{before,after}: mean return, success
                             rate (final distance <= 0.02) and final distance of 20
                             deterministic episodes before and after training.
--quick: 3 windows of 0.5 s. --sb3-only: only the Stable-Baselines3 part. A part whose imports fail prints `skip.<key> <reason>`.
Also prints `python <version>` and `version.<pkg> <version>` lines.
"""

import platform
import sys
import time
import warnings
from importlib.metadata import PackageNotFoundError, version

QUICK = "--quick" in sys.argv
WINDOWS, SECONDS = (3, 0.5) if QUICK else (5, 1.0)


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def loop_rate(env, actions):
    """Median env.step calls/s over the windows, resetting when an episode ends."""
    env.reset(seed=0)
    n_actions = len(actions)
    rates = []
    i = 0
    for _ in range(WINDOWS):
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < SECONDS:
            for _ in range(100):
                _, _, terminated, truncated, _ = env.step(actions[i % n_actions])
                i += 1
                if terminated or truncated:
                    env.reset()
            n += 100
        rates.append(n / (time.perf_counter() - t))
    return median(rates)


def vec_rate(envs, actions):
    envs.reset(seed=0)
    k = envs.num_envs
    rates = []
    i = 0
    for _ in range(WINDOWS):
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < SECONDS:
            envs.step(actions[i % len(actions)])
            i += 1
            n += k
        rates.append(n / (time.perf_counter() - t))
    return median(rates)


def sim_us(step, windows=WINDOWS):
    """Median microseconds per call of `step` over the windows."""
    rates = []
    for _ in range(windows):
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < SECONDS:
            for _ in range(100):
                step()
            n += 100
        rates.append((time.perf_counter() - t) / n * 1e6)
    return median(rates)


def main():
    print(f"python {platform.python_version()}")
    if "--sb3-only" in sys.argv:
        warnings.filterwarnings("ignore")
        sb3(int(sys.argv[sys.argv.index("--sb3") + 1]) if "--sb3" in sys.argv else 200_000)
        return
    for pkg in ("imitate", "gymnasium", "mujoco", "numpy", "stable-baselines3", "torch"):
        try:
            print(f"version.{pkg} {version(pkg)}")
        except PackageNotFoundError:
            pass
    warnings.filterwarnings("ignore")
    import gymnasium as gym
    import numpy as np

    import imitate

    class NoOp(gym.Env):
        """Reacher-v5's spaces and nothing else: the cost of the loop and the wrappers."""

        def __init__(self):
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float64)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
            self._obs = np.zeros(10)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self._obs, {}

        def step(self, action):
            return self._obs, 0.0, False, False, {}

    gym.register("bench/NoOp-v0", entry_point=NoOp, max_episode_steps=50)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(4096, 2)).astype(np.float32)
    envs = {"imitate_reacher": "imitate/reacher", "noop": "bench/NoOp-v0"}
    try:
        import mujoco  # noqa: F401

        envs["mujoco_reacher"] = "Reacher-v5"
    except Exception as e:  # noqa: BLE001
        print(f"skip.loop.mujoco_reacher {type(e).__name__}: {e}")
    # Interleaved rounds, so a change in the machine's load hits every env alike.
    rates = {name: [] for name in envs}
    made = {name: gym.make(env_id) for name, env_id in envs.items()}
    for _ in range(3):
        for name, env in made.items():
            rates[name].append(loop_rate(env, actions))
    for name, rs in rates.items():
        r = median(rs)
        print(f"loop.{name}.steps_per_s {r:.1f}")
        print(f"loop.{name}.us_per_step {1e6 / r:.3f}")

    # The simulators alone, without their Gymnasium env's Python code.
    native = imitate._imitate.Env("reacher")
    obs = np.zeros(10, dtype=np.float32)
    native.reset(0, obs)
    state = {"i": 0, "episode": 0}

    def native_step():
        i = state["i"] = (state["i"] + 1) % len(actions)
        r = native.step(actions[i], obs)
        if r[1] or r[2]:
            state["episode"] += 1
            native.reset(state["episode"], obs)

    print(f"sim.imitate_reacher.us_per_step {sim_us(native_step):.3f}")
    if "mujoco_reacher" in envs:
        import mujoco

        u = made["mujoco_reacher"].unwrapped
        model, data, skip = u.model, u.data, u.frame_skip

        def mj_step():
            i = state["i"] = (state["i"] + 1) % len(actions)
            data.ctrl[:] = actions[i]
            mujoco.mj_step(model, data, nstep=skip)

        print(f"sim.mujoco_reacher.us_per_step {sim_us(mj_step):.3f}")

    k = 64
    vec_actions = rng.uniform(-1, 1, size=(256, k, 2)).astype(np.float32)
    vecs = {
        "imitate_reacher": imitate.make_vec("reacher", num_envs=k),
        "imitate_reacher_2threads": imitate.make_vec("reacher", num_envs=k, threads=2),
    }
    if "mujoco_reacher" in envs:
        vecs["mujoco_reacher"] = gym.vector.SyncVectorEnv(
            [lambda: gym.make("Reacher-v5") for _ in range(k)]
        )
    # Interleaved rounds here too.
    vec_rates = {name: [] for name in vecs}
    for _ in range(3):
        for name, v in vecs.items():
            vec_rates[name].append(vec_rate(v, vec_actions))
    for name, rs in vec_rates.items():
        print(f"vec64.{name}.steps_per_s {median(rs):.1f}")

    if "mujoco_reacher" in envs:
        hosted(gym, np, imitate)
    else:
        print("skip.hosted.halfcheetah mujoco is not installed")

    if "--sb3" in sys.argv:
        steps = int(sys.argv[sys.argv.index("--sb3") + 1])
        try:
            sb3(steps)
        except ImportError as e:
            print(f"skip.sb3.ppo.imitate_reacher {type(e).__name__}: {e}")


HOSTED = """
[run]
name = "hosted-{actors}"
seed = 0
actors = {actors}
restarts = 0

[env]
gymnasium = "HalfCheetah-v5"

[policy]
kind = "gaussian"
hidden = [64, 64]

[algorithm]
kind = "ppo"
rounds = {rounds}
episodes_per_round = {episodes}

[ppo]
epochs = 1
minibatches = 4

[eval]
episodes = 1

[actor]
envs_per_actor = {envs}
"""


def quietly(f, *args, **kwargs):
    """`f(...)` with this process's stdout (file descriptor 1, where the run's Rust code
    prints its round lines) sent to /dev/null, so only `key value` lines reach the bench."""
    import os

    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        return f(*args, **kwargs)
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


# Episodes of 1000 steps a round in the hosted runs: rounds of a few seconds, so the
# round's own fixed costs (weights, claims, the last rows) weigh little.
EPISODES = 16 if QUICK else 48


def hosted(gym, np, imitate):
    """Gymnasium's HalfCheetah-v5 hosted in a run's actors (PPO, so no labeller shares the
    cores: each actor steps its envs with the policy's actions) against the same env in a
    plain loop, in this process. The machine's speed drifts over minutes, so the loop and
    the 1- and 2-actor runs are interleaved, three times, and each figure is the median of
    its three."""
    import tempfile
    from pathlib import Path

    env = gym.make("HalfCheetah-v5")
    actions = np.random.default_rng(1).uniform(-1, 1, size=(4096, 6)).astype(np.float32)
    rounds = 3 if QUICK else 4
    loops, runs = [], {1: [], 2: []}
    with tempfile.TemporaryDirectory() as d:
        for rep in range(1 if QUICK else 3):
            loops.append(loop_rate(env, actions))
            for actors in (1, 2):
                config = Path(d) / f"hosted-{actors}.toml"
                # One env per actor: a Python env gains nothing from batched inference
                # (the policy is a few percent of a step), and HalfCheetah's episodes all
                # run their 1000 steps, so slots of one actor free up together and a
                # round's last wave waits on whichever actor claimed more (2 actors of 8
                # envs measured about 1.0x of one of 16 on the AMD EPYC; of one env each, 2.0x).
                config.write_text(HOSTED.format(actors=actors, rounds=rounds, envs=1,
                                                episodes=EPISODES))
                run = quietly(imitate.run, config, out=Path(d) / "runs", name=f"hosted-{actors}-{rep}")
                log = imitate.read_log(run)
                # Rounds >= 1 collect (round 0 evaluates the initial policy): rows / collect seconds.
                rates = [s / c for r, s, c in zip(log["round"], log["samples"], log["collect_seconds"]) if r >= 1]
                runs[actors].append(median(rates))
    for key, rs in (("loop", loops), ("actors1", runs[1]), ("actors2", runs[2])):
        print(f"hosted.halfcheetah.{key}.steps_per_s {median(rs):.1f}")
        print(f"hosted.halfcheetah.{key}.lo {min(rs):.1f}")
        print(f"hosted.halfcheetah.{key}.hi {max(rs):.1f}")


def evaluate(model, env, episodes=20):
    returns, successes, distances = [], [], []
    for j in range(episodes):
        obs, _ = env.reset(seed=10_000 + j)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
        successes.append(bool(info["success"]))
        distances.append(float(info["distance"]))
    n = len(returns)
    return sum(returns) / n, sum(successes) / n, sum(distances) / n


def sb3(steps):
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    import imitate  # noqa: F401  (registers imitate/*)

    check_env(gym.make("imitate/reacher").unwrapped)
    env = gym.make("imitate/reacher")
    model = PPO("MlpPolicy", env, seed=0, device="cpu")
    before, success_before, distance_before = evaluate(model, gym.make("imitate/reacher"))
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t
    after, success, distance = evaluate(model, gym.make("imitate/reacher"))
    print(f"sb3.ppo.imitate_reacher.steps_per_s {steps / seconds:.1f}")
    print(f"sb3.ppo.imitate_reacher.steps {steps}")
    print(f"sb3.ppo.imitate_reacher.return_before {before:.3f}")
    print(f"sb3.ppo.imitate_reacher.success_before {success_before:.3f}")
    print(f"sb3.ppo.imitate_reacher.return_after {after:.3f}")
    print(f"sb3.ppo.imitate_reacher.success_after {success:.3f}")
    print(f"sb3.ppo.imitate_reacher.distance_before {distance_before:.4f}")
    print(f"sb3.ppo.imitate_reacher.distance_after {distance:.4f}")


if __name__ == "__main__":
    main()
