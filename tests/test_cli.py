"""Smoke tests of every ``shield-data`` verb on tiny budgets, in-process, and its one-line errors."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest
from rerun.chunk import RrdReader

from shield_data.cli import main
from shield_data.logs import list_episode_logs, read_episode
from shield_data.sim_collect.tasks import supported_pairs

RESULTS_KEYS = {"task", "policy", "episodes", "successes", "success_rate", "wilson95", "insertion_time_s"}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def ok(capsys, *argv: str) -> str:
    rc, out, err = run(capsys, *argv)
    assert rc == 0, err
    return out


def check_results(path: pathlib.Path, policy: str, episodes: int) -> dict:
    res = json.loads(path.read_text())
    assert RESULTS_KEYS <= set(res)
    assert res["task"] == "nist-usb" and res["policy"] == policy and res["episodes"] == episodes
    assert 0 <= res["successes"] <= episodes and res["success_rate"] == res["successes"] / episodes
    lo, hi = res["wilson95"]
    assert 0.0 <= lo <= res["success_rate"] <= hi <= 1.0
    assert set(res["insertion_time_s"]) == {"mean", "median"}
    return res


def rrd_entities(path: pathlib.Path) -> set[str]:
    assert path.is_file() and path.stat().st_size > 0
    return {c.entity_path for c in RrdReader(path).stream()}


# ------------------------------------------------------------------------------------------ pipeline
def test_collect_convert_train_eval(tmp_path, capsys) -> None:
    logs, spiral = tmp_path / "logs", tmp_path / "spiral_logs"
    out = ok(
        capsys,
        "collect",
        "--task",
        "nist-usb",
        "--policy",
        "scripted",
        "--episodes",
        2,
        "--seed",
        1,
        "--out",
        logs,
    )
    assert "collected 2 episodes of nist-usb with scripted" in out and str(logs.resolve()) in out
    out = ok(
        capsys,
        "collect",
        "--task",
        "nist-usb",
        "--policy",
        "spiral",
        "--episodes",
        1,
        "--out",
        spiral,
        "--epsilon",
        "0.001,0.001,0.0005,0",
    )
    assert "collected 1 episodes of nist-usb with spiral" in out
    ep = read_episode(list_episode_logs(spiral)[0])
    assert ep.meta["policy"] == "spiral" and ep.meta["epsilon"] == [0.001, 0.001, 0.0005, 0.0]
    assert [p.name for p in list_episode_logs(logs)] == ["episode_000000.mcap", "episode_000001.mcap"]
    frames = sum(read_episode(p).num_steps for p in list_episode_logs(logs))

    ds = tmp_path / "ds"
    out = ok(capsys, "convert", logs, "--repo-id", "local/ds", "--root", ds)
    assert f"wrote 2 episodes, {frames} frames" in out and (ds / "meta" / "info.json").is_file()

    run_dir = tmp_path / "run"
    out = ok(
        capsys,
        "train",
        "--dataset",
        ds,
        "--repo-id",
        "local/ds",
        "--out",
        run_dir,
        "--offline-steps",
        20,
        "--online-episodes",
        2,
        "--online-minutes",
        1,
        "--updates-per-step",
        0.25,
        "--validation-episodes",
        2,
    )
    summary = json.loads(out[: out.rindex("}") + 1])
    assert summary["mode"] == "async" and summary["online_episodes"] == 2
    assert summary["replay_size"] > frames and (run_dir / "actor.safetensors").is_file()
    assert len(list_episode_logs(run_dir / "online_logs")) == summary["online_episodes"]
    # a finished run resumed: nothing more to do, and the command names the run it continued
    out = ok(capsys, "train", "--resume", run_dir)
    assert json.loads(out[: out.rindex("}") + 1])["online_episodes"] == 2 and f"run: {run_dir.resolve()}" in out

    results = tmp_path / "RESULTS_run.json"
    out = ok(capsys, "eval", "--policy", run_dir, "--episodes", 3, "--out", results)
    check_results(results, f"ddpgfd:{run_dir.resolve()}", 3)
    assert "wilson95" in out.splitlines()[0] and str(results.resolve()) in out

    out = ok(capsys, "check", logs)
    assert "0 errors" in out


SUITE_CLI = supported_pairs()


def test_the_suite_is_every_task_and_its_conditions() -> None:
    assert len(SUITE_CLI) == 12 and {t for t, _ in SUITE_CLI} == {"nist-usb", "nist-dsub", "nist-waterproof",
                                                                  "hdmi-moving", "key-lock"}


@pytest.mark.parametrize("task, condition", SUITE_CLI)
def test_every_task_runs_collect_convert_train_eval(task, condition, tmp_path, capsys) -> None:
    """Tiny budgets; the moving HDMI task observes vision-ft, so it goes through pretrain-vae and --vae."""
    from shield_data.sim_collect.tasks import get_task

    vision = get_task(task).modality == "vision-ft"
    logs, ds, run_dir = tmp_path / "logs", tmp_path / "ds", tmp_path / "run"
    ok(capsys, "collect", "--task", task, "--condition", condition, "--policy", "scripted", "--episodes", 2,
       "--out", logs)
    eps = [read_episode(p) for p in list_episode_logs(logs)]
    assert all(e.meta["task"] == task and e.meta["condition"] == condition for e in eps)
    assert bool(eps[0].images) == vision
    ok(capsys, "convert", logs, "--repo-id", "local/ds", "--root", ds)
    extra: list = []
    if vision:
        out = ok(capsys, "pretrain-vae", "--dataset", ds, "--camera", "wrist", "--out", tmp_path / "vae",
                 "--steps", 3, "--latent", 4)
        assert "beta-VAE on" in out
        extra = ["--vae", tmp_path / "vae"]
    out = ok(capsys, "train", "--dataset", ds, "--task", task, "--condition", condition, "--out", run_dir,
             "--offline-steps", 3, "--online-episodes", 1, "--updates-per-step", 0.05, "--sync",
             "--validation-episodes", 0, *extra)
    assert json.loads(out[: out.rindex("}") + 1])["online_episodes"] == 1
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["task"] == task and cfg["condition"] == condition
    assert cfg["modality"] == get_task(task).modality
    online = read_episode(list_episode_logs(run_dir / "online_logs")[0])
    assert online.meta["condition"] == condition and online.meta["modality"] == cfg["modality"]
    res_path = tmp_path / "RESULTS.json"
    ok(capsys, "eval", "--policy", run_dir, "--task", task, "--condition", condition, "--episodes", 1,
       "--out", res_path)
    res = json.loads(res_path.read_text())
    assert res["task"] == task and res["condition"] == condition and res["episodes"] == 1


def test_train_image_modality_without_vae_is_one_line(dataset, tmp_path, capsys) -> None:
    rc, _, err = run(capsys, "train", "--dataset", dataset.root, "--modality", "pose-ft-vision", "--out",
                     tmp_path / "r")
    assert rc == 2 and "--vae" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("policy", ["scripted", "spiral"])
def test_eval_baselines(policy, tmp_path, capsys) -> None:
    out = tmp_path / "RESULTS.json"
    ok(
        capsys,
        "eval",
        "--policy",
        policy,
        "--episodes",
        3,
        "--seed",
        2,
        "--out",
        out,
        "--log-dir",
        tmp_path / "logs",
    )
    res = check_results(out, policy, 3)
    assert res["successes"] >= 2
    assert len(list_episode_logs(tmp_path / "logs")) == 3


def test_eval_and_collect_take_a_spiral_spec(tmp_path, capsys) -> None:
    spec = "spiral:pitch=0.0007,spiral_speed=0.015,max_radius=0.006"
    out = tmp_path / "RESULTS.json"
    ok(capsys, "eval", "--policy", spec, "--episodes", 2, "--seed", 2, "--out", out)
    assert json.loads(out.read_text())["policy"] == spec
    ok(capsys, "collect", "--task", "nist-usb", "--policy", spec, "--episodes", 1, "--out", tmp_path / "logs",
       "--workers", 1)
    assert len(list_episode_logs(tmp_path / "logs")) == 1
    for verb, flag in (("eval", "--out"), ("collect", "--out")):
        rc, _, err = run(capsys, verb, "--task", "nist-usb", "--policy", "spiral:pich=0.001", "--episodes", 1, flag,
                         tmp_path / verb)
        assert rc == 2 and "'pich=0.001'" in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / verb).exists()


def test_view_log_and_dataset(scripted_logs, dataset, tmp_path, capsys) -> None:
    out = ok(capsys, "view", scripted_logs.paths[0], "--save", tmp_path / "log.rrd")
    assert "recording:" in out and f"({scripted_logs.results[0].steps} steps)" in out
    from_log = rrd_entities(tmp_path / "log.rrd")
    out = ok(capsys, "view", dataset.root, "--episode", 1, "--save", tmp_path / "ds.rrd")
    assert f"({scripted_logs.results[1].steps} steps)" in out
    from_ds = rrd_entities(tmp_path / "ds.rrd")
    assert len(from_log) > 5 and len(from_ds) > 5


# ------------------------------------------------------------------------------------------ errors
def error_cases(tmp: pathlib.Path, dataset) -> dict[str, tuple[list, str]]:
    fake = tmp / "fake" / "x.mcap"
    fake.parent.mkdir()
    fake.write_text("this is not an MCAP file")
    taken = tmp / "taken.json"
    taken.write_text("{}")
    return {
        "unknown task": (
            ["collect", "--task", "nist-usb-c", "--policy", "scripted", "--episodes", 1, "--out", tmp / "l"],
            "nist-usb-c",
        ),
        "missing log dir": (
            ["convert", tmp / "no-logs", "--repo-id", "local/x", "--root", tmp / "d"],
            str(tmp / "no-logs"),
        ),
        "non-MCAP file for convert": (
            ["convert", fake.parent, "--repo-id", "local/x", "--root", tmp / "d"],
            str(fake),
        ),
        "non-MCAP file for view": (["view", fake, "--save", tmp / "v.rrd"], str(fake)),
        "missing log for view": (
            ["view", tmp / "gone.mcap", "--save", tmp / "v.rrd"],
            str(tmp / "gone.mcap"),
        ),
        "existing dataset root": (
            ["convert", dataset.logs.dir, "--repo-id", "local/x", "--root", dataset.root],
            str(dataset.root),
        ),
        "missing dataset dir for train": (
            ["train", "--dataset", tmp / "no-ds", "--out", tmp / "run"],
            str(tmp / "no-ds"),
        ),
        "nonexistent policy path": (
            ["eval", "--policy", tmp / "no-run", "--episodes", 1],
            str(tmp / "no-run"),
        ),
        "existing --out for eval": (
            ["eval", "--policy", "scripted", "--episodes", 1, "--out", taken],
            str(taken),
        ),
        "bad --epsilon": (
            [
                "collect",
                "--task",
                "nist-usb",
                "--policy",
                "scripted",
                "--episodes",
                1,
                "--out",
                tmp / "l",
                "--epsilon",
                "0.001,0.001,0.001,-0.1",
            ],
            "epsilon",
        ),
        "bad --repo-id": (
            ["convert", dataset.logs.dir, "--repo-id", "nodash", "--root", tmp / "d"],
            "--repo-id",
        ),
        "bad --episodes": (
            ["collect", "--task", "nist-usb", "--policy", "scripted", "--episodes", 0, "--out", tmp / "l"],
            "--episodes",
        ),
        # errors of the library configs (TrainConfig, EvalConfig) name the flag, not the dataclass field
        "bad train --ddpg.batch-size": (
            ["train", "--dataset", dataset.root, "--out", tmp / "r", "--ddpg.batch-size", 0],
            "error: --ddpg.batch-size=0: ",
        ),
        "bad train --online-episodes": (
            ["train", "--dataset", dataset.root, "--out", tmp / "r", "--online-episodes", -1],
            "error: --online-episodes=-1: ",
        ),
        "bad eval --episodes": (
            ["eval", "--policy", "scripted", "--episodes", 0, "--out", tmp / "e.json"],
            "error: --episodes=0: ",
        ),
    }


CASES = [
    "unknown task",
    "missing log dir",
    "non-MCAP file for convert",
    "non-MCAP file for view",
    "missing log for view",
    "existing dataset root",
    "missing dataset dir for train",
    "nonexistent policy path",
    "existing --out for eval",
    "bad --epsilon",
    "bad --repo-id",
    "bad --episodes",
    "bad train --ddpg.batch-size",
    "bad train --online-episodes",
    "bad eval --episodes",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_exits_2_with_one_line(case, tmp_path, dataset, capsys) -> None:
    argv, needle = error_cases(tmp_path, dataset)[case]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rc, _, err = run(capsys, *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"shield-data {argv[0]}: error: ") and needle in lines[0]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written


def test_malformed_epsilon_is_an_argparse_error(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "collect",
                "--task",
                "nist-usb",
                "--policy",
                "scripted",
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "l"),
                "--epsilon",
                "0.001,0.001",
            ]
        )
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--epsilon '0.001,0.001': expected 4 numbers" in err.strip().splitlines()[-1]
    assert not (tmp_path / "l").exists()


def test_installed_console_script_help() -> None:
    exe = pathlib.Path(sys.executable).parent / "shield-data"
    assert exe.is_file(), exe
    proc = subprocess.run(
        [str(exe), "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: shield-data")
    for verb in ("collect", "convert", "train", "eval", "view", "demo"):
        assert verb in proc.stdout
