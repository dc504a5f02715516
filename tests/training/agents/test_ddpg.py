"""The never-evicting n-step replay, the DDPG learner and its checkpoints, and a tiny DDPGfD training run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from shield_data import schema
from shield_data.errors import ConfigError, PolicyError
from shield_data.logs import list_episode_logs, read_episode
from shield_data.schema import ActionSource
from shield_data.sim_collect.observation import get_modality
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner, load_actor
from shield_data.training.config import BudgetConfig, TrainConfig
from shield_data.training.data.replay import UniformReplay
from shield_data.training.train import train

GAMMA, N = 0.5, 3
OBS_DIM, ACT_DIM = 3, 2


def hand_episode(T: int = 5, base: float = 0.0):
    """States whose every entry is ``base + k`` (row k), rewards 1..T, so every target is checkable by hand."""
    states = (base + np.arange(T + 1, dtype=np.float32))[:, None].repeat(OBS_DIM, 1)
    actions = np.full((T, ACT_DIM), 0.5, np.float32)
    rewards = np.arange(1, T + 1, dtype=np.float32)
    sources = np.array([ActionSource.DEMO] * (T - 1) + [ActionSource.AGENT], np.int8)
    return states, actions, rewards, sources


def rows_by_obs(replay: UniformReplay) -> dict[float, dict[str, np.ndarray]]:
    """Every stored row, keyed by its obs value, through the public sampler."""
    batch = replay.sample(np.random.default_rng(0), 50 * len(replay))
    out = {}
    for i in range(batch["obs"].shape[0]):
        out[float(batch["obs"][i, 0])] = {k: v[i].numpy() for k, v in batch.items()}
    assert len(out) == len(replay)
    return out


def expected_nstep(rewards: np.ndarray, t: int, horizon: int) -> tuple[float, int]:
    m = min(N, horizon - t)
    return float(sum(GAMMA**i * rewards[t + i] for i in range(m))), m


# ------------------------------------------------------------------------------------------ replay
@pytest.mark.parametrize("terminated", [True, False])
def test_nstep_targets_by_hand(terminated: bool) -> None:
    states, actions, rewards, sources = hand_episode()
    rb = UniformReplay(OBS_DIM, ACT_DIM, gamma=GAMMA, n_step=N)
    rb.add_episode(states, actions, rewards, terminated, sources)
    assert len(rb) == 5 and rb.episodes == 1
    rows = rows_by_obs(rb)
    # t = 0: a full horizon; R = 1 + 0.5*2 + 0.25*3, bootstrap from s_3 with 0.5^3 either way.
    np.testing.assert_allclose(rows[0.0]["nreturn"], 2.75)
    np.testing.assert_allclose(rows[0.0]["ndiscount"], 0.125)
    np.testing.assert_array_equal(rows[0.0]["nobs"], states[3])
    # t = 3: two steps left; R = 4 + 0.5*5 from s_5, which is terminal or bootstrapped with 0.25.
    np.testing.assert_allclose(rows[3.0]["nreturn"], 6.5)
    np.testing.assert_allclose(rows[3.0]["ndiscount"], 0.0 if terminated else 0.25)
    np.testing.assert_array_equal(rows[3.0]["nobs"], states[5])
    # t = 4: the last step.
    np.testing.assert_allclose(rows[4.0]["nreturn"], 5.0)
    np.testing.assert_allclose(rows[4.0]["ndiscount"], 0.0 if terminated else 0.5)
    np.testing.assert_allclose(rows[4.0]["discount1"], 0.0 if terminated else 0.5)
    np.testing.assert_array_equal(rows[4.0]["next_obs"], states[5])
    for t in range(5):
        ret, m = expected_nstep(rewards, t, 5)
        row = rows[float(t)]
        np.testing.assert_allclose(row["nreturn"], ret, rtol=1e-6)
        end = terminated and t + m == 5
        np.testing.assert_allclose(row["ndiscount"], 0.0 if end else GAMMA**m)
        np.testing.assert_array_equal(row["nobs"], states[t + m])
        np.testing.assert_array_equal(row["next_obs"], states[t + 1])
        np.testing.assert_array_equal(row["action"], actions[t])
        np.testing.assert_allclose(row["reward"], rewards[t])
        if t < 4:
            np.testing.assert_allclose(row["discount1"], GAMMA)
    assert rb.source_counts.tolist() == [1, 4, 0]


def test_unknown_final_state_drops_the_last_step_and_shortens_horizons() -> None:
    states, actions, rewards, sources = hand_episode()
    rb = UniformReplay(OBS_DIM, ACT_DIM, gamma=GAMMA, n_step=N)
    rb.add_episode(states, actions, rewards, False, sources, bootstrap_last=False)
    rows = rows_by_obs(rb)
    assert sorted(rows) == [0.0, 1.0, 2.0, 3.0]
    for t in range(4):
        ret, m = expected_nstep(rewards, t, 4)
        np.testing.assert_allclose(rows[float(t)]["nreturn"], ret, rtol=1e-6)
        np.testing.assert_allclose(rows[float(t)]["ndiscount"], GAMMA**m)
        assert t + m <= 4  # never bootstraps from the unknown s_5
        np.testing.assert_array_equal(rows[float(t)]["nobs"], states[t + m])


def test_replay_never_evicts() -> None:
    rb = UniformReplay(OBS_DIM, ACT_DIM, gamma=GAMMA, n_step=N, capacity=8)
    for e in range(4):
        rb.add_episode(*hand_episode(base=100.0 * e)[:3], e % 2 == 0, hand_episode()[3])  # even: terminated
    assert len(rb) == 20 and rb.episodes == 4  # grown past the initial capacity of 8
    rows = rows_by_obs(rb)
    assert sorted(rows) == sorted(100.0 * e + t for e in range(4) for t in range(5))
    # The earliest rows survived the growth intact.
    states = hand_episode()[0]
    np.testing.assert_array_equal(rows[0.0]["nobs"], states[3])
    np.testing.assert_allclose(rows[4.0]["nreturn"], 5.0)
    np.testing.assert_allclose(rows[4.0]["ndiscount"], 0.0)  # episode 0 was terminated
    np.testing.assert_allclose(rows[104.0]["ndiscount"], 0.5)
    assert rb.source_counts.tolist() == [4, 16, 0]


def test_empty_episode_is_ignored() -> None:
    rb = UniformReplay(OBS_DIM, ACT_DIM, gamma=GAMMA, n_step=N)
    rb.add_episode(
        np.zeros((1, OBS_DIM), np.float32),
        np.zeros((0, ACT_DIM), np.float32),
        np.zeros(0, np.float32),
        False,
        np.zeros(0, np.int8),
    )
    assert len(rb) == 0 and rb.episodes == 0


# ------------------------------------------------------------------------------------------ learner
def small_learner(seed: int = 0, **cfg) -> DDPGLearner:
    idx = get_modality("pose-ft").indices()
    return DDPGLearner(
        DDPGConfig(hidden=(64, 64), batch_size=64, **cfg),
        len(schema.ACTION_NAMES_XYZRZ),
        idx,
        [schema.STATE_SCALE[i] for i in idx],
        seed=seed,
    )


@pytest.fixture(scope="module")
def demo_replay(dataset) -> UniformReplay:
    rb = UniformReplay(len(schema.STATE_NAMES), len(schema.ACTION_NAMES_XYZRZ), gamma=0.99, n_step=10)
    for p in dataset.logs.paths:
        ep = read_episode(p)
        rb.add_episode(ep.state(), ep.action, ep.reward, bool(ep.terminated[-1]), ep.source)
    return rb


def test_ddpg_config_validation() -> None:
    with pytest.raises(ConfigError, match="gamma"):
        DDPGConfig(gamma=0.0)
    with pytest.raises(ConfigError, match="n_step"):
        DDPGConfig(n_step=0)
    with pytest.raises(ConfigError, match="batch_size"):
        DDPGConfig(batch_size=0)
    assert DDPGConfig(hidden=[32]).hidden == (32,)


def test_learner_reduces_critic_loss_on_a_fixed_batch(demo_replay) -> None:
    torch.set_num_threads(1)
    learner = small_learner()
    batch = demo_replay.sample(np.random.default_rng(1), 64)
    first = learner.step(batch)
    for _ in range(49):
        last = learner.step(batch)
    assert learner.steps == 50
    assert last["critic_loss"] < 0.7 * first["critic_loss"]
    assert all(np.isfinite(v) for v in last.values())


@pytest.mark.parametrize("bc_filter", [True, False])
def test_behaviour_cloning_on_the_demonstrations_with_and_without_the_q_filter(demo_replay, bc_filter) -> None:
    """Unfiltered, the BC loss is the actor's squared error on every demonstration row of the batch; the Q
    filter keeps only the rows where the critic rates the demo's action above the actor's, and agent rows
    never count."""
    torch.set_num_threads(1)
    learner = small_learner(bc_weight=1.0, bc_filter=bc_filter)
    batch = demo_replay.sample(np.random.default_rng(2), 64)
    batch["source"][::2] = int(ActionSource.AGENT)  # half the rows the agent's own
    demo = batch["source"] == int(ActionSource.DEMO)
    with torch.no_grad():
        err = ((learner.actor(batch["obs"]) - batch["action"]) ** 2).sum(-1)
    every_demo = float((err * demo).sum() / demo.sum())
    m = learner.step(batch)
    if bc_filter:  # the filter compares Q after this step's critic update: a subset of the demo rows
        assert 0 <= m["bc_loss"] < every_demo
    else:
        assert m["bc_loss"] == pytest.approx(every_demo, rel=1e-5)


def test_behaviour_cloning_of_the_corrections_is_an_option(demo_replay) -> None:
    """Corrections are cloned beside the demonstrations only with ``bc_corrections`` (HIL-SERL's demo share)."""
    torch.set_num_threads(1)
    batch = demo_replay.sample(np.random.default_rng(2), 64)
    batch["source"][:] = int(ActionSource.CORRECTION)
    for on in (False, True):
        learner = small_learner(bc_weight=1.0, bc_filter=False, bc_corrections=on)
        with torch.no_grad():
            err = float(((learner.actor(batch["obs"]) - batch["action"]) ** 2).sum(-1).mean())
        m = learner.step({k: v.clone() for k, v in batch.items()})
        assert m["bc_loss"] == (pytest.approx(err, rel=1e-5) if on else 0.0)


def test_the_bc_weight_halves_every_half_life(demo_replay) -> None:
    torch.set_num_threads(1)
    learner = small_learner(bc_weight=8.0, bc_filter=False, bc_half_life=2)
    weights = [learner.run(demo_replay, 1)["bc_weight"] for _ in range(5)]
    assert weights == pytest.approx([8.0, 8.0 * 0.5 ** 0.5, 4.0, 4.0 * 0.5 ** 0.5, 2.0])
    assert small_learner(bc_weight=8.0).run(demo_replay, 3)["bc_weight"] == 8.0
    with pytest.raises(ConfigError, match="bc_half_life"):
        DDPGConfig(bc_half_life=0)


def test_the_bc_weight_halves_toward_its_floor(demo_replay) -> None:
    """``bc_floor``: the weight's excess over the floor halves every half-life, so it ends at the floor."""
    torch.set_num_threads(1)
    learner = small_learner(bc_weight=9.0, bc_filter=False, bc_half_life=2, bc_floor=1.0)
    weights = [learner.run(demo_replay, 1)["bc_weight"] for _ in range(5)]
    assert weights == pytest.approx([9.0, 1.0 + 8.0 * 0.5 ** 0.5, 5.0, 1.0 + 8.0 * 0.5 ** 1.5, 3.0])
    assert DDPGConfig(bc_weight=9.0, bc_half_life=2, bc_floor=1.0).bc_weight_at(10**6) == pytest.approx(1.0)
    # each of BC's defaults stays one flag to undo under a floor: no BC, and a constant weight
    assert DDPGConfig(bc_weight=0.0, bc_half_life=2, bc_floor=1.0).bc_weight_at(0) == 0.0
    assert DDPGConfig(bc_weight=9.0, bc_half_life=None, bc_floor=1.0).bc_weight_at(10**6) == 9.0
    with pytest.raises(ConfigError, match="bc_floor"):
        DDPGConfig(bc_weight=1.0, bc_half_life=2, bc_floor=-0.5)


def test_a_critic_ensemble_learns_each_head_on_the_clipped_double_q_target(demo_replay) -> None:
    """Two heads: the TD target bootstraps from the smaller target head, each head has its own TD loss, Q is
    their mean; one head keeps the single critic's parameter names (its files load as before)."""
    torch.set_num_threads(1)
    single = small_learner()
    assert not any(k.startswith("more.") for k in single.critic.state_dict())
    learner = small_learner(critics=2)
    assert learner.critic.ensemble == 2 and learner.critic_t.ensemble == 2
    with torch.no_grad():  # the targets' heads differ from the start: each is initialised on its own
        for p in learner.critic_t.more.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = demo_replay.sample(np.random.default_rng(4), 64)
    cfg = learner.cfg
    with torch.no_grad():
        both = torch.cat([batch["next_obs"], batch["nobs"]])
        heads = learner.critic_t.all(both, learner.actor_t(both))
        assert heads.shape == (2, 128) and not torch.equal(heads[0], heads[1])
        q_next, b = heads.amin(0), 64
        y1 = (batch["reward"] + batch["discount1"] * q_next[:b]).clamp(*cfg.target_bounds)
        yn = (batch["nreturn"] + batch["ndiscount"] * q_next[b:]).clamp(*cfg.target_bounds)
        q_all = learner.critic.all(batch["obs"], batch["action"])
        assert torch.allclose(learner.critic(batch["obs"], batch["action"]), q_all.mean(0))
        want = float((((q_all - y1) ** 2 + cfg.n_step_weight * (q_all - yn) ** 2).sum(0)).mean())
        with_max = float((((q_all - (batch["reward"] + batch["discount1"] * heads.amax(0)[:b]).clamp(0, 1)) ** 2
                           + cfg.n_step_weight * (q_all - (batch["nreturn"] + batch["ndiscount"]
                                                           * heads.amax(0)[b:]).clamp(0, 1)) ** 2).sum(0)).mean())
    m = learner.step(batch)
    assert m["critic_loss"] == pytest.approx(want, rel=1e-5) and want != pytest.approx(with_max, rel=1e-3)
    assert m["q_mean"] == pytest.approx(float(q_all.mean()), rel=1e-5)


def test_learner_is_seeded(demo_replay) -> None:
    torch.set_num_threads(1)
    out = []
    for _ in range(2):
        learner = small_learner(seed=3)
        learner.run(demo_replay, 5)
        out.append(learner.act(np.zeros(18, np.float32)))
    np.testing.assert_array_equal(out[0], out[1])


def test_save_and_load_actor_round_trip(demo_replay, tmp_path) -> None:
    learner = small_learner()
    learner.run(demo_replay, 3)
    idx = get_modality("pose-ft").indices()
    learner.save(
        tmp_path / "run",
        {
            "obs_indices": idx,
            "obs_scale": [schema.STATE_SCALE[i] for i in idx],
            "action_names": schema.ACTION_NAMES_XYZRZ,
            "task": "nist-usb",
        },
    )
    files = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert files == ["actor.safetensors", "config.json", "critic.safetensors"]  # no pickle, no temp files
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["learner_steps"] == 3 and cfg["ddpg"]["hidden"] == [64, 64] and cfg["task"] == "nist-usb"
    with safe_open(str(tmp_path / "run" / "actor.safetensors"), framework="pt") as f:
        assert f.metadata()["learner_steps"] == "3"
        assert set(f.keys()) == set(learner.actor.state_dict())
    actor, loaded_cfg = load_actor(tmp_path / "run")
    assert loaded_cfg == cfg and not actor.training
    x = demo_replay.sample(np.random.default_rng(5), 32)["obs"]
    with torch.no_grad():
        torch.testing.assert_close(actor(x), learner.actor(x), rtol=0, atol=0)


def test_load_actor_refuses_a_non_run_directory(tmp_path) -> None:
    with pytest.raises(PolicyError, match="not a training run directory"):
        load_actor(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "actor.safetensors").write_bytes(b"")
    with pytest.raises(PolicyError, match="cannot build the actor from config.json: KeyError"):
        load_actor(tmp_path)


# ------------------------------------------------------------------------------------------ train()
def test_train_config_validation(tmp_path) -> None:
    with pytest.raises(ConfigError, match="modality"):
        TrainConfig(dataset=tmp_path, out=tmp_path / "run", modality="vision")
    with pytest.raises(ConfigError, match="offline_steps"):
        TrainConfig(dataset=tmp_path, out=tmp_path / "run", budget=BudgetConfig(offline_steps=-1))
    with pytest.raises(ConfigError, match="task"):
        TrainConfig(dataset=tmp_path, out=tmp_path / "run", task="nope")


def test_train_tiny_budget(train_run) -> None:
    s, run = train_run.summary, train_run.dir
    frames = train_run.dataset.report.frames
    assert s["offline_steps"] == 20 and s["online_episodes"] == 2
    logs = list_episode_logs(run / "online_logs")
    assert [p.name for p in logs] == ["episode_000000.mcap", "episode_000001.mcap"]
    online = [read_episode(p) for p in logs]
    steps = sum(ep.num_steps for ep in online)
    for i, ep in enumerate(online):
        assert ep.complete and ep.meta["phase"] == "online" and ep.meta["episode_index"] == i
        assert set(ep.source.tolist()) == {int(ActionSource.AGENT)}
        assert ep.meta["policy"] == f"ddpgfd:{run.name}"
    # Every online step joined the demonstrations in the replay, and each step was one update.
    assert s["replay_size"] == frames + steps > frames
    assert s["replay_source_counts"] == {"agent": steps, "demo": frames, "correction": 0}
    assert s["learner_steps"] == 20 + steps
    assert sorted(p.name for p in run.iterdir()) == [
        "README.md",  # the model card
        "actor.safetensors",
        "checkpoint",  # the full learner state and the run state: --resume
        "config.json",
        "critic.safetensors",
        "online_logs",
        "progress.jsonl",  # the typed progress events
        "train_log.jsonl",
    ]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["summary"]["replay_size"] == s["replay_size"] and cfg["learner_steps"] == s["learner_steps"]
    assert cfg["state_names"] == schema.STATE_NAMES and cfg["modality"] == "pose-ft"
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in log] == ["offline", "online", "online"]
    actor, _ = load_actor(run)
    assert actor(torch.zeros(18)).shape == (4,)


def test_train_refuses_a_non_empty_out(dataset, tmp_path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="exists already"):
        train(
            TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run",
                        budget=BudgetConfig(offline_steps=1, online_episodes=0))
        )
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["keep.txt"]
