"""The imitate command line, run in this process."""

from __future__ import annotations

import os
from pathlib import Path

from . import _imitate


class RunError(RuntimeError):
    """`imitate.run` failed; the message is the command line's error."""


def cli(args: list[str]) -> int:
    """Runs `imitate ARGS...` in this process and returns its exit status (0 done, 1
    failed, 2 a usage error, 130 interrupted), as the binary would exit. While it runs,
    SIGINT and SIGTERM are the command line's (a Ctrl-C stops a run cleanly); afterwards
    Python's again."""
    return _imitate.cli(["imitate", *map(os.fspath, args)])


def run(
    config: str | os.PathLike,
    *,
    actors: int | None = None,
    name: str | None = None,
    out: str | os.PathLike | None = None,
    seed: int | None = None,
    in_process: bool = False,
    dataset: str | os.PathLike | None = None,
    init_from: str | os.PathLike | None = None,
    bc_dataset: str | os.PathLike | None = None,
    expert: str | os.PathLike | None = None,
    listen: str | None = None,
    secret_file: str | os.PathLike | None = None,
    tls_ca: str | os.PathLike | None = None,
    tls_cert: str | os.PathLike | None = None,
    tls_key: str | os.PathLike | None = None,
) -> Path:
    """`imitate run CONFIG` with the CLI's flags as keywords: the learner, expert and
    actors as processes (this interpreter loading imitate's native module), or threads of
    this process with `in_process=True`. Prints the CLI's progress and summary; returns
    the run directory. Raises RunError with the CLI's message, ValueError for a flag the
    CLI refuses, KeyboardInterrupt when interrupted (the run stops cleanly)."""
    args: list[str] = [os.fspath(config)]
    flags = {
        "--actors": actors,
        "--name": name,
        "--out": out,
        "--seed": seed,
        "--dataset": dataset,
        "--init-from": init_from,
        "--bc-dataset": bc_dataset,
        "--expert": expert,
        "--listen": listen,
        "--secret-file": secret_file,
        "--tls-ca": tls_ca,
        "--tls-cert": tls_cert,
        "--tls-key": tls_key,
    }
    for flag, value in flags.items():
        if value is not None:
            text = str(value) if isinstance(value, int) else os.fspath(value)
            args.append(f"{flag}={text}")
    if in_process:
        args.append("--in-process")
    status, directory, error = _imitate.run(args)
    if status == 0:
        return Path(directory)
    if status == 130:
        raise KeyboardInterrupt(f"imitate run was interrupted ({directory})")
    if status == 2:
        raise ValueError(error)
    where = f" (run directory {directory})" if directory else ""
    raise RunError(f"{error or 'the run failed'}{where}")
