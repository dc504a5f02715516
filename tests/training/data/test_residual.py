"""Residual learning on the spiral: a logged episode's spiral actions are recomputed exactly from its states, a
network that outputs 0 acts as the spiral does, the replay gets the residual, and bad specs are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shield_data.errors import ConfigError
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import get_task
from shield_data.training.acting.policy import ActorPolicy
from shield_data.training.data.episodes import add_episodes, from_episode
from shield_data.training.data.features import Featurizer, WrenchConditioning
from shield_data.training.data.residual import COLUMNS, ResidualBase, ResidualConfig

SIZED = "spiral:pitch=0.0007,spiral_speed=0.015,max_radius=0.006"
CORNER = {"epsilon": [0.004, 0.004, 0.001, 0.0349], "offset": [0.004, -0.004, 0.0, 0.02]}
"""A reset at a corner of the +-4 mm square: the sized spiral needs a few turns, through every phase."""


@pytest.fixture(scope="module")
def cell():
    """The CLI's cell (iiwa, sensor noise) at +-4 mm, and the sized spiral as base."""
    task = get_task("nist-usb").replace(epsilon=(0.004, 0.004, 0.001, 0.0349))
    env = InsertionEnv(task, "pose-ft", robot="iiwa", sensor_noise=True)
    yield env, task, ResidualBase(ResidualConfig(SIZED, scale=0.5), task)
    env.close()


class Zero(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*x.shape[:-1], 4)


class Push(torch.nn.Module):
    """A constant residual: +x at full reach."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(*x.shape[:-1], 4)


def test_a_logged_spiral_episode_recomputes_to_its_own_actions(cell) -> None:
    env, task, base = cell
    for seed, options in ((1, CORNER), (2, {})):
        r = run_episode(env, make_scripted_policy(SIZED, task), seed=seed, index=0, keep=True, options=options)
        ep = r.episode
        cols = base.columns(ep.state())
        assert cols.shape == (ep.num_steps + 1, len(COLUMNS))
        np.testing.assert_allclose(cols[:-1, :4], ep.action, atol=1e-6)
        np.testing.assert_allclose(base.residual(cols[:-1, :4], ep.action), 0.0, atol=1e-5)
        phases = cols[:, 4:7]
        assert np.all(phases.sum(axis=1) == 1) and phases[0, 0] == 1  # one phase at a time, from the approach
        assert phases[:, 1].any() and np.all(cols[:, 7] >= 0)


def test_a_zero_residual_acts_as_the_spiral_and_a_push_moves_the_plug(cell) -> None:
    env, task, base = cell
    f = Featurizer("pose-ft", wrench=WrenchConditioning(tare=True, ema=0.5), residual=base)
    spiral = run_episode(env, make_scripted_policy(SIZED, task), seed=3, index=0, keep=True)
    zero = run_episode(env, ActorPolicy(Zero(), f), seed=3, index=0, keep=True)
    assert (zero.success, zero.steps) == (spiral.success, spiral.steps)
    np.testing.assert_allclose(zero.episode.action, spiral.episode.action, atol=1e-5)
    push = run_episode(env, ActorPolicy(Push(), f), seed=3, index=0, keep=True)
    applied = push.episode.action
    # the applied (logged) action is the spiral's + 0.5 in x, clipped; the plug drifts +x of the spiral's path
    cols = base.columns(push.episode.state())[:-1]
    np.testing.assert_allclose(applied, np.clip(cols[:, :4] + [0.5, 0, 0, 0], -1, 1), atol=1e-5)
    assert push.episode.state()[-1, 0] > spiral.episode.state()[-1, 0] + 0.002


def test_stream_rows_are_the_episode_rows_and_the_replay_gets_the_residual(cell) -> None:
    env, task, base = cell
    f = Featurizer("pose-ft", wrench=WrenchConditioning(tare=True, ema=0.5, history=2), residual=base)
    assert f.dim == 18 + 6 + len(COLUMNS) and f.names[-len(COLUMNS):] == COLUMNS
    assert f.indices[-len(COLUMNS):] == list(range(24, 24 + len(COLUMNS)))
    ep = run_episode(env, make_scripted_policy("scripted", task), seed=4, index=0, keep=True).episode
    rows = f.rows(ep.state())
    stream = f.stream()
    np.testing.assert_allclose(np.stack([stream.row(s) for s in ep.state()]), rows, atol=1e-6)

    class Recorder:
        def add_episode(self, states, actions, *args, **kwargs) -> None:
            self.states, self.actions = states, actions

    replay = Recorder()
    add_episodes(replay, f, [from_episode(ep)])  # type: ignore[arg-type]
    want = np.clip((ep.action - rows[:-1, f.base_action]) / 0.5, -1, 1)
    np.testing.assert_allclose(replay.actions, want, atol=1e-6)
    assert np.abs(replay.actions).max() > 0.1  # the demonstrator is not the spiral: a residual to learn


@pytest.mark.parametrize("kw, field, what", [
    ({"base": "scripted"}, "residual.base", "socket's true pose"),
    ({"base": "spiral:bogus=1"}, "--policy", "bogus"),
    ({"base": "spiral", "scale": 0.0}, "residual.scale", "(0, 2]"),
    ({"base": "spiral", "scale": float("nan")}, "residual.scale", "(0, 2]"),
])
def test_bad_residual_configs_are_refused_naming_the_field(kw, field, what) -> None:
    with pytest.raises(ConfigError, match=r"\(0, 2\]" if "(" in what else what) as exc:
        ResidualConfig(**kw)
    assert exc.value.field == field


def test_the_recorded_base_round_trips() -> None:
    base = ResidualBase(ResidualConfig(SIZED, scale=0.25), "nist-usb")
    again = ResidualBase.from_json(base.to_json())
    assert again is not None and again.cfg == base.cfg and again.task.name == "nist-usb"
    assert ResidualBase.from_json(None) is None
    with pytest.raises(ConfigError, match="no base"):
        ResidualBase(ResidualConfig(), "nist-usb")
