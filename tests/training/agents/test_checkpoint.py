"""A learner's files (``training.checkpoint``): the full state and the run directory's weights."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from shield_data.training.agents.checkpoint import read_learner_state, save_learner_state, save_run


def test_learner_state_round_trips_tensors_and_metadata(tmp_path) -> None:
    p = tmp_path / "learner_state.safetensors"
    tensors = {"actor.w": torch.arange(6.0).reshape(2, 3), "steps": torch.tensor([7])}
    meta = {"steps": 7, "rng": {"bit_generator": "PCG64", "state": 12345}}
    save_learner_state(p, tensors, meta)
    back, meta_back = read_learner_state(p)
    assert meta_back == meta
    assert set(back) == set(tensors) and all(torch.equal(back[k], tensors[k]) for k in tensors)


def test_a_failed_state_save_keeps_the_previous_one(tmp_path) -> None:
    p = tmp_path / "learner_state.safetensors"
    save_learner_state(p, {"w": torch.ones(2)}, {"steps": 1})
    with pytest.raises(ValueError):  # not a tensor: safetensors refuses it inside the write
        save_learner_state(p, {"w": "not a tensor"}, {"steps": 2})  # type: ignore[dict-item]
    back, meta = read_learner_state(p)
    assert meta == {"steps": 1} and torch.equal(back["w"], torch.ones(2))
    assert [f.name for f in tmp_path.iterdir()] == [p.name]


def test_save_run_writes_each_network_tagged_with_the_step_and_the_config(tmp_path) -> None:
    net = torch.nn.Linear(3, 2)
    run = tmp_path / "run"
    save_run(run, {"actor": net.state_dict()}, 42, {"algo": "ddpg"})
    assert json.loads((run / "config.json").read_text()) == {"algo": "ddpg"}
    with safe_open(str(run / "actor.safetensors"), "pt") as fh:
        assert fh.metadata()["learner_steps"] == "42"
        assert torch.equal(fh.get_tensor("weight"), net.weight.detach())
    assert sorted(f.name for f in run.iterdir()) == ["actor.safetensors", "config.json"]
