"""Learner speed: DDPGLearner against a bare PyTorch loop, and the actor's env rate beside a running learner.

* ``learner_ratio``: updates/s of ``DDPGLearner.run`` on a replay filled from real scripted nist-usb
  episodes ÷ a bare, CleanRL-style PyTorch loop written here with the same ``Actor``/``Critic`` modules and
  sizes, batch size, Adam optimisers (same learning rates and weight decay), 1-step + n-step TD losses with
  the same target bounds and Polyak update, sampling its minibatches from the same numpy arrays (target
  >= 0.85). The two are timed in turn (A, B, A, B, ...) in this process and the medians divided.
* ``backends`` (at each of ``--backend-hidden``, 256x256 and 128x128): updates per CPU second of the torch
  learner, of the JAX-compiled one (``--ddpg.backend jax``) and of a bare jitted JAX loop of the same update
  written here (the fastest reference found: eager torch, ``torch.compile`` and JAX were measured for issue 20),
  timed in turn on the same replay with ``time.process_time`` (every thread's CPU counts).
  ``jax_over_torch`` is the speed-up a run gets; ``jax_learner_over_bare_jax`` the learner's overhead over the
  bare loop (target >= 0.9). The headline ``ratio`` is the faster backend over the fastest reference.
* ``demo_over_default_steps_per_s``: updates/s of the learner with the demo preset's hidden sizes
  (``DemoConfig.hidden``, 128x128) ÷ with the learner's default ones (256x256), timed in turn.
* ``actor_ratio``: env steps/s of an ``EpisodeActor`` (the async system's actor: MCAP log per episode,
  ``keep=True``) on the same episode seeds while a learner process runs ``DDPGLearner`` updates
  continuously (multiprocessing spawn, one thread each) ÷ the same actor with the learner process idle
  (target >= 0.8; needs two free cores). Alone and beside the learner are timed in turn; medians.
  ``actor_cpu_ratio`` divides env steps per CPU second of the actor process instead: near 1 when the
  learner slows the actor only by taking a core that was not free (a loaded machine), below 1 when it
  interferes otherwise (caches, memory bandwidth, the logging disk).
* ``--time-to-target`` (off by default; ~10+ minutes): the demo preset (25 scripted demos, floating plug,
  no sensor noise, epsilon (1.5, 1.5, 1) mm, its learner sizes and validation) trained until an actor passes
  validation, asynchronous vs ``--sync``, the same seed, in wall seconds and env steps, and env steps per
  wall second (the throughput; wall = env steps needed / throughput), and each shipped actor on 500
  held-out episodes (``--eval-episodes``). One seed per call: the env steps a run needs vary 2x between
  runs of either mode, so compare modes over many seeds (docs/benchmarks.md); ``--modes async`` runs one
  mode only (several draws of the nondeterministic asynchronous run against one of the synchronous one).

Every process uses ``torch.set_num_threads(1)``. Prints ``name: value`` lines and ends with the headline
``ratio: R``: the faster learner backend ÷ the fastest reference at the first ``--backend-hidden`` (without
the backend comparison, the torch learner ÷ the bare torch loop).
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing as mp
import os
import pathlib
import shutil
import statistics
import tempfile
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch
import torch.nn.functional as F

TASK = "nist-usb"
MODALITY = "pose-ft"


def _torch_setup() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as train() does
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")


def _env():
    from shield_data.sim_collect.env import InsertionEnv

    return InsertionEnv(TASK, MODALITY, robot="floating", sensor_noise=False)


def collect_episodes(n: int, seed: int = 0) -> list:
    """``n`` scripted nist-usb episodes as ``EpisodeData`` (what the replay takes)."""
    from shield_data.sim_collect.collector import episode_seed, run_episode
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.training.data.episodes import from_episode

    env = _env()
    pol = make_scripted_policy("scripted", env.spec_task)
    return [from_episode(run_episode(env, pol, seed=episode_seed(seed, i), index=i, keep=True).episode)
            for i in range(n)]


def build_learner(episodes: list, seed: int = 0, hidden: tuple[int, ...] | None = None):
    """(featurizer, replay, learner) with the default configs (``hidden``: other hidden layer sizes), the
    replay holding ``episodes``."""
    from shield_data import schema
    from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner
    from shield_data.training.data.episodes import add_episodes
    from shield_data.training.data.features import Featurizer
    from shield_data.training.data.replay import UniformReplay

    cfg = DDPGConfig() if hidden is None else DDPGConfig(hidden=hidden)
    feat = Featurizer(MODALITY)
    action_dim = len(schema.ACTION_NAMES_XYZRZ)
    replay = UniformReplay(feat.dim, action_dim, gamma=cfg.gamma, n_step=cfg.n_step)
    add_episodes(replay, feat, episodes)
    learner = DDPGLearner(cfg, action_dim, feat.indices, feat.scale, seed=seed)
    return feat, replay, learner


# --------------------------------------------------------------------------------------- bare PyTorch
class BareDDPG:
    """The plain loop, CleanRL's ``ddpg_continuous_action.py`` shape, on the learner's own module classes."""

    def __init__(self, learner, replay, seed: int = 0) -> None:
        from shield_data.training.agents.networks import Actor, Critic, ObsEncoder

        cfg = learner.cfg
        self.cfg = cfg
        enc = learner.actor.encoder
        indices, scale = enc.indices.tolist(), (1.0 / enc.inv_scale).tolist()
        action_dim = learner.actor.net[-2].out_features
        torch.manual_seed(seed)
        self.actor = Actor(ObsEncoder(indices, scale), action_dim, cfg.hidden)
        self.qf = Critic(ObsEncoder(indices, scale), action_dim, cfg.hidden, layer_norm=cfg.critic_layer_norm)
        self.actor_t = copy.deepcopy(self.actor)
        self.qf_t = copy.deepcopy(self.qf)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, weight_decay=cfg.weight_decay)
        self.q_opt = torch.optim.Adam(self.qf.parameters(), lr=cfg.critic_lr, weight_decay=cfg.weight_decay)
        self.data = replay._data  # the very arrays the learner samples from
        self.size = replay.size
        self.rng = np.random.default_rng([seed, 7])

    def run(self, num_steps: int) -> None:
        cfg, d = self.cfg, self.data
        for _ in range(num_steps):
            idx = self.rng.integers(0, self.size, size=cfg.batch_size)
            obs = torch.from_numpy(d["obs"][idx])
            act = torch.from_numpy(d["action"][idx])
            rew = torch.from_numpy(d["reward"][idx])
            nxt = torch.from_numpy(d["next_obs"][idx])
            disc1 = torch.from_numpy(d["discount1"][idx])
            nobs = torch.from_numpy(d["nobs"][idx])
            nret = torch.from_numpy(d["nreturn"][idx])
            ndisc = torch.from_numpy(d["ndiscount"][idx])
            with torch.no_grad():
                y1 = rew + disc1 * self.qf_t(nxt, self.actor_t(nxt))
                yn = nret + ndisc * self.qf_t(nobs, self.actor_t(nobs))
                if cfg.target_bounds is not None:
                    y1 = y1.clamp(*cfg.target_bounds)
                    yn = yn.clamp(*cfg.target_bounds)
            q = self.qf(obs, act)
            qf_loss = F.mse_loss(q, y1) + cfg.n_step_weight * F.mse_loss(q, yn)
            self.q_opt.zero_grad()
            qf_loss.backward()
            self.q_opt.step()

            actor_loss = -self.qf(obs, self.actor(obs)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()

            with torch.no_grad():
                for p, tp in zip(self.actor.parameters(), self.actor_t.parameters()):
                    tp.data.copy_(cfg.tau * p.data + (1 - cfg.tau) * tp.data)
                for p, tp in zip(self.qf.parameters(), self.qf_t.parameters()):
                    tp.data.copy_(cfg.tau * p.data + (1 - cfg.tau) * tp.data)


def bench_learner(episodes: list, steps: int, repeats: int) -> dict[str, float]:
    _, replay, learner = build_learner(episodes)
    bare = BareDDPG(learner, replay)
    learner.run(replay, 50)  # warm up both
    bare.run(50)
    a, b = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        learner.run(replay, steps)
        a.append(steps / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        bare.run(steps)
        b.append(steps / (time.perf_counter() - t0))
    ratios = [x / y for x, y in zip(a, b)]
    return {"replay_transitions": len(replay), "batch_size": learner.cfg.batch_size,
            "learner_steps_per_s": statistics.median(a), "bare_torch_steps_per_s": statistics.median(b),
            "learner_ratio_pairwise_median": statistics.median(ratios),
            "learner_ratio": statistics.median(a) / statistics.median(b)}


# ------------------------------------------------------------------------------------------ bare JAX
class BareJAX:
    """The same update as ``BareDDPG`` (1-step + n-step targets from one target pass, the LayerNorm critic,
    Adam with L2 weight decay, Polyak), jitted whole by JAX, sampling from the learner's replay arrays."""

    def __init__(self, learner, replay, seed: int = 0) -> None:
        import jax
        import jax.numpy as jnp
        import optax

        from shield_data.training.agents import ddpg_jax  # sets XLA's one-thread flags before jax loads

        cfg = learner.cfg
        self.cfg = cfg
        enc = learner.actor.encoder
        idx, inv = enc.indices.numpy(), enc.inv_scale.numpy()
        a_plan = ddpg_jax._plan(learner.actor.net, "net.")
        c_plan = ddpg_jax._plan(learner.critic.net, "net.")
        mlp = ddpg_jax._mlp

        def actor(p, o):
            return mlp(a_plan, p, o[:, idx] * inv)

        def critic(p, o, a):
            return mlp(c_plan, p, jnp.concatenate([o[:, idx] * inv, a], -1))[..., 0]

        opt_a = optax.chain(optax.add_decayed_weights(cfg.weight_decay), optax.adam(cfg.actor_lr))
        opt_c = optax.chain(optax.add_decayed_weights(cfg.weight_decay), optax.adam(cfg.critic_lr))
        lo, hi = cfg.target_bounds
        tau, nw = cfg.tau, cfg.n_step_weight

        cols = {f: c for f, c in replay.columns.items() if f != "source"}

        def update(s, rows):  # the fields cut from the gathered rows inside XLA: the fastest form measured
            b = {f: rows[:, c] for f, c in cols.items()}
            n = b["obs"].shape[0]
            both = jnp.concatenate([b["next_obs"], b["nobs"]])
            qn = critic(s["ct"], both, actor(s["at"], both))
            y1 = jnp.clip(b["reward"] + b["discount1"] * qn[:n], lo, hi)
            yn = jnp.clip(b["nreturn"] + b["ndiscount"] * qn[n:], lo, hi)

            def closs(pc):
                q = critic(pc, b["obs"], b["action"])
                return ((q - y1) ** 2 + nw * (q - yn) ** 2).mean()

            lc, gc = jax.value_and_grad(closs)(s["c"])
            uc, oc = opt_c.update(gc, s["oc"], s["c"])
            pc = optax.apply_updates(s["c"], uc)
            la, ga = jax.value_and_grad(lambda pa: -critic(pc, b["obs"], actor(pa, b["obs"])).mean())(s["a"])
            ua, oa = opt_a.update(ga, s["oa"], s["a"])
            pa = optax.apply_updates(s["a"], ua)
            lerp = lambda t, o: t + tau * (o - t)  # noqa: E731
            return {"a": pa, "c": pc, "at": jax.tree.map(lerp, s["at"], pa), "ct": jax.tree.map(lerp, s["ct"], pc),
                    "oa": oa, "oc": oc}, lc, la

        pa, pc = ddpg_jax._params(learner.actor), ddpg_jax._params(learner.critic)
        self.state = {"a": pa, "c": pc, "at": pa, "ct": pc, "oa": opt_a.init(pa), "oc": opt_c.init(pc)}
        self.update = jax.jit(update)
        self.mat, self.size = replay._mat, replay.size  # the learner's own storage
        self.rng = np.random.default_rng([seed, 7])

    def run(self, num_steps: int) -> None:
        for _ in range(num_steps):
            rows = self.mat[self.rng.integers(0, self.size, size=self.cfg.batch_size)]  # one gather, as the replay
            self.state, lc, la = self.update(self.state, rows)
        float(lc), float(la)  # a loop reads its last losses, as the learner does (once a run call)


