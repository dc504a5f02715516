"""The JAX-compiled DDPG update (``--ddpg.backend jax``): the torch learner's update, weights and run files;
its own checkpoints resume it bit-identically; a sync run on the realistic cell trains and evaluates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.logs import read_episode
from shield_data.schema import ActionSource
from shield_data.sim_collect.observation import get_modality
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.agents.registry import make_learner
from shield_data.training.data.replay import PrioritizedReplay, ReplayConfig, UniformReplay

jax_ddpg = pytest.importorskip("shield_data.training.agents.ddpg_jax")


def _fill(rb, dataset):
    for p in dataset.logs.paths:
        ep = read_episode(p)
        rb.add_episode(ep.state(), ep.action, ep.reward, bool(ep.terminated[-1]), ep.source)
    return rb


@pytest.fixture(scope="module")
def demo_replay(dataset) -> UniformReplay:
    return _fill(UniformReplay(len(schema.STATE_NAMES), len(schema.ACTION_NAMES_XYZRZ), gamma=0.99, n_step=10),
                 dataset)


def _pair(**cfg):
    idx = get_modality("pose-ft").indices()
    config = DDPGConfig(hidden=(32, 32), batch_size=64, **cfg)
    args = (config, len(schema.ACTION_NAMES_XYZRZ), idx, [schema.STATE_SCALE[i] for i in idx])
    return DDPGLearner(*args, seed=3), jax_ddpg.JaxDDPGLearner(*args, seed=3)


@pytest.mark.parametrize("cfg", [{}, {"bc_weight": 10.0, "bc_filter": False, "bc_half_life": 20, "bc_floor": 1.0},
                                 {"critics": 2, "bc_weight": 1.0, "bc_corrections": True, "n_step_weight": 0.5}],
                         ids=["plain", "bc-unfiltered-decaying", "ensemble-filtered-bc"])
def test_the_jax_update_is_the_torch_update(demo_replay, cfg) -> None:
    """Same seed, same minibatches: the same initial weights, the same losses and, after 30 updates, the same
    weights to float rounding (another matmul and reduction order)."""
    torch.set_num_threads(1)
    ref, fast = _pair(**cfg)
    for name in ("actor", "critic", "actor_t", "critic_t"):
        for (k, a), b in zip(getattr(ref, name).state_dict().items(), getattr(fast, name).state_dict().values()):
            assert torch.equal(a, b), (name, k)
    for i in range(30):
        batch = demo_replay.sample(np.random.default_rng(i), 64)
        m_ref = ref.step({k: v.clone() for k, v in batch.items()})
        m_fast = fast.step({k: v.clone() for k, v in batch.items()})
        assert m_fast.keys() == m_ref.keys()
        for k in m_ref:
            assert m_fast[k] == pytest.approx(m_ref[k], rel=1e-3, abs=1e-5), (i, k)
    for name in ("actor", "critic", "critic_t"):
        for k, a in getattr(ref, name).state_dict().items():
            np.testing.assert_allclose(getattr(fast, name).state_dict()[k], a, atol=2e-4, err_msg=f"{name}.{k}")
    assert fast.steps == ref.steps == 30


class _Unpacked:
    """A replay without ``sample_rows``: the learner's general path (per-field tensors)."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def sample(self, rng, batch_size):
        return self.inner.sample(rng, batch_size)

    def update(self, batch, td) -> None:
        pass


