"""The one road into the replay: episodes from a dataset or from online rollouts as one small shape.

Usage::

    replay = UniformReplay(featurizer.dim, action_dim, gamma=0.99, n_step=10)
    add_episodes(replay, featurizer, dataset_episodes(load_replay(repo_id, root)))   # offline
    add_episodes(replay, featurizer, [from_episode(run_episode(..., keep=True).episode)])  # online

Both sources produce :class:`EpisodeData` (T+1 state rows, T step rows), and :func:`add_episodes` is the
only place that featurizes states and hands them to :meth:`UniformReplay.add_episode`, which derives each
transition's next state (1-step and n-step) from the T+1 rows once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator

import numpy as np

from shield_data import schema
from shield_data.datasets import ReplayTensors
from shield_data.episode import Episode
from shield_data.errors import DatasetError
from shield_data.training.data.features import Featurizer, goal_in_reset_frame
from shield_data.training.data.replay import UniformReplay


@dataclasses.dataclass(frozen=True)
class EpisodeData:
    """One episode as the replay takes it.

    Attributes:
        states: float32 (T+1, 18) ``observation.state`` rows; row T is the final state.
        actions: float32 (T, A) normalised actions.
        rewards: float32 (T,) rewards of the transitions.
        terminated: whether the last transition ended in a terminal state (no bootstrap from it).
        sources: (T,) ``schema.ActionSource`` values.
        bootstrap_last: False when the final state is unknown (a truncated dataset episode without a
            logged final state): the last transition is then dropped.
        images: uint8 (T+1, H, W, 3) camera frames aligned with ``states``, for image modalities; None
            otherwise.
        reset_pose: the episode's reset pose ``(x, y, z, rx, ry, yaw)`` in the base frame (its meta's
            ``reset_pose``), which a base-frame featurizer needs; None where unknown.
        goal: the episode's privileged goal (``features.goal_in_reset_frame``), which an asymmetric critic's
            featurizer needs; None where not asked for.
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    sources: np.ndarray
    bootstrap_last: bool = True
    images: np.ndarray | None = None
    reset_pose: np.ndarray | None = None
    goal: np.ndarray | None = None

    @property
    def num_steps(self) -> int:
        return int(len(self.actions))


def check_replay_tensors(rt: ReplayTensors, where: object, *,
                         action_names: list[str] = schema.ACTION_NAMES_XYZRZ) -> None:
    """Refuse replay tensors training cannot use, before any work: a typed one-line ``DatasetError``.

    ``action_names``: the action layout of the sim the policy will act in (the actor's output)."""
    if len(rt) == 0:
        raise DatasetError(where, "has no transitions (zero episodes or zero steps)")
    n_state = len(schema.STATE_NAMES)
    if rt.obs.ndim != 2 or rt.obs.shape[1] != n_state:
        raise DatasetError(where, f"observation.state has shape {tuple(rt.obs.shape)}, expected (N, {n_state}) "
                                  "(schema.STATE_NAMES)")
    if rt.action.ndim != 2 or rt.action.shape[1] == 0:
        raise DatasetError(where, f"action has shape {tuple(rt.action.shape)}: no action column with "
                                  "values (feature 'action' is missing or empty)")
    if rt.action.shape[1] != len(action_names):
        raise DatasetError(where, f"action has {rt.action.shape[1]} components; the sim acts with "
                                  f"{len(action_names)} ({', '.join(action_names)})")


def dataset_episodes(rt: ReplayTensors, frames: np.ndarray | None = None,
                     reset_poses: dict[int, np.ndarray] | None = None,
                     goals: dict[int, np.ndarray] | None = None) -> Iterator[EpisodeData]:
    """Episodes of a dataset's bulk replay tensors, in dataset order.

    An episode's T+1 states are its T step rows followed by its final state (the logged final state when
    the dataset has one, else the last step's own state with ``bootstrap_last`` from ``rt.valid``). A
    dataset has no camera frame of the final state, so ``frames`` (one per step row) repeats the last
    step's frame there (only bootstrapping from a truncated end reads it; a terminal end never is).
    ``reset_poses``, ``goals``: each dataset episode's reset pose and privileged goal, by episode index, where
    known.
    """
    ep = rt.episode_index.numpy()
    cuts = np.flatnonzero(np.diff(ep)) + 1
    obs, nxt = rt.obs.numpy(), rt.next_obs.numpy()
    action, reward, source = rt.action.numpy(), rt.reward.numpy(), rt.source.numpy()
    for idx in np.split(np.arange(len(ep)), cuts):
        if len(idx) == 0:
            continue
        last = idx[-1]
        yield EpisodeData(states=np.concatenate([obs[idx], nxt[idx[-1:]]], axis=0), actions=action[idx],
                          rewards=reward[idx], terminated=bool(rt.terminated[last]), sources=source[idx],
                          bootstrap_last=bool(rt.valid[last]),
                          images=None if frames is None else frames[np.concatenate([idx, idx[-1:]])],
                          reset_pose=(reset_poses or {}).get(int(ep[last])), goal=(goals or {}).get(int(ep[last])))


def from_episode(ep: Episode, camera: str | None = None, *, goal: bool = False) -> EpisodeData:
    """An in-memory episode (an online rollout, ``run_episode(keep=True)``) as :class:`EpisodeData`;
    ``camera``: the camera whose frames image modalities observe (None: no images); ``goal``: with its
    privileged goal from its meta (an asymmetric critic)."""
    return EpisodeData(states=ep.state(), actions=ep.action, rewards=ep.reward,
                       terminated=bool(ep.terminated[-1]) if ep.num_steps else False, sources=ep.source,
                       images=None if camera is None else ep.images.get(camera),
                       reset_pose=None if ep.meta.get("reset_pose") is None else np.asarray(ep.meta["reset_pose"]),
                       goal=goal_in_reset_frame(ep.meta, f"episode {ep.meta.get('seed', '?')}'s log") if goal else None)


def add_episodes(replay: UniformReplay, featurizer: Featurizer, episodes: Iterable[EpisodeData]) -> int:
    """Featurize each episode's states (and frames) and add it to ``replay``; returns the episodes read. A
    residual featurizer's replay gets each step's residual, not its applied action."""
    n = 0
    for e in episodes:
        rows = featurizer.rows(e.states, e.images if featurizer.image else None, reset_pose=e.reset_pose,
                               goal=e.goal)
        actions = e.actions
        if featurizer.residual is not None:  # the network's part of each applied action (``data.residual``)
            actions = featurizer.residual.residual(rows[:len(actions), featurizer.base_action], np.asarray(actions))
        replay.add_episode(rows, actions, e.rewards, e.terminated, e.sources, bootstrap_last=e.bootstrap_last)
        n += 1
    return n