def bench_backends(episodes: list, steps: int, repeats: int, hidden: tuple[int, ...]) -> dict[str, float | str]:
    """Updates per CPU second of the torch learner, the JAX learner and the bare JAX loop, interleaved."""
    import dataclasses

    from shield_data.training.agents.ddpg_jax import JaxDDPGLearner

    _, replay, torch_learner = build_learner(episodes, hidden=hidden)
    cfg = dataclasses.replace(torch_learner.cfg, backend="jax")
    enc = torch_learner.actor.encoder
    jax_learner = JaxDDPGLearner(cfg, torch_learner.actor.net[-2].out_features, enc.indices.tolist(),
                                 (1.0 / enc.inv_scale).tolist())
    bare = BareJAX(torch_learner, replay)
    runs = {"torch_learner": lambda n: torch_learner.run(replay, n), "jax_learner": lambda n: jax_learner.run(replay, n),
            "bare_jax": bare.run}
    rates: dict[str, list[float]] = {k: [] for k in runs}
    for run in runs.values():
        run(50)  # warm up (and compile)
    for _ in range(repeats):
        for k, run in runs.items():
            t0 = time.process_time()
            run(steps)
            rates[k].append(steps / (time.process_time() - t0))
    tag = "x".join(map(str, hidden))
    med = {k: statistics.median(v) for k, v in rates.items()}
    out: dict[str, float | str] = {f"backends_{tag}_{k}_steps_per_cpu_s": v for k, v in med.items()}
    out[f"backends_{tag}_jax_over_torch"] = med["jax_learner"] / med["torch_learner"]
    out[f"backends_{tag}_jax_learner_over_bare_jax"] = med["jax_learner"] / med["bare_jax"]
    out[f"backends_{tag}_best_over_fastest_reference"] = max(med["jax_learner"], med["torch_learner"]) / med["bare_jax"]
    return out


