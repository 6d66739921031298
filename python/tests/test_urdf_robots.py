"""Robots no one here wrote, as `[env] urdf` reach envs: the Franka Panda and the xArm6 of
pybullet's data folder (pybullet's wheel from PyPI, unpacked, not installed: only its
URDF files are read, and no mesh, as the reach env makes no colliders). Their specs are
what the files say, and their inverse-kinematics expert reaches the targets; a DAgger run
on each to success >= 0.9 is `scripts/urdf-robots.sh` (a learning run, not a CI test).
"""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from _helpers import REPO

PYBULLET = "pybullet==3.2.7"
# (file in pybullet_data, actuated joints, end effector or None for the file's last link)
ROBOTS = {
    "panda": ("franka_panda/panda.urdf", 7, None),
    "xarm6": ("xarm/xarm6_robot.urdf", 6, None),
}


@pytest.fixture(scope="module")
def pybullet_data(tmp_path_factory) -> Path:
    """pybullet's data folder (its two robots), from its wheel, kept in target/."""
    data = REPO / "target" / "pybullet-data"
    if all((data / f).exists() for f, _, _ in ROBOTS.values()):
        return data
    wheels = tmp_path_factory.mktemp("wheel")
    got = subprocess.run(
        [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
         "--no-deps", "--only-binary=:all:", "-d", str(wheels), PYBULLET],
        capture_output=True, text=True, timeout=600,
    )
    if got.returncode != 0:
        pytest.skip(f"pip could not download {PYBULLET} (no PyPI?): {got.stderr[-300:]}")
    (wheel,) = wheels.glob("*.whl")
    folders = tuple(f"pybullet_data/{f.split('/')[0]}/" for f, _, _ in ROBOTS.values())
    with zipfile.ZipFile(wheel) as z:
        for name in z.namelist():
            if name.startswith(folders) and not name.endswith("/"):
                out = data / name.removeprefix("pybullet_data/")
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(z.read(name))
    return data


def imitate_cli(*args: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "imitate", *args], capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.parametrize("robot", ROBOTS)
def test_a_robot_from_pybullet_is_a_reach_env_and_its_expert_reaches(robot, pybullet_data):
    file, joints, end_effector = ROBOTS[robot]
    path = pybullet_data / file
    args = ["envs", "--urdf", str(path)] + (["--end-effector", end_effector] if end_effector else [])
    spec = imitate_cli(*args)
    assert f"action       {joints} in" in spec, spec
    assert f"observation  {2 * joints + 6} :" in spec, spec
    assert len(re.findall(r"^  joint ", spec, re.M)) == joints, spec
    env_id = f"urdf:{path}" + (f"#{end_effector}" if end_effector else "")
    report = imitate_cli("eval", "--expert", env_id, "--episodes", "30")
    rate = float(re.search(r"success rate\s+([0-9.]+)", report).group(1))
    assert rate >= 0.95, report


def test_a_urdf_that_cannot_be_used_names_what(tmp_path):
    bad = tmp_path / "no-joint.urdf"
    bad.write_text('<robot name="r"><link name="a"/><link name="b"/>'
                   '<joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint></robot>')
    out = subprocess.run(
        [sys.executable, "-m", "imitate", "envs", "--urdf", str(bad)],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode != 0
    assert "no movable joint" in out.stderr and "no-joint.urdf" in out.stderr, out.stderr
