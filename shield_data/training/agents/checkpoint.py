"""A learner's files, the same for every algorithm: its full state as one safetensors file (the JSON rest in
the file's metadata) and a run directory's weights and ``config.json``, each written whole or not at all
(:mod:`shield_data.files`), so a crash keeps the previous version."""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from shield_data.errors import PolicyError, one_line
from shield_data.files import atomic_path, write_atomic
from shield_data.training.run_dir import RunDir

__all__ = ["load_optimizer", "load_run_actor", "load_weights", "optimizer_tensors", "prefixed", "read_learner_state", "save_learner_state", "save_run"]


def save_learner_state(path: pathlib.Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    """``tensors`` as ``path``, with ``meta`` (JSON) under the metadata key ``learner``."""
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"learner": json.dumps(meta)})


def read_learner_state(path: pathlib.Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """What :func:`save_learner_state` wrote: the tensors and the JSON metadata."""
    with safe_open(str(path), "pt") as fh:
        meta = json.loads(fh.metadata()["learner"])
    return load_file(str(path)), meta


def optimizer_tensors(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """An optimiser's state as flat tensors (``PREFIX/PARAM_INDEX/KEY``, copies) and its JSON param groups."""
    sd = opt.state_dict()
    tensors = {f"{prefix}/{idx}/{k}": torch.as_tensor(v).clone().contiguous()
               for idx, st in sd["state"].items() for k, v in st.items()}
    return tensors, sd["param_groups"]


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], prefix: str,
                   param_groups: list[dict]) -> None:
    """Restore ``opt`` from what :func:`optimizer_tensors` returned (``tensors`` may hold other names too)."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in prefixed(tensors, f"{prefix}/").items():
        idx, key = k.split("/", 1)
        state.setdefault(int(idx), {})[key] = v.clone()
    opt.load_state_dict({"state": state, "param_groups": param_groups})


def prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries of ``tensors`` whose names start with ``prefix``, the prefix stripped."""
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def load_weights(module: torch.nn.Module, path: pathlib.Path, run_dir: pathlib.Path) -> None:
    """Load the safetensors file ``path`` into ``module``; a ``PolicyError`` of ``run_dir`` naming the file
    when it is unreadable or does not fit the network."""
    try:
        sd = load_file(str(path))
    except (OSError, SafetensorError) as exc:
        raise PolicyError(run_dir, f"{path}: not a readable safetensors file ({exc})") from None
    try:
        module.load_state_dict(sd)
    except RuntimeError as exc:
        raise PolicyError(run_dir, f"{path}: does not fit the network its config describes "
                                   f"({one_line(exc, 300)})") from None


def load_run_actor(run_dir: pathlib.Path, build: Callable[[dict[str, Any]], torch.nn.Module]
                   ) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A run directory's acting network, made by ``build(config)`` and loaded from ``actor.safetensors``
    (eval mode), and its config; a ``PolicyError`` naming what is missing or wrong."""
    run = RunDir(run_dir)
    cfg = run.run_config()
    try:
        actor = build(cfg)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise PolicyError(run.root, f"cannot build the actor from config.json: {type(exc).__name__}: {exc}") from exc
    load_weights(actor, run.actor, run.root)
    actor.eval()
    return actor, cfg


def save_run(run_dir: pathlib.Path, weights: dict[str, dict[str, torch.Tensor]], steps: int,
             config: dict[str, Any]) -> None:
    """``NAME.safetensors`` for each state dict of ``weights`` (tagged with the learner step) and
    ``config.json``, in ``run_dir``."""
    run = RunDir(run_dir)
    run.root.mkdir(parents=True, exist_ok=True)
    for name, sd in weights.items():
        with atomic_path(run.root / f"{name}.safetensors") as tmp:
            save_file({k: v.detach().clone().contiguous() for k, v in sd.items()}, str(tmp),
                      metadata={"format": "pt", "learner_steps": str(steps)})
    write_atomic(run.config, json.dumps(config, indent=1))