def bench_hidden(episodes: list, steps: int, repeats: int) -> dict[str, float | str]:
    """Learner updates/s with the demo preset's hidden sizes ÷ with the learner's default ones, interleaved
    (the same replay, batch and optimiser)."""
    from shield_data.demo import DemoConfig
    from shield_data.training.agents.ddpg import DDPGConfig

    sizes = {"default": DDPGConfig().hidden, "demo": tuple(DemoConfig().hidden)}
    learners = {k: build_learner(episodes, hidden=h) for k, h in sizes.items()}
    rates: dict[str, list[float]] = {k: [] for k in sizes}
    for _, replay, learner in learners.values():
        learner.run(replay, 50)  # warm up
    for _ in range(repeats):
        for k, (_, replay, learner) in learners.items():
            t0 = time.perf_counter()
            learner.run(replay, steps)
            rates[k].append(steps / (time.perf_counter() - t0))
    out: dict[str, float | str] = {}
    for k, h in sizes.items():
        out[f"{k}_hidden"] = "x".join(map(str, h))
        out[f"{k}_hidden_steps_per_s"] = statistics.median(rates[k])
    out["demo_over_default_steps_per_s"] = statistics.median(rates["demo"]) / statistics.median(rates["default"])
    return out


# ---------------------------------------------------------------------------------- actor + learner
def _learner_proc(episodes: list, ready, go, stop, queue) -> None:
    """Runs learner updates while ``go`` is set; reports (updates, seconds) of each busy period."""
    _torch_setup()
    _, replay, learner = build_learner(episodes, seed=1)
    learner.run(replay, 20)
    ready.set()
    while not stop.is_set():
        if not go.wait(0.05):
            continue
        n, t0 = 0, time.perf_counter()
        while go.is_set() and not stop.is_set():
            learner.run(replay, 20)
            n += 20
        queue.put((n, time.perf_counter() - t0))


