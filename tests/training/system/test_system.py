"""The learning system with real processes and real files: the asynchronous actor/learner, the synchronous
loop's reproducibility, liveness (a killed, a stalled actor; a dead learner), Ctrl-C and resume after
kill -9, corrections flowing into the replay and the dataset, and both curricula in the logs.

Subprocess runs are driven by a small script calling ``train()``, so signals hit real processes; actor
processes are found by their command line in /proc.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from run_helpers import assert_books_match_the_logs, config, readable_logs, reports, small  # noqa: E402
from safetensors.torch import load_file

from shield_data import schema
from shield_data.logs import read_episode
from shield_data.schema import ActionSource
from shield_data.training.config import TrainConfig
from shield_data.training.run_dir import TRAIN_LOG
from shield_data.training.train import train

ACTOR_MODULE = "shield_data.training.system.actor_process"
WALL_KEYS = {"wall_s", "seconds", "cpu_s", "t"}

SCRIPT = """
import json, pathlib, sys
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.config import TrainConfig
from shield_data.training.train import train

kw = json.loads(sys.argv[1])
kw["ddpg"] = DDPGConfig(**kw.pop("ddpg"))
kw["curriculum"] = CurriculumConfig(**kw.pop("curriculum"))
summary = train(TrainConfig.from_flat(kw))
print("SUMMARY " + json.dumps(summary), flush=True)
"""


def start(tmp_path: pathlib.Path, kw: dict) -> tuple[subprocess.Popen, pathlib.Path]:
    """``train()`` in a subprocess of its own process group; its output goes to a file."""
    script = tmp_path / "train_script.py"
    script.write_text(SCRIPT)
    out = tmp_path / f"train_{kw['seed']}_{time.monotonic_ns()}.out"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1"}
    with open(out, "wb") as fh:
        proc = subprocess.Popen([sys.executable, str(script), json.dumps(kw)], stdout=fh, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, preexec_fn=_terminal_sigint)
    return proc, out


def _terminal_sigint() -> None:
    """The child takes SIGINT as from a terminal, even where this test runs under a shell that started it in
    the background with SIGINT ignored (which the child would inherit, and train on through our Ctrl-C)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def module_pids(module: str, run_dir: pathlib.Path) -> list[int]:
    """Live processes running ``python -m module`` on ``run_dir`` (by their command line; zombies have none)."""
    pids = []
    for d in pathlib.Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if module.encode() in args and str(run_dir).encode() in args:
            pids.append(int(d.name))
    return sorted(pids)


def actor_pids(run_dir: pathlib.Path) -> list[int]:
    """Live actor processes of a run."""
    return module_pids(ACTOR_MODULE, run_dir)


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None, out: pathlib.Path | None = None):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        got = cond()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the training process exited ({proc.returncode}) waiting for {what}:\n"
                        + (out.read_text()[-4000:] if out else ""))
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}" + (f":\n{out.read_text()[-4000:]}" if out else ""))


def log_files(run_dir: pathlib.Path) -> dict[str, tuple[int, int]]:
    """Every online log's (size, mtime_ns): what "no log overwritten" compares."""
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted((run_dir / "online_logs").glob("*.mcap"))}


def logged_steps(run_dir: pathlib.Path) -> int:
    """Steps of every online log the replay should hold (readable, not sim-faulted)."""
    return sum(ep.num_steps for _, ep in readable_logs(run_dir) if not ep.meta.get("sim_fault"))


def train_rows(run_dir: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / TRAIN_LOG).read_text().splitlines()]


def online_rows(run_dir: pathlib.Path) -> list[dict]:
    return [r for r in train_rows(run_dir) if r.get("phase") == "online"]


def end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


# --------------------------------------------------------------------------------------- async runs
@pytest.fixture(scope="module")
def corrected_run(dataset, tmp_path_factory):
    """Async, one actor, the scripted corrector with a budget of 1, the action curriculum from 0.25."""
    out = tmp_path_factory.mktemp("system") / "corrected"
    kw = small(dataset, out, corrector="scripted", correction_budget=1,
               curriculum={"start_fraction": 0.25, "action_scale_start": 0.25})
    return out, train(config(kw))


@pytest.fixture(scope="module")
def two_actor_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("system") / "two_actors"
    return out, train(config(small(dataset, out, actors=2, online_episodes=4)))


