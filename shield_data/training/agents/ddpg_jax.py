"""The DDPG update of ``ddpg.DDPGLearner`` compiled whole with JAX (``--ddpg.backend jax``).

The same learner, the same update: 1-step + n-step TD targets from one target pass, the critic ensemble's
clipped double-Q target, LayerNorm, the TD-target clamp, BC (Q-filtered or not, with the corrections, with a
half-life), gradient clipping, Adam with torch's L2 weight decay, Polyak averaging, prioritised weights.
What differs is how it runs: one jitted XLA program per update instead of some 200 eager PyTorch ops, so
about twice the updates per CPU second at the sizes SHIELD uses (``benchmarks/learner_speed.py``).

The torch modules stay the learner's face: they are initialised as the torch learner initialises them (same
seed, same weights), the update's parameters are taken from them, and they are written back after every
``run``/``step`` call, so the actors, ``weights()``, the checkpoints and the run files (``actor.safetensors``,
``critic.safetensors``) are the torch learner's, name for name. A checkpoint of one backend does not resume
the other (their optimiser states differ in form).

Its numerics differ from the torch learner's in the last bits (another matmul and reduction order); within
its own backend a run is bit-reproducible (XLA on one CPU thread is deterministic).
"""

from __future__ import annotations

import os

# one thread, as the torch learner's torch.set_num_threads(1): set before jax is first imported
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import pathlib  # noqa: E402
import warnings  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from shield_data.schema import ActionSource  # noqa: E402
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner  # noqa: E402
from shield_data.training.data.replay import Replay  # noqa: E402

# XLA's compiled update kept across processes (a resumed run, the next cell, the validator's restarts): about
# half a learner's start-up CPU (4.7 -> 2.2 CPU-s at 128x128); a user's JAX_COMPILATION_CACHE_DIR wins
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache")) / "shield-data" / "jax"
    jax.config.update("jax_compilation_cache_dir", str(_cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# The actor and validator processes start by subprocess (fork and exec at once: nothing of JAX runs in the
# child), which JAX's fork hook would warn of at every start.
warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)

Params = dict[str, jax.Array]
_NO_TD = torch.empty(0)
"""What a replay that ignores TD errors is handed instead of them."""
NETS = ("actor", "critic", "actor_t", "critic_t")
BATCH_KEYS = ("obs", "action", "reward", "discount1", "next_obs", "nreturn", "ndiscount", "nobs", "source")


def _plan(seq: nn.Sequential, prefix: str) -> list[tuple[str, str]]:
    """The layers of an ``networks.mlp`` as (kind, parameter prefix)."""
    kinds = {nn.Linear: "linear", nn.LayerNorm: "ln", nn.ReLU: "relu", nn.Tanh: "tanh"}
    out = []
    for i, layer in enumerate(seq):
        kind = kinds.get(type(layer))
        if kind is None:
            raise TypeError(f"the JAX update knows no {type(layer).__name__} layer")
        out.append((kind, f"{prefix}{i}"))
    return out


def _mlp(plan: list[tuple[str, str]], p: Params, x: jax.Array) -> jax.Array:
    for kind, name in plan:
        if kind == "linear":
            x = x @ p[f"{name}.weight"].T + p[f"{name}.bias"]
        elif kind == "ln":  # torch's LayerNorm: biased variance, eps 1e-5
            m = x.mean(-1, keepdims=True)
            v = ((x - m) ** 2).mean(-1, keepdims=True)
            x = (x - m) / jnp.sqrt(v + 1e-5) * p[f"{name}.weight"] + p[f"{name}.bias"]
        elif kind == "relu":
            x = jax.nn.relu(x)
        else:
            x = jnp.tanh(x)
    return x


def _params(module: nn.Module) -> Params:
    return {k: jnp.asarray(v.detach().numpy()) for k, v in module.named_parameters()}


def _optimizer(lr: float, weight_decay: float, grad_clip: float | None) -> optax.GradientTransformation:
    """torch's Adam with ``weight_decay`` (L2 added to the gradient, after ``clip_grad_norm_``)."""
    parts = [optax.clip_by_global_norm(grad_clip)] if grad_clip is not None else []
    parts += [optax.add_decayed_weights(weight_decay), optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8),
              optax.scale(-lr)]
    return optax.chain(*parts)