def test_the_packed_rows_of_a_uniform_replay_train_as_its_batches(demo_replay) -> None:
    """``run`` on a uniform replay cuts the fields from one gathered row matrix inside XLA: the same draws,
    the same update, as the per-field batches (and the torch learner's), to float rounding."""
    torch.set_num_threads(1)
    rows = demo_replay.sample_rows(np.random.default_rng(4), 64)
    batch = demo_replay.sample(np.random.default_rng(4), 64)
    assert demo_replay.columns.keys() == batch.keys()
    for f, c in demo_replay.columns.items():
        np.testing.assert_array_equal(rows[:, c], batch[f].numpy())
    ref, packed = _pair(bc_weight=10.0, bc_filter=False)
    _, plain = _pair(bc_weight=10.0, bc_filter=False)
    for learner, replay in ((ref, _Unpacked(demo_replay)), (packed, demo_replay), (plain, _Unpacked(demo_replay))):
        learner.rng = np.random.default_rng(9)
        learner.run(replay, 25)
    assert packed.steps == plain.steps == 25 and packed.last_metrics.keys() == plain.last_metrics.keys()
    for k in plain.last_metrics:
        assert packed.last_metrics[k] == pytest.approx(plain.last_metrics[k], rel=1e-4, abs=1e-6), k
    for k, a in plain.critic.state_dict().items():
        np.testing.assert_allclose(packed.critic.state_dict()[k], a, atol=1e-5, err_msg=k)
        np.testing.assert_allclose(packed.critic.state_dict()[k], ref.critic.state_dict()[k], atol=2e-4, err_msg=k)
    assert PrioritizedReplay.sample_rows is None  # its batches carry weights: never packed


def test_prioritised_weights_and_td_errors_as_the_torch_learner(dataset) -> None:
    torch.set_num_threads(1)
    ref, fast = _pair()
    tds = []
    for learner in (ref, fast):
        rb = _fill(PrioritizedReplay(len(schema.STATE_NAMES), len(schema.ACTION_NAMES_XYZRZ), gamma=0.99,
                                     n_step=10), dataset)
        learner.rng = np.random.default_rng(5)
        learner.run(rb, 5)
        tds.append(learner._last_td)
    np.testing.assert_allclose(tds[1], tds[0], rtol=1e-3, atol=1e-6)


def test_a_restored_jax_learner_continues_bit_identically(demo_replay, tmp_path) -> None:
    torch.set_num_threads(1)
    _, a = _pair(bc_weight=2.0)
    a.run(demo_replay, 7)
    a.save_state(tmp_path / "state.safetensors")
    _, b = _pair(bc_weight=2.0)
    b.restore_state(tmp_path / "state.safetensors")
    a.run(demo_replay, 6)
    b.run(demo_replay, 6)
    assert a.last_metrics == b.last_metrics and a.steps == b.steps == 13
    for k, v in a.critic.state_dict().items():
        assert torch.equal(v, b.critic.state_dict()[k]), k
    ref, _ = _pair(bc_weight=2.0)  # the torch learner's checkpoint is another form: refused, named
    ref.save_state(tmp_path / "torch.safetensors")
    with pytest.raises(ValueError, match="--ddpg.backend torch"):
        b.restore_state(tmp_path / "torch.safetensors")


def test_the_acting_network_is_updated_in_place_and_weights_go_both_ways(demo_replay) -> None:
    """The sync loop acts with ``learner.actor`` itself: after ``run`` it holds the new weights; weights put
    in with ``load_weights`` are what the next update starts from."""
    torch.set_num_threads(1)
    _, fast = _pair()
    actor = fast.actor
    before = fast.weights()
    fast.run(demo_replay, 3)
    assert fast.actor is actor and not torch.equal(actor.net[0].weight, before["net.0.weight"])
    fast.load_weights(before)
    np.testing.assert_array_equal(np.asarray(fast._state["actor"]["net.0.weight"]), before["net.0.weight"].numpy())


