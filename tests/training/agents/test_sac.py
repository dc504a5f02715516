"""The SAC learner on LeRobot's SAC against the learner interface, RLPD's symmetric sampler, and a real
synchronous ``--algo sac`` run that ``eval`` loads (its deterministic mean actor)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.training.agents.sac import GaussianMeanActor, RLPDConfig, SACConfig, SACLearner
from shield_data.training.data.replay import SymmetricReplay, UniformReplay

OBS_DIM, ACT_DIM = 3, 2
TINY = {"hidden": (16, 16), "latent_dim": 16, "batch_size": 16}


def learner(seed: int = 0, cls: type[SACConfig] = SACConfig, **cfg) -> SACLearner:
    torch.set_num_threads(1)
    return SACLearner(cls(**{**TINY, "n_step": 3, **cfg}), ACT_DIM, list(range(OBS_DIM)), [2.0] * OBS_DIM, seed=seed)


def replay(episodes: int = 4, T: int = 12, demos: int = 2, rb=None) -> UniformReplay:
    """``episodes`` random episodes (the first ``demos`` of them demonstrations) into ``rb`` (a new uniform
    replay by default)."""
    rng = np.random.default_rng(0)
    rb = UniformReplay(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3) if rb is None else rb
    for e in range(episodes):
        rewards = np.zeros(T, np.float32)
        rewards[-1] = float(e % 2)
        src = np.full(T, ActionSource.DEMO if e < demos else ActionSource.AGENT, np.int8)
        rb.add_episode(rng.normal(size=(T + 1, OBS_DIM)).astype(np.float32),
                       rng.uniform(-1, 1, size=(T, ACT_DIM)).astype(np.float32), rewards, bool(e % 2), src)
    return rb


def test_a_step_moves_every_network_and_reports_finite_metrics() -> None:
    ln = learner()
    before = {k: v.clone() for k, v in ln.policy.state_dict().items()}
    critics = {k: v.clone() for k, v in ln.algo.state_dict().items()}
    m = ln.run(replay(), 2)
    assert ln.steps == 2 and m is ln.last_metrics
    assert {"critic_loss", "actor_loss", "q_mean", "temperature"} <= m.keys()
    assert all(np.isfinite(v) for v in m.values())
    moved = {k.split(".")[0] for k, v in ln.policy.state_dict().items() if not torch.equal(v, before[k])}
    assert {"actor", "encoder_critic"} <= moved  # the mean/std heads and the critic-trained shared encoder
    after = ln.algo.state_dict()
    for k in ("critic_ensemble.critics.0.output_layer.weight", "critic_target.critics.0.output_layer.weight",
              "log_alpha"):
        assert not torch.equal(after[k], critics[k]), k


def test_the_acting_network_is_tanh_of_the_gaussian_mean() -> None:
    ln = learner()
    ln.run(replay(), 1)
    s = torch.randn(5, OBS_DIM)
    _, _, mean = ln.policy.actor({"observation.state": ln.actor.encoder(s)})
    assert torch.allclose(ln.actor(s), torch.tanh(mean))
    assert np.allclose(ln.act(s[0].numpy()), torch.tanh(mean[0]).detach().numpy(), atol=1e-6)
    assert torch.equal(ln.actor(s), ln.actor(s))  # deterministic: no sample drawn


def test_save_state_and_restore_continue_bit_for_bit(tmp_path) -> None:
    rb = replay()
    a = learner(seed=1, cls=RLPDConfig, utd_ratio=2)
    a.run(rb, 3)
    a.save_state(tmp_path / "learner.safetensors")
    saved, saved_meta = a.state_dict()
    after_a = a.run(rb, 2)
    b = learner(seed=99, cls=RLPDConfig, utd_ratio=2)
    b.restore_state(tmp_path / "learner.safetensors")  # torch's generator too: LeRobot's SAC samples from it
    tb, mb = b.state_dict()
    assert saved.keys() == tb.keys() and all(torch.equal(saved[k], tb[k]) for k in saved)
    assert json.loads(json.dumps(saved_meta)) == json.loads(json.dumps(mb)) and b.steps == 3
    assert b.run(rb, 2) == after_a  # optimisers, temperature, both generators and the ensemble draw
    ta, tb = a.state_dict()[0], b.state_dict()[0]
    assert all(torch.equal(v, tb[k]) for k, v in ta.items())


def test_plain_critics_drop_layer_norm_and_utd_takes_that_many_batches() -> None:
    plain = learner(critic_layer_norm=False)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.algo.critic_ensemble.critics.modules())
    assert any(isinstance(m, torch.nn.LayerNorm) for m in learner().algo.critic_ensemble.critics.modules())
    rb = replay()
    ln = learner(utd_ratio=3)
    with pytest.raises(ValueError, match="utd_ratio is 3"):
        ln.step(rb.sample(ln.rng, 16))
    ln.step([rb.sample(ln.rng, 16) for _ in range(3)])
    assert ln.steps == 1


def test_symmetric_sampler_splits_demo_and_online_rows_half_and_half() -> None:
    rng = np.random.default_rng(0)
    # 12 demo rows, 60 agent rows: uniform sampling would draw about 1/6 demonstrations
    sym = replay(episodes=6, demos=1, rb=SymmetricReplay(UniformReplay(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3)))
    assert len(sym) == 72 and sym.episodes == 6 and sym.source_counts[int(ActionSource.DEMO)] == 12
    src = sym.sample(rng, 64)["source"].numpy()
    assert (src[:32] == ActionSource.DEMO).all() and (src[32:] != ActionSource.DEMO).all()


def test_symmetric_sampler_puts_the_named_sources_on_the_demo_side_and_packs_the_same_draw() -> None:
    """``demo_sources`` (HIL-SERL's corrections beside the demonstrations) and ``sample_rows``: the packed rows
    of the very rows ``sample`` draws from the same generator state, at the inner replay's ``columns``."""
    sym = SymmetricReplay(UniformReplay(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3), 0.25,
                          (ActionSource.DEMO, ActionSource.CORRECTION))
    replay(episodes=6, demos=1, rb=sym)
    T = 4
    sym.add_episode(np.ones((T + 1, OBS_DIM), np.float32), np.zeros((T, ACT_DIM), np.float32),
                    np.zeros(T, np.float32), False, np.full(T, ActionSource.CORRECTION, np.int8))
    src = sym.sample(np.random.default_rng(1), 64)["source"].numpy()
    assert np.isin(src[:16], [ActionSource.DEMO, ActionSource.CORRECTION]).all()
    assert (src[16:] == ActionSource.AGENT).all()
    assert (src[:16] == ActionSource.CORRECTION).any()  # 4 of the side's 16 rows: drawn in 16 with p ~ 0.99
    batch, rows = sym.sample(np.random.default_rng(2), 32), sym.sample_rows(np.random.default_rng(2), 32)
    assert sym.columns == sym.inner.columns
    for f, c in sym.columns.items():
        got = rows[:, c]
        assert np.array_equal(got, batch[f].numpy().astype(got.dtype)), f


def test_symmetric_sampler_is_uniform_while_one_side_is_empty() -> None:
    only_demos = SymmetricReplay(UniformReplay(OBS_DIM, ACT_DIM, gamma=0.9, n_step=3))
    only_demos.add_episode(np.zeros((5, OBS_DIM), np.float32), np.zeros((4, ACT_DIM), np.float32),
                           np.zeros(4, np.float32), False, np.full(4, ActionSource.DEMO, np.int8))
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    assert torch.equal(only_demos.sample(a, 8)["obs"], only_demos.inner.sample(b, 8)["obs"])


@pytest.mark.parametrize(("field", "value"), [("num_subsample_critics", 3), ("demo_fraction", 1.0),
                                              ("utd_ratio", 0), ("hidden", ())])
def test_config_rejects_bad_values_naming_the_field(field, value) -> None:
    with pytest.raises(ConfigError, match=f"rlpd.{field}"):
        RLPDConfig(**{"num_critics": 2, field: value})


def test_a_sync_sac_run_ships_a_mean_actor_that_eval_loads(dataset, tmp_path) -> None:
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.data.replay import ReplayConfig
    from shield_data.training.train import train

    out = tmp_path / "run"
    cfg = TrainConfig(algo="sac", robot="floating", sensor_noise=False, dataset=dataset.root,
                      repo_id=dataset.repo_id, out=out, log_online=False, sac=SACConfig(**TINY, n_step=2),
                      system=SystemConfig(sync=True),
                      budget=BudgetConfig(offline_steps=4, online_episodes=1),
                      validation=ValidationConfig(validation_episodes=0))
    summary = train(cfg)
    assert summary["online_episodes"] == 1 and summary["learner_steps"] > 4
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["algo"] == "sac" and recorded["sac"]["n_step"] == 2 and recorded["train"]["algo"] == "sac"
    assert "# SAC (LeRobot's) policy: nist-usb" in (out / "README.md").read_text()
    policy, pid = resolve_policy(str(out), get_task("nist-usb"))
    assert isinstance(policy.actor, GaussianMeanActor) and pid.startswith("sac:")
    state = np.zeros(len(recorded["state_names"]), np.float32)
    action, source = policy.act(None, {"state": state})
    assert action.shape == (4,) and np.all(np.abs(action) <= 1) and source is ActionSource.AGENT
    with pytest.raises(ConfigError, match="replay.prioritized"):
        TrainConfig(algo="rlpd", dataset=dataset.root, out=tmp_path / "x", replay=ReplayConfig(prioritized=True))
