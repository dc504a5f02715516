"""Bad input to ``train``: each root cause gets a typed one-line error before any work, never a traceback."""

from __future__ import annotations

import json
import pathlib
import shutil

import pyarrow.parquet as pq
import pytest

from shield_data.errors import ConfigError, DatasetError
from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
from shield_data.training.train import train


def _cfg(dataset, out: pathlib.Path, root: pathlib.Path | None = None) -> TrainConfig:
    return TrainConfig(dataset=root or dataset.root, repo_id=dataset.repo_id, out=out,
                       system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                       budget=BudgetConfig(offline_steps=1, online_episodes=0))


def _without_action(dataset, tmp_path: pathlib.Path, *, in_info: bool) -> pathlib.Path:
    """A copy of the fixture dataset whose data files lack the ``action`` column (and, unless ``in_info``,
    whose ``meta/info.json`` no longer declares it)."""
    root = tmp_path / "no-action"
    shutil.copytree(dataset.root, root)
    files = sorted((root / "data").rglob("*.parquet"))
    assert files
    for p in files:
        pq.write_table(pq.read_table(p).drop(["action"]), p)
    if not in_info:
        info = json.loads((root / "meta" / "info.json").read_text())
        del info["features"]["action"]
        (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root


def test_out_pointing_at_a_file_is_a_config_error(dataset, tmp_path) -> None:
    out = tmp_path / "run"
    out.write_text("keep me")
    with pytest.raises(ConfigError, match="out=.*is a file") as exc:
        train(_cfg(dataset, out))
    assert "\n" not in str(exc.value) and str(out) in str(exc.value)
    assert out.read_text() == "keep me"


@pytest.mark.parametrize("in_info", [True, False], ids=["declared-but-absent", "undeclared"])
def test_dataset_without_action_is_a_dataset_error(dataset, tmp_path, in_info) -> None:
    root = _without_action(dataset, tmp_path, in_info=in_info)
    out = tmp_path / "run"
    with pytest.raises(DatasetError, match="action") as exc:
        train(_cfg(dataset, out, root))
    assert "\n" not in str(exc.value) and str(root) in str(exc.value)
    assert not out.exists()  # refused before any work: no run directory


def test_cli_train_bad_inputs_exit_2_with_one_line(dataset, tmp_path, capsys) -> None:
    from shield_data.cli import main

    out_file = tmp_path / "run.txt"
    out_file.write_text("x")
    root = _without_action(dataset, tmp_path, in_info=True)
    for args, what in (([str(dataset.root), str(out_file)], "out"), ([str(root), str(tmp_path / "r2")], "action")):
        rc = main(["train", "--dataset", args[0], "--repo-id", dataset.repo_id, "--out", args[1],
                   "--offline-steps", "1", "--online-episodes", "0"])
        err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("shield-data")]
        assert rc == 2 and len(err) == 1 and what in err[0], err
        assert "Traceback" not in err[0]


def test_out_below_a_file_is_a_config_error(dataset, tmp_path) -> None:
    (tmp_path / "file").write_text("keep me")
    with pytest.raises(ConfigError, match="is a file, not a directory") as exc:
        train(_cfg(dataset, tmp_path / "file" / "run"))
    assert "\n" not in str(exc.value) and (tmp_path / "file").read_text() == "keep me"


def _resized(dataset, tmp_path: pathlib.Path, key: str, k: int) -> pathlib.Path:
    """A copy of the fixture dataset whose ``key`` rows have ``k`` components (zero-padded or cut), in the
    data files and in ``meta/info.json`` alike: a dataset LeRobot opens, of another robot's layout."""
    import numpy as np
    import pyarrow as pa

    root = tmp_path / f"{key}-{k}"
    shutil.copytree(dataset.root, root)
    for p in sorted((root / "data").rglob("*.parquet")):
        t = pq.read_table(p)
        col = t.column(key).combine_chunks()
        rows = col.flatten().to_numpy().reshape(len(col), -1)
        rows = np.concatenate([rows, np.zeros((len(rows), max(0, k - rows.shape[1])), rows.dtype)], 1)[:, :k]
        new = pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), k)
        pq.write_table(t.set_column(t.column_names.index(key), key, new), p)
    info = json.loads((root / "meta" / "info.json").read_text())
    feature = info["features"][key]
    feature["shape"] = [k]
    if feature.get("names"):
        feature["names"] = (list(feature["names"]) + [f"extra_{i}" for i in range(k)])[:k]
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root


@pytest.mark.parametrize("key, k", [("action", 6), ("action", 3), ("observation.state", 17)])
def test_dataset_of_another_layout_is_refused_before_training(dataset, tmp_path, key, k) -> None:
    """Actions the sim cannot take (today: a traceback in the online phase, after the offline work)."""
    root = _resized(dataset, tmp_path, key, k)
    out = tmp_path / "run"
    with pytest.raises(DatasetError, match=key.split(".")[-1]) as exc:
        train(_cfg(dataset, out, root))
    assert "\n" not in str(exc.value) and str(root) in str(exc.value)
    assert not out.exists()


# ------------------------------------------------------------------------------------- a damaged run
def _truncate(path: pathlib.Path) -> None:
    path.write_bytes(path.read_bytes()[:100])


def _narrow_hidden(path: pathlib.Path) -> None:
    cfg = json.loads(path.read_text())
    cfg["ddpg"]["hidden"] = [64, 64]
    path.write_text(json.dumps(cfg))


DAMAGES = {
    "actor weights truncated": ("actor.safetensors", _truncate, "actor.safetensors: not a readable safetensors"),
    "config not JSON": ("config.json", lambda p: p.write_text("{bad"), "config.json: not readable as JSON"),
    "config not an object": ("config.json", lambda p: p.write_text("[1, 2]"), "config.json: not a JSON object"),
    "weights of another shape": ("config.json", _narrow_hidden, "actor.safetensors: does not fit the network"),
}


def _damaged(train_run, tmp_path: pathlib.Path, file: str, damage) -> tuple[pathlib.Path, dict[str, bytes]]:
    run = tmp_path / "run"
    shutil.copytree(train_run.dir, run)
    target = next(run.glob(file)) if "*" in file else run / file
    damage(target)
    return run, {str(p): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("case", list(DAMAGES))
def test_eval_of_a_damaged_run_names_the_file_in_one_line(train_run, tmp_path, capsys, case) -> None:
    from shield_data.cli import main

    file, damage, needle = DAMAGES[case]
    run, before = _damaged(train_run, tmp_path, file, damage)
    assert main(["eval", "--policy", str(run), "--episodes", "1", "--out", str(tmp_path / "ev.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and str(run) in err[0], err
    assert {str(p): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == before
    assert not (tmp_path / "ev.json").exists()


@pytest.mark.parametrize("file, damage, needle", [
    ("config.json", lambda p: p.write_text("{bad"), "config.json: not readable as JSON"),
    ("config.json", lambda p: p.write_text('{"train": {"seed": 0}}'), "config.json: not a training config"),
    ("checkpoint/state.json", lambda p: p.write_text("{"), "state.json: not a checkpoint state"),
    ("checkpoint/learner_*.safetensors", _truncate, "safetensors: not a learner state"),
], ids=["config not JSON", "config of another shape", "state not JSON", "learner state truncated"])
def test_resume_of_a_damaged_run_names_the_file_and_changes_nothing(train_run, tmp_path, capsys, file, damage,
                                                                   needle) -> None:
    from shield_data.cli import main

    run, before = _damaged(train_run, tmp_path, file, damage)
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume=" in err[0] and needle in err[0], err
    assert {str(p): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == before
