"""Python functions as a run's expert (`[expert] kind = "python"`): a function that
wraps the shipped hopper checkpoint labels exactly as `kind = "policy"` with that
checkpoint (same dataset, same policy, byte for byte), in role processes and in-process;
a function that raises, returns the wrong shape or NaN, or cannot be imported is an error
naming it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import imitate
from _helpers import same_data

REPO = Path(__file__).resolve().parents[2]
HOPPER = REPO / "assets" / "experts" / "hopper.safetensors"

# Written beside the config: the launcher puts the config's folder first on sys.path.
EXPERTS = f'''
import numpy as np
import imitate

_policy = imitate.load_policy({str(HOPPER)!r})

def act(obs):
    assert obs.dtype == np.float32 and obs.ndim == 2
    return _policy.act(obs)

class Nested:
    @staticmethod
    def act(obs):
        return _policy.act(obs).tolist()

def boom(obs):
    raise ValueError("the expert fell over")

def wrong_shape(obs):
    return np.zeros((len(obs), 2), dtype=np.float32)

def nan(obs):
    out = _policy.act(obs)
    out[-1, 0] = np.nan
    return out

not_a_function = 3
'''


def _config(tmp_path: Path, expert: str, name: str, restarts: int = 3) -> Path:
    """hopper-dagger with a small budget and the given [expert] section."""
    text = (REPO / "configs" / "hopper-dagger.toml").read_text()
    for old, new in [
        ('kind = "policy"           # a trained network labels (its deterministic action)\n'
         'checkpoint = "assets/experts/hopper.safetensors"   # relative to the current directory\n',
         expert),
        ("rounds = 5\n", "rounds = 1\n"),
        ("expert_episodes = 20 ", "expert_episodes = 3 "),
        ("episodes_per_round = 20\n", "episodes_per_round = 3\n"),
        ("steps_per_round = 2000 ", "steps_per_round = 50 "),
        ("episodes = 20\n", "episodes = 2\n"),
        ('name = "hopper-dagger"', f'name = "{name}"\nrestarts = {restarts}'),
    ]:
        assert old in text, f"configs/hopper-dagger.toml changed shape: {old!r}"
        text = text.replace(old, new)
    (tmp_path / "hopper_experts.py").write_text(EXPERTS)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_a_python_expert_labels_as_the_checkpoint_it_wraps(tmp_path):
    out = tmp_path / "runs"
    policy = _config(
        tmp_path, f'kind = "policy"\ncheckpoint = "{HOPPER}"\n', "with-policy"
    )
    python = _config(tmp_path, 'kind = "python"\ncallable = "hopper_experts:act"\n', "with-python")
    nested = _config(
        tmp_path, 'kind = "python"\ncallable = "hopper_experts:Nested.act"\n', "nested"
    )
    a = imitate.run(policy, out=out)
    # Role processes (the actors execute the expert in round 0, the labeller labels).
    b = imitate.run(python, out=out)
    same_data(a, b)
    assert (a / "policy.safetensors").read_bytes() == (b / "policy.safetensors").read_bytes()
    # Threads of this process; an attribute path; a list returned instead of an array.
    c = imitate.run(nested, out=out, in_process=True)
    same_data(a, c)
    assert (a / "policy.safetensors").read_bytes() == (c / "policy.safetensors").read_bytes()


@pytest.mark.parametrize(
    "function, message",
    [
        ("boom", r"expert.callable hopper_experts:boom: raised ValueError: the expert fell over"),
        ("wrong_shape", r"expert.callable hopper_experts:wrong_shape: returned shape \[\d+, 2\]"),
        ("nan", r"expert.callable hopper_experts:nan: returned a non-finite action \(NaN\)"),
    ],
)
def test_a_failing_python_expert_stops_the_run_naming_it(tmp_path, function, message):
    config = _config(
        tmp_path, f'kind = "python"\ncallable = "hopper_experts:{function}"\n', function, restarts=0
    )
    with pytest.raises(imitate.RunError, match=message):
        imitate.run(config, out=tmp_path / "runs")


@pytest.mark.parametrize(
    "callable_, message",
    [
        ("no_such_module:act", r"expert.callable no_such_module:act: .*No module named 'no_such_module'"),
        ("hopper_experts:missing", r"expert.callable hopper_experts:missing: .*has no attribute 'missing'"),
        ("hopper_experts:not_a_function", r"`not_a_function` in hopper_experts is a int, not a function"),
    ],
)
def test_an_expert_that_cannot_be_loaded_is_refused_before_anything_starts(tmp_path, callable_, message):
    config = _config(tmp_path, f'kind = "python"\ncallable = "{callable_}"\n', "refused")
    with pytest.raises(imitate.RunError, match=message):
        imitate.run(config, out=tmp_path / "runs")
    assert not (tmp_path / "runs" / "refused").exists()


def test_the_package_command_runs_a_python_expert(tmp_path):
    config = _config(tmp_path, 'kind = "python"\ncallable = "hopper_experts:act"\n', "from-command")
    done = subprocess.run(
        [sys.executable, "-m", "imitate", "run", str(config), "--out", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert len(imitate.read_log(tmp_path / "runs" / "from-command")["round"]) == 2


def test_an_sb3_expert_without_stable_baselines3_names_what_to_install(tmp_path):
    """CI's venv has no stable-baselines3 (torch is several GB): the run is refused before
    anything starts, saying what to install. (With it, test_sb3.py runs the real models.)"""
    try:
        import stable_baselines3  # noqa: F401
        pytest.skip("stable-baselines3 is installed here: test_sb3.py loads real models")
    except ImportError:
        pass
    import json
    import zipfile
    model = tmp_path / "model.zip"
    with zipfile.ZipFile(model, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {"__module__": "stable_baselines3.sac.policies"}}))
    config = _config(tmp_path, f'kind = "sb3"\ncheckpoint = "{model}"\n', "sb3")
    with pytest.raises(imitate.RunError, match=r"model.zip: ImportError: .*pip install stable-baselines3"):
        imitate.run(config, out=tmp_path / "runs")
    assert not (tmp_path / "runs" / "sb3").exists()
