"""The experiment matrix as data: each preset's cells, their Table I bound, held-out seeds, the headline cell,
and cell records that round-trip (finished results stay valid)."""

from __future__ import annotations

import dataclasses
import json

import pytest
from reproduce_helpers import BASELINE, CELL

from shield_data.experiments.matrix import (
    DEMO_SEED,
    EPSILON_FACTOR,
    EVAL_SEED,
    HEADLINE_EPISODES,
    HEADLINE_SEED,
    HEADLINE_SOURCE,
    KEYLOCK_B_MM,
    PRESETS,
    SPIRAL_LARGEST_SOLVED_M,
    TABLE1_CONDITIONS,
    TABLE1_MODALITIES,
    TABLE1_TASKS,
    Cell,
    matrix,
)


@pytest.mark.parametrize("preset", PRESETS)
def test_cell_names_are_unique_and_epsilon_is_twice_the_spiral(preset) -> None:
    cells = matrix(preset)
    assert len({c.name for c in cells}) == len(cells)
    for c in cells:
        if c.table == "table1":
            spiral = SPIRAL_LARGEST_SOLVED_M[(c.task, c.robot, c.sensor_noise)]
            assert c.epsilon[0] == c.epsilon[1] >= EPSILON_FACTOR * spiral - 1e-12, c
            assert c.epsilon[0] > 0 and "docs/baseline.md" in c.epsilon_source
            assert c.sweep and c.kind == ("transfer" if c.condition == "rot45" else "train")
    tables = {c.name: c for c in cells if c.kind in ("train", "transfer")}
    for c in (c for c in cells if c.kind == "transfer"):
        # the paper's 45° column: the actors trained at the first location, tested at the new one untouched
        src = next(s for s in cells if s.name == c.source)
        assert (src.kind, src.condition, c.condition) == ("train", "perturbation", "rot45")
        assert dataclasses.replace(c, name=src.name, kind="train", condition=src.condition, source=None,
                                   baseline=src.baseline, ablation=src.ablation) == src
    baselines = {(c.task, c.condition) for c in cells if c.kind == "baseline"}
    assert {(c.task, c.condition) for c in tables.values() if c.table == "table1"} <= baselines


def test_presets() -> None:
    quick = matrix("quick")
    assert [c.name for c in quick] == [BASELINE, CELL]
    assert all(c.robot == "floating" and not c.sensor_noise for c in quick)
    for preset in ("standard", "full"):
        cells = matrix(preset)
        t1 = [c for c in cells if c.table == "table1"]
        assert {(c.task, c.modality, c.condition) for c in t1} == {
            (t, m, c) for t in TABLE1_TASKS for m in TABLE1_MODALITIES for c in TABLE1_CONDITIONS}
        assert len(t1) == 12 and all(c.robot == "iiwa" and c.sensor_noise and c.seeds == (0, 1, 2) for c in cells
                                     if c.kind == "train")
        kl = [c for c in cells if c.table == "key-lock"]
        assert [c.b_mm for c in kl] == [float(b) for b in KEYLOCK_B_MM]
        assert all(c.modality == "pose-ft" and c.epsilon[:2] == (c.b_mm / 1000,) * 2 for c in kl)
        assert len([c for c in cells if c.kind == "baseline"]) == 6
    assert matrix("full")[-1].budget.keylock_eval_episodes >= 1000
    assert all(c.eval_episodes >= 2000 for c in matrix("full") if c.table == "table1")
    assert matrix("standard", seeds=[4], cpu_minutes=2)[-1].seeds == (4,)
    assert matrix("standard", seeds=[4], cpu_minutes=2)[-1].budget.cpu_minutes == 2.0


def test_eval_seeds_are_held_out() -> None:
    from shield_data.training.system.seeds import TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET

    seeds = {s for c in matrix("full") for s in c.seeds}
    assert all(EVAL_SEED not in (s + TRAIN_SEED_OFFSET, s + VALIDATION_SEED_OFFSET) for s in seeds)
    assert EVAL_SEED > max(seeds) + 10_000  # nor a demonstration stream (DEMO_SEED + seed)



def test_headline_cell_and_new_fields_round_trip() -> None:
    from shield_data.training.system.seeds import TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET

    for preset in ("standard", "full"):
        cells = matrix(preset)
        head = [c for c in cells if c.kind == "headline"]
        assert len(head) == 1 and head[0].source == HEADLINE_SOURCE and head[0].table == "headline"
        src = next(c for c in cells if c.name == HEADLINE_SOURCE)
        assert (head[0].epsilon, head[0].task, head[0].modality, head[0].condition, head[0].robot) == (
            src.epsilon, src.task, src.modality, src.condition, src.robot)
        assert head[0].headline_episodes == HEADLINE_EPISODES[preset]
        for c in cells:
            assert Cell.from_json(json.loads(json.dumps(c.to_json()))) == c
    assert HEADLINE_EPISODES["full"] >= 100_000
    seeds = {s for c in matrix("full") for s in c.seeds}
    others = {EVAL_SEED, 0} | {s + o for s in seeds for o in (TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET, 0)} | {
        DEMO_SEED + s for s in seeds}
    assert not others & set(range(HEADLINE_SEED, HEADLINE_SEED + 100))
    # a Table I cell's record is what it was before these fields existed (finished results stay valid)
    assert not {"ablation", "baseline", "train_flags", "train_epsilon", "source", "headline_episodes"} & set(
        matrix("quick")[1].to_json())
