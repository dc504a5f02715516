"""``TrainConfig``: the one config of ``shield-data train``, its options grouped by what they decide.

Three groups are nested configs whose fields are top-level options (tyro's ``arg(name="")``):
``system`` (:class:`SystemConfig`: where the actors and the learner run), ``budget`` (:class:`BudgetConfig`:
how much training, at what rate) and ``validation`` (:class:`ValidationConfig`: what ships). So the command
line (``--cpu-minutes``, ``--validation-episodes``, ``--actors``) and a run's ``config.json`` (its ``train``
section, :meth:`TrainConfig.to_json`) name every option flat, while Python reads
``cfg.budget.cpu_minutes``. The learners' and the curricula's own configs stay prefixed (``--ddpg.hidden``).
Usage::

    cfg = TrainConfig(dataset=ds, out=run, budget=BudgetConfig(cpu_minutes=10), system=SystemConfig(sync=True))
    cfg = TrainConfig.from_flat({"dataset": ds, "out": run, "cpu_minutes": 10, "sync": True})   # the same
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Mapping
from typing import Annotated, Any

import tyro

from shield_data.errors import ConfigError
from shield_data.executors import check_executor_fields, import_ray
from shield_data.sim_collect.arm import ROBOTS
from shield_data.sim_collect.observation import get_modality
from shield_data.sim_collect.tasks import apply_condition, get_task
from shield_data.training.acting.corrector import CORRECTORS
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.agents.registry import ALGOS, LearnerConfig
from shield_data.training.agents.sac import RLPDConfig, SACConfig
from shield_data.training.data.features import FRAMES, WrenchConditioning
from shield_data.training.data.replay import ReplayConfig
from shield_data.training.data.residual import ResidualConfig

DEFAULT_DDPG = DDPGConfig(hidden=(128, 128), bc_weight=10.0, bc_filter=False, bc_half_life=20_000)
"""``train``'s learner: DDPG at 128x128 (twice the updates per CPU second of 256x256) with the demonstrations
cloned, unfiltered, at weight 10 halving every 20,000 updates (issue 20's ablations, ``docs/training.md``; a
floor under the halving weight, ``--ddpg.bc-floor``, was measured and left out).
``DDPGConfig()`` itself stays plain DDPG (no BC), as a run recorded before these defaults reads its own."""
DEFAULT_WRENCH = WrenchConditioning(tare=True, ema=0.5)
"""``train``'s wrench conditioning where the modality observes the wrench: tared at reset, EMA 0.5."""

RECORDED_BEFORE: dict[str, Any] = {"cpu_minutes": None, "selection_episodes": None}
"""What a run recorded before an option existed ran with, where ``train``'s default is now another (its
``wrench`` and ``ddpg`` fields: ``WrenchConditioning.from_json`` and ``DDPGConfig``'s own defaults)."""

FLAT = tyro.conf.arg(name="")
"""The marker of a group whose fields are top-level options (``--cpu-minutes``, not ``--budget.cpu-minutes``)."""


def _at_least(cfg: object, names: tuple[str, ...], low: int) -> None:
    for f in names:
        if getattr(cfg, f) < low:
            raise ConfigError(f, getattr(cfg, f), f"must be >= {low}")


@dataclasses.dataclass
class SystemConfig:
    """Where and how the actors and the learner run.

    Attributes:
        sync: the synchronous loop (actor and learner alternate in one process; bit-reproducible) instead
            of the asynchronous actor and learner processes.
        actors: actor processes of the asynchronous system.
        executor: where the actors run: local (subprocesses of this process) | ray (Ray actors on a Ray
            cluster; the learner stays here; docs/scale.md).
        ray_address: with executor ray, the cluster to join: auto | HOST:PORT (default: start a Ray on this
            machine). On a cluster the run directory must be on a filesystem every node sees.
        publish_every: learner updates between weight publications to the actors.
        heartbeat_deadline_s: an actor whose heartbeat is older than this is restarted; an actor stops when
            the learner's is.
    """

    sync: bool = False
    actors: int = 1
    executor: str = "local"
    ray_address: str | None = None
    publish_every: int = 100
    heartbeat_deadline_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.heartbeat_deadline_s > 0:
            raise ConfigError("heartbeat_deadline_s", self.heartbeat_deadline_s, "must be > 0")
        _at_least(self, ("actors", "publish_every"), 1)
        check_executor_fields(self.executor, None, self.ray_address, prefix="")
        if self.executor == "ray" and self.sync:
            raise ConfigError("executor", "ray", "--sync runs in one process: train without --sync to put the "
                                                 "actors on Ray")


