"""Dataset recipes: a small TOML file that rebuilds a dataset exactly (task, policy, episodes, seeds,
condition, converter options). ``shield-data build RECIPE.toml``.

Example::

    [dataset]
    repo_id = "local/nist-usb-demos"
    root = "datasets/nist-usb-demos"

    [[collect]]
    task = "nist-usb"
    policy = "scripted"
    episodes = 25
    seed = 0
    condition = "perturbation"
    epsilon = [0.002, 0.002, 0.001, 0.0]   # optional, x y z (m) rz (rad)

    [convert]
    include_incomplete = false
"""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
import tomllib
from collections.abc import Callable
from typing import Any

from shield_data.errors import ConfigError, DatasetError
from shield_data.progress import ProgressSink
from shield_data.sim_collect.policies import SCRIPTED_POLICIES, Policy, is_scripted, make_scripted_policy
from shield_data.sim_collect.tasks import TaskSpec

PolicyResolver = Callable[[str, TaskSpec], tuple[Policy, str]]
"""``(policy spec, task) -> (policy, policy id)``, e.g. ``training.acting.policy.resolve_policy``."""

CONDITIONS = ("perturbation",)


@dataclasses.dataclass
class CollectStep:
    """One collection run of a recipe (see ``shield-data collect``)."""

    task: str
    policy: str
    episodes: int
    seed: int
    condition: str = "perturbation"
    epsilon: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise ConfigError("collect.condition", self.condition, f"known conditions: {list(CONDITIONS)}")
        if self.episodes < 1:
            raise ConfigError("collect.episodes", self.episodes, "must be >= 1")
        if self.epsilon is not None:
            self.epsilon = tuple(float(e) for e in self.epsilon)  # type: ignore[assignment]
            if len(self.epsilon) != 4:
                raise ConfigError("collect.epsilon", self.epsilon, "needs 4 numbers: x, y, z (m), rz (rad)")


@dataclasses.dataclass
class Recipe:
    """A dataset recipe.

    Attributes:
        repo_id: the dataset's repo id.
        root: where the dataset is built (relative paths are relative to the recipe file).
        collect: the collection runs, in order (episode indices continue across runs).
        include_incomplete: converter option.
        keep_logs: keep the MCAP logs next to the dataset (``<root>.logs``) instead of deleting them.
    """

    repo_id: str
    root: pathlib.Path
    collect: list[CollectStep]
    include_incomplete: bool = False
    keep_logs: bool = True
    source: str = ""


def load_recipe(path: pathlib.Path) -> Recipe:
    """Parse and validate a recipe file; errors name the file and the field."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("recipe", str(path), "no such file")
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("recipe", str(path), f"not valid TOML: {exc}") from None
    ds: dict[str, Any] = data.get("dataset", {})
    for key in ("repo_id", "root"):
        if key not in ds:
            raise ConfigError(f"{path}: dataset.{key}", None, "is required")
    steps = data.get("collect")
    if not steps:
        raise ConfigError(f"{path}: collect", None, "needs at least one [[collect]] table")
    known = {f.name for f in dataclasses.fields(CollectStep)}
    parsed = []
    for i, st in enumerate(steps):
        extra = sorted(set(st) - known)
        if extra:
            raise ConfigError(f"{path}: collect[{i}]", extra, f"unknown keys; known: {sorted(known)}")
        try:
            parsed.append(CollectStep(**st))
        except TypeError as exc:
            raise ConfigError(f"{path}: collect[{i}]", st, str(exc)) from None
    conv = data.get("convert", {})
    root = pathlib.Path(ds["root"])
    if not root.is_absolute():
        root = path.parent / root
    return Recipe(repo_id=ds["repo_id"], root=root, collect=parsed,
                  include_incomplete=bool(conv.get("include_incomplete", False)),
                  keep_logs=bool(ds.get("keep_logs", True)), source=text)


def _task(st: CollectStep) -> TaskSpec:
    from shield_data.sim_collect.tasks import get_task

    task = get_task(st.task)
    return task if st.epsilon is None else task.replace(epsilon=st.epsilon)


def logs_dir(recipe: Recipe) -> pathlib.Path:
    """Where ``build`` keeps the recipe's MCAP logs (``<root>.logs``, beside the dataset)."""
    return recipe.root.with_name(recipe.root.name + ".logs")


def shipped_policy(spec: str, task: TaskSpec) -> tuple[Policy, str]:
    """The default :data:`PolicyResolver`: the shipped seeded policies (``scripted``, ``spiral``) only."""
    if not is_scripted(spec):
        raise ConfigError("collect.policy", spec, f"this build resolves only {list(SCRIPTED_POLICIES)}; pass a "
                                                  "resolver for run directories (shield-data build does)")
    return make_scripted_policy(spec, task), spec


def build(recipe: Recipe, *, resolve_policy: PolicyResolver = shipped_policy,
          progress: ProgressSink | None = None) -> Any:
    """Collect every run of the recipe into fresh logs and convert them into ``recipe.root``.

    Nothing that exists is touched: an existing dataset root or logs directory (``<root>.logs``) is
    refused before anything runs. The logs directory this build creates is removed again if the build
    fails, or when the recipe does not keep its logs. ``resolve_policy`` turns each run's policy spec into
    a policy (the CLI passes the one that also loads training run directories: converters import nothing
    from training). ``progress`` gets the collection and conversion stages' events."""
    from shield_data.converters.lerobot_writer import convert_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv

    if recipe.root.exists():
        raise DatasetError(recipe.root, "exists already, not overwriting")
    logs = logs_dir(recipe)
    if logs.exists():
        raise DatasetError(logs, "exists already, not overwriting (the logs of an earlier build: move them away)")
    policies = [resolve_policy(st.policy, _task(st)) for st in recipe.collect]  # a bad spec fails before any run
    try:
        index = 0
        for i, st in enumerate(recipe.collect):
            policy, pid = policies[i]
            collect(InsertionEnv(_task(st)), policy, episodes=st.episodes, seed=st.seed,
                    out_dir=logs, policy_id=pid, first_index=index,
                    command=f"recipe collect[{i}]: {dataclasses.asdict(st)}", progress=progress)
            index += st.episodes
        report = convert_logs(logs, repo_id=recipe.repo_id, root=recipe.root,
                              include_incomplete=recipe.include_incomplete, command="shield-data build (recipe)",
                              progress=progress)
        with open(recipe.root / "meta" / "shield_recipe.toml", "x") as fh:
            fh.write(recipe.source)
    except BaseException:
        shutil.rmtree(logs, ignore_errors=True)  # created by this build (refused above if it existed)
        raise
    if not recipe.keep_logs:
        shutil.rmtree(logs)
    return report
