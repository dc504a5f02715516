"""The one road into the replay: dataset episodes and online rollouts as ``EpisodeData``, added by one function."""

from __future__ import annotations

import numpy as np

from shield_data.datasets import load_replay
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.training.data.episodes import EpisodeData, add_episodes, dataset_episodes, from_episode
from shield_data.training.data.features import Featurizer
from shield_data.training.data.replay import _FIELDS, UniformReplay


def _replay(dim: int = 18, action_dim: int = 4) -> UniformReplay:
    return UniformReplay(dim, action_dim, gamma=0.99, n_step=10)


def _contents(rb: UniformReplay) -> dict[str, np.ndarray]:
    return {f: rb._data[f][: rb.size].copy() for f in _FIELDS}


def test_dataset_episodes_cover_the_dataset_in_order(dataset) -> None:
    rt = load_replay(dataset.repo_id, dataset.root)
    eps = list(dataset_episodes(rt))
    assert len(eps) == dataset.report.episodes == len(dataset.logs.results)
    assert [e.num_steps for e in eps] == [r.steps for r in dataset.logs.results]
    np.testing.assert_array_equal(np.concatenate([e.actions for e in eps]), rt.action.numpy())
    np.testing.assert_array_equal(np.concatenate([e.states[:-1] for e in eps]), rt.obs.numpy())
    for e in eps:
        assert e.states.shape == (e.num_steps + 1, 18) and e.states.dtype == np.float32
        assert e.images is None and e.bootstrap_last
    # The final state row is the logged final state, not a copy of the last step's state.
    assert all(not np.array_equal(e.states[-1], e.states[-2]) for e in eps)


def test_replay_next_obs_is_the_dataset_next_state(dataset) -> None:
    """The replay derives next states from the T+1 rows once; they agree with the loader's flat next_obs."""
    rt = load_replay(dataset.repo_id, dataset.root)
    rb = _replay()
    assert add_episodes(rb, Featurizer("pose-ft"), dataset_episodes(rt)) == dataset.report.episodes
    d = _contents(rb)
    valid = rt.valid.numpy()
    assert len(rb) == int(valid.sum())
    np.testing.assert_array_equal(d["obs"], rt.obs.numpy()[valid])
    np.testing.assert_array_equal(d["next_obs"], rt.next_obs.numpy()[valid])
    np.testing.assert_array_equal(d["source"], rt.source.numpy()[valid])
    assert (d["discount1"] == 0).sum() == int(rt.terminated.sum())


def test_online_episode_takes_the_same_road(make_env, task) -> None:
    ep = run_episode(make_env(), make_scripted_policy("scripted", task), seed=4, keep=True).episode
    data = from_episode(ep)
    assert data.num_steps == ep.num_steps and data.terminated == bool(ep.terminated[-1]) and data.images is None
    np.testing.assert_array_equal(data.states, ep.state())
    by_road, direct = _replay(), _replay()
    add_episodes(by_road, Featurizer("pose-ft"), [data])
    direct.add_episode(ep.state(), ep.action, ep.reward, bool(ep.terminated[-1]), ep.source)
    a, b = _contents(by_road), _contents(direct)
    for f in _FIELDS:
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)


def test_unknown_final_state_drops_the_last_transition() -> None:
    T = 4
    e = EpisodeData(states=np.zeros((T + 1, 18), np.float32), actions=np.zeros((T, 4), np.float32),
                    rewards=np.zeros(T, np.float32), terminated=False, sources=np.zeros(T, np.int8),
                    bootstrap_last=False)
    rb = _replay()
    add_episodes(rb, Featurizer("pose-ft"), [e])
    assert len(rb) == T - 1

