"""imitate from Python: its rapier environments as Gymnasium environments, its policies,
datasets, logs and runs.

    import gymnasium as gym, imitate
    env = gym.make("imitate/reacher")                               # every env of `imitate envs`
    envs = imitate.make_vec("pointmaze-fork", num_envs=64, seed=0)  # Gymnasium VectorEnv, stepped in Rust
    policy = imitate.load_policy("runs/reacher-dagger/policy.safetensors")
    data = imitate.load_dataset("runs/reacher-dagger")
    log = imitate.read_log("runs/reacher-dagger")
    imitate.run("configs/reacher-dagger.toml", actors=2)

Everything is the Rust code of the `imitate` crates (the native module `imitate._imitate`);
errors carry its messages.
"""

import sys as _sys

from . import _imitate
from ._imitate import CheckpointError, DatasetError, PhysicsError, __version__, inference_kernel
from ._data import Dataset, load_dataset, read_log, save_dataset
from ._envs import ImitateEnv, ImitateVectorEnv, env_ids, env_spec, make, make_vec, register_envs
from ._policy import Policy, load_policy
from ._run import RunError, cli, run
from . import seeds

# Roles that `imitate.run` starts are this interpreter loading the native module.
_imitate.host(_sys.executable, _imitate.__file__)

register_envs()

__all__ = [
    "CheckpointError",
    "DatasetError",
    "Dataset",
    "ImitateEnv",
    "ImitateVectorEnv",
    "PhysicsError",
    "Policy",
    "RunError",
    "cli",
    "env_ids",
    "env_spec",
    "inference_kernel",
    "load_dataset",
    "load_policy",
    "make",
    "make_vec",
    "read_log",
    "register_envs",
    "run",
    "save_dataset",
    "seeds",
    "__version__",
]
