"""Feature maps: read LeRobot v3 datasets written by other tools into shield-data's replay layout.

A feature map is a TOML file (see ``docs/feature-map.md``) loaded by :meth:`FeatureMap.load`. It names the
dataset's action, reward and done features, which of its columns fill which components of our 18-d
``observation.state`` (``schema.STATE_NAMES``), how its action columns become our normalised action
(``schema.ACTION_NAMES_XYZRZ``), and the sim task of the online phase (``"none"``: offline only).
:func:`load_mapped_replay` then returns the same :class:`ReplayTensors` as :func:`load_replay`.

Usage::

    fmap = FeatureMap.load("maps/hil_serl.toml")
    check_modality(fmap, "pose-ft")          # FeatureMapError naming the components it lacks
    rt = load_mapped_replay("datasets/theirs", fmap)
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from shield_data import schema
from shield_data.datasets.format import column, load_dataset, table_of
from shield_data.datasets.replay import ReplayTensors
from shield_data.errors import ConfigError, DatasetError, one_line
from shield_data.schema import ActionSource

__all__ = ["OFFLINE", "STATE_GROUPS", "ActionColumn", "FeatureMap", "FeatureMapError", "FeatureRef",
           "StateEntry", "UnmappableDatasetError", "check_modality", "load_mapped_replay",
           "provided_components"]

OFFLINE = "none"
"""``task`` of a map whose dataset trains offline only (no sim task for the online phase)."""

_P, _V, _W = schema.POSE_NAMES, schema.VEL_NAMES, schema.WRENCH_NAMES
STATE_GROUPS: dict[str, tuple[str, ...]] = {
    "pose": tuple(_P), "position": tuple(_P[:3]), "rotation": tuple(_P[3:]),
    "velocity": tuple(_V), "linear_velocity": tuple(_V[:3]), "angular_velocity": tuple(_V[3:]),
    "wrench": tuple(_W), "force": tuple(_W[:3]), "torque": tuple(_W[3:]),
    **{name: (name,) for name in schema.STATE_NAMES},
}
"""Names a ``[state]`` key may use: a group of ``STATE_NAMES`` components, or one component."""

_REF = re.compile(r"^(?P<key>[^\[\]]+?)\s*(?:\[(?P<lo>\d*)(?P<colon>:?)(?P<hi>\d*)\])?$")
_KEYS = {"action": True, "reward": True, "done": True, "truncated": False, "intervention": False,
         "action_source": False}
"""``[keys]`` entries: whether each is required."""
_TOP = ("task", "default_source", "keys", "state", "action_map")


class FeatureMapError(ConfigError):
    """A feature map key has an invalid value, is unknown, or the file cannot be read; names the file."""

    def __init__(self, field: str, value: object, why: str, *, path: object = None) -> None:
        self.path, self.why = path, why
        super().__init__(field, value, why)
        if path is not None:
            self.args = (f"{path}: {self.args[0]}",)


class UnmappableDatasetError(DatasetError):
    """A dataset's features do not fit a feature map: lists each problem and the features it has."""

    def __init__(self, where: object, problems: list[str], features: list[str]) -> None:
        self.problems, self.features = problems, features
        super().__init__(where, f"cannot map features: {'; '.join(problems)}; dataset has [{', '.join(features)}]")


# ------------------------------------------------------------------------------------------ map entries
@dataclasses.dataclass(frozen=True)
class FeatureRef:
    """Columns of one dataset feature: ``key`` (all), ``key[i]`` (one) or ``key[a:b]`` (a:b, either open)."""

    key: str
    start: int | None = None
    stop: int | None = None
    single: bool = False

    @classmethod
    def parse(cls, text: object) -> FeatureRef:
        """Raises ValueError for anything but ``key``, ``key[i]`` or ``key[a:b]`` with ``a < b``."""
        m = _REF.match(text.strip()) if isinstance(text, str) else None
        if m is None or not m.group("key").strip():
            raise ValueError("must be 'feature', 'feature[i]' or 'feature[a:b]'")
        lo, colon, hi = m.group("lo"), m.group("colon"), m.group("hi")
        if "[" not in text:
            return cls(m.group("key"))
        if not colon:
            if not lo:
                raise ValueError("empty index '[]'")
            return cls(m.group("key"), int(lo), int(lo) + 1, single=True)
        start, stop = int(lo) if lo else None, int(hi) if hi else None
        if start is not None and stop is not None and stop <= start:
            raise ValueError(f"empty slice [{start}:{stop}]")
        return cls(m.group("key"), start, stop)

    def columns(self, width: int) -> range:
        """The column indices in a feature of ``width`` columns; ValueError when out of range."""
        start = 0 if self.start is None else self.start
        stop = width if self.stop is None else self.stop
        if start >= width or stop > width:
            raise ValueError(f"{self} is out of range: {self.key!r} has {width} column{'s' * (width != 1)}")
        return range(start, stop)

    def __str__(self) -> str:
        if self.single:
            return f"{self.key}[{self.start}]"
        if self.start is None and self.stop is None:
            return self.key
        return f"{self.key}[{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}]"


