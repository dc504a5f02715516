"""Each step's command line: the ablations flip exactly one choice of their baseline (parsed by the real
parser), and options set on a command replace or append."""

from __future__ import annotations

import dataclasses

import pytest

from shield_data.errors import ConfigError
from shield_data.experiments.commands import seed_commands, with_flags
from shield_data.experiments.matrix import ABLATION_BASELINE, ABLATIONS, matrix


def _flat(d: dict, pre: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{pre}{k}."))
        else:
            out[f"{pre}{k}"] = v
    return out


def _parsed(argv: list[str]) -> dict:
    """A command line as the real parser reads it: its config's fields, flattened."""
    from shield_data.cli import parse_args

    return _flat(dataclasses.asdict(parse_args(argv)[1]))


EXPECTED_FLIPS = {
    "ablation-noise": {"train": {"ddpg.exploration_noise": (0.0, 0.1)}},
    "ablation-prioritized": {"train": {"replay.prioritized": (False, True)}},
    "ablation-no-corrections": {"train": {"corrector": ("scripted", "none")}},
    "ablation-no-curriculum": {"train": {"curriculum.start_fraction": (0.25, 1.0)}},
    "ablation-no-offline": {"train": {"budget.offline_steps": (2000, 0)}},
    "ablation-no-demos": {"train": {"demos": (True, False), "budget.offline_steps": (2000, 0)}},
    "ablation-absolute-coords": {"train": {"obs_frame": ("reset", "base")}},
    "ablation-sac": {"train": {"algo": ("ddpgfd", "sac")}},
    "ablation-rlpd": {"train": {"algo": ("ddpgfd", "rlpd")}},
}


@pytest.mark.parametrize("preset", ["standard", "full"])
def test_ablations_flip_exactly_one_choice_of_their_baseline(preset, tmp_path) -> None:
    cells = {c.name: c for c in matrix(preset)}
    base = cells[ABLATION_BASELINE]
    abl = [c for c in cells.values() if c.table == "ablation" and c.kind == "train"]
    assert [c.name for c in abl] == [f"ablation-{a.name}" for a in ABLATIONS]
    moved = [c for c in cells.values() if c.table == "ablation" and c.kind == "transfer"]
    assert [(c.name, c.source, c.baseline) for c in moved] == [
        ("ablation-absolute-coords-rot45", "ablation-absolute-coords", "nist-usb-pose-ft-rot45")]
    assert set(EXPECTED_FLIPS) | {"ablation-no-goal-randomisation"} == {c.name for c in abl}
    target = base.epsilon
    for c in abl:
        assert c.kind == "train" and not c.sweep and c.baseline == ABLATION_BASELINE and c.ablation
        assert (c.seeds, c.budget, c.epsilon, c.eval_episodes) == (base.seeds, base.budget, base.epsilon,
                                                                  base.eval_episodes)
        ours, theirs = seed_commands(c, tmp_path, 1, 2), seed_commands(base, tmp_path, 1, 2)
        for step in ("collect", "convert", "train", "eval"):
            a = _parsed([t.replace(c.name, base.name) for t in ours[step]])
            b = _parsed(theirs[step])
            diff = {k: (b.get(k), a.get(k)) for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
            if c.name == "ablation-no-demos" and step == "train":  # and neither --dataset nor --repo-id
                assert (a["dataset"], a["repo_id"]) == (None, None) and b["dataset"] and b["repo_id"]
                diff = {k: v for k, v in diff.items() if k not in ("dataset", "repo_id")}
            if c.name == "ablation-no-goal-randomisation":
                # trained at epsilon 0 (the demonstrations and the run), evaluated at the target
                want = {"epsilon": (target, (0.0,) * 4)} if step in ("collect", "train") else {}
            else:
                want = EXPECTED_FLIPS[c.name].get(step, {})
            assert diff == want, (c.name, step, diff)
        assert ours["eval"][ours["eval"].index("--epsilon") + 1] == ",".join(repr(float(e)) for e in target)
        assert len(ours["train"]) == len(set(t for t in ours["train"] if t.startswith("--"))) + \
            sum(not t.startswith("--") for t in ours["train"])  # no option named twice
    assert not [c for c in matrix("quick") if c.table in ("ablation", "headline")]


def test_with_flags_replaces_or_appends() -> None:
    argv = ["train", "--offline-steps", "2000", "--seed", "1"]
    assert with_flags(argv, ("--offline-steps", "0")) == ["train", "--offline-steps", "0", "--seed", "1"]
    assert with_flags(argv, ("--replay.prioritized",)) == [*argv, "--replay.prioritized"]
    with pytest.raises(ConfigError):
        with_flags(argv, ("0",))
