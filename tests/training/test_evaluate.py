"""Evaluation: the Wilson interval, the RESULTS schema, policy resolution, the table and the JSON writer."""

from __future__ import annotations

import json
import math

import pytest

from shield_data.errors import ConfigError, PolicyError, ShieldDataError
from shield_data.logs import list_episode_logs, read_episode
from shield_data.training.acting.policy import ActorPolicy, resolve_policy
from shield_data.training.evaluate import (
    EvalConfig,
    evaluate_policy,
    results_table,
    wilson_interval,
    write_results,
)

RESULT_KEYS = {
    "task",
    "condition",
    "policy",
    "episodes",
    "successes",
    "success_rate",
    "wilson95",
    "insertion_time_s",
    "epsilon",
    "seed",
    "sim_faults",
    "per_episode",
}


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        (0, 10, 0.0, 0.27753),
        (10, 10, 0.72247, 1.0),
        (5, 10, 0.23659, 0.76341),
        (1, 20, 0.00889, 0.23612),
        (190, 200, 0.91039, 0.97262),
    ],
)
def test_wilson_interval_known_values(k, n, lo, hi) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=5e-5)


def test_wilson_interval_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / (10 + 1.959964**2))
    for n in (1, 7, 50):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n + 1e-12 and k / n - 1e-12 <= hi <= 1.0


def test_evaluate_policy_result(make_env, task, tmp_path) -> None:
    policy, pid = resolve_policy("scripted", task)
    res = evaluate_policy(make_env(), policy, episodes=4, seed=3, policy_id=pid, log_dir=tmp_path / "logs")
    assert set(res) == RESULT_KEYS
    assert res["task"] == "nist-usb" and res["policy"] == "scripted" and res["episodes"] == 4
    assert res["condition"] == "perturbation"
    assert res["successes"] == sum(e["success"] for e in res["per_episode"])
    assert res["success_rate"] == res["successes"] / 4
    assert res["wilson95"] == list(wilson_interval(res["successes"], 4))
    times = [e["time_s"] for e in res["per_episode"] if e["success"]]
    assert res["insertion_time_s"]["mean"] == pytest.approx(sum(times) / len(times))
    assert set(res["insertion_time_s"]) == {"mean", "median"}
    assert res["epsilon"] == list(task.epsilon) and res["seed"] == 3 and res["sim_faults"] == 0
    for e in res["per_episode"]:
        assert e["time_s"] == pytest.approx(e["steps"] / task.control_hz)
    logs = list_episode_logs(tmp_path / "logs")
    assert len(logs) == 4
    assert [read_episode(p).num_steps for p in logs] == [e["steps"] for e in res["per_episode"]]
    again = evaluate_policy(
        make_env(), resolve_policy("scripted", task)[0], episodes=4, seed=3, policy_id=pid
    )
    assert again["per_episode"] == res["per_episode"]  # same seeds, same episodes
    json.dumps(res)


def test_evaluate_without_successes(make_env, task) -> None:
    class Idle:
        name = "idle"

        def reset(self, rng, info):
            pass

        def act(self, obs, info):
            import numpy as np

            from shield_data.schema import ActionSource

            return np.zeros(4, np.float32), ActionSource.AGENT

    res = evaluate_policy(make_env(task.replace(episode_s=0.5)), Idle(), episodes=2, seed=0, policy_id="idle")
    assert res["successes"] == 0 and res["insertion_time_s"] == {"mean": None, "median": None}
    assert res["wilson95"][0] == 0.0
    assert "idle" in results_table([res])


def test_resolve_policy(task, train_run, tmp_path) -> None:
    for name in ("scripted", "spiral"):
        policy, pid = resolve_policy(name, task)
        assert pid == name == policy.name
    policy, pid = resolve_policy(str(train_run.dir), task)
    assert isinstance(policy, ActorPolicy) and pid == f"ddpgfd:{train_run.dir.resolve()}"
    with pytest.raises(PolicyError, match="neither 'scripted', 'spiral' nor an existing run directory"):
        resolve_policy(str(tmp_path / "nope"), task)
    with pytest.raises(PolicyError, match="trained on task 'nist-usb'"):
        resolve_policy(str(train_run.dir), task.replace(name="other"))


def test_evaluate_a_trained_run(make_env, task, train_run) -> None:
    policy, pid = resolve_policy(str(train_run.dir), task)
    res = evaluate_policy(make_env(), policy, episodes=2, seed=0, policy_id=pid)
    assert set(res) == RESULT_KEYS and res["episodes"] == 2 and res["sim_faults"] == 0


def test_results_table_and_writer(tmp_path) -> None:
    res = {
        "task": "nist-usb",
        "policy": "spiral",
        "episodes": 10,
        "successes": 9,
        "success_rate": 0.9,
        "wilson95": list(wilson_interval(9, 10)),
        "insertion_time_s": {"mean": 2.5, "median": 2.25},
    }
    table = results_table([res, {**res, "policy": "x" * 40}]).splitlines()
    assert table[0].split()[:3] == ["policy", "task", "k/n"]
    assert "spiral" in table[2] and "9/10" in table[2] and "90.0%" in table[2] and "2.50s" in table[2]
    assert table[3].startswith("…") and len(table[3].split()[0]) == 28
    out = tmp_path / "sub" / "RESULTS.json"
    write_results(res, out)
    assert json.loads(out.read_text()) == res
    assert [p.name for p in out.parent.iterdir()] == ["RESULTS.json"]
    with pytest.raises(ShieldDataError, match="exists already"):
        write_results(res, out)


def test_eval_config_validation() -> None:
    with pytest.raises(ConfigError, match="episodes"):
        EvalConfig(policy="scripted", episodes=0)
    assert math.isclose(EvalConfig(policy="scripted").episodes, 200)


def test_evaluate_policy_emits_stage_events(make_env, task) -> None:
    from shield_data.progress import StageAdvanced, StageFinished, StageStarted

    got: list = []
    policy, pid = resolve_policy("scripted", task)
    evaluate_policy(make_env(task.replace(episode_s=0.3)), policy, episodes=2, seed=0, policy_id=pid,
                    progress=got.append)
    stage = f"eval {pid}"
    assert got == [StageStarted(stage, total=2, unit="ep"), StageAdvanced(stage, done=1, total=2),
                   StageAdvanced(stage, done=2, total=2), StageFinished(stage)]
