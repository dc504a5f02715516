"""``shield-data report``: a run's training log as PNG plots and a one-screen summary, killed runs included."""

from __future__ import annotations

import json
import pathlib
import pickle

import numpy as np
import pytest
from PIL import Image

from shield_data.cli import main
from shield_data.errors import ConfigError
from shield_data.training.report import (
    INCOMPLETE,
    PLOTS,
    ReportConfig,
    ReportError,
    read_train_log,
    report,
    summary_text,
)
from shield_data.training.run_dir import TRAIN_LOG

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def check_png(path: pathlib.Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000, path
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        w, h = im.size
    assert w >= 800 and h >= 800, (path, im.size)


def offline_rows(n: int = 2) -> list[dict]:
    return [{"phase": "offline", "learner_steps": 500 * (i + 1), "critic_loss": 1.0 / (i + 1),
             "actor_loss": -0.1 * i, "q_mean": 0.2 * i, "wall_s": 1.0 + i} for i in range(n)]


def online_row(i: int, success: bool, steps: int, level: int, rate: float, **extra) -> dict:
    return {"phase": "online", "episode": i, "success": success, "steps": steps, "curriculum_level": level,
            "epsilon": [0.001, 0.001, 0.0005, 0.0], "learner_steps": 1000 + 10 * i, "recent_success": rate,
            "replay": 200 + steps * (i + 1), "critic_loss": 0.5, "actor_loss": -0.3, "q_mean": 0.4,
            "wall_s": 10.0 + 2 * i, **extra}


def write_run(run: pathlib.Path, rows: list[dict], config: dict | None, tail: str = "") -> pathlib.Path:
    run.mkdir(parents=True)
    (run / TRAIN_LOG).write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)
    (run / "progress.jsonl").write_text("")
    if config is not None:
        (run / "config.json").write_text(json.dumps(config, indent=1))
    return run


TRAIN = {"task": "nist-usb", "modality": "pose-ft", "robot": "iiwa", "seed": 3, "window": 4,
         "curriculum": {"levels": 2}}

# Level 0 for episodes 0-2, then level 1 (final); the window (4 final-level episodes) is first full at
# episode 6 (rate 0.75) and first reaches 1.0 at episode 7. Steps 10, 11, ... -> env steps cumulative.
LEGACY = [
    (False, 0, 0.0), (True, 0, 0.0), (True, 0, 0.0),
    (True, 1, 1.0), (False, 1, 0.5), (True, 1, 2 / 3), (True, 1, 0.75), (True, 1, 0.75), (True, 1, 0.75),
    (True, 1, 1.0), (False, 1, 0.75),
]


def legacy_run(tmp_path: pathlib.Path, summary: bool = True, tail: str = "") -> pathlib.Path:
    rows = offline_rows() + [online_row(i, s, 10 + i, lv, r) for i, (s, lv, r) in enumerate(LEGACY)]
    config = {"task": "nist-usb", "modality": "pose-ft", "learner_steps": 1100, "train": TRAIN}
    if summary:
        config["summary"] = {"stop_reason": "online_episodes reached", "replay_size": 400,
                             "replay_source_counts": {"agent": 150, "demo": 250, "correction": 0}}
    return write_run(tmp_path / "run", rows, config, tail)