@dataclasses.dataclass
class BudgetConfig:
    """How much the run trains, and at what rate.

    Attributes:
        offline_steps: gradient updates on the dataset before acting.
        online_episodes: maximum online episodes (episode indices 0 .. online_episodes - 1, over all actors).
        online_minutes: wall-clock budget of the online phase.
        cpu_minutes: CPU-time budget of the whole run (learner and actor processes, offline phase and
            validation included). The online phase stops early enough to leave the final selection's
            validation inside it, at the rate the run's validations have measured. None: no CPU budget.
        updates_per_step: gradient updates per online env step; the asynchronous loop holds both sides to it
            (actors wait while the learner is behind, the learner while it has trained on every env step).
    """

    offline_steps: int = 2000
    online_episodes: int = 100_000
    online_minutes: float = 120.0
    cpu_minutes: float | None = 15.0
    updates_per_step: float = 1.0

    def __post_init__(self) -> None:
        _at_least(self, ("offline_steps", "online_episodes"), 0)
        for f in ("online_minutes", "updates_per_step"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f, getattr(self, f), "must be >= 0")


@dataclasses.dataclass
class ValidationConfig:
    """What ships: the held-out validation of candidate weights, and the rolling window that triggers it.

    Attributes:
        target_success: the success rate the actor must reach on the ``validation_episodes`` held-out
            validation episodes to ship and stop the run.
        window: episodes in the rolling success window.
        validation_episodes: held-out episodes (their own seeds) that check an actor before it is shipped;
            0 ships the last weights unchecked.
        validate_at: rolling success (full window, final curriculum level) at which the current weights are
            validated; they ship, and the run stops, when they pass ``target_success`` on the validation
            episodes (with ``validation_episodes`` 0 the rolling window itself must reach the target).
            Every validation runs on a fresh block of validation seeds, so that repeated tries never select
            weights for one fixed set of episodes.
        validation_rounds: fresh blocks of ``validation_episodes`` the weights must pass in a row to ship (the
            later ones confirm the first: a policy just under the target that passes one block by luck
            seldom passes two).
        revalidate_after: online episodes from the start of a failed validation to the start of the next
            (None: ``window // 5``). The validator process's verdict comes some episodes after its start (the
            learner went on); the next validation starts at once when they are more than this.
        selection_episodes: held-out episodes each candidate of the final selection runs (a run that did not
            pass a validation ships the best of its last, best-window and best-validated weights); None:
            ``validation_episodes``. The CPU budget keeps them back for the whole run (up to three candidates),
            so fewer buy training time, for a noisier choice between candidates.
    """

    target_success: float = 0.995
    window: int = 100
    validation_episodes: int = 400
    validate_at: float = 0.9
    validation_rounds: int = 2
    revalidate_after: int | None = None
    selection_episodes: int | None = None

    def __post_init__(self) -> None:
        _at_least(self, ("validation_episodes",), 0)
        if self.selection_episodes is not None and not 1 <= self.selection_episodes <= max(1, self.validation_episodes):
            raise ConfigError("selection_episodes", self.selection_episodes,
                              f"must be 1 to validation_episodes ({self.validation_episodes}), or unset")
        if self.revalidate_after is not None and self.revalidate_after < 0:
            raise ConfigError("revalidate_after", self.revalidate_after, "must be >= 0 (or unset)")
        for f in ("target_success", "validate_at"):
            if not 0 <= getattr(self, f) <= 1:
                raise ConfigError(f, getattr(self, f), "must be in [0, 1]")
        _at_least(self, ("window", "validation_rounds"), 1)

    @property
    def trigger(self) -> float:
        """The rolling success (full window) at which the current weights are validated."""
        return self.validate_at if self.validation_episodes > 0 else self.target_success

    @property
    def need(self) -> int:
        """Successes a validation round needs to pass (ceil with a tolerance, so 0.99 * 100 is 99)."""
        return int(math.ceil(self.target_success * self.validation_episodes - 1e-9))

    @property
    def selection(self) -> int:
        """Held-out episodes a candidate of the final selection runs."""
        return self.selection_episodes if self.selection_episodes is not None else self.validation_episodes

    @property
    def gap(self) -> int:
        """Online episodes from the start of a failed validation to the start of the next."""
        return self.revalidate_after if self.revalidate_after is not None else max(1, self.window // 5)


GROUPS: dict[str, type] = {"system": SystemConfig, "budget": BudgetConfig, "validation": ValidationConfig}
"""The nested configs whose fields are top-level options, by their ``TrainConfig`` field."""
_PATHS = ("dataset", "out", "vae", "resume", "feature_map")


@dataclasses.dataclass
class TrainConfig:
    """``shield-data train``: DDPGfD (or a comparison learner, ``--algo``) offline on a dataset, then online in sim.

    Attributes:
        algo: the learner: ddpgfd (DDPG with demonstrations in the replay, ``--ddpg.*``) | sac (LeRobot's own
            SAC and gaussian actor, ``--sac.*``) | rlpd (that SAC with symmetric demo/online sampling, LayerNorm
            critics and a critic ensemble, ``--rlpd.*``); the actors act with the deterministic action.
        dataset: root directory of the LeRobot dataset with the demonstrations (None: ``repo_id`` in the
            local Hugging Face / LeRobot cache).
        out: run directory (checkpoints, config, online MCAP logs, training log, progress events); must not
            exist (or be an empty directory).
        repo_id: the dataset's repo id (default ``local/<dataset dir name>``).
        resume: continue the run in this directory from its last checkpoint (every other option is the
            run's own).
        feature_map: TOML mapping another tool's dataset features onto the observation spec
            (``docs/feature-map.md``).
        demos: learn from the dataset's demonstrations (``--no-demos``: plain online DDPG from an empty
            replay, the paper's "pure RL without demonstrations" baseline; no dataset, ``--offline-steps 0``;
            the learner's first update waits for a batch of online transitions).
        obs_frame: the frame of the observed pose and twist: ``reset`` (the episode's reset pose, the paper's
            relative coordinates) or ``base`` (one fixed frame of the robot base, at the trained location's
            nominal pose: the relative-coordinates-off ablation; a dataset must log its reset poses).
        wrench: how the wrist wrench reaches the networks (``features.WrenchConditioning``): tared at reset
            (``--wrench.tare``), low-passed (``--wrench.ema``), with a short history (``--wrench.history``).
            By default tared and EMA 0.5 where the modality observes the wrench (``DEFAULT_WRENCH``); off where
            it does not. An explicit conditioning needs a modality that observes the wrench.
        residual: residual learning on the task's spiral search (``data.residual``): ``--residual.base spiral``
            (or a spec with overrides) applies the spiral's action plus ``--residual.scale`` times the
            network's, and the networks also see the spiral's action and progress; off by default.
        task: sim task for the online phase.
        modality: observation spec the networks see (``observation.MODALITIES``); None: the task's.
        condition: test condition of the online phase (``tasks.CONDITIONS``).
        robot: the plug's robot online (``arm.ROBOTS``: iiwa | floating).
        vae: pretrained beta-VAE directory (``shield-data pretrain-vae``) whose frozen features the image
            modalities observe; copied into the run so the actor is self-contained.
        camera: the dataset camera those features are computed from.
        epsilon: reset perturbation bound (x, y, z m; rz rad) of the online phase; None keeps the task's.
        seed: seeds networks, minibatch sampling and online episodes.
        system: where and how the actors and the learner run.
        corrector: on-policy corrections: none | scripted (the task's scripted corrector) | teleop.
        correction_budget: the most corrector takeovers in a run.
        budget: how much the run trains, and at what rate.
        validation: what ships.
        log_online: write every online episode to ``out/online_logs`` as MCAP (the asynchronous system's
            transport: always on there).
        sensor_noise: apply the env's default sensor noise online (``sim_collect.noise.SensorNoise``).
        checkpoint_every: online episodes between checkpoints.
        torch_threads: torch intra-op threads of the learner.
        ddpg: learner hyper-parameters of ``--algo ddpgfd``.
        sac: learner hyper-parameters of ``--algo sac``.
        rlpd: learner hyper-parameters of ``--algo rlpd``.
        replay: replay options.
        curriculum: task (perturbation) and action-space curricula of the online phase; the stopping
            window counts only episodes at their final levels.
    """

    dataset: pathlib.Path | None = None
    out: pathlib.Path | None = None
    algo: str = "ddpgfd"
    repo_id: str | None = None
    resume: pathlib.Path | None = None
    feature_map: pathlib.Path | None = None
    demos: bool = True
    obs_frame: str = "reset"
    wrench: WrenchConditioning = dataclasses.field(default_factory=lambda: DEFAULT_WRENCH)
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    task: str = "nist-usb"
    modality: str | None = None
    condition: str = "perturbation"
    robot: str = "iiwa"
    vae: pathlib.Path | None = None
    camera: str = "wrist"
    epsilon: tuple[float, float, float, float] | None = None
    seed: int = 0
    system: Annotated[SystemConfig, FLAT] = dataclasses.field(default_factory=SystemConfig)
    corrector: str = "scripted"
    correction_budget: int = 20
    budget: Annotated[BudgetConfig, FLAT] = dataclasses.field(default_factory=BudgetConfig)
    validation: Annotated[ValidationConfig, FLAT] = dataclasses.field(default_factory=ValidationConfig)
    log_online: bool = True
    sensor_noise: bool = True
    checkpoint_every: int = 10
    torch_threads: int = 1
    ddpg: DDPGConfig = dataclasses.field(default_factory=lambda: dataclasses.replace(DEFAULT_DDPG))
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    rlpd: RLPDConfig = dataclasses.field(default_factory=RLPDConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    curriculum: CurriculumConfig = dataclasses.field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        if self.resume is not None:
            self.resume = pathlib.Path(self.resume)
            return  # the run's own config is loaded by train()
        if self.out is None:
            raise ConfigError("--out", None, "give the run directory to create (or --resume RUN_DIR)")
        self._check_data()
        for f in _PATHS:
            if getattr(self, f) is not None:
                setattr(self, f, pathlib.Path(getattr(self, f)))
        self._check_choices()
        self._check_observation()
        _at_least(self, ("correction_budget",), 0)
        _at_least(self, ("checkpoint_every", "torch_threads"), 1)
        self._check_system()
        if self.epsilon is not None:
            eps = tuple(float(e) for e in self.epsilon)
            if len(eps) != 4 or not all(math.isfinite(e) and e >= 0 for e in eps):
                raise ConfigError("epsilon", self.epsilon, "needs 4 finite bounds >= 0 (x, y, z m; rz rad)")

    def _check_data(self) -> None:
        """A dataset, or ``--no-demos`` and nothing that needs one."""
        if not self.demos:
            for f in ("dataset", "repo_id", "feature_map"):
                if getattr(self, f) is not None:
                    raise ConfigError(f"--{f.replace('_', '-')}", str(getattr(self, f)),
                                      "contradicts --no-demos (which trains without a dataset)")
            if self.budget.offline_steps:
                raise ConfigError("--offline-steps", self.budget.offline_steps,
                                  "--no-demos has no dataset to learn from offline: give --offline-steps 0")
        elif self.dataset is None and not self.repo_id:
            raise ConfigError("--dataset", None, "give a dataset directory, or --repo-id of one in the local cache "
                                                 "(or --no-demos to train without demonstrations)")

    def _check_choices(self) -> None:
        """The task and condition, and each option that names one of a registry's entries."""
        apply_condition(get_task(self.task), self.condition)
        known = {"obs_frame": (FRAMES, "observation frame"), "robot": (ROBOTS, "robot"), "algo": (ALGOS, "learner")}
        for f, (names, what) in known.items():
            if getattr(self, f) not in names:
                raise ConfigError(f, getattr(self, f), f"unknown {what}; known: {', '.join(names)}")
        if self.algo != "ddpgfd" and self.replay.prioritized:
            raise ConfigError("replay.prioritized", True, f"--algo {self.algo} samples uniformly or symmetrically "
                                                          "(rlpd); prioritised replay is DDPGfD's option")
        if self.replay.prioritized and getattr(self.learner, "demo_fraction", None) is not None:
            raise ConfigError("replay.prioritized", True, "samples by TD error; --ddpg.demo-fraction samples "
                                                          "each side uniformly: choose one")
        if self.corrector not in CORRECTORS:
            raise ConfigError("corrector", self.corrector, f"unknown corrector; known: {', '.join(CORRECTORS)}")

    def _check_observation(self) -> None:
        """The modality (default: the task's) and the VAE its image needs."""
        if self.modality is None:
            self.modality = apply_condition(get_task(self.task), self.condition).modality
        image = get_modality(self.modality).image
        if image and self.vae is None:
            raise ConfigError("vae", None, f"modality {self.modality} observes the wrist camera: pass --vae "
                                           "VAE_DIR from shield-data pretrain-vae")
        if not image and self.vae is not None:
            raise ConfigError("vae", str(self.vae), f"modality {self.modality} observes no image")
        if self.wrench.on and not set(range(12, 18)) <= set(get_modality(self.modality).indices()):
            if self.wrench == DEFAULT_WRENCH:  # the default conditions the wrench where there is one
                self.wrench = WrenchConditioning()
            else:
                raise ConfigError("wrench", dataclasses.asdict(self.wrench),
                                  f"modality {self.modality} observes no wrench to condition")

    def _check_system(self) -> None:
        """What the system's choices need of the rest: Ray installed, a viewer, the online logs."""
        if self.system.executor == "ray":
            if self.corrector == "teleop":
                raise ConfigError("executor", "ray", "--corrector teleop needs the actor's viewer on this machine: "
                                                     "use --executor local")
            import_ray()  # without the extra: the one-line error that names it
        if not self.system.sync and not self.log_online:
            raise ConfigError("log_online", False, "the asynchronous system moves every online episode through its "
                                                   "MCAP log: keep --log-online, or train with --sync")

    @property
    def learner(self) -> LearnerConfig:
        """The learner config of ``algo`` (``ddpg``, ``sac`` or ``rlpd``)."""
        return getattr(self, ALGOS[self.algo])

    def to_json(self) -> dict[str, Any]:
        """The flat record of ``config.json["train"]``: every option under its command-line name."""
        d: dict[str, Any] = {}
        for k, v in dataclasses.asdict(self).items():
            if k in GROUPS:
                d.update(v)
            elif k in _PATHS:
                d[k] = None if v is None else str(v)
            else:
                d[k] = v
        for f in ALGOS.values():
            d[f]["hidden"] = list(getattr(self, f).hidden)
        return d

    @classmethod
    def from_flat(cls, values: Mapping[str, Any]) -> TrainConfig:
        """A config from options under their command-line names (a group's fields flat, nested configs as
        instances); an unknown name is a ``TypeError``, as for the constructor."""
        kw = dict(values)
        for g, group in GROUPS.items():
            mine = {f.name: kw.pop(f.name) for f in dataclasses.fields(group) if f.name in kw}
            if mine and g in kw:
                raise TypeError(f"TrainConfig.from_flat got {g} both as a config and by its fields {sorted(mine)}")
            if mine:
                kw[g] = group(**mine)
        return cls(**kw)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        """The config a run recorded (``config.json["train"]``; names this version does not know are left out;
        an option a run recorded before it existed is what that run ran with, ``RECORDED_BEFORE``)."""
        d = {**RECORDED_BEFORE, **d}
        d["ddpg"] = DDPGConfig(**{"backend": "torch", **d["ddpg"]})  # runs from before the JAX update: torch
        d["sac"] = SACConfig(**d.get("sac", {}))  # runs from before --algo have neither
        d["rlpd"] = RLPDConfig(**d.get("rlpd", {}))
        d["replay"] = ReplayConfig(**d.get("replay", {}))
        d["curriculum"] = CurriculumConfig(**d["curriculum"])
        d["wrench"] = WrenchConditioning.from_json(d.get("wrench"))  # runs from before it had none
        d["residual"] = ResidualConfig.from_json(d.get("residual"))  # runs from before residuals: off
        if d.get("epsilon") is not None:
            d["epsilon"] = tuple(d["epsilon"])
        d["resume"] = None
        known = {f.name for f in dataclasses.fields(cls)} - set(GROUPS)
        known |= {f.name for c in GROUPS.values() for f in dataclasses.fields(c)}
        return cls.from_flat({k: v for k, v in d.items() if k in known})