@dataclasses.dataclass(frozen=True)
class StateEntry:
    """One ``[state]`` entry: our ``components`` <- the concatenated ``refs`` columns times ``scale``."""

    name: str
    components: tuple[str, ...]
    refs: tuple[FeatureRef, ...]
    scale: float = 1.0


@dataclasses.dataclass(frozen=True)
class ActionColumn:
    """One ``[action_map]`` entry: our action ``component`` = their action ``column`` / ``scale``."""

    component: str
    column: int
    scale: float = 1.0


@dataclasses.dataclass(frozen=True)
class FeatureMap:
    """A parsed feature map (build it with :meth:`load` or :meth:`from_dict`, which validate every key).

    Attributes:
        task: the sim task of the online phase; None for an offline-only dataset (``task = "none"``).
        action, reward, done: the dataset's feature keys of the action, the reward and the done flag.
        truncated: the key of a truncation flag, or None (an episode end without done counts as cut).
        intervention: the key of a bool flag whose true steps are ``ActionSource.CORRECTION``, or None.
        action_source: the key of an integer ``ActionSource`` column, or None.
        default_source: the source of every step that ``intervention`` does not mark.
        state: the ``[state]`` entries, in file order.
        action_map: our action components from their action's columns; None: the action is ours as is.
        clip: clip the mapped action to [-1, 1] instead of refusing values outside it.
        path: the file the map came from (named by every error), or None.
    """

    task: str | None
    action: str
    reward: str
    done: str
    state: tuple[StateEntry, ...]
    truncated: str | None = None
    intervention: str | None = None
    action_source: str | None = None
    default_source: ActionSource = ActionSource.DEMO
    action_map: tuple[ActionColumn, ...] | None = None
    clip: bool = False
    path: pathlib.Path | None = None

    @property
    def offline_only(self) -> bool:
        return self.task is None

    @classmethod
    def load(cls, path: str | pathlib.Path) -> FeatureMap:
        """Read a feature map TOML file.

        Raises:
            FeatureMapError: the file is missing, is not TOML, or a key is unknown, missing or invalid;
                the message names the file and the key.
        """
        path = pathlib.Path(path)
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise FeatureMapError("path", str(path), f"cannot read the feature map: {exc.strerror or exc}") from None
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise FeatureMapError("path", str(path), f"not valid TOML: not UTF-8 text (byte {exc.start})") \
                from None
        except (tomllib.TOMLDecodeError, ValueError, RecursionError) as exc:
            raise FeatureMapError("path", str(path), f"not valid TOML: {one_line(exc)}") from None
        return cls.from_dict(data, path=path)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, path: str | pathlib.Path | None = None) -> FeatureMap:
        """A map from parsed TOML; raises :class:`FeatureMapError` naming ``path`` and the key."""
        path = None if path is None else pathlib.Path(path)

        def fail(field: str, value: object, why: str) -> FeatureMapError:
            return FeatureMapError(field, value, why, path=path)

        _known(data, "", _TOP, fail)
        task = data.get("task")
        if not isinstance(task, str) or not task.strip():
            raise fail("task", task, f"required: the sim task of the online phase, or {OFFLINE!r} for offline only")
        if task != OFFLINE:
            from shield_data.sim_collect.tasks import TASKS  # imports mujoco: only for maps that name a task

            if task not in TASKS:
                raise fail("task", task, f"unknown task; known: {', '.join(sorted(TASKS))}, or {OFFLINE!r} for "
                                         "offline only")
        source = data.get("default_source", "demo")
        try:
            if not isinstance(source, str):
                raise ValueError(f"must be one of {[s.label for s in ActionSource]}")
            default = ActionSource.parse(source)
        except ValueError as exc:
            raise fail("default_source", source, str(exc)) from None

        keys = _table(data, "keys", fail, required=True)
        _known(keys, "keys", tuple(_KEYS), fail)
        for k, required in _KEYS.items():
            v = keys.get(k)
            if (v is None and required) or (v is not None and (not isinstance(v, str) or not v.strip())):
                raise fail(f"keys.{k}", v, "required: the dataset's feature key" if v is None else
                           "must be a non-empty feature key string")
        if keys.get("intervention") and keys.get("action_source"):
            raise fail("keys.action_source", keys["action_source"], "give keys.intervention or keys.action_source, "
                                                                    "not both")

        state_tab = _table(data, "state", fail, required=True)
        if not state_tab:
            raise fail("state", {}, "must map at least one state component")
        entries, owner = [], {}
        for name, value in state_tab.items():
            field = f"state.{name}"
            if name not in STATE_GROUPS:
                raise fail(field, value, f"unknown state name; known: {', '.join(STATE_GROUPS)}")
            scale = 1.0
            if isinstance(value, Mapping):
                _known(value, field, ("from", "scale"), fail)
                scale = value.get("scale", 1.0)
                if isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) \
                        or scale == 0:
                    raise fail(f"{field}.scale", scale, "must be a finite non-zero number (SI value = column * scale)")
                value = value.get("from")
                field += ".from"
            items = [value] if isinstance(value, str) else value
            if not isinstance(items, list) or not items:
                raise fail(field, value, "must be 'feature[a:b]', a list of them, or a table {from, scale}")
            try:
                refs = tuple(FeatureRef.parse(v) for v in items)
            except ValueError as exc:
                raise fail(field, value, str(exc)) from None
            for comp in STATE_GROUPS[name]:
                if comp in owner:
                    raise fail(field, value, f"component {comp} is mapped twice (also by state.{owner[comp]})")
                owner[comp] = name
            entries.append(StateEntry(name, STATE_GROUPS[name], refs, float(scale)))

        action_map, clip = None, False
        amap = _table(data, "action_map", fail, required=False)
        if amap is not None:
            _known(amap, "action_map", (*schema.ACTION_NAMES_XYZRZ, "clip"), fail)
            clip = amap.get("clip", False)
            if not isinstance(clip, bool):
                raise fail("action_map.clip", clip, "must be true or false")
            cols = []
            for comp in schema.ACTION_NAMES_XYZRZ:
                if comp in amap:
                    cols.append(_action_column(comp, amap[comp], fail))
            if not cols:
                raise fail("action_map", dict(amap), f"must map at least one of {schema.ACTION_NAMES_XYZRZ}")
            action_map = tuple(cols)
        return cls(task=None if task == OFFLINE else task, action=keys["action"], reward=keys["reward"],
                   done=keys["done"], truncated=keys.get("truncated"), intervention=keys.get("intervention"),
                   action_source=keys.get("action_source"), default_source=default, state=tuple(entries),
                   action_map=action_map, clip=clip, path=path)


