"""Task and action-space curricula: geometric levels, promotion on the rolling success rate, the HDMI
socket knobs, and that the options they choose reach the env and its logged metadata."""

from __future__ import annotations

import pytest

from shield_data.errors import ConfigError
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import get_task
from shield_data.training.acting.curriculum import (
    ActionCurriculum,
    Curriculum,
    CurriculumConfig,
    PerturbationCurriculum,
)

EPS = (0.002, 0.002, 0.001, 0.01)


def test_levels_are_geometric_up_to_the_target() -> None:
    cur = PerturbationCurriculum(EPS, CurriculumConfig(start_fraction=0.25, levels=3))
    assert cur.fractions == pytest.approx([0.25, 0.5, 1.0])
    assert cur.level == 0 and cur.options()["epsilon"] == pytest.approx(tuple(e * 0.25 for e in EPS))
    assert "socket_range" not in cur.options() and "action_scale" not in cur.options()


def test_action_curriculum_grows_exponentially_to_the_cap() -> None:
    cur = ActionCurriculum(0.2, CurriculumConfig(window=2, promote_at=1.0, action_growth=2.0))
    seen = [cur.scale]
    for _ in range(8):
        cur.update(True)
        seen.append(cur.scale)
    # every full window of successes doubles the speed fraction, which stops at the task's cap (1.0)
    assert seen == pytest.approx([0.2, 0.2, 0.4, 0.4, 0.8, 0.8, 1.0, 1.0, 1.0]) and cur.final
    slow = ActionCurriculum(0.2, CurriculumConfig(window=2, promote_at=1.0))
    for ok in (True, False, True, False):
        assert not slow.update(ok)  # an unreliable policy keeps its small speed
    assert slow.options() == {"action_scale": pytest.approx(0.2)}


def test_action_curriculum_is_on_by_default_for_hdmi_moving_only() -> None:
    hdmi = Curriculum.for_task(get_task("hdmi-moving"), CurriculumConfig())
    usb = Curriculum.for_task(get_task("nist-usb"), CurriculumConfig())
    assert hdmi.options()["action_scale"] < 1.0 and not hdmi.action.final
    assert usb.options()["action_scale"] == 1.0 and usb.action.final
    forced = Curriculum.for_task(get_task("nist-usb"), CurriculumConfig(action_scale_start=0.5))
    assert forced.options()["action_scale"] == 0.5


def test_curriculum_state_round_trips() -> None:
    cfg = CurriculumConfig(window=3, promote_at=0.6, levels=3, action_scale_start=0.25)
    a = Curriculum.for_task(get_task("nist-usb"), cfg)
    for ok in (True, True, False, True, True, True, False):
        a.update(ok)
    b = Curriculum.for_task(get_task("nist-usb"), cfg)
    b.load_state_dict(a.state_dict())
    assert b.options() == a.options() and b.level == a.level and b.state_dict() == a.state_dict()
    for ok in (True, True, True):  # and both continue alike
        assert a.update(ok) == b.update(ok)
    assert b.options() == a.options()


def test_promotes_only_on_a_full_window_at_the_rate() -> None:
    cur = PerturbationCurriculum(EPS, CurriculumConfig(levels=3, window=5, promote_at=0.8))
    for ok in (True, True, True, False):
        assert not cur.update(ok)
    assert cur.update(True) and cur.level == 1  # 4/5 = 0.8 over a full window
    for _ in range(4):
        assert not cur.update(True)  # the window starts again at the new level
    assert cur.update(True) and cur.final
    for _ in range(10):
        assert not cur.update(True)  # nothing beyond the last level
    assert cur.options()["epsilon"] == pytest.approx(EPS)


def test_level_window_counts_the_current_level_only() -> None:
    """The progress line's per-level success: the rolling window since the last promotion, not the final
    level's (which reads 0 at every earlier level)."""
    cur = Curriculum(PerturbationCurriculum(EPS, CurriculumConfig(window=4, promote_at=0.75, start_fraction=0.25,
                                                                  levels=3)), ActionCurriculum(1.0))
    assert cur.level_window() == (0, 0)
    for ok in (True, False, True):
        cur.update(ok)
    assert cur.level == 0 and cur.level_window() == (2, 3)
    cur.update(True)  # 3 of 4 promotes, and the new level's window starts empty
    assert cur.level == 1 and cur.level_window() == (0, 0)
    cur.update(False)
    assert cur.level_window() == (0, 1)
    for _ in range(8):  # to the last level, where the window only rolls: no promotion clears it
        cur.update(True)
    assert cur.level == 2 and cur.task.final and cur.level_window() == (4, 4)
    cur.update(False)
    assert cur.level_window() == (3, 4)


def test_disabled_curriculum_starts_at_the_target() -> None:
    cur = PerturbationCurriculum(EPS, CurriculumConfig(start_fraction=1.0))
    assert cur.final and cur.options() == {"epsilon": pytest.approx(EPS)}


def test_hdmi_socket_knobs_scale_with_the_level_and_reach_the_log(tmp_path) -> None:
    from shield_data.logs import read_episode

    cur = PerturbationCurriculum(EPS, CurriculumConfig(start_fraction=0.25, levels=2), socket=(0.06, 0.025))
    opts = cur.options()
    assert opts["socket_range"] == pytest.approx(0.015) and opts["socket_speed"] == pytest.approx(0.00625)
    env = InsertionEnv("hdmi-moving", "pose-ft")
    run_episode(env, make_scripted_policy("scripted", env.spec_task), seed=4, out_path=tmp_path / "e.mcap",
                options=opts)
    meta = read_episode(tmp_path / "e.mcap").meta
    motion = meta["socket_motion"]
    assert motion["socket_range"] == pytest.approx(0.015) and motion["socket_speed"] == pytest.approx(0.00625)
    assert max(abs(v) for v in motion["start"]) <= 0.015 and motion["speed"] <= 0.00625
    assert meta["epsilon"] == pytest.approx([e * 0.25 for e in EPS])


@pytest.mark.parametrize("field, value", [("start_fraction", 0.0), ("levels", 0), ("action_scale_start", 1.5),
                                         ("action_growth", 1.0)])
def test_bad_config_names_the_field(field, value) -> None:
    with pytest.raises(ConfigError, match=f"curriculum.{field}"):
        CurriculumConfig(**{field: value})