def test_the_registry_builds_it_and_a_sync_run_on_the_realistic_cell_trains_and_evaluates(dataset, tmp_path) -> None:
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.train import train

    idx = get_modality("pose-ft").indices()
    assert isinstance(make_learner(DDPGConfig(backend="jax"), 4, idx, [1.0] * len(idx), seed=0),
                      jax_ddpg.JaxDDPGLearner)
    runs = []
    for name in ("a", "b"):
        cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / name, seed=0,
                          ddpg=DDPGConfig(hidden=(32, 32), batch_size=32, backend="jax", bc_weight=10.0,
                                          bc_filter=False),
                          system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                          budget=BudgetConfig(offline_steps=20, online_episodes=2))
        assert cfg.robot == "iiwa" and cfg.sensor_noise
        s = train(cfg)
        assert s["online_episodes"] == 2
        runs.append(tmp_path / name)
    recorded = json.loads((runs[0] / "config.json").read_text())
    assert recorded["ddpg"]["backend"] == "jax"
    from safetensors.torch import load_file

    a, b = (load_file(str(r / "actor.safetensors")) for r in runs)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit-reproducible in its mode
    policy, _ = resolve_policy(str(runs[0]), get_task("nist-usb"))  # eval's torch actor loads its weights
    act, _ = policy.act(None, {"state": np.zeros(18, np.float32)})
    assert act.shape == (4,) and np.all(np.abs(act) <= 1)


def test_jax_is_the_default_and_a_run_recorded_before_it_resumes_with_torch(tmp_path) -> None:
    """The learner runs the JAX update unless told otherwise; a run recorded before the backend existed was
    the torch learner's, and its checkpoint resumes with torch."""
    from shield_data.training.config import SystemConfig, TrainConfig

    assert DDPGConfig().backend == "jax"
    cfg = TrainConfig(dataset=tmp_path, out=tmp_path / "run", system=SystemConfig(sync=True))
    old = cfg.to_json()
    del old["ddpg"]["backend"]
    assert TrainConfig.from_json(old).ddpg.backend == "torch"
    assert TrainConfig.from_json(cfg.to_json()).ddpg.backend == "jax"


def test_ddpg_with_a_demo_fraction_samples_symmetrically_on_the_packed_path(dataset, tmp_path) -> None:
    """``--ddpg.demo-fraction``: the run's replay is symmetric (the corrections on the demonstrations' side
    with ``bc_corrections``), and the JAX learner takes its packed rows: the same weights as the torch
    learner on the same draws."""
    from shield_data.training.config import TrainConfig
    from shield_data.training.data.replay import SymmetricReplay
    from shield_data.training.system.parts import make_replay

    for corr, side in ((False, {int(ActionSource.DEMO)}), (True, {int(ActionSource.DEMO), int(ActionSource.CORRECTION)})):
        cfg = TrainConfig.from_flat({"out": tmp_path / f"r{corr}", "demos": False, "offline_steps": 0,
                                     "ddpg": DDPGConfig(demo_fraction=0.25, bc_weight=1.0, bc_corrections=corr)})
        rb = make_replay(cfg, 4, 2)
        assert isinstance(rb, SymmetricReplay) and set(rb._demo_sources.tolist()) == side
    with pytest.raises(ConfigError, match="demo_fraction"):
        DDPGConfig(demo_fraction=1.0)
    with pytest.raises(ConfigError, match="replay.prioritized"):
        TrainConfig.from_flat({"out": tmp_path / "p", "demos": False, "offline_steps": 0,
                               "replay": ReplayConfig(prioritized=True), "ddpg": DDPGConfig(demo_fraction=0.25)})
    torch.set_num_threads(1)
    sym = SymmetricReplay(UniformReplay(len(schema.STATE_NAMES), len(schema.ACTION_NAMES_XYZRZ), gamma=0.99,
                                        n_step=10), 0.5)
    for p in dataset.logs.paths:  # each episode twice: as a demonstration, and as the agent's
        ep = read_episode(p)
        for src in (ActionSource.DEMO, ActionSource.AGENT):
            sym.add_episode(ep.state(), ep.action, ep.reward, bool(ep.terminated[-1]),
                            np.full(len(ep.action), src, np.int8))
    ref, fast = _pair(demo_fraction=0.5, bc_weight=1.0, bc_filter=False)
    ref.run(sym, 10)
    fast.run(sym, 10)
    assert fast.steps == ref.steps == 10
    for k, a in ref.actor.state_dict().items():
        np.testing.assert_allclose(fast.actor.state_dict()[k], a, atol=2e-4, err_msg=k)