def _known(table: Mapping[str, Any], section: str, known: tuple[str, ...], fail) -> None:
    for k in table:
        if k not in known:
            raise fail(f"{section}.{k}" if section else k, table[k], f"unknown key; known: {', '.join(known)}")


def _table(data: Mapping[str, Any], key: str, fail, *, required: bool) -> Mapping[str, Any] | None:
    value = data.get(key)
    if value is None and not required:
        return None
    if not isinstance(value, Mapping):
        raise fail(key, value, f"required: a [{key}] table" if value is None else "must be a table")
    return value


def _action_column(comp: str, value: object, fail) -> ActionColumn:
    field, scale = f"action_map.{comp}", 1.0
    if isinstance(value, Mapping):
        _known(value, field, ("column", "scale"), fail)
        scale = value.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) or not scale > 0:
            raise fail(f"{field}.scale", scale, "must be a positive finite number (the value that maps to 1)")
        value, field = value.get("column"), f"{field}.column"
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise fail(field, value, "must be a column index (integer >= 0) of the action feature")
    return ActionColumn(comp, value, float(scale))


# ------------------------------------------------------------------------------------------ checks
def provided_components(fmap: FeatureMap) -> list[str]:
    """The ``STATE_NAMES`` components the map fills, in ``STATE_NAMES`` order (the others are 0)."""
    have = {c for e in fmap.state for c in e.components}
    return [n for n in schema.STATE_NAMES if n in have]