# ------------------------------------------------------------------------------------------ hand-made runs
def test_a_finished_run_of_the_current_loop(tmp_path) -> None:
    run = legacy_run(tmp_path)
    s = report(ReportConfig(run))
    assert s["plots"] == [str(run / "report" / name) for name in PLOTS.values()]
    for p in s["plots"]:
        check_png(pathlib.Path(p))
    assert s["phases"] == {"offline": 2, "online": 11}
    assert (s["online_episodes"], s["successes"]) == (11, 8)
    assert s["env_steps"] == sum(10 + i for i in range(11))  # no env_steps column: the sum of steps
    assert s["final_rolling_success"] == 0.75 and s["window_fill"] == 4 and s["window"] == 4
    assert s["best_rolling_success"] == 1.0  # the partial window's 1.0 at episode 3 does not count
    assert s["first_target"] == {"episode": 9, "wall_s": 28.0, "env_steps": sum(10 + i for i in range(10))}
    assert s["curriculum_level"] == 1 and s["curriculum_levels"] == 2
    assert s["replay_sources"] == {"agent": 150, "demo": 250, "correction": 0}
    assert s["corrections"] is None and s["learner_steps"] == 1100 and s["wall_s"] == 30.0
    assert (s["task"], s["modality"], s["robot"], s["seed"]) == ("nist-usb", "pose-ft", "iiwa", 3)
    text = summary_text(s)
    lines = text.splitlines()
    assert len(lines) < 25
    assert "task nist-usb  modality pose-ft  robot iiwa  seed 3" in lines
    assert "online episodes: 11, successes 8 (72.7%); 165 env steps, 30.0 s wall" in lines
    assert "rolling success: final 0.750 (window 4/4 at final level), best full window 1.000" in lines
    assert "first rolling >= 99%: 28.0 s wall, 145 env steps (episode 9)" in lines
    assert "corrections: not logged" in lines and "stop: online_episodes reached" in lines
    assert "replay: agent 150, demo 250, correction 0; total 420" in lines


def test_the_new_trainers_optional_columns_and_validations(tmp_path) -> None:
    rows = offline_rows(1)
    for i in range(6):
        src = {"demo": 250, "agent": 30 * (i + 1), "correction": 5 * i}
        rows.append(online_row(i, i != 1, 30, min(i, 2), 0.5, env_steps=100 * (i + 1), action_scale=0.5 + 0.1 * i,
                               corrections=i, correction_steps=5 * i, replay_sources=src, actor_version=i,
                               actor=i % 2))
        if i in (2, 5):
            rows.append({"phase": "validation", "successes": 9 + i // 5, "episodes": 10, "learner_steps": 1000 + i,
                         "wall_s": 11.0 + 2 * i, "passed": i == 5})
    run = write_run(tmp_path / "run", rows, {"train": {**TRAIN, "window": 2, "curriculum": {"levels": 3}}})
    s = report(ReportConfig(run, out=tmp_path / "plots"))
    for name in PLOTS.values():
        check_png(tmp_path / "plots" / name)
    assert s["env_steps"] == 600  # the logged cumulative count wins over the sum of steps (180)
    assert s["corrections"] == 5 and s["correction_steps"] == 25 and s["action_scale"] == pytest.approx(1.0)
    assert s["replay_sources"] == {"demo": 250, "agent": 180, "correction": 25} and s["actors"] == 2
    assert s["validations"] == 2 and s["last_validation"]["passed"] is True
    assert s["first_target"] is None and s["stop_reason"] is None
    lines = summary_text(s).splitlines()
    assert "corrections: 5 (25 steps)" in lines and "first rolling >= 99%: not reached" in lines
    assert "curriculum level: 2 of 0..2, action scale 1" in lines
    assert "validations: 2; last 10/10 (passed) at 1005 learner steps" in lines
    assert f"stop: {INCOMPLETE}" in lines and "actors: 2" in lines


def test_a_killed_runs_partial_last_line_is_skipped(tmp_path) -> None:
    run = legacy_run(tmp_path, summary=False, tail='{"phase": "online", "episode": 11, "succ')
    rows, skipped = read_train_log(run / TRAIN_LOG)
    assert skipped and len(rows) == 13
    s = report(ReportConfig(run))
    assert s["online_episodes"] == 11 and s["skipped_partial_line"]
    assert s["stop_reason"] is None and s["replay_sources"] is None
    text = summary_text(s)
    assert f"stop: {INCOMPLETE}" in text and "skipped a partial last line" in text
    assert "replay: by source not logged; total 420" in text


