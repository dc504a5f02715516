"""Executors: episodes and logs in worker processes and on Ray give exactly the single-process results.

The Ray tests start a local Ray inside the test module (2 CPUs, loopback only, no dashboard) and share it.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import sys

import numpy as np
import pytest
from conftest import start_local_ray

from shield_data.cli import main
from shield_data.executors import ExecutorError, InProcess, LocalPool, RayPool, make_executor
from shield_data.logs import list_episode_logs, read_episode
from shield_data.progress import Note, StageAdvanced
from shield_data.sim_collect.collector import EpisodeSetup, collect
from shield_data.training.evaluate import evaluate_policy, write_results

SETUP = EpisodeSetup(task="nist-usb", policy="scripted", robot="floating")
"""Episodes of the fast robot (the executors do not care which robot runs)."""


def _eval(tmp_path: pathlib.Path, name: str, executor=None, episodes: int = 6, progress=None) -> bytes:
    env, policy = SETUP.build()
    res = evaluate_policy(env, policy, episodes=episodes, seed=5, policy_id="scripted", executor=executor,
                          setup=SETUP, progress=progress)
    write_results(res, tmp_path / f"{name}.json")
    return (tmp_path / f"{name}.json").read_bytes()


def _episodes_equal(a: pathlib.Path, b: pathlib.Path) -> None:
    ea, eb = read_episode(a), read_episode(b)
    assert ea.meta == eb.meta
    for field in ("t_ns", "pose_rel", "pose_abs", "velocity", "wrench", "action", "source", "reward",
                  "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(ea, field), getattr(eb, field), err_msg=field)


def _dataset_files(root: pathlib.Path) -> dict[str, bytes]:
    """Every file of a dataset by relative path, except the card (it names the dataset's directory)."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "README.md"}


def _same_dataset(a: pathlib.Path, b: pathlib.Path) -> None:
    fa, fb = _dataset_files(a), _dataset_files(b)
    assert sorted(fa) == sorted(fb)
    differ = [k for k in fa if fa[k] != fb[k]]
    assert not differ, f"files differ: {differ}"


# ------------------------------------------------------------------------------------- local processes
def test_worker_processes_give_the_single_process_eval_results(tmp_path) -> None:
    events: list = []
    one = _eval(tmp_path, "one")
    two = _eval(tmp_path, "two", LocalPool(workers=2), progress=events.append)
    assert one == two  # RESULTS.json byte for byte
    res = json.loads(two)
    assert res["episodes"] == 6 and len(res["per_episode"]) == 6
    assert [e.done for e in events if isinstance(e, StageAdvanced)] == [1, 2, 3, 4, 5, 6]


def test_worker_processes_write_the_single_process_logs(tmp_path) -> None:
    env, policy = SETUP.build()
    one = collect(env, policy, episodes=4, seed=2, out_dir=tmp_path / "one", policy_id="scripted")
    two = collect(env, policy, episodes=4, seed=2, out_dir=tmp_path / "two", policy_id="scripted",
                  executor=LocalPool(workers=2), setup=SETUP)
    strip = lambda rs: [{**vars(r), "path": r.path.name, "log_cpu_s": None} for r in rs]  # noqa: E731 - a timing
    assert strip(one) == strip(two)
    for a, b in zip(list_episode_logs(tmp_path / "one"), list_episode_logs(tmp_path / "two"), strict=True):
        _episodes_equal(a, b)
    # rerun in workers: the complete logs are kept (resume), the results are the same
    again = collect(env, policy, episodes=4, seed=2, out_dir=tmp_path / "two", policy_id="scripted",
                    executor=LocalPool(workers=2), setup=SETUP)
    assert strip(again) == strip(one)


def test_a_workers_error_is_raised_in_the_parent(tmp_path) -> None:
    from shield_data.errors import LogExistsError

    env, policy = SETUP.build()
    collect(env, policy, episodes=1, seed=9, out_dir=tmp_path / "other", policy_id="scripted")
    (tmp_path / "logs").mkdir()
    shutil.copy(tmp_path / "other" / "episode_000000.mcap", tmp_path / "logs" / "episode_000002.mcap")
    with pytest.raises(LogExistsError, match="episode_000002.mcap"):  # another episode's log: never overwritten
        collect(env, policy, episodes=4, seed=2, out_dir=tmp_path / "logs", policy_id="scripted",
                executor=LocalPool(workers=2), setup=SETUP)


_ORPHAN_CHILD = """
import os, pathlib, sys, time
from shield_data.executors import LocalPool

def setup():
    return None

def work(state, job):
    (pathlib.Path(job["dir"]) / str(os.getpid())).write_text("")
    time.sleep(120)
    return {}

if __name__ == "__main__":
    jobs = [{"dir": sys.argv[1]}] * 2
    for _ in LocalPool(workers=2).map(setup, work, jobs):
        pass
"""


def _no_state() -> None:
    return None


def _slow_or_failing(state, job) -> dict:
    """Job 0 takes a while and then fails; job 1 fails at once; the others succeed."""
    import time

    from shield_data.errors import LogError

    if job["i"] == 0:
        time.sleep(1.0)
    if job["i"] in (0, 1):
        raise LogError(pathlib.Path(f"log_{job['i']}.mcap"), "bad")
    return {"i": job["i"]}


def test_an_ordered_map_raises_the_earliest_failing_jobs_error() -> None:
    """Whichever job fails first in time, an ordered map names the earliest one in job order (a directory of
    bad logs always reports the same file)."""
    from shield_data.errors import LogError

    jobs = [{"i": i} for i in range(4)]
    with pytest.raises(LogError, match="log_0.mcap"):
        list(LocalPool(workers=2).map(_no_state, _slow_or_failing, jobs, ordered=True))


def test_workers_leave_when_their_parent_is_killed(tmp_path) -> None:
    import signal
    import subprocess
    import time

    script, pids = tmp_path / "pool_child.py", tmp_path / "pids"
    script.write_text(_ORPHAN_CHILD)
    pids.mkdir()
    parent = subprocess.Popen([sys.executable, str(script), str(pids)])
    try:
        deadline = time.monotonic() + 120
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        workers = [int(p.name) for p in pids.iterdir()]
        assert len(workers) == 2, "the workers never started their jobs"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()

    def alive(pid: int) -> bool:  # a zombie (exited, not yet reaped by its new parent) counts as gone
        try:
            status = pathlib.Path(f"/proc/{pid}/status").read_text()
        except (FileNotFoundError, ProcessLookupError):
            return False
        return "\nState:\tZ" not in status

    deadline = time.monotonic() + 15
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [w for w in workers if alive(w)]
    for w in left:  # leave nothing behind even when the test fails
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"


def test_a_worker_executor_needs_a_setup(tmp_path) -> None:
    from shield_data.errors import ConfigError

    env, policy = SETUP.build()
    with pytest.raises(ConfigError, match="setup"):
        evaluate_policy(env, policy, episodes=2, seed=0, policy_id="scripted", executor=LocalPool(workers=2))


def test_make_executor() -> None:
    assert isinstance(make_executor("local", workers=1), InProcess)
    assert make_executor("local", workers=3) == LocalPool(workers=3)
    with pytest.raises(ValueError, match="workers"):
        make_executor("local", workers=0)


def test_cli_eval_in_workers_writes_the_single_process_results(tmp_path, capsys) -> None:
    args = ["eval", "--policy", "scripted", "--robot", "floating", "--episodes", "4", "--seed", "1"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "one.json")]) == 0
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two.json")]) == 0
    assert (tmp_path / "one.json").read_bytes() == (tmp_path / "two.json").read_bytes()