def check_modality(fmap: FeatureMap, modality: str) -> None:
    """Refuse a modality whose state components the map does not provide.

    Raises:
        ConfigError: the modality is unknown.
        FeatureMapError: the modality observes the wrist camera (a map carries no frames), or needs
            components the map's ``[state]`` lacks (named).
    """
    from shield_data.sim_collect.observation import get_modality

    spec = get_modality(modality)
    if spec.image:
        raise FeatureMapError("modality", modality, "observes the wrist camera; a feature map maps no camera "
                                                    "frames (use pose or pose-ft)", path=fmap.path)
    have = set(provided_components(fmap))
    missing = [schema.STATE_NAMES[i] for i in spec.indices() if schema.STATE_NAMES[i] not in have]
    if missing:
        raise FeatureMapError("modality", modality, f"needs state components {', '.join(missing)} that the "
                                                    f"map's [state] does not provide (it provides "
                                                    f"{', '.join(sorted(have, key=schema.STATE_NAMES.index))})",
                              path=fmap.path)


# ------------------------------------------------------------------------------------------ loading
class _Columns:
    """Reads a dataset's columns once each as float 2-D arrays, collecting problems instead of raising."""

    def __init__(self, table, where: object) -> None:
        self.table, self.where = table, where
        self.names = set(table.column_names)
        self.cache: dict[str, np.ndarray] = {}
        self.problems: list[str] = []

    def get(self, key: str, what: str, field: str) -> np.ndarray | None:
        if key not in self.names:
            self.problems.append(f"missing {what} (map key {field} = {key!r} not in dataset)")
            return None
        if key not in self.cache:
            arr = column(self.table, key, self.where)
            try:
                arr = arr.astype(np.float64)
            except (TypeError, ValueError):
                self.problems.append(f"{field} = {key!r}: feature is not numeric (dtype {arr.dtype})")
                return None
            self.cache[key] = arr.reshape(len(arr), -1)
        return self.cache[key]

    def scalar(self, key: str | None, what: str, field: str) -> np.ndarray | None:
        if key is None:
            return None
        arr = self.get(key, what, field)
        if arr is not None and arr.shape[1] != 1:
            self.problems.append(f"{field} = {key!r}: has {arr.shape[1]} columns, expected 1")
            return None
        return None if arr is None else arr[:, 0]


def _map_state(cols: _Columns, fmap: FeatureMap, n: int) -> np.ndarray:
    obs = np.zeros((n, len(schema.STATE_NAMES)), np.float64)
    for e in fmap.state:
        field, parts = f"state.{e.name}", []
        for ref in e.refs:
            arr = cols.get(ref.key, field, field)
            if arr is None:
                continue
            try:
                parts.append(arr[:, list(ref.columns(arr.shape[1]))])
            except ValueError as exc:
                cols.problems.append(f"{field} = {str(ref)!r}: {exc}")
        if len(parts) != len(e.refs):
            continue
        got = sum(p.shape[1] for p in parts)
        if got != len(e.components):
            refs = ", ".join(repr(str(r)) for r in e.refs)
            cols.problems.append(f"{field} = {refs}: gives {got} column{'s' * (got != 1)} for "
                                 f"{len(e.components)} component{'s' * (len(e.components) != 1)} "
                                 f"({', '.join(e.components)})")
            continue
        obs[:, [schema.STATE_NAMES.index(c) for c in e.components]] = np.concatenate(parts, axis=1) * e.scale
    return obs


def _map_action(cols: _Columns, fmap: FeatureMap) -> np.ndarray | None:
    arr = cols.get(fmap.action, "action", "keys.action")
    if arr is None:
        return None
    ours = schema.ACTION_NAMES_XYZRZ
    if fmap.action_map is None:
        if arr.shape[1] != len(ours):
            cols.problems.append(f"keys.action = {fmap.action!r}: has {arr.shape[1]} columns, our action has "
                                 f"{len(ours)} ({', '.join(ours)}): add an [action_map]")
            return None
        return arr
    out = np.zeros((len(arr), len(ours)), np.float64)
    for c in fmap.action_map:
        if c.column >= arr.shape[1]:
            cols.problems.append(f"action_map.{c.component} = {c.column}: out of range, {fmap.action!r} has "
                                 f"{arr.shape[1]} columns")
            continue
        out[:, ours.index(c.component)] = arr[:, c.column] / c.scale
    return out


