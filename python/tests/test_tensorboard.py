"""Every run writes TensorBoard event files under `<run>/tensorboard/`: TensorBoard's own
reader (`EventAccumulator`) finds every log.csv column of a reacher DAgger run as a scalar
with log.csv's values, stepped by the dataset's labelled rows (PPO: env steps), the config
as text, and still reads the rest of a file whose last record was torn (a run killed
mid-write). `[run] tensorboard = false` writes none."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import imitate

event_accumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator",
    reason="tensorboard is not installed (python/ci-requirements.txt installs it)",
)

REPO = Path(__file__).resolve().parents[2]


def _reacher(tmp_path: Path, extra: str = "") -> Path:
    config = (REPO / "configs" / "reacher-dagger.toml").read_text()
    for old, new in [
        ("rounds = 5 ", "rounds = 2 "),
        ("steps_per_round = 1000 ", "steps_per_round = 100 "),
        ("episodes = 100 ", "episodes = 10 "),
        ("restarts = 3 ", f"restarts = 3\n{extra}\n#"),
    ]:
        assert old in config, f"configs/reacher-dagger.toml changed shape: {old!r}"
        config = config.replace(old, new)
    path = tmp_path / "tb.toml"
    path.write_text(config)
    return imitate.run(path, actors=1, out=tmp_path / "runs")


def _load(folder: Path):
    acc = event_accumulator.EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def test_tensorboard_reads_every_log_column_of_a_run(tmp_path):
    run = _reacher(tmp_path)
    files = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert len(files) == 1, files
    acc = _load(run / "tensorboard")
    log = imitate.read_log(run)
    tags = set(acc.Tags()["scalars"])
    for column, values in log.items():
        finite = np.isfinite(values)
        if not finite.any():
            assert column not in tags, column  # NaN columns (PPO's, here) have no points
            continue
        events = acc.Scalars(column)
        assert [e.step for e in events] == [int(s) for s in log["samples"][finite]], column
        np.testing.assert_allclose([e.value for e in events], values[finite].astype(np.float32),
                                   rtol=1e-6, err_msg=column)
    spread = acc.Scalars("eval/return_mean_plus_std")
    np.testing.assert_allclose([e.value for e in spread],
                               (log["test_return_mean"] + log["test_return_std"]).astype(np.float32), rtol=1e-5)
    assert len(log["round"]) == 3 and "success_rate" in tags
    # The config, as the text plugin shows it.
    text = acc.Tensors("config")[0].tensor_proto.string_val[0].decode()
    assert 'id = "reacher"' in text

    # A torn last record: the reader keeps every complete one before it.
    data = files[0].read_bytes()
    files[0].write_bytes(data[:-7])
    torn = _load(run / "tensorboard")
    rounds = [e.step for e in torn.Scalars("round")]
    assert rounds == [int(s) for s in log["samples"][:-1]], rounds


def test_tensorboard_false_writes_none(tmp_path):
    run = _reacher(tmp_path, "tensorboard = false")
    assert not (run / "tensorboard").exists()
