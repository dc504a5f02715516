"""Each part of the learning system against its interface: the learner's full state, bounded targets and the
Q-filtered BC loss, the replays, the corrector factory and the actor (real MuJoCo episodes, real MCAP logs)."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

from shield_data.errors import ConfigError
from shield_data.logs import read_episode
from shield_data.schema import ActionSource
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.data.replay import PrioritizedReplay, UniformReplay

OBS_DIM, ACT_DIM = 3, 2


def learner(seed: int = 0, **cfg) -> DDPGLearner:
    torch.set_num_threads(1)
    config = DDPGConfig(**{"hidden": (16, 16), "batch_size": 16, "n_step": 3, **cfg})
    return DDPGLearner(config, ACT_DIM, list(range(OBS_DIM)), [1.0] * OBS_DIM, seed=seed)


def random_replay(cls=UniformReplay, episodes: int = 4, T: int = 12, seed: int = 0, **kw) -> UniformReplay:
    rng = np.random.default_rng(seed)
    rb = cls(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3, **kw)
    for e in range(episodes):
        states = rng.normal(size=(T + 1, OBS_DIM)).astype(np.float32)
        actions = rng.uniform(-1, 1, size=(T, ACT_DIM)).astype(np.float32)
        rewards = np.zeros(T, np.float32)
        rewards[-1] = float(e % 2)
        src = np.full(T, ActionSource.DEMO if e < 2 else ActionSource.AGENT, np.int8)
        rb.add_episode(states, actions, rewards, bool(e % 2), src)
    return rb


def assert_same_state(a: DDPGLearner, b: DDPGLearner) -> None:
    ta, ma = a.state_dict()
    tb, mb = b.state_dict()
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    assert json.loads(json.dumps(ma)) == json.loads(json.dumps(mb))  # a restored one has lists for tuples


# ------------------------------------------------------------------------------------------- learner
def test_a_restored_learner_continues_bit_for_bit(tmp_path) -> None:
    rb = random_replay()
    original = learner(seed=1)
    original.run(rb, 7)  # optimiser moments, targets and the generator all moved
    original.save_state(tmp_path / "learner.safetensors")
    assert not list(tmp_path.glob(".*"))  # the temp file was renamed into place
    restored = learner(seed=99)  # different networks, generator and step count until restored
    restored.restore_state(tmp_path / "learner.safetensors")
    assert restored.steps == 7
    assert_same_state(original, restored)
    m1 = original.run(rb, 9)
    m2 = restored.run(rb, 9)
    assert m1 == m2
    assert restored.steps == original.steps == 16
    assert_same_state(original, restored)  # actor, critic, targets, optimisers, step count, rng
    state = restored.state_dict()[0]
    assert any(k.startswith("actor_opt/") for k in state) and any(k.startswith("critic_t/") for k in state)


def test_state_dict_round_trips_in_memory() -> None:
    rb = random_replay()
    a = learner(seed=2)
    a.run(rb, 3)
    b = learner(seed=3)
    b.load_state_dict(*a.state_dict())
    assert_same_state(a, b)
    a.run(rb, 4)
    b.run(rb, 4)
    assert_same_state(a, b)


def _large_bootstrap(lr: DDPGLearner, value: float) -> None:
    """The target critic says every next state is worth ``value`` (a diverged critic)."""
    with torch.no_grad():
        last = lr.critic_t.net[-1]
        last.weight.zero_()
        last.bias.fill_(value)


@pytest.mark.parametrize("value", [100.0, -100.0])
def test_bounded_targets_keep_q_in_the_unit_interval(value: float) -> None:
    rb = random_replay()
    batch = rb.sample(np.random.default_rng(0), 16)
    bounded, free = learner(critic_lr=1e-2), learner(critic_lr=1e-2, target_bounds=None)
    for lr in (bounded, free):
        _large_bootstrap(lr, value)
        for _ in range(150):
            lr.step(batch)
    with torch.no_grad():
        q_bounded = bounded.critic(batch["obs"], batch["action"])
        q_free = free.critic(batch["obs"], batch["action"])
    assert float(q_bounded.min()) > -0.1 and float(q_bounded.max()) < 1.1, q_bounded
    # without the bounds the same bootstraps drag Q far outside [0, 1]
    assert float(q_free.abs().mean()) > 2.0, q_free


def _demo_batch(seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    n = 32
    src = np.where(np.arange(n) % 4 == 3, int(ActionSource.AGENT), int(ActionSource.DEMO))
    return {"obs": torch.from_numpy(rng.normal(size=(n, OBS_DIM)).astype(np.float32)),
            "action": torch.from_numpy(rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)),
            "reward": torch.zeros(n), "next_obs": torch.from_numpy(rng.normal(size=(n, OBS_DIM)).astype(np.float32)),
            "discount1": torch.full((n,), 0.9), "nobs": torch.from_numpy(rng.normal(size=(n, OBS_DIM)).astype(np.float32)),
            "nreturn": torch.zeros(n), "ndiscount": torch.full((n,), 0.729),
            "source": torch.from_numpy(src.astype(np.int64))}


def test_bc_loss_counts_only_demo_rows_the_q_filter_passes() -> None:
    # a critic that barely moves in one step, so the filter can be recomputed from the nets before the step
    base = learner(seed=4, critic_lr=1e-12, actor_lr=1e-3)
    batch = _demo_batch()
    with torch.no_grad():
        pi = base.actor(batch["obs"])
        q_demo = base.critic(batch["obs"], batch["action"])
        q_pi = base.critic(batch["obs"], pi)
    demo = batch["source"] == int(ActionSource.DEMO)
    better = (q_demo > q_pi) & demo
    assert 0 < int(better.sum()) < int(demo.sum())  # the filter passes some demo rows, not all
    expected = float((((pi - batch["action"]) ** 2).sum(-1) * better).sum() / demo.sum())

    plain = copy.deepcopy(base)
    bc = copy.deepcopy(base)
    bc.cfg = dataclasses.replace(bc.cfg, bc_weight=0.5)
    m_plain, m_bc = plain.step(batch), bc.step(batch)
    assert m_bc["bc_loss"] == pytest.approx(expected, rel=1e-4)
    assert m_bc["actor_loss"] - m_plain["actor_loss"] == pytest.approx(0.5 * expected, rel=1e-4)
    assert "bc_loss" not in m_plain

    # rows outside the filter do not move the actor: move the agent rows' actions far off, and make every
    # demo row fail the filter by handing it the actor's own action (zero BC term): the update equals plain
    off = copy.deepcopy(base)
    off.cfg = dataclasses.replace(off.cfg, bc_weight=0.5)
    batch2 = {k: v.clone() for k, v in batch.items()}
    batch2["action"][demo] = pi[demo]
    batch2["action"][~demo] = 1.0
    plain2 = copy.deepcopy(base)
    plain2.step(batch2)
    off.step(batch2)
    for (k, a), b in zip(plain2.actor.state_dict().items(), off.actor.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-7, msg=k)
    # and with no demo rows at all, BC adds nothing
    batch3 = {**batch, "source": torch.full_like(batch["source"], int(ActionSource.AGENT))}
    p3, b3 = copy.deepcopy(base), copy.deepcopy(base)
    b3.cfg = dataclasses.replace(b3.cfg, bc_weight=0.5)
    assert b3.step(batch3)["actor_loss"] == p3.step(batch3)["actor_loss"]


# ------------------------------------------------------------------------------------------- replays
def test_prioritized_replay_samples_by_priority_and_update_changes_them() -> None:
    rb = PrioritizedReplay(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3, alpha=1.0, beta=0.5, eps=0.0)
    T = 4
    states = np.arange(T + 1, dtype=np.float32)[:, None].repeat(OBS_DIM, 1)  # row k's obs are all k
    rb.add_episode(states, np.zeros((T, ACT_DIM), np.float32), np.zeros(T, np.float32), True,
                   np.full(T, ActionSource.AGENT, np.int8))
    rng = np.random.default_rng(0)

    def freq(n: int = 40_000) -> tuple[np.ndarray, dict[str, torch.Tensor]]:
        b = rb.sample(rng, n)
        rows = b["obs"][:, 0].numpy().astype(int)
        np.testing.assert_array_equal(rows, b["index"].numpy())
        return np.bincount(rows, minlength=T) / n, b

    f, b = freq()
    np.testing.assert_allclose(f, 0.25, atol=0.02)  # new rows all get the same (max) priority
    np.testing.assert_allclose(b["weight"].numpy(), 1.0)
    td = torch.tensor([1.0, 2.0, 3.0, 4.0])
    rb.update({"index": torch.arange(T)}, td)  # priorities |td|^alpha
    f, b = freq()
    np.testing.assert_allclose(f, np.array([1, 2, 3, 4]) / 10, atol=0.02)
    w = b["weight"].numpy()
    assert w.max() <= 1.0 and w.max() == pytest.approx(1.0)
    idx = b["index"].numpy()
    expected = (T * (idx + 1) / 10.0) ** -0.5
    np.testing.assert_allclose(w, expected / expected.max(), rtol=1e-5)  # (N P(i))^-beta / max
    rb.update({"index": torch.tensor([0])}, torch.tensor([-16.0]))  # |td|: sign does not matter
    f, _ = freq()
    np.testing.assert_allclose(f, np.array([16, 2, 3, 4]) / 25, atol=0.02)
    # a new episode enters at the largest priority seen
    rb.add_episode(states + 10, np.zeros((T, ACT_DIM), np.float32), np.zeros(T, np.float32), True,
                   np.full(T, ActionSource.AGENT, np.int8))
    b = rb.sample(rng, 40_000)
    new = (b["obs"][:, 0] >= 10).float().mean().item()
    assert new == pytest.approx(4 * 16 / (25 + 4 * 16), abs=0.02)


def test_learner_run_feeds_td_errors_back_to_the_prioritized_replay() -> None:
    rb = random_replay(PrioritizedReplay)
    lr = learner(seed=5)
    lr.run(rb, 5)  # learner.run feeds the TD errors back: priorities are no longer all equal
    p = rb._prio[: len(rb)]
    assert np.unique(p).size > 1


def test_uniform_update_is_a_no_op() -> None:
    rb = random_replay()
    before = rb.sample(np.random.default_rng(3), 64)
    rb.update(before, torch.full((64,), 100.0))
    after = rb.sample(np.random.default_rng(3), 64)
    for k in before:
        assert torch.equal(before[k], after[k]), k
    assert "weight" not in before  # the uniform replay weights nothing


def test_make_replay_picks_by_config(tmp_path) -> None:
    from shield_data.training.config import TrainConfig
    from shield_data.training.data.replay import ReplayConfig
    from shield_data.training.system.parts import make_replay

    base = dict(dataset=tmp_path / "ds", out=tmp_path / "run", ddpg=DDPGConfig(hidden=(16, 16), gamma=0.9, n_step=4))
    uni = make_replay(TrainConfig.from_flat(base), OBS_DIM, ACT_DIM)
    assert type(uni) is UniformReplay and (uni.gamma, uni.n_step) == (0.9, 4)
    pri = make_replay(TrainConfig.from_flat(dict(**base, replay=ReplayConfig(prioritized=True, alpha=0.7, beta=0.3))),
                      OBS_DIM, ACT_DIM)
    assert isinstance(pri, PrioritizedReplay) and (pri.alpha, pri.beta, pri.gamma, pri.n_step) == (0.7, 0.3, 0.9, 4)


# ------------------------------------------------------------------------------------ corrector, actor
@pytest.fixture(scope="module")
def usb():
    from shield_data.sim_collect.tasks import get_task

    return get_task("nist-usb")


def test_make_corrector_by_name(usb) -> None:
    from shield_data.sim_collect.corrector import Corrector
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.sim_collect.teleop import ScriptedDevice, TeleopPolicy
    from shield_data.training.acting.corrector import make_corrector

    agent = make_scripted_policy("scripted", usb)
    assert make_corrector("none", usb) is None
    wrapped = make_corrector("scripted", usb)(agent, 3)
    assert isinstance(wrapped, Corrector) and wrapped.inner is agent and wrapped.cfg.max_takeovers == 3
    assert make_corrector("scripted", usb)(agent, None).cfg.max_takeovers is None
    device = ScriptedDevice([])
    tele = make_corrector("teleop", usb, teleop_device=device)(agent, 5)
    assert isinstance(tele, TeleopPolicy) and tele.device is device and tele.agent is agent
    with pytest.raises(ConfigError, match="corrector"):
        make_corrector("oracle", usb)


def _actor(usb, corrector):
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.training.acting.actor import EpisodeActor
    from shield_data.training.agents.networks import Actor, ObsEncoder
    from shield_data.training.data.features import Featurizer

    torch.set_num_threads(1)
    fz = Featurizer("pose-ft")
    net = Actor(ObsEncoder(fz.indices, fz.scale), 4, (16, 16))
    with torch.no_grad():  # a zero network: action 0 every step, the plug hovers and never gets closer
        for p in net.parameters():
            p.zero_()
    env = InsertionEnv(usb, "pose-ft", robot="floating", sensor_noise=False)
    return EpisodeActor(env, net, fz, corrector=corrector, policy_id="ddpgfd:test")


def test_actor_with_the_scripted_corrector_labels_its_takeovers(usb, tmp_path) -> None:
    from shield_data.training.acting.corrector import make_corrector

    actor = _actor(usb, make_corrector("scripted", usb))
    path = tmp_path / "episode_000000.mcap"
    out = actor.run(index=0, seed=11, out_path=path, options={"epsilon": (0.0005, 0.0005, 0.0, 0.0)},
                    meta={"weights_version": 3, "phase": "online"}, takeovers_left=2)
    assert 1 <= out.takeovers <= 2 and out.correction_steps > 0
    ep = read_episode(path)
    corr = ep.source == int(ActionSource.CORRECTION)
    assert int(corr.sum()) == out.correction_steps
    assert set(np.unique(ep.source).tolist()) <= {int(ActionSource.AGENT), int(ActionSource.CORRECTION)}
    assert not corr[0]  # the agent acts first; the corrector takes over once it is stuck
    np.testing.assert_array_equal(out.result.episode.source, ep.source)  # the replay's copy says the same
    assert ep.meta["weights_version"] == 3 and ep.meta["policy"] == "ddpgfd:test"
    # no takeovers left: the same stuck agent runs uncorrected
    path2 = tmp_path / "episode_000001.mcap"
    out2 = actor.run(index=1, seed=11, out_path=path2, options={"epsilon": (0.0005, 0.0005, 0.0, 0.0)},
                     meta={}, takeovers_left=0)
    assert out2.takeovers == 0 and out2.correction_steps == 0
    assert not np.any(read_episode(path2).source == int(ActionSource.CORRECTION))


def test_the_correction_budget_is_split_among_the_actors() -> None:
    from shield_data.training.acting.corrector import correction_shares

    assert correction_shares(20, 1) == [20]
    assert correction_shares(5, 2) == [3, 2]
    assert correction_shares(1, 3) == [1, 0, 0]
    assert sum(correction_shares(7, 4)) == 7


def test_an_actor_ahead_of_the_learners_books_spends_only_its_own_share() -> None:
    from shield_data.training.acting.corrector import takeovers_allowed

    assert takeovers_allowed({"corrections_left": None}, 0, 0) is None  # no corrector
    ctl = {"corrections_left": [1, 3], "takeovers_counted": [0, 0]}
    assert takeovers_allowed(ctl, 0, taken=0) == 1
    assert takeovers_allowed(ctl, 0, taken=1) == 0  # its takeover is not yet counted by the learner
    assert takeovers_allowed(ctl, 1, taken=2) == 1  # at most one per episode, 1 of its 3 left
    assert takeovers_allowed(ctl, 1, taken=3) == 0
    counted = {"corrections_left": [0, 2], "takeovers_counted": [1, 1]}  # the learner caught up
    assert takeovers_allowed(counted, 0, taken=1) == 0 and takeovers_allowed(counted, 1, taken=1) == 1


def test_actor_with_a_teleop_device_labels_the_engaged_steps(usb, tmp_path) -> None:
    from shield_data.sim_collect.teleop import ScriptedDevice
    from shield_data.training.acting.corrector import make_corrector

    device = ScriptedDevice(lambda k: ((0.0, 0.0, 0.3, 0.0), 5 <= k < 15))
    actor = _actor(usb, make_corrector("teleop", usb, teleop_device=device))
    path = tmp_path / "episode_000000.mcap"
    out = actor.run(index=0, seed=12, out_path=path, options={}, meta={}, takeovers_left=None)
    assert out.takeovers == 1 and out.correction_steps == 10
    src = read_episode(path).source
    np.testing.assert_array_equal(np.flatnonzero(src == int(ActionSource.CORRECTION)), np.arange(5, 15))


def test_an_episodes_seconds_are_its_cpu_time_not_the_wall_clock(usb, monkeypatch) -> None:
    """The CPU budget prices validation episodes by these seconds: on a loaded machine wall time runs
    2-3x ahead of CPU time, and a wall-priced reserve stopped runs at half their budget."""
    import time

    actor = _actor(usb, None)
    slept = []
    policy_act = actor.policy.act

    def slow_act(obs, info):  # waits as a loaded machine makes it wait: wall time without CPU time
        time.sleep(0.01)
        slept.append(0.01)
        return policy_act(obs, info)

    monkeypatch.setattr(actor.policy, "act", slow_act)
    t0 = time.perf_counter()
    out = actor.run(index=0, seed=3, out_path=None, options={"epsilon": (0.0005, 0.0005, 0.0, 0.0)}, meta={})
    wall = time.perf_counter() - t0
    assert sum(slept) > 0.5 and out.seconds < wall - 0.8 * sum(slept), (out.seconds, wall, sum(slept))