def load_mapped_replay(root: str | pathlib.Path | None, fmap: FeatureMap, *, repo_id: str | None = None,
                       dataset=None) -> ReplayTensors:
    """Bulk-load the transitions of any LeRobot v3 dataset through a feature map.

    The same tensors as :func:`load_replay`: ``obs`` has the 18 ``STATE_NAMES`` columns (the unmapped ones
    0), ``action`` our 4 normalised components. A dataset has no final states here (a sidecar's are in
    our layout, not the dataset's), so an episode's last ``next_obs`` is its own state, and a last step
    that is not terminal (not done, or truncated) is ``truncated`` with ``valid`` False (never bootstrapped).

    Args:
        root: the dataset directory (None: ``repo_id`` in the Hugging Face cache).
        fmap: the feature map.
        repo_id: the dataset's repo id (default ``local/<root name>``).
        dataset: an already open ``LeRobotDataset``, to skip opening it again.

    Raises:
        UnmappableDatasetError: a mapped feature is missing or has the wrong shape, a slice is out of
            range (every problem, and the features the dataset has, on one line).
        DatasetError: the dataset cannot be opened, or holds NaN/inf or out-of-range actions or sources.
    """
    if repo_id is None:
        if root is None:
            raise DatasetError("dataset", "give root or repo_id")
        repo_id = f"local/{pathlib.Path(root).name}"
    ds = dataset if dataset is not None else load_dataset(repo_id, root)
    where = root or repo_id
    table = table_of(ds)
    cols = _Columns(table, where)
    n = table.num_rows
    ep_idx = cols.get("episode_index", "episode_index (LeRobot's episode column)", "episode_index")
    obs = _map_state(cols, fmap, n)
    action = _map_action(cols, fmap)
    reward = cols.scalar(fmap.reward, "reward", "keys.reward")
    done = cols.scalar(fmap.done, "done", "keys.done")
    trunc = cols.scalar(fmap.truncated, "truncated", "keys.truncated")
    interv = cols.scalar(fmap.intervention, "intervention", "keys.intervention")
    src = cols.scalar(fmap.action_source, "action_source", "keys.action_source")
    if cols.problems:
        raise UnmappableDatasetError(where, cols.problems, sorted(table.column_names))
    assert ep_idx is not None and action is not None and reward is not None and done is not None
    if not (np.isfinite(obs).all() and np.isfinite(action).all() and np.isfinite(reward).all()):
        raise DatasetError(where, "a mapped state, action or reward contains NaN/inf")
    peak = float(np.abs(action).max(initial=0.0))
    if peak > 1.0 + 1e-6:
        if not fmap.clip:
            raise DatasetError(where, f"mapped action reaches {peak:.4g}, outside [-1, 1]: set action_map "
                                      f"scales (the value that maps to 1), or action_map.clip = true")
        action = np.clip(action, -1.0, 1.0)
    source = np.full(n, int(fmap.default_source), np.int64)
    if interv is not None:
        source[interv != 0] = ActionSource.CORRECTION
    if src is not None:
        bad = sorted({float(v) for v in src if v not in {s.value for s in ActionSource}})
        if bad:
            raise DatasetError(where, f"{fmap.action_source!r} holds {bad[:5]}, not ActionSource values "
                                      f"{[int(s) for s in ActionSource]}")
        source = src.astype(np.int64)
    ep_idx = ep_idx[:, 0].astype(np.int64)
    done = done != 0
    trunc = trunc != 0 if trunc is not None else np.zeros(n, bool)
    last = np.ones(n, bool)
    last[:-1] = ep_idx[1:] != ep_idx[:-1]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = obs[last]
    terminated = done & ~trunc
    trunc = trunc | (last & ~terminated)  # an end without done was cut by the recording
    valid = ~(last & trunc)
    t = torch.from_numpy
    return ReplayTensors(obs=t(obs.astype(np.float32)), action=t(action.astype(np.float32)),
                         reward=t(reward.astype(np.float32)), next_obs=t(next_obs.astype(np.float32)),
                         terminated=t(terminated), truncated=t(trunc), source=t(source), episode_index=t(ep_idx),
                         valid=t(valid), state_names=list(schema.STATE_NAMES),
                         action_names=list(schema.ACTION_NAMES_XYZRZ))
