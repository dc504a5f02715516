"""``train --executor ray``: the actors as Ray actors feeding the learner in this process.

A local Ray is started inside the module (2 CPUs, loopback only, no dashboard) and shared by the tests; the
launcher joins it rather than starting its own. Weights, episodes and reports move through the run directory
as with subprocess actors (``test_system.py``), so the same checks on the logs and the books apply.
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
import threading
import time

import pytest
import run_helpers  # noqa: E402
from conftest import start_local_ray
from run_helpers import assert_books_match_the_logs, config, readable_logs, reports  # noqa: E402

from shield_data.errors import ConfigError, ShieldDataError
from shield_data.training.system import launchers
from shield_data.training.train import train


def small(dataset, out: pathlib.Path, **kw) -> dict:
    """``run_helpers.small`` without validation episodes."""
    return run_helpers.small(dataset, out, **{"validation_episodes": 0, **kw})


@pytest.fixture(scope="module")
def ray_cluster():
    ray = start_local_ray()
    yield ray
    ray.shutdown()


def _cpus_back(ray, n: float, timeout: float = 20.0) -> bool:
    """Whether the cluster's CPUs are all free again (every Ray actor of the run ended) within ``timeout``."""
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if ray.available_resources().get("CPU", 0) >= n:
            return True
        time.sleep(0.1)
    return False


def test_two_ray_actors_feed_the_learner(ray_cluster, dataset, tmp_path) -> None:
    out = tmp_path / "ray2"
    summary = train(config(small(dataset, out, actors=2, executor="ray", online_episodes=6, validation_episodes=0)))
    assert summary["mode"] == "async" and summary["actors"] == 2 and summary["actor_restarts"] == 0
    logs = list(readable_logs(out))
    rows = reports(out)
    assert len(logs) == len(rows) == summary["online_episodes"] >= 6
    assert {ep.meta["actor"] for _, ep in logs} == {r["actor"] for r in rows} == {0, 1}
    for _, ep in logs:
        assert ep.complete and ep.meta["weights_version"] >= 1 and ep.meta["actor"] == ep.meta["episode_index"] % 2
    assert summary["replay_size"] == dataset.logs.steps + sum(ep.num_steps for _, ep in logs)
    assert_books_match_the_logs(out, summary)
    assert "Ray worker pid" in (out / "actors" / "actor_1.log").read_text()  # the actor's output, in the run dir
    assert _cpus_back(ray_cluster, 2), "the run's Ray actors still hold CPUs after it ended"


def test_a_killed_ray_actor_is_replaced(ray_cluster, dataset, tmp_path, monkeypatch) -> None:
    out = tmp_path / "ray_kill"
    handles: list[launchers.RayActorHandle] = []
    start = launchers.RayLauncher.start

    def recording_start(self, actor_id):
        h = start(self, actor_id)
        handles.append(h)
        return h

    monkeypatch.setattr(launchers.RayLauncher, "start", recording_start)
    killed: dict[str, float | int] = {}

    def killer() -> None:  # once actor 0 has reported an episode, SIGKILL its Ray worker
        t = time.monotonic()
        while time.monotonic() - t < 120:
            if handles and any(r["actor"] == 0 for r in reports(out)):
                pid = handles[0].worker_pid()
                killed["t"], killed["pid"] = time.time(), pid
                os.kill(pid, signal.SIGKILL)
                return
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    summary = train(config(small(dataset, out, actors=1, executor="ray", online_episodes=5, validation_episodes=0,
                                 checkpoint_every=5)))
    th.join(5)
    assert killed, "actor 0 never reported an episode"
    assert summary["actor_restarts"] >= 1 and summary["online_episodes"] >= 5  # and what came in during the stop
    after = [r for r in reports(out) if r["t"] > killed["t"]]
    assert after, "no episode came after the kill"
    assert len(handles) >= 2 and handles[-1].actor is handles[0].actor  # Ray restarted the same actor
    assert handles[-1].worker_pid() != killed["pid"]
    notes = (out / "progress.jsonl").read_text()
    assert "actor 0 exited" in notes and "restarting it" in notes
    assert_books_match_the_logs(out, summary)
    assert _cpus_back(ray_cluster, 2)


def test_the_executor_is_checked(dataset, tmp_path, monkeypatch) -> None:
    with pytest.raises(ConfigError, match="executor"):
        config(small(dataset, tmp_path / "a", executor="slurm"))
    with pytest.raises(ConfigError, match="needs --executor ray"):
        config(small(dataset, tmp_path / "b", ray_address="auto"))
    with pytest.raises(ConfigError, match="--sync"):
        config(small(dataset, tmp_path / "c", executor="ray", sync=True))
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ShieldDataError, match=r"pip install 'shield-data\[ray\]'"):
        config(small(dataset, tmp_path / "d", executor="ray"))


def test_without_ray_the_cli_says_which_extra(dataset, tmp_path, monkeypatch, capsys) -> None:
    from shield_data.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)
    argv = ["train", "--dataset", str(dataset.root), "--repo-id", dataset.repo_id, "--out", str(tmp_path / "r"),
            "--executor", "ray"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "shield-data[ray]" in err
    assert not (tmp_path / "r").exists()