@pytest.mark.parametrize("which", ["corrected_run", "two_actor_run"])
def test_async_run_logs_every_episode_with_its_weight_version(which, request, dataset) -> None:
    out, summary = request.getfixturevalue(which)
    n_actors = 2 if which == "two_actor_run" else 1
    assert summary["mode"] == "async" and summary["actors"] == n_actors and summary["actor_restarts"] == 0
    logs = list(readable_logs(out))
    rows = reports(out)
    assert len(logs) == len(rows) == summary["online_episodes"] >= 3
    by_name = {r["path"]: r for r in rows}
    for p, ep in logs:
        assert ep.complete and p.name in by_name
        row = by_name[p.name]
        assert isinstance(ep.meta["weights_version"], int) and ep.meta["weights_version"] >= 1
        assert ep.meta["weights_version"] == row["version"]
        assert ep.meta["actor"] == row["actor"] == row["index"] % n_actors
        assert ep.meta["episode_index"] == row["index"]
    assert {r["actor"] for r in rows} == set(range(n_actors))
    # every received episode is in the replay, after the dataset
    assert summary["replay_size"] == dataset.logs.steps + logged_steps(out)
    assert_books_match_the_logs(out, summary)
    assert summary["env_steps"] == sum(ep.num_steps for _, ep in logs)
    assert len(online_rows(out)) >= 1
    assert not actor_pids(out)  # every actor process is gone


@pytest.mark.parametrize("which", ["corrected_run", "two_actor_run"])
def test_the_async_learner_never_trains_ahead_of_its_env_steps(which, request) -> None:
    """The rate limiter's learner side: no online update before the first episode is received (the actors
    were starting), and never more than ``updates_per_step`` (1) per env step received."""
    out, summary = request.getfixturevalue(which)
    cfg = json.loads((out / "config.json").read_text())["train"]
    rows = online_rows(out)
    assert rows[0]["learner_steps"] == cfg["offline_steps"]
    assert all(r["learner_steps"] - cfg["offline_steps"] <= r["env_steps"] for r in rows)
    assert summary["learner_steps"] - cfg["offline_steps"] <= summary["env_steps"]


def test_corrections_flow_into_the_replay_and_the_dataset(corrected_run, tmp_path) -> None:
    from shield_data.converters import convert_logs
    from shield_data.datasets import load_dataset

    out, summary = corrected_run
    logs = list(readable_logs(out))
    corr = [ep.source == int(ActionSource.CORRECTION) for _, ep in logs]
    n_corr = int(sum(c.sum() for c in corr))
    assert summary["corrections"] > 0 and summary["correction_steps"] == n_corr > 0
    assert summary["replay_source_counts"]["correction"] == n_corr
    assert summary["replay_source_counts"]["agent"] == sum(ep.num_steps for _, ep in logs) - n_corr
    # the budget caps takeovers exactly, however far the actor runs ahead of the learner's books
    assert summary["corrections"] == 1
    assert online_rows(out)[-1]["corrections"] == summary["corrections"]

    root = tmp_path / "online_ds"
    convert_logs(out / "online_logs", repo_id="local/online", root=root)
    ds = load_dataset("local/online", root).hf_dataset.with_format("numpy")
    flag = np.asarray(ds[schema.IS_INTERVENTION]).reshape(-1).astype(bool)
    ep_index = np.asarray(ds["episode_index"]).reshape(-1)
    assert flag.size == sum(c.size for c in corr)
    for k, c in enumerate(corr):  # the dataset keeps the logs' order
        np.testing.assert_array_equal(flag[ep_index == k], c)
    assert int(flag.sum()) == n_corr


def test_both_curricula_reach_the_logs(corrected_run) -> None:
    from shield_data.sim_collect.tasks import get_task

    out, _ = corrected_run
    eps = np.asarray(get_task("nist-usb").epsilon) * 0.25  # the task curriculum's first level
    logs = list(readable_logs(out))
    for _, ep in logs:
        assert ep.meta["action_scale"] == pytest.approx(0.25)
        np.testing.assert_allclose(ep.meta["epsilon"], eps)
        assert ep.meta["curriculum_level"] == 0
    rows = online_rows(out)
    assert rows
    for r in rows:
        assert r["action_scale"] == pytest.approx(0.25)
        np.testing.assert_allclose(r["epsilon"], eps)
        assert r["curriculum_level"] == 0


# ------------------------------------------------------------------------------------ reproducibility
def test_sync_runs_are_bit_reproducible(dataset, tmp_path) -> None:
    outs, summaries = [], []
    for k in range(2):
        out = tmp_path / f"sync_{k}"
        summaries.append(train(config(small(dataset, out, sync=True, online_episodes=2, offline_steps=20,
                                            corrector="scripted"))))
        outs.append(out)
    a, b = (load_file(str(o / "actor.safetensors")) for o in outs)
    assert a.keys() == b.keys() and all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in WALL_KEYS} for r in rows]

    ra, rb = (strip(train_rows(o)) for o in outs)
    assert ra == rb and any(r.get("phase") == "online" for r in ra)
    assert summaries[0]["mode"] == "sync"
    sa, sb = ({k: v for k, v in s.items() if k not in WALL_KEYS | {"online_s"}} for s in summaries)
    sa["validations"], sb["validations"] = strip(sa["validations"]), strip(sb["validations"])
    assert sa == sb and sa["validations"]
    for name in ("episode_000000.mcap", "episode_000001.mcap"):
        ea, eb = (read_episode(o / "online_logs" / name) for o in outs)
        np.testing.assert_array_equal(ea.action, eb.action)
        np.testing.assert_array_equal(ea.state(), eb.state())


