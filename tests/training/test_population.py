"""Parallel seeds: a seed ended early by the population leaves through Python, releasing its semaphores."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = '''
import multiprocessing, pathlib, sys, time
from shield_data.training.curriculum import CurriculumConfig
from shield_data.training.loop import TrainConfig
from shield_data.training import population

if __name__ == "__main__":
    out = pathlib.Path(sys.argv[1])
    cfg = TrainConfig(dataset=pathlib.Path(sys.argv[2]), repo_id=sys.argv[3], out=out, offline_steps=2,
                      online_episodes=10000, window=10000, online_minutes=5, log_online=False,
                      curriculum=CurriculumConfig(start_fraction=1.0))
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