def _actor_pass(actor, seeds: list[int], out_dir: pathlib.Path) -> tuple[int, float, float]:
    """The episodes of ``seeds``, each logged to a fresh MCAP file as the async actor does; returns (env
    steps, wall seconds, this process's CPU seconds)."""
    steps, t0, c0 = 0, time.perf_counter(), time.process_time()
    for i, seed in enumerate(seeds):
        path = out_dir / f"episode_{len(list(out_dir.iterdir())):06d}.mcap"
        r = actor.run(index=i, seed=seed, out_path=path, options={}, meta={})
        steps += r.result.steps
    return steps, time.perf_counter() - t0, time.process_time() - c0


def bench_actor(episodes: list, n_episodes: int, repeats: int) -> dict[str, float]:
    from shield_data import schema
    from shield_data.sim_collect.collector import episode_seed
    from shield_data.training.acting.actor import EpisodeActor
    from shield_data.training.agents.ddpg import DDPGConfig
    from shield_data.training.agents.networks import Actor, ObsEncoder
    from shield_data.training.data.features import Featurizer

    feat = Featurizer(MODALITY)
    torch.manual_seed(0)
    net = Actor(ObsEncoder(feat.indices, feat.scale), len(schema.ACTION_NAMES_XYZRZ), DDPGConfig().hidden)
    actor = EpisodeActor(_env(), net, feat)
    seeds = [episode_seed(1_000_003, i) for i in range(n_episodes)]
    out_dir = pathlib.Path(tempfile.mkdtemp(prefix="shield-learner-speed-"))

    ctx = mp.get_context("spawn")
    ready, go, stop, queue = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_learner_proc, args=(episodes, ready, go, stop, queue), daemon=True)
    proc.start()
    try:
        if not ready.wait(300):
            raise RuntimeError("the learner process did not start")
        _actor_pass(actor, seeds[:1], out_dir)  # warm up
        alone, beside, lrates, cpu_alone, cpu_beside = [], [], [], [], []
        for _ in range(repeats):
            n, t, c = _actor_pass(actor, seeds, out_dir)
            alone.append(n / t)
            cpu_alone.append(n / c)
            go.set()
            time.sleep(0.2)  # the learner is busy before the actor starts
            n, t, c = _actor_pass(actor, seeds, out_dir)
            go.clear()
            beside.append(n / t)
            cpu_beside.append(n / c)
            k, s = queue.get(timeout=60)
            lrates.append(k / s)
    finally:
        stop.set()
        go.clear()
        proc.join(10)
        if proc.is_alive():
            proc.terminate()
            proc.join()
        shutil.rmtree(out_dir, ignore_errors=True)
    ratios = [x / y for x, y in zip(beside, alone)]
    return {"actor_episodes_per_pass": n_episodes, "actor_env_steps_per_pass": n,
            "env_steps_per_s_alone": statistics.median(alone),
            "actor_env_steps_per_s_with_learner": statistics.median(beside),
            "learner_steps_per_s_beside_actor": statistics.median(lrates),
            "env_steps_per_cpu_s_alone": statistics.median(cpu_alone),
            "env_steps_per_cpu_s_with_learner": statistics.median(cpu_beside),
            "actor_cpu_ratio": statistics.median(cpu_beside) / statistics.median(cpu_alone),
            "actor_ratio_pairwise_median": statistics.median(ratios),
            "actor_ratio": statistics.median(beside) / statistics.median(alone)}