def test_cli_convert_in_workers_writes_the_single_process_dataset(scripted_logs, tmp_path, capsys) -> None:
    for n in ("1", "2"):
        assert main(["convert", str(scripted_logs.dir), "--repo-id", "local/usb", "--root", str(tmp_path / n),
                     "--workers", n]) == 0
    a, b = _dataset_files(tmp_path / "1"), _dataset_files(tmp_path / "2")
    prov = "meta/shield_provenance.json"  # it records the command line, which differs by --workers
    assert json.loads(a.pop(prov))["collect"] == json.loads(b.pop(prov))["collect"]
    assert a == b


def test_without_ray_the_error_names_the_extra(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ExecutorError, match=r"pip install 'shield-data\[ray\]'"):
        make_executor("ray")
    assert main(["eval", "--policy", "scripted", "--episodes", "1", "--executor", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "shield-data[ray]" in err


def test_ray_address_needs_the_ray_executor(capsys) -> None:
    assert main(["eval", "--policy", "scripted", "--episodes", "1", "--ray-address", "auto"]) == 2
    assert "needs --executor ray" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_cluster():
    ray = start_local_ray()
    yield ray
    ray.shutdown()


def test_ray_workers_run_at_the_drivers_priority(ray_cluster) -> None:
    """The private Ray a command starts keeps its workers at the driver's niceness (Ray's default is 15,
    which starves them next to any other work on the machine)."""
    def no_state() -> None:  # closures: Ray sends them by value
        return None

    def niceness(state, job) -> dict:
        import os

        return {"nice": os.nice(0)}

    got = [r["nice"] for _, r in RayPool(workers=2).map(no_state, niceness, [{}, {}])]
    assert got == [os.nice(0)] * 2


def test_ray_gives_the_local_eval_results(ray_cluster, tmp_path) -> None:
    events: list = []
    local = _eval(tmp_path, "local", InProcess())
    on_ray = _eval(tmp_path, "ray", RayPool(workers=2), progress=events.append)
    assert local == on_ray
    assert [e.done for e in events if isinstance(e, StageAdvanced)] == [1, 2, 3, 4, 5, 6]


def test_ray_gives_the_local_conversion(ray_cluster, scripted_logs, tmp_path) -> None:
    from shield_data.converters import convert_logs

    local = convert_logs(scripted_logs.dir, repo_id="local/usb", root=tmp_path / "local")
    on_ray = convert_logs(scripted_logs.dir, repo_id="local/usb", root=tmp_path / "ray",
                          executor=RayPool(workers=2))
    assert (local.episodes, local.frames, local.successes) == (on_ray.episodes, on_ray.frames, on_ray.successes)
    _same_dataset(tmp_path / "local", tmp_path / "ray")
    # and appending the same logs again through Ray dedupes them by source hash, as locally
    with pytest.raises(Exception, match="duplicate"):
        convert_logs(scripted_logs.dir, repo_id="local/usb", root=tmp_path / "ray", append=True,
                     executor=RayPool(workers=2))


def test_ray_retries_a_crashed_worker_and_reports_one_that_keeps_failing(ray_cluster, tmp_path) -> None:
    marker = tmp_path / "crashed-once"

    def flaky(state, job):  # a closure: Ray sends it by value
        if job["crash"] == "always" or (job["crash"] == "once" and not os.path.exists(job["marker"])):
            pathlib.Path(job["marker"]).touch()
            os._exit(1)  # the worker process dies mid-task
        return {"twice": 2 * job["x"]}

    notes: list = []
    jobs = [{"x": i, "crash": "once" if i == 1 else "no", "marker": str(marker)} for i in range(3)]
    out = dict(RayPool(workers=2, max_retries=1).map(lambda: None, flaky, jobs, progress=notes.append))
    assert out == {0: {"twice": 0}, 1: {"twice": 2}, 2: {"twice": 4}}
    assert any(isinstance(n, Note) and "job 1 failed" in n.text and "retry 1/1" in n.text for n in notes)
    with pytest.raises(ExecutorError, match=r"1 of 1 jobs failed after 2 attempts"):
        list(RayPool(workers=2, max_retries=1).map(lambda: None, flaky,
                                                    [{"x": 0, "crash": "always", "marker": str(marker)}]))


def test_ray_ordered_map_raises_the_earliest_failing_jobs_error(ray_cluster) -> None:
    from shield_data.errors import LogError

    module = sys.modules[__name__]
    ray_cluster.cloudpickle.register_pickle_by_value(module)  # Ray's workers cannot import this test module
    try:
        jobs = [{"i": i} for i in range(4)]
        with pytest.raises(LogError, match="log_0.mcap"):
            list(RayPool(workers=2).map(_no_state, _slow_or_failing, jobs, ordered=True))
    finally:
        ray_cluster.cloudpickle.unregister_pickle_by_value(module)