def test_a_malformed_line_elsewhere_names_the_file_and_line(tmp_path) -> None:
    run = legacy_run(tmp_path)
    lines = (run / TRAIN_LOG).read_text().splitlines(keepends=True)
    lines[4] = '{"phase": "online", oops\n'
    (run / TRAIN_LOG).write_text("".join(lines))
    with pytest.raises(ReportError, match=rf"{TRAIN_LOG}:5: not JSON") as exc:
        report(ReportConfig(run))
    assert exc.value.path == run / TRAIN_LOG and exc.value.line == 5
    assert not (run / "report").exists()
    # a complete (newline-terminated) last line is never a partial one
    (run / TRAIN_LOG).write_text("".join(lines[:4]) + "[1, 2]\n")
    with pytest.raises(ReportError, match=r":5: not a metrics row"):
        read_train_log(run / TRAIN_LOG)


def test_an_absent_or_empty_log_is_an_error_naming_the_file(tmp_path) -> None:
    with pytest.raises(ReportError, match="no training log") as exc:
        report(ReportConfig(tmp_path))
    assert str(tmp_path / TRAIN_LOG) in str(exc.value)
    (tmp_path / TRAIN_LOG).write_text("\n")
    with pytest.raises(ReportError, match=rf"{TRAIN_LOG}: empty"):
        report(ReportConfig(tmp_path))
    err = pickle.loads(pickle.dumps(exc.value))
    assert str(err) == str(exc.value) and err.path == exc.value.path


def test_an_offline_only_run_without_config_still_plots(tmp_path) -> None:
    run = write_run(tmp_path / "run", offline_rows(3), None)
    s = report(ReportConfig(run))
    assert s["online_episodes"] == 0 and s["phases"] == {"offline": 3} and s["learner_steps"] == 1500
    for p in s["plots"]:
        check_png(pathlib.Path(p))
    assert "online episodes: 0, successes 0; 0 env steps, 3.0 s wall" in summary_text(s)


def test_a_non_empty_out_is_refused_before_reading(tmp_path) -> None:
    out = tmp_path / "plots"
    out.mkdir()
    (out / "report_wall.png").write_bytes(b"mine")
    with pytest.raises(ConfigError, match="not empty") as exc:
        report(ReportConfig(tmp_path / "no-run", out=out))  # no run there: the refusal comes first
    assert exc.value.field == "out" and exc.value.value == str(out)
    assert (out / "report_wall.png").read_bytes() == b"mine"


# ------------------------------------------------------------------------------------------------ CLI
def test_the_report_verb(tmp_path, capsys) -> None:
    run = legacy_run(tmp_path)
    assert main(["report", str(run)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) < 25 and out[0] == f"run: {run}" and "stop: online_episodes reached" in out
    assert out[-1] == "plots: " + " ".join(str(run / "report" / n) for n in PLOTS.values())
    assert main(["report", str(run)]) == 2  # report/ now holds the plots: refused, one line
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("shield-data report: error: --out=") and "not empty" in err[0]
    assert main(["report", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r2")]) == 2
    assert f"{tmp_path / 'nowhere' / TRAIN_LOG}: no training log" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ a real run
def test_report_of_a_real_training_run(train_run, tmp_path) -> None:
    """The tiny DDPGfD run (20 offline updates, 2 online episodes): the report matches its log and summary."""
    rows = [json.loads(line) for line in (train_run.dir / TRAIN_LOG).read_text().splitlines()]
    online = [r for r in rows if r["phase"] == "online"]
    s = report(ReportConfig(train_run.dir, out=tmp_path / "rep"))
    for name in PLOTS.values():
        check_png(tmp_path / "rep" / name)
    summ = train_run.summary
    assert s["online_episodes"] == summ["online_episodes"] == len(online) == 2
    assert s["successes"] == summ["online_successes"] == sum(r["success"] for r in online)
    assert s["env_steps"] == int(np.sum([r["steps"] for r in online])) > 0
    assert s["learner_steps"] == summ["learner_steps"] and s["stop_reason"] == summ["stop_reason"]
    assert s["replay_sources"] == {k: v for k, v in summ["replay_source_counts"].items()}
    assert (s["task"], s["modality"], s["robot"], s["seed"]) == ("nist-usb", "pose-ft", "iiwa", 0)
    assert s["window"] == 2 and s["phases"]["offline"] >= 1
    text = summary_text(s)
    assert f"online episodes: 2, successes {summ['online_successes']}" in text
    assert "stop: online_episodes reached" in text