# ------------------------------------------------------------------------------------ time to target
def time_to_target(seed: int, online_minutes: float, modes: tuple[str, ...] = ("async", "sync"),
                   eval_episodes: int = 500, keep: pathlib.Path | None = None) -> dict[str, float]:
    """The demo preset's pipeline (``shield_data.demo.run_demo``): 25 scripted demos -> MCAP -> LeRobot,
    then one training run to 99% success per mode (asynchronous, synchronous), the same seed; each shipped
    actor is then evaluated on ``eval_episodes`` held-out episodes (the demo's evaluation seeds). ``keep``:
    leave the runs there (else a temporary directory, removed)."""
    from shield_data.converters import convert_logs
    from shield_data.demo import DemoConfig, preset_task, preset_train_config
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.evaluate import evaluate_policy, wilson_interval
    from shield_data.training.train import train

    dc = DemoConfig(seed=seed)
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=False)  # refuses an existing directory
    tmp = keep or pathlib.Path(tempfile.mkdtemp(prefix="shield-ttt-"))
    task = preset_task(dc)
    env = InsertionEnv(task, MODALITY, robot=dc.robot, sensor_noise=dc.sensor_noise)
    collect(env, make_scripted_policy("scripted", task), episodes=dc.demos, seed=dc.seed, out_dir=tmp / "logs",
            policy_id="scripted")
    repo_id = "local/nist-usb-demos"
    convert_logs(tmp / "logs", repo_id=repo_id, root=tmp / "dataset")
    out: dict[str, float] = {}
    for mode in modes:
        run = tmp / f"run_{mode}"
        cfg = preset_train_config(dc, dataset=tmp / "dataset", repo_id=repo_id, out=run,
                                  online_minutes=online_minutes, sync=mode == "sync")
        s = train(cfg)
        out[f"{mode}_wall_s"] = s["wall_s"]
        out[f"{mode}_online_s"] = s["online_s"]
        out[f"{mode}_env_steps"] = s["env_steps"]
        out[f"{mode}_online_episodes"] = s["online_episodes"]
        out[f"{mode}_learner_steps"] = s["learner_steps"]
        out[f"{mode}_final_window_success"] = s["final_window_success"]
        out[f"{mode}_stop"] = s["stop"]
        # wall = env steps needed / env steps per wall second: the second factor is the system's throughput
        # (steady from seed to seed), the first the learning's luck (it varies 2x between runs of either mode)
        out[f"{mode}_env_steps_per_wall_s"] = s["env_steps"] / s["wall_s"]
        if eval_episodes:  # what the stop shipped, on episodes neither training nor validation saw
            policy, _ = resolve_policy(str(run), task)
            r = evaluate_policy(env, policy, episodes=eval_episodes, seed=dc.seed + 100_000, policy_id=mode)
            lo, hi = wilson_interval(r["successes"], r["episodes"])
            out[f"{mode}_heldout"] = f"{r['successes']}/{r['episodes']} [{100 * lo:.1f}, {100 * hi:.1f}]"
    if {"async", "sync"} <= set(modes):
        out["async_over_sync_wall"] = out["async_wall_s"] / out["sync_wall_s"]
        out["async_over_sync_env_steps"] = out["async_env_steps"] / max(1, out["sync_env_steps"])
        out["async_over_sync_env_steps_per_wall_s"] = (out["async_env_steps_per_wall_s"]
                                                       / out["sync_env_steps_per_wall_s"])
    if keep is None:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _print(d: dict) -> None:
    for k, v in d.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=25, help="scripted episodes filling the replay")
    ap.add_argument("--steps", type=int, default=300, help="updates per timed learner/bare repeat")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved repeats of each measurement")
    ap.add_argument("--actor-episodes", type=int, default=8, help="episodes per timed actor pass")
    ap.add_argument("--actor-repeats", type=int, default=5)
    ap.add_argument("--no-actor", action="store_true", help="skip the actor-beside-learner measurement")
    ap.add_argument("--backend-hidden", default="256x256,128x128",
                    help="hidden sizes of the backend comparison, comma-separated ('' skips it)")
    ap.add_argument("--time-to-target", action="store_true", help="also train the demo preset to 99%% async and "
                                                                  "sync (long: ~10+ minutes)")
    ap.add_argument("--online-minutes", type=float, default=11.0, help="online budget of each time-to-target run")
    ap.add_argument("--modes", default="async,sync", help="time-to-target modes, in order: async,sync")
    ap.add_argument("--eval-episodes", type=int, default=500,
                    help="held-out episodes evaluating each time-to-target run's shipped actor (0: none)")
    ap.add_argument("--keep", type=pathlib.Path, default=None,
                    help="keep the time-to-target runs in this new directory (else removed)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    _torch_setup()
    episodes = collect_episodes(args.episodes)
    print(f"cpu_count: {os.cpu_count()}")
    print(f"torch_threads: {torch.get_num_threads()}")
    lr = bench_learner(episodes, args.steps, args.repeats)
    _print(lr)
    _print(bench_hidden(episodes, args.steps, args.repeats))
    headline = None
    for h in filter(None, args.backend_hidden.split(",")):
        br = bench_backends(episodes, args.steps, args.repeats, tuple(int(x) for x in h.split("x")))
        _print(br)
        headline = br[f"backends_{h}_best_over_fastest_reference"] if headline is None else headline
    ar = None
    if not args.no_actor:
        ar = bench_actor(episodes, args.actor_episodes, args.actor_repeats)
        _print(ar)
    if args.time_to_target:
        modes = tuple(m.strip() for m in args.modes.split(","))
        if not modes or not set(modes) <= {"async", "sync"}:
            raise SystemExit(f"--modes {args.modes!r}: expected async, sync or async,sync")
        _print(time_to_target(args.seed, args.online_minutes, modes, args.eval_episodes, args.keep))
    print(f"ratio: {lr['learner_ratio'] if headline is None else headline:.3f}")


if __name__ == "__main__":
    main()