# ------------------------------------------------------------------------------------------- liveness
def test_liveness_then_resume_after_kill_9(dataset, tmp_path) -> None:
    """A killed actor is restarted, a stalled one replaced, a dead learner stops its actors; the run then
    resumes from its checkpoint with every logged interaction in the replay and no log overwritten."""
    run = tmp_path / "live"
    kw = small(dataset, run, online_episodes=7, heartbeat_deadline_s=6.0)
    proc, out = start(tmp_path, kw)
    try:
        n_reports = lambda: len(reports(run))  # noqa: E731
        first = wait_for(lambda: actor_pids(run), 90, "the actor process", proc, out)
        assert len(first) == 1
        wait_for(lambda: n_reports() >= 1, 90, "a first episode", proc, out)

        # kill -9 an actor mid-run: it is restarted and rejoins
        os.kill(first[0], signal.SIGKILL)
        second = wait_for(lambda: [p for p in actor_pids(run) if p != first[0]], 30, "a restarted actor", proc, out)
        before = log_files(run)  # the killed actor's logs (one maybe torn) stay as they are
        seen = n_reports()
        wait_for(lambda: n_reports() > seen, 60, "an episode from the restarted actor", proc, out)

        # stall it (SIGSTOP): killed and replaced after the heartbeat deadline
        os.kill(second[0], signal.SIGSTOP)
        t_stop = time.monotonic()
        wait_for(lambda: [p for p in actor_pids(run) if p not in (first[0], second[0])], 60,
                         "the stalled actor's replacement", proc, out)
        assert time.monotonic() - t_stop >= 5.0  # not before the deadline (6 s, heartbeats every 0.5 s)
        assert not os.path.exists(f"/proc/{second[0]}/cmdline") or second[0] not in actor_pids(run)
        seen = n_reports()
        wait_for(lambda: n_reports() > seen, 60, "an episode from the replacement", proc, out)
        assert '"online"' in (run / TRAIN_LOG).read_text()

        # kill -9 the learner: its actors stop by themselves within seconds
        assert proc.poll() is None, out.read_text()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        wait_for(lambda: not actor_pids(run), 10, "the actors to stop after the learner died")
    finally:
        end(proc)
        for p in actor_pids(run):
            os.kill(p, signal.SIGKILL)
    events = (run / "progress.jsonl").read_text()
    assert events.count("restarting it") >= 2 and "stalled: no heartbeat" in events and "exited with code -9" in events
    for name, stat in before.items():
        assert log_files(run)[name] == stat, name  # not overwritten by the restarted actors
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["actor_restarts"] >= 1  # the checkpoint may predate the last restart's first episode
    done_at_kill = state["episodes"]
    assert 2 <= done_at_kill < 7
    killed = log_files(run)
    rows_before = (run / TRAIN_LOG).read_text()

    summary = train(TrainConfig(resume=run))
    assert summary["online_episodes"] == 7 > done_at_kill  # indices 0..6, however many actors died
    assert summary["mode"] == "async" and summary["actor_restarts"] >= state["actor_restarts"]
    after = log_files(run)
    for name, stat in killed.items():
        assert after[name] == stat, name  # resume wrote no log over an old one
    # every index 0..6 logged once; the resumed actors log the ones missing at the kill (none when the actors
    # had run all seven before the learner died: on a busy machine they run ahead of its books)
    assert sorted(after) == [f"episode_{i:06d}.mcap" for i in range(7)]
    # the replay: the dataset plus every logged step (torn logs' whole steps included)
    assert summary["replay_size"] == dataset.logs.steps + logged_steps(run)
    assert_books_match_the_logs(run, summary)
    assert (run / TRAIN_LOG).read_text().startswith(rows_before)  # appended, not rewritten
    assert len(online_rows(run)) > rows_before.count('"online"')
    assert not actor_pids(run)