class JaxDDPGLearner(DDPGLearner):
    """``DDPGLearner`` with its update compiled by JAX; see the module docstring."""

    def __init__(self, config: DDPGConfig, action_dim: int, indices: list[int], scale: list[float],
                 *, seed: int = 0, critic_indices: list[int] | None = None,
                 critic_scale: list[float] | None = None) -> None:
        super().__init__(config, action_dim, indices, scale, seed=seed, critic_indices=critic_indices,
                         critic_scale=critic_scale)
        idx, inv = self.actor.encoder.indices.numpy().copy(), self.actor.encoder.inv_scale.numpy().copy()
        c_idx, c_inv = self.critic.encoder.indices.numpy().copy(), self.critic.encoder.inv_scale.numpy().copy()
        actor_plan = _plan(self.actor.net, "net.")
        heads = [_plan(self.critic.net, "net."), *(_plan(h, f"more.{i}.") for i, h in enumerate(self.critic.more))]
        cfg = self.cfg

        def encode(obs: jax.Array) -> jax.Array:
            return obs[:, idx] * inv

        def actor(p: Params, obs: jax.Array) -> jax.Array:
            return _mlp(actor_plan, p, encode(obs))

        def critic_all(p: Params, obs: jax.Array, act: jax.Array) -> jax.Array:
            x = jnp.concatenate([obs[:, c_idx] * c_inv, act], -1)
            return jnp.stack([_mlp(h, p, x)[..., 0] for h in heads])

        self._opt_a = _optimizer(cfg.actor_lr, cfg.weight_decay, cfg.grad_clip)
        self._opt_c = _optimizer(cfg.critic_lr, cfg.weight_decay, cfg.grad_clip)
        opt_a, opt_c = self._opt_a, self._opt_c
        lo, hi = cfg.target_bounds if cfg.target_bounds is not None else (-jnp.inf, jnp.inf)
        demo_ids = [int(ActionSource.DEMO)] + ([int(ActionSource.CORRECTION)] if cfg.bc_corrections else [])

        def update(s: dict[str, Any], b: dict[str, jax.Array], weight: jax.Array | None, bc_w: jax.Array):
            n = b["obs"].shape[0]
            both = jnp.concatenate([b["next_obs"], b["nobs"]])
            q_next = critic_all(s["critic_t"], both, actor(s["actor_t"], both)).min(0)
            y1 = jnp.clip(b["reward"] + b["discount1"] * q_next[:n], lo, hi)
            yn = jnp.clip(b["nreturn"] + b["ndiscount"] * q_next[n:], lo, hi)

            def critic_loss(pc: Params):
                q_all = critic_all(pc, b["obs"], b["action"])
                td = ((q_all - y1) ** 2 + cfg.n_step_weight * (q_all - yn) ** 2).sum(0)
                loss = td.mean() if weight is None else (weight * td).mean()
                return loss, (td, q_all.mean(0))

            (c_loss, (td, q)), gc = jax.value_and_grad(critic_loss, has_aux=True)(s["critic"])
            uc, oc = opt_c.update(gc, s["critic_opt"], s["critic"])
            pc = optax.apply_updates(s["critic"], uc)

            def actor_loss(pa: Params):
                pi = actor(pa, b["obs"])
                q_pi = critic_all(pc, b["obs"], pi).mean(0)
                loss = -q_pi.mean()
                if cfg.bc_weight > 0:
                    demo = jnp.isin(b["source"], jnp.asarray(demo_ids))
                    better = (q > q_pi) & demo if cfg.bc_filter else demo
                    bc = ((pi - b["action"]) ** 2).sum(-1)
                    bc_loss = (bc * better).sum() / jnp.maximum(demo.sum(), 1)
                    return loss + bc_w * bc_loss, bc_loss
                return loss, jnp.float32(0)

            (a_loss, bc_loss), ga = jax.value_and_grad(actor_loss, has_aux=True)(s["actor"])
            ua, oa = opt_a.update(ga, s["actor_opt"], s["actor"])
            pa = optax.apply_updates(s["actor"], ua)
            tau = cfg.tau
            new = {"actor": pa, "critic": pc, "actor_opt": oa, "critic_opt": oc,
                   "actor_t": jax.tree.map(lambda t, o: t + tau * (o - t), s["actor_t"], pa),
                   "critic_t": jax.tree.map(lambda t, o: t + tau * (o - t), s["critic_t"], pc)}
            return new, (c_loss, a_loss, q.mean(), bc_loss, td)

        self._update = jax.jit(update)
        self._raw_update = update
        self._packed: dict[tuple, Any] = {}  # a uniform replay's column layout -> its jitted packed update
        self._state = self._state_from_torch(fresh=True)

    # ------------------------------------------------------------------------------------- the update
    def _state_from_torch(self, fresh: bool) -> dict[str, Any]:
        s: dict[str, Any] = {name: _params(getattr(self, name)) for name in NETS}
        if fresh:
            s["actor_opt"], s["critic_opt"] = self._opt_a.init(s["actor"]), self._opt_c.init(s["critic"])
        else:
            s["actor_opt"], s["critic_opt"] = self._state["actor_opt"], self._state["critic_opt"]
        return s

    def _to_torch(self) -> None:
        """The update's parameters into the torch modules (in place: the sync loop acts with ``actor``)."""
        with torch.no_grad():
            for name in NETS:
                for k, v in getattr(self, name).named_parameters():
                    v.copy_(torch.from_numpy(np.array(self._state[name][k])))

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        m = self._step(batch)
        self._to_torch()
        return m

    def _step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        b = {k: batch[k].numpy() for k in BATCH_KEYS}
        b["source"] = b["source"].astype(np.int32)
        weight = batch.get("weight")
        w = self.cfg.bc_weight_at(self.steps)
        self._state, out = self._update(self._state, b, None if weight is None else weight.numpy(), np.float32(w))
        self.steps += 1
        return self._metrics(out, w)

    def _metrics(self, out: tuple, w: float) -> dict[str, float]:
        """``last_metrics`` (and the TD errors) of an update's outputs, read from XLA at once."""
        c_loss, a_loss, q_mean, bc_loss, td = out
        c_loss, a_loss, q_mean, bc_loss = map(float, jax.device_get((c_loss, a_loss, q_mean, bc_loss)))  # one read
        self.last_metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q_mean}
        if self.cfg.bc_weight > 0:
            self.last_metrics |= {"bc_loss": bc_loss, "bc_weight": w}
        self._td = td
        return self.last_metrics

    @property
    def _last_td(self) -> torch.Tensor:
        """The last update's TD errors (what a prioritised replay reads), read from the update on demand."""
        return torch.from_numpy(np.array(self._td))

    def _packed_update(self, cols: dict[str, slice | int]) -> Any:
        """The update on a uniform replay's gathered rows (``UniformReplay.sample_rows``): the fields are cut
        from them inside the compiled program, so a minibatch crosses into XLA as one array, not nine."""
        key = tuple((f, (c.start, c.stop) if isinstance(c, slice) else c) for f, c in cols.items())
        fn = self._packed.get(key)
        if fn is None:
            update = self._raw_update

            def packed(s: dict[str, Any], rows: jax.Array, bc_w: jax.Array):
                b = {f: rows[:, c] for f, c in cols.items()}
                b["source"] = b["source"].astype(jnp.int32)
                return update(s, b, None, bc_w)

            fn = self._packed[key] = jax.jit(packed)
        return fn

    def run(self, replay: Replay, num_steps: int) -> dict[str, float]:
        sample_rows = getattr(replay, "sample_rows", None)
        if sample_rows is not None and num_steps:  # a uniform replay: the packed fast path, one read at the end
            fn = self._packed_update(replay.columns)
            out = None
            for _ in range(num_steps):
                w = self.cfg.bc_weight_at(self.steps)
                self._state, out = fn(self._state, sample_rows(self.rng, self.cfg.batch_size), np.float32(w))
                self.steps += 1
            self._metrics(out, w)
            self._to_torch()
            return self.last_metrics
        for _ in range(num_steps):
            batch = replay.sample(self.rng, self.cfg.batch_size)
            self._step(batch)
            # only a prioritised replay reads the TD errors (its batches carry their rows' index)
            replay.update(batch, self._last_td if "index" in batch else _NO_TD)
        if num_steps:
            self._to_torch()
        return self.last_metrics

    def load_weights(self, weights: dict[str, torch.Tensor]) -> None:
        super().load_weights(weights)
        self._state["actor"] = _params(self.actor)

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The torch learner's tensors for the networks; the optimisers' Adam moments and counts as
        ``{actor,critic}_opt/{mu,nu}/<param>`` and ``.../count``."""
        tensors: dict[str, torch.Tensor] = {}
        for name in NETS:
            for k, v in getattr(self, name).state_dict().items():
                tensors[f"{name}/{k}"] = v.detach().clone().contiguous()
        for name in ("actor_opt", "critic_opt"):
            adam = _adam_state(self._state[name])
            tensors[f"{name}/count"] = torch.from_numpy(np.array(adam.count))
            for part in ("mu", "nu"):
                for k, v in getattr(adam, part).items():
                    tensors[f"{name}/{part}/{k}"] = torch.from_numpy(np.array(v))
        tensors["torch_rng"] = torch.get_rng_state()
        return tensors, {"steps": self.steps, "rng": self.rng.bit_generator.state, "backend": "jax"}

    def load_state_dict(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        if meta.get("backend") != "jax":
            raise ValueError("a checkpoint of the torch learner: resume it with --ddpg.backend torch")
        from shield_data.training.agents import checkpoint

        for name in NETS:
            getattr(self, name).load_state_dict(checkpoint.prefixed(tensors, f"{name}/"))
        s = self._state_from_torch(fresh=False)
        for name in ("actor_opt", "critic_opt"):
            adam = _adam_state(s[name])
            new = adam._replace(count=jnp.asarray(tensors[f"{name}/count"].numpy()),
                                **{part: {k: jnp.asarray(tensors[f"{name}/{part}/{k}"].numpy())
                                          for k in getattr(adam, part)} for part in ("mu", "nu")})
            s[name] = _replace_adam(s[name], new)
        self._state = s
        torch.set_rng_state(tensors["torch_rng"])
        self.steps = int(meta["steps"])
        self.rng.bit_generator.state = meta["rng"]


def _adam_state(opt_state: tuple) -> optax.ScaleByAdamState:
    return next(x for x in opt_state if isinstance(x, optax.ScaleByAdamState))


def _replace_adam(opt_state: tuple, adam: optax.ScaleByAdamState) -> tuple:
    return tuple(adam if isinstance(x, optax.ScaleByAdamState) else x for x in opt_state)
