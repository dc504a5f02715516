"""Frozen behaviour of the default task: nist-usb, condition ``perturbation``, modality ``pose-ft``.

The training demo depends on these exact dynamics, observations and reset distribution. The golden file
holds three seeded scripted-demonstrator episodes recorded before the task suite was added; the env must
reproduce every observation, state, reward and flag bit for bit from the recorded actions, and the
demonstrator must choose the same actions. Regenerate only on purpose:
``python tests/sim_collect/test_regression_nist_usb.py`` (it refuses to overwrite the file).
"""

from __future__ import annotations

import pathlib

import numpy as np

GOLDEN = pathlib.Path(__file__).with_name("data") / "nist_usb_perturbation_pose_ft.npz"
SEEDS = (0, 1, 2)  # episode_seed(0, i)
KEYS = ("obs", "state", "action", "reward", "terminated", "truncated", "reset_q", "hole_rel", "reset_pose")
EPSILON = (0.002, 0.002, 0.001, 0.0)  # the recording's reset distribution: no yaw error
"""Pinned: the recording predates the NIST tasks' yaw error and sensor noise (both off here)."""


def _task():
    from shield_data.sim_collect.tasks import get_task

    task = get_task("nist-usb")  # as recorded: no yaw error, so no yaw alignment by the demonstrator either
    return task.replace(epsilon=EPSILON, demo=tuple(kv for kv in task.demo if kv[0] != "yaw_gain"))


def _record() -> dict[str, np.ndarray]:
    from shield_data.sim_collect.collector import episode_seed
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy

    task = _task()
    env = InsertionEnv(task, "pose-ft", sensor_noise=False)
    out: dict[str, np.ndarray] = {}
    for i in SEEDS:
        seed = episode_seed(0, i)
        policy = make_scripted_policy("scripted", task)
        obs, info = env.reset(seed=seed)
        policy.reset(np.random.default_rng([seed, 1]), info)
        rec = {k: [] for k in KEYS}
        rec["obs"].append(obs)
        rec["state"].append(info["state"])
        rec["reset_q"].append(env.task.reset_q.copy())
        rec["hole_rel"].append(info["hole_rel"])
        rec["reset_pose"].append(np.array(env.episode_meta()["reset_pose"]))
        while True:
            a, _ = policy.act(obs, info)
            obs, r, term, trunc, info = env.step(a)
            rec["action"].append(a)
            rec["obs"].append(obs)
            rec["state"].append(info["state"])
            rec["reward"].append(r)
            rec["terminated"].append(term)
            rec["truncated"].append(trunc)
            if term or trunc:
                break
        for k, v in rec.items():
            out[f"{i}/{k}"] = np.array(v)
        out[f"{i}/seed"] = np.array(seed)
    return out


def _golden() -> dict[str, np.ndarray]:
    with np.load(GOLDEN) as z:
        return dict(z)


def test_env_reproduces_recorded_episodes_bit_for_bit() -> None:
    """Replaying the recorded actions gives the recorded observations (dynamics, reset, observation)."""
    from shield_data.sim_collect.env import InsertionEnv

    gold = _golden()
    env = InsertionEnv(_task(), "pose-ft", sensor_noise=False)
    for i in SEEDS:
        obs, info = env.reset(seed=int(gold[f"{i}/seed"]))
        got = {"obs": [obs], "state": [info["state"]], "reward": [], "terminated": [], "truncated": []}
        np.testing.assert_array_equal(env.task.reset_q, gold[f"{i}/reset_q"][0])
        np.testing.assert_array_equal(info["hole_rel"], gold[f"{i}/hole_rel"][0])
        np.testing.assert_array_equal(env.episode_meta()["reset_pose"], gold[f"{i}/reset_pose"][0])
        for a in gold[f"{i}/action"]:
            obs, r, term, trunc, info = env.step(a)
            for k, v in zip(("obs", "reward", "terminated", "truncated"), (obs, r, term, trunc)):
                got[k].append(v)
            got["state"].append(info["state"])
        for k, v in got.items():
            ref = gold[f"{i}/{k}"]
            arr = np.array(v)
            assert arr.dtype == ref.dtype, (i, k, arr.dtype, ref.dtype)
            np.testing.assert_array_equal(arr, ref, err_msg=f"episode {i} {k}")


def test_gymnasium_default_and_explicit_condition_match_the_recording() -> None:
    """gym.make of the registered id, with the default and the explicit condition, is the same env."""
    import gymnasium

    import shield_data.sim_collect  # noqa: F401

    gold = _golden()
    seed = int(gold["0/seed"])
    acts = gold["0/action"]
    for kwargs in ({}, {"condition": "perturbation", "modality": "pose-ft"}):
        env = gymnasium.make("shield_data/NistUsb-v0", **kwargs, sensor_noise=False).unwrapped
        obs, _ = env.reset(seed=seed, options={"epsilon": EPSILON})
        seq = [obs]
        for a in acts:
            seq.append(env.step(a)[0])
        np.testing.assert_array_equal(np.array(seq), gold["0/obs"], err_msg=str(kwargs))


def test_scripted_demonstrator_chooses_the_recorded_actions() -> None:
    got, gold = _record(), _golden()
    assert sorted(got) == sorted(gold)
    for k in gold:
        np.testing.assert_array_equal(got[k], gold[k], err_msg=k)


if __name__ == "__main__":
    if GOLDEN.exists():
        raise SystemExit(f"{GOLDEN} exists already, not overwriting")
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **_record())
    print(f"wrote {GOLDEN}")