def test_ctrl_c_leaves_a_resumable_run(dataset, tmp_path) -> None:
    run = tmp_path / "interrupted"
    # enough episodes that the run cannot finish between the second report and the signal
    episodes = 16
    proc, out = start(tmp_path, small(dataset, run, online_episodes=episodes))
    try:
        wait_for(lambda: len(reports(run)) >= 2, 120, "two episodes", proc, out)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in a terminal: the whole foreground group
        proc.wait(60)
    finally:
        end(proc)
    text = out.read_text()
    assert "KeyboardInterrupt" in text and "SUMMARY" not in text
    wait_for(lambda: not actor_pids(run), 10, "the actors to stop")
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    # the episodes the learner had taken in (one may have been reported as the signal came: resume takes it)
    assert 1 <= state["episodes"] < episodes and state["episodes"] <= len(reports(run))
    assert "interrupted: checkpoint saved" in (run / "progress.jsonl").read_text()
    logs_before = log_files(run)
    rows_before = (run / TRAIN_LOG).read_text()

    summary = train(TrainConfig(resume=run))
    assert summary["online_episodes"] == episodes > state["episodes"]
    after = log_files(run)
    assert len(after) > len(logs_before)
    for name, stat in logs_before.items():
        assert after[name] == stat, name
    assert (run / TRAIN_LOG).read_text().startswith(rows_before)
    assert len(online_rows(run)) > rows_before.count('"online"')
    assert summary["replay_size"] == dataset.logs.steps + logged_steps(run)
    assert_books_match_the_logs(run, summary)


# ------------------------------------------------------------------------------------------ validator
VALIDATOR_MODULE = "shield_data.training.system.validator"


def test_async_validation_runs_beside_the_learner(dataset, tmp_path) -> None:
    """The asynchronous loop hands a validation to the validator process: the learner keeps updating
    meanwhile, the pass ships the snapshot that was validated (not the learner's later weights), and the
    process's rounds are what the in-place validation gives for those weights on those seed blocks."""
    from shield_data.training.run_dir import RunDir
    from shield_data.training.system.actor_spec import ActorSpec, build_actor
    from shield_data.training.system.transport import WeightStore, read_reports
    from shield_data.training.system.validator import run_round

    out = tmp_path / "aside"
    # the episode cap only has to outlast the validator's start (imports, its sim): the verdict stops the run
    s = train(config(small(dataset, out, online_episodes=2000, validate_at=0.0, target_success=0.0,
                           validation_episodes=3, validation_rounds=2)))
    assert s["stop"] == "target" and s["mode"] == "async"
    vals = s["validations"]
    assert [v["block"] for v in vals] == [0, 1] and all(v["validator"] and v["passed"] for v in vals)
    verdicts = read_reports(out / "actors" / "validator.jsonl")
    assert len(verdicts) == 1 and [r["block"] for r in verdicts[0]["rounds"]] == [0, 1]
    assert s["learner_steps"] > vals[0]["learner_steps"]  # the learner went on while the validator worked
    shipped = load_file(str(out / "actor.safetensors"))
    validated = load_file(str(out / "checkpoint" / "best_validated_actor.safetensors"))
    requested, meta = WeightStore(out / "live" / "validation.safetensors").read()
    for k in shipped:
        np.testing.assert_array_equal(shipped[k].numpy(), validated[k].numpy())
        np.testing.assert_array_equal(shipped[k].numpy(), requested[k].numpy())
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    final = load_file(str(out / "checkpoint" / state["learner"]))
    assert any(not np.array_equal(final[f"actor/{k}"].numpy(), shipped[k].numpy()) for k in shipped)
    actor = build_actor(ActorSpec.read(RunDir(out).actor_spec).for_validation())
    actor.load_weights(shipped)
    req = meta["control"]
    for r in verdicts[0]["rounds"]:
        assert run_round(actor, seed=0, block=r["block"], episodes=3, need=req["need"], early_stop=True,
                         options=req["options"]) == (r["successes"], r["episodes"])
    assert not module_pids(VALIDATOR_MODULE, out)  # ended with the run


def test_a_killed_validator_is_restarted_and_its_verdict_still_comes(dataset, tmp_path) -> None:
    import threading

    out = tmp_path / "killed"
    killed: list[int] = []

    def kill_the_first_validator() -> None:
        t = time.monotonic()
        while time.monotonic() - t < 120:
            pids = module_pids(VALIDATOR_MODULE, out)
            if pids:  # at once: it is still importing, far from a verdict
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
                return
            time.sleep(0.01)

    watcher = threading.Thread(target=kill_the_first_validator, daemon=True)
    watcher.start()
    s = train(config(small(dataset, out, online_episodes=2000, validate_at=0.0, target_success=0.0,
                           validation_episodes=3)))
    watcher.join(5)
    assert killed and s["stop"] == "target"
    assert "validator exited with code -9; restarting it" in (out / "progress.jsonl").read_text()
    assert [v["validator"] for v in s["validations"]] == [True]
