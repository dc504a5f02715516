"""Parallel seeds: a seed ended early by the population leaves through Python, releasing its semaphores."""

from __future__ import annotations

import json
import os
import subprocess
import sys

SCRIPT = '''
import multiprocessing, pathlib, sys, time
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.config import TrainConfig
from shield_data.training import population

if __name__ == "__main__":
    out = pathlib.Path(sys.argv[1])
    cfg = TrainConfig.from_flat(dict(sync=True, validation_episodes=0, dataset=pathlib.Path(sys.argv[2]), repo_id=sys.argv[3],
                                     out=out, offline_steps=2, online_episodes=10000, window=10000, online_minutes=5,
                                     log_online=False, curriculum=CurriculumConfig(start_fraction=1.0)))
    p = multiprocessing.get_context("spawn").Process(target=population._child, args=(cfg,), daemon=True)
    p.start()
    t0 = time.time()
    log = out / "train_log.jsonl"
    while time.time() - t0 < 120 and not (log.exists() and '"online"' in log.read_text()):
        time.sleep(0.1)
    p.terminate()  # what train_population does to the seeds that lost
    p.join()
    print("exitcode", p.exitcode)
'''


def test_a_terminated_seed_exits_cleanly(tmp_path, dataset) -> None:
    script = tmp_path / "term.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run([sys.executable, str(script), str(tmp_path / "run"), str(dataset.root), dataset.repo_id],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert "exitcode 143" in r.stdout, (r.stdout, r.stderr)  # SystemExit from the SIGTERM handler, not -15
    assert "leaked semaphore" not in r.stderr
    assert '"online"' in (tmp_path / "run" / "train_log.jsonl").read_text()


def test_event_tail_reads_only_complete_lines(tmp_path) -> None:
    from shield_data.progress import Note, to_dict
    from shield_data.training.population import _EventTail

    path = tmp_path / "progress.jsonl"
    tail = _EventTail(path)
    assert tail.read() == []  # not created yet
    line = json.dumps(to_dict(Note("a"))) + "\n"
    path.write_text(line + line[:10])
    assert tail.read() == [Note("a")]
    with open(path, "a") as fh:
        fh.write(line[10:] + "not json\n")
    assert tail.read() == [Note("a")] and tail.read() == []


def test_reached_target_is_the_typed_stop() -> None:
    from shield_data.training.population import reached_target

    assert reached_target({"stop": "target", "stop_reason": "recent success 1.00 >= 0.99"})
    assert not reached_target({"stop": "time", "stop_reason": "recent success"})  # no prefix matching
    assert not reached_target(None) and not reached_target({})


def test_population_forwards_typed_events_and_picks_by_stop_reason(tmp_path, dataset) -> None:
    from shield_data.progress import Note, StopReason, TrainFinished, TrainProgress
    from shield_data.training.acting.curriculum import CurriculumConfig
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.population import train_population

    got: list = []
    base = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "runs",
                       log_online=False, curriculum=CurriculumConfig(start_fraction=1.0),
                       system=SystemConfig(sync=True),
                       validation=ValidationConfig(validation_episodes=0, window=1, target_success=0.0),
                       budget=BudgetConfig(offline_steps=2, online_episodes=3))
    run, summaries = train_population(base, [5, 6], progress=got.append, poll_s=0.2)
    seed = next(s for s in (5, 6) if run == base.out / f"seed_{s}")
    assert summaries[seed]["seed"] == seed and summaries[seed]["stop"] == StopReason.TARGET.value
    finished = [e for e in got if isinstance(e, TrainFinished)]
    assert seed in {e.seed for e in finished} and all(e.stop_reason is StopReason.TARGET for e in finished)
    ticks = [e for e in got if isinstance(e, TrainProgress)]
    assert {e.seed for e in ticks} <= {5, 6} and seed in {e.seed for e in ticks}
    notes = [e.text for e in got if isinstance(e, Note)]
    assert notes and all(t.startswith(("seed 5: ", "seed 6: ")) for t in notes)


ORPHAN_SCRIPT = '''
import pathlib, sys
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.config import TrainConfig
from shield_data.training.population import train_population

if __name__ == "__main__":
    cfg = TrainConfig.from_flat(dict(sync=True, validation_episodes=0, dataset=pathlib.Path(sys.argv[2]),
                                     repo_id=sys.argv[3], out=pathlib.Path(sys.argv[1]), offline_steps=2,
                                     online_episodes=10000, window=10000, online_minutes=5, log_online=False,
                                     curriculum=CurriculumConfig(start_fraction=1.0)))
    train_population(cfg, [5, 6], poll_s=0.2)
'''


def test_seeds_stop_resumably_when_the_population_is_killed(tmp_path, dataset) -> None:
    """A kill -9 of the process running the seeds (``shield-data demo``): each seed notices, checkpoints,
    says so, and exits, instead of training on for its whole budget."""
    import signal
    import time

    from shield_data.training.run_dir import PROGRESS_LOG, TRAIN_LOG

    script, out = tmp_path / "population.py", tmp_path / "runs"
    script.write_text(ORPHAN_SCRIPT)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    parent = subprocess.Popen([sys.executable, str(script), str(out), str(dataset.root), dataset.repo_id], env=env,
                              start_new_session=True)
    runs = [out / "seed_5", out / "seed_6"]

    def has(path, text: str) -> bool:
        return path.exists() and text in path.read_text()

    try:
        deadline = time.monotonic() + 180
        while not all(has(r / TRAIN_LOG, '"online"') for r in runs) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert all(has(r / TRAIN_LOG, '"online"') for r in runs), "the seeds never went online"
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 60
        while not all(has(r / PROGRESS_LOG, "interrupted: checkpoint saved") for r in runs) and (
                time.monotonic() < deadline):
            time.sleep(0.2)
        assert all(has(r / PROGRESS_LOG, "interrupted: checkpoint saved") for r in runs)
        sizes = [(r / TRAIN_LOG).stat().st_size for r in runs]
        time.sleep(1.5)
        assert [(r / TRAIN_LOG).stat().st_size for r in runs] == sizes  # no seed trains on
        assert all((r / "checkpoint" / "state.json").is_file() for r in runs)  # each one resumable
    finally:
        try:
            os.killpg(parent.pid, signal.SIGKILL)  # the seeds too, should the test fail
        except ProcessLookupError:
            pass
