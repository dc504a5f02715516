"""``validator.run_round``: the seeds of a validation block and its early stop (a fake actor; the validator
process itself runs in tests/training/test_system.py)."""

from __future__ import annotations

import types

from shield_data.sim_collect.collector import episode_seed
from shield_data.training.system.seeds import VALIDATION_SEED_OFFSET
from shield_data.training.system.validator import run_round


class ScriptedOutcomes:
    """An actor whose episodes succeed or fail in a given order; records the seeds and options it got."""

    def __init__(self, outcomes: list[bool]) -> None:
        self.outcomes, self.seeds, self.options = list(outcomes), [], []

    def run(self, *, index, seed, out_path, options, meta):
        assert out_path is None and meta == {"phase": "validation"}
        self.seeds.append(seed)
        self.options.append(options)
        return types.SimpleNamespace(result=types.SimpleNamespace(success=self.outcomes[index]))


def test_a_round_takes_its_blocks_seeds_in_order() -> None:
    actor = ScriptedOutcomes([True] * 4)
    beats = []
    opts = {"epsilon": (0.001, 0.001, 0.0, 0.0), "action_scale": 1.0}
    assert run_round(actor, seed=7, block=2, episodes=4, need=4, early_stop=True, options=opts,
                     on_episode=lambda: beats.append(1)) == (4, 4)
    assert actor.seeds == [episode_seed(7 + VALIDATION_SEED_OFFSET, 2 * 4 + j) for j in range(4)]
    assert actor.options == [opts] * 4 and len(beats) == 4


def test_early_stop_ends_a_round_once_it_is_decided() -> None:
    # need 3 of 5 (2 failures allowed): the third failure decides it
    assert run_round(ScriptedOutcomes([False, True, False, False, True]), seed=0, block=0, episodes=5, need=3,
                     early_stop=True, options={}) == (1, 4)
    # ... and so does the third success
    assert run_round(ScriptedOutcomes([True, False, True, True, False]), seed=0, block=0, episodes=5, need=3,
                     early_stop=True, options={}) == (3, 4)
    # without early stop every episode runs
    assert run_round(ScriptedOutcomes([False, False, False, True, True]), seed=0, block=0, episodes=5, need=3,
                     early_stop=False, options={}) == (2, 5)
