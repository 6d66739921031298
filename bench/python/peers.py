"""Python peers for `imitate bench --python VENV`; run with the venv's python (see setup.sh).

Prints one `key value` line per figure (values are plain floats):
  torch.train.t{T}.b{B}          samples/s training the Gaussian MLP 11-256-256-2 (tanh hidden,
                                 state-independent log-std, init -0.5, clamped to [-5, 4]) with
                                 Adam lr 1e-3 on minibatches of B rows drawn with replacement
                                 (torch.randint) from 10,000 random rows, at T torch threads.
                                 Median of 5 windows of 2 s after 20 warm-up steps. Each T runs
                                 in its own process with OMP_NUM_THREADS=T and set_num_threads(T).
  torch.infer.b1_us              median microseconds of one batch-1 forward, no_grad, 1 thread,
                                 over 20,000 calls.
  gym.<env>.steps_per_s          env.step calls/s in a plain Python loop with pre-generated random
                                 actions, resetting on terminated/truncated (reset time counts),
                                 median of 3 windows of 2 s. Envs: Reacher-v5, HalfCheetah-v5, Hopper-v5, Walker2d-v5,
                                 gymnasium_robotics PointMaze_UMaze-v3.
  sb3.ppo.reacher_v5.steps_per_s env steps/s of Stable-Baselines3 PPO with its defaults
                                 ("MlpPolicy", one Reacher-v5 env, CPU, torch's default threads:
                                 2048-step rollouts, 10 epochs of 64-row minibatches), timed from
                                 building the model to the end of learn(): 5 rollouts (10,240
                                 steps) after one untimed rollout of warm-up.
--quick: 3 windows of 0.4 s for training, 2,000 inference calls, 0.5 s gym windows, 2 PPO
rollouts.
A peer whose imports fail prints `skip.<key> <reason>` instead. Also prints `python <version>`
and `version.<pkg> <version>` lines.
"""
import os
import platform
import subprocess
import sys
import time
import warnings
from importlib.metadata import PackageNotFoundError, version

QUICK = "--quick" in sys.argv
THREADS = (1, 2)
BATCHES = (256, 1024)


def word(s):
    return "_".join(str(s).split()) or "unknown"


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def windows(step, count, seconds, per_step=1):
    """Median rate (per_step units/s) over `count` windows of `seconds` each."""
    rates = []
    for _ in range(count):
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            step()
            n += 1
        rates.append(n * per_step / (time.perf_counter() - t))
    return median(rates)


def torch_worker(threads):
    """Runs in a child process whose OMP_NUM_THREADS is `threads`."""
    import torch

    torch.set_num_threads(threads)
    for batch in BATCHES:
        torch.manual_seed(0)
        net = torch.nn.Sequential(
            torch.nn.Linear(11, 256), torch.nn.Tanh(),
            torch.nn.Linear(256, 256), torch.nn.Tanh(),
            torch.nn.Linear(256, 2),
        )
        log_std = torch.nn.Parameter(torch.full((2,), -0.5))
        opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-3)
        obs = torch.rand(10_000, 11) * 2 - 1
        act = torch.rand(10_000, 2) * 2 - 1

        def step():
            idx = torch.randint(0, obs.shape[0], (batch,))
            x, y = obs[idx], act[idx]
            mu = net(x)
            ls = log_std.clamp(-5.0, 4.0)
            loss = (0.5 * ((y - mu) / ls.exp()) ** 2).sum(1).mean() + ls.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()

        for _ in range(20):
            step()
        rate = windows(step, 3 if QUICK else 5, 0.4 if QUICK else 2.0, batch)
        print(f"torch.train.t{threads}.b{batch} {rate}", flush=True)

    if threads == 1:
        x1 = torch.rand(1, 11)
        lat = []
        with torch.no_grad():
            for _ in range(2000 if QUICK else 20000):
                t = time.perf_counter()
                net(x1)
                lat.append((time.perf_counter() - t) * 1e6)
        print(f"torch.infer.b1_us {median(lat)}", flush=True)


def torch_peers():
    keys = [f"torch.train.t{t}.b{b}" for t in THREADS for b in BATCHES] + ["torch.infer.b1_us"]
    try:
        import torch  # noqa: F401  (only to learn whether it imports)
    except Exception as e:
        for k in keys:
            print(f"skip.{k} import_failed:{word(type(e).__name__)}")
        return
    for threads in THREADS:
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        args = [sys.executable, __file__, "--torch-worker", str(threads)] + (["--quick"] if QUICK else [])
        out = subprocess.run(args, env=env, stdout=subprocess.PIPE, text=True)
        sys.stdout.write(out.stdout)
        if out.returncode != 0:
            done = {line.split()[0] for line in out.stdout.splitlines()}
            for k in keys:
                if f".t{threads}." in k or (threads == 1 and k == "torch.infer.b1_us"):
                    if k not in done:
                        print(f"skip.{k} worker_exit_{out.returncode}")
        sys.stdout.flush()


def gym_peer(key, env_id, robotics=False):
    try:
        import numpy as np
        import gymnasium as gym

        if robotics:
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        env = gym.make(env_id)
    except Exception as e:
        print(f"skip.{key} {word(type(e).__name__)}:{word(e)[:80]}")
        return
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = np.stack([env.action_space.sample() for _ in range(10_000)])
    i = 0

    def step():
        nonlocal i
        _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
        i += 1
        if terminated or truncated:
            env.reset()

    rate = windows(step, 3, 0.5 if QUICK else 2.0)
    env.close()
    print(f"{key} {rate}", flush=True)


def sb3_peer(key, env_id):
    try:
        import gymnasium as gym
        from stable_baselines3 import PPO

        env = gym.make(env_id)
    except Exception as e:
        print(f"skip.{key} {word(type(e).__name__)}:{word(e)[:80]}")
        return
    # One rollout first, so imports and first-call costs are not in the window.
    PPO("MlpPolicy", env, device="cpu", seed=0, verbose=0).learn(total_timesteps=2048)
    steps = 2048 * (2 if QUICK else 5)
    t = time.perf_counter()
    model = PPO("MlpPolicy", env, device="cpu", seed=1, verbose=0)
    model.learn(total_timesteps=steps)
    rate = steps / (time.perf_counter() - t)
    env.close()
    print(f"{key} {rate}", flush=True)


def versions():
    print(f"python {platform.python_version()}")
    for pkg, dist in [("torch", "torch"), ("gymnasium", "gymnasium"), ("mujoco", "mujoco"),
                      ("gymnasium_robotics", "gymnasium-robotics"), ("numpy", "numpy"),
                      ("stable_baselines3", "stable-baselines3")]:
        try:
            v = version(dist)
        except PackageNotFoundError:
            v = "not_installed"
        print(f"version.{pkg} {v}")


if __name__ == "__main__":
    warnings.filterwarnings("ignore")
    if "--torch-worker" in sys.argv:
        torch_worker(int(sys.argv[sys.argv.index("--torch-worker") + 1]))
        sys.exit(0)
    versions()
    sys.stdout.flush()
    torch_peers()
    gym_peer("gym.reacher_v5.steps_per_s", "Reacher-v5")
    gym_peer("gym.pointmaze_umaze.steps_per_s", "PointMaze_UMaze-v3", robotics=True)
    gym_peer("gym.halfcheetah_v5.steps_per_s", "HalfCheetah-v5")
    gym_peer("gym.hopper_v5.steps_per_s", "Hopper-v5")
    gym_peer("gym.walker2d_v5.steps_per_s", "Walker2d-v5")
    sb3_peer("sb3.ppo.reacher_v5.steps_per_s", "Reacher-v5")
