"""Feature maps: real foreign LeRobot v3 datasets mapped onto our replay layout, and every way a map can fail."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from shield_data import schema
from shield_data.datasets import load_replay
from shield_data.datasets.feature_map import (
    FeatureMap,
    FeatureMapError,
    UnmappableDatasetError,
    check_modality,
    load_mapped_replay,
    provided_components,
)
from shield_data.datasets.format import write_dataset
from shield_data.episode import Episode
from shield_data.errors import ConfigError, DatasetError
from shield_data.schema import ActionSource

SPEED = 0.05  # m/s that their action's 1.0 is: their action is in m/s


def _f32(shape: tuple[int, ...]) -> dict:
    return {"dtype": "float32", "shape": shape, "names": None}


def _bool() -> dict:
    return {"dtype": "bool", "shape": (1,), "names": None}


def write_foreign(root: pathlib.Path, features: dict[str, dict], episodes: list[dict[str, np.ndarray]]) -> None:
    """A LeRobot v3 dataset written by LeRobot itself, as another tool would; each episode maps keys to
    (T, D) arrays."""
    ds = LeRobotDataset.create(f"theirs/{root.name}", fps=10, features=features, root=root, use_videos=False)
    try:
        for ep in episodes:
            for k in range(len(next(iter(ep.values())))):
                ds.add_frame({key: np.asarray(v[k], dtype=np.dtype(features[key]["dtype"]))
                              for key, v in ep.items()} | {"task": "insert"})
            ds.save_episode()
    finally:
        ds.finalize()


def hil_episode(rng: np.random.Generator, steps: int, *, done: bool, corrected: slice) -> dict[str, np.ndarray]:
    """A HIL-SERL-like episode: state = [gripper, x, y, z, rx, ry, rz], force (6,), action in m/s (3,)."""
    return {
        "observation.state": rng.normal(size=(steps, 7)).astype(np.float32),
        "observation.force": rng.normal(size=(steps, 6)).astype(np.float32),
        "action": rng.uniform(-SPEED, SPEED, size=(steps, 3)).astype(np.float32),
        "next.reward": (np.arange(steps) == steps - 1).astype(np.float32)[:, None] * float(done),
        "next.done": (np.arange(steps) == steps - 1)[:, None] & done,
        "complementary_info.is_intervention": (np.arange(steps)[:, None] >= corrected.start)
                                               & (np.arange(steps)[:, None] < corrected.stop),
    }


HIL_FEATURES = {"observation.state": _f32((7,)), "observation.force": _f32((6,)), "action": _f32((3,)),
                "next.reward": _f32((1,)), "next.done": _bool(), "complementary_info.is_intervention": _bool()}


@pytest.fixture(scope="module")
def hil(tmp_path_factory) -> tuple[pathlib.Path, list[dict[str, np.ndarray]]]:
    """Episode 0 (6 steps) ends done with a corrected span 2:4; episode 1 (5 steps) stops without done."""
    rng = np.random.default_rng(0)
    eps = [hil_episode(rng, 6, done=True, corrected=slice(2, 4)), hil_episode(rng, 5, done=False,
                                                                                corrected=slice(0, 0))]
    root = tmp_path_factory.mktemp("hil") / "hil"
    write_foreign(root, HIL_FEATURES, eps)
    return root, eps


HIL_MAP = {
    "task": "none",
    "keys": {"action": "action", "reward": "next.reward", "done": "next.done",
             "intervention": "complementary_info.is_intervention"},
    "state": {"pose": "observation.state[1:7]", "wrench": "observation.force"},
    "action_map": {"vx": {"column": 0, "scale": SPEED}, "vy": {"column": 1, "scale": SPEED},
                   "vz": {"column": 2, "scale": SPEED}},
}


def write_map(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_text(text)
    return path


HIL_TOML = """
task = "nist-usb"

[keys]
action = "action"
reward = "next.reward"
done = "next.done"
intervention = "complementary_info.is_intervention"

[state]
position = "observation.state[1:4]"
rotation = { from = "observation.state[4:]", scale = 1.0 }
wrench = "observation.force"

[action_map]
vx = { column = 0, scale = 0.05 }
vy = { column = 1, scale = 0.05 }
vz = { column = 2, scale = 0.05 }
"""


def test_foreign_dataset_maps_to_what_was_written(hil, tmp_path):
    root, eps = hil
    fmap = FeatureMap.load(write_map(tmp_path / "hil.toml", HIL_TOML))
    assert fmap.task == "nist-usb" and not fmap.offline_only
    rt = load_mapped_replay(root, fmap)
    state = np.concatenate([e["observation.state"] for e in eps])
    force = np.concatenate([e["observation.force"] for e in eps])
    act = np.concatenate([e["action"] for e in eps])
    assert len(rt) == 11 and rt.state_names == schema.STATE_NAMES
    obs = rt.obs.numpy()
    np.testing.assert_array_equal(obs[:, 0:6], state[:, 1:7])
    np.testing.assert_array_equal(obs[:, 6:12], 0.0)  # velocity: not provided
    np.testing.assert_array_equal(obs[:, 12:18], force)
    np.testing.assert_allclose(rt.action.numpy()[:, :3], act / SPEED, rtol=1e-6)
    np.testing.assert_array_equal(rt.action.numpy()[:, 3], 0.0)  # wz: not mapped
    assert rt.action_names == schema.ACTION_NAMES_XYZRZ
    np.testing.assert_array_equal(rt.reward.numpy(), [0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(rt.episode_index.numpy(), [0] * 6 + [1] * 5)
    np.testing.assert_array_equal(rt.source.numpy(), [1, 1, 2, 2, 1, 1] + [1] * 5)  # DEMO, CORRECTION on 2:4
    np.testing.assert_array_equal(rt.next_obs.numpy()[:5], obs[1:6])
    np.testing.assert_array_equal(rt.next_obs.numpy()[6:10], obs[7:11])


def test_episode_ends(hil):
    """A done end is terminal and valid; an end without done is cut: truncated, never bootstrapped."""
    rt = load_mapped_replay(hil[0], FeatureMap.from_dict(HIL_MAP))
    obs, nxt = rt.obs.numpy(), rt.next_obs.numpy()
    np.testing.assert_array_equal(nxt[[5, 10]], obs[[5, 10]])  # no final state: the step's own
    assert np.flatnonzero(rt.terminated.numpy()).tolist() == [5]
    assert np.flatnonzero(rt.truncated.numpy()).tolist() == [10]
    assert np.flatnonzero(~rt.valid.numpy()).tolist() == [10]


def test_default_source_and_provided_components(hil):
    fmap = FeatureMap.from_dict(HIL_MAP | {"default_source": "agent"})
    assert fmap.offline_only and fmap.task is None
    rt = load_mapped_replay(hil[0], fmap, repo_id="theirs/hil")
    np.testing.assert_array_equal(rt.source.numpy()[:6], [0, 0, 2, 2, 0, 0])  # AGENT, CORRECTION on 2:4
    assert provided_components(fmap) == schema.POSE_NAMES + schema.WRENCH_NAMES


GYM_FEATURES = {"obs.pose": _f32((6,)), "obs.twist": _f32((6,)), "act": _f32((4,)), "rew": _f32((1,)),
                "done": _bool(), "truncated": _bool(), "who": {"dtype": "int64", "shape": (1,), "names": None}}


@pytest.fixture(scope="module")
def gym(tmp_path_factory):
    """A gymnasium-style dataset: episode 0 terminates (4 steps), episode 1 is truncated (3 steps, done and
    truncated set at the end); the action is already ours (4, normalised); ``who`` holds ActionSource values."""
    rng = np.random.default_rng(1)
    eps = []
    for steps, trunc in ((4, False), (3, True)):
        end = (np.arange(steps) == steps - 1)[:, None]
        eps.append({"obs.pose": rng.normal(size=(steps, 6)), "obs.twist": rng.normal(size=(steps, 6)),
                    "act": rng.uniform(-1, 1, size=(steps, 4)), "rew": -np.ones((steps, 1)),
                    "done": end, "truncated": end & trunc, "who": rng.integers(0, 3, size=(steps, 1))})
    root = tmp_path_factory.mktemp("gym") / "gym"
    write_foreign(root, GYM_FEATURES, eps)
    return root, eps


GYM_MAP = {"task": "none", "keys": {"action": "act", "reward": "rew", "done": "done", "truncated": "truncated",
                                    "action_source": "who"},
           "state": {"pose": "obs.pose", "linear_velocity": "obs.twist[0:3]", "angular_velocity": "obs.twist[3:6]"}}


def test_truncation_identity_action_and_source_column(gym):
    root, eps = gym
    rt = load_mapped_replay(root, FeatureMap.from_dict(GYM_MAP))
    np.testing.assert_allclose(rt.action.numpy(), np.concatenate([e["act"] for e in eps]), rtol=1e-6)
    np.testing.assert_allclose(rt.obs.numpy()[:, 6:12], np.concatenate([e["obs.twist"] for e in eps]), rtol=1e-6)
    np.testing.assert_array_equal(rt.source.numpy(), np.concatenate([e["who"][:, 0] for e in eps]))
    np.testing.assert_array_equal(rt.reward.numpy(), -np.ones(7))
    assert np.flatnonzero(rt.terminated.numpy()).tolist() == [3]
    assert np.flatnonzero(rt.truncated.numpy()).tolist() == [6]
    assert rt.valid.numpy().tolist() == [True] * 6 + [False]


def test_check_modality(gym):
    fmap = FeatureMap.from_dict(GYM_MAP)
    check_modality(fmap, "pose")
    with pytest.raises(FeatureMapError, match=r"modality='pose-ft': needs state components force_x, force_y, "
                                              r"force_z, torque_x, torque_y, torque_z that the map's \[state\]"):
        check_modality(fmap, "pose-ft")
    check_modality(FeatureMap.from_dict(GYM_MAP | {"state": GYM_MAP["state"] | {"wrench": "obs.pose"}}), "pose-ft")
    with pytest.raises(FeatureMapError, match="observes the wrist camera"):
        check_modality(fmap, "pose-ft-vision")
    with pytest.raises(ConfigError, match="unknown modality"):
        check_modality(fmap, "sonar")


def test_modality_error_names_the_file(hil, tmp_path):
    path = write_map(tmp_path / "hil.toml", HIL_TOML)
    with pytest.raises(FeatureMapError) as err:
        check_modality(FeatureMap.load(path), "pose")
    assert str(err.value).startswith(f"{path}: modality='pose': needs state components vel_x, vel_y, vel_z, "
                                     "vel_rx, vel_ry, vel_rz")


def _with(base: dict, section: str | None, **changes) -> dict:
    if section is None:
        return base | changes
    return base | {section: base[section] | changes}


@pytest.mark.parametrize(("fmap", "problem"), [
    (_with(HIL_MAP, "keys", reward="next.rew"),
     "missing reward (map key keys.reward = 'next.rew' not in dataset)"),
    (_with(HIL_MAP, "state", wrench="observation.ft"),
     "missing state.wrench (map key state.wrench = 'observation.ft' not in dataset)"),
    (_with(HIL_MAP, "state", pose="observation.state[2:8]"),
     "state.pose = 'observation.state[2:8]': observation.state[2:8] is out of range: 'observation.state' has "
     "7 columns"),
    (_with(HIL_MAP, "state", pose="observation.state[0:5]"),
     "state.pose = 'observation.state[0:5]': gives 5 columns for 6 components (rel_x, rel_y, rel_z, rel_rx, "
     "rel_ry, rel_rz)"),
    (_with(HIL_MAP, "keys", reward="observation.force"),
     "keys.reward = 'observation.force': has 6 columns, expected 1"),
    ({k: v for k, v in HIL_MAP.items() if k != "action_map"},
     "keys.action = 'action': has 3 columns, our action has 4 (vx, vy, vz, wz): add an [action_map]"),
    (_with(HIL_MAP, "action_map", wz=3),
     "action_map.wz = 3: out of range, 'action' has 3 columns"),
])
def test_unmappable_dataset_one_line(hil, fmap, problem):
    root = hil[0]
    with pytest.raises(UnmappableDatasetError) as err:
        load_mapped_replay(root, FeatureMap.from_dict(fmap))
    msg = str(err.value)
    assert "\n" not in msg and isinstance(err.value, DatasetError)
    assert msg.startswith(f"{root}: cannot map features: {problem}; dataset has [action, "
                          "complementary_info.is_intervention, episode_index, frame_index, index, next.done, ")
    assert err.value.problems == [problem]


def test_every_problem_at_once(hil):
    fmap = _with(_with(HIL_MAP, "keys", done="next.finished", action="act"), "state", pose="observation.state[9]")
    with pytest.raises(UnmappableDatasetError) as err:
        load_mapped_replay(hil[0], FeatureMap.from_dict(fmap))
    assert len(err.value.problems) == 3
    assert "missing done (map key keys.done = 'next.finished' not in dataset)" in err.value.problems


def test_action_outside_unit_range(hil):
    fmap = _with(HIL_MAP, "action_map", vx={"column": 0, "scale": SPEED / 4})
    with pytest.raises(DatasetError, match=r"mapped action reaches [0-9.]+, outside \[-1, 1\]"):
        load_mapped_replay(hil[0], FeatureMap.from_dict(fmap))
    rt = load_mapped_replay(hil[0], FeatureMap.from_dict(_with(fmap, "action_map", clip=True)))
    act = np.concatenate([e["action"] for e in hil[1]])[:, 0]
    np.testing.assert_allclose(rt.action.numpy()[:, 0], np.clip(act / (SPEED / 4), -1, 1), rtol=1e-6)


def test_bad_action_source_values(gym, tmp_path):
    root, _ = gym
    fmap = _with(GYM_MAP, "keys", action_source="rew")  # -1 is no ActionSource
    with pytest.raises(DatasetError, match=r"'rew' holds \[-1.0\], not ActionSource values \[0, 1, 2\]"):
        load_mapped_replay(root, FeatureMap.from_dict(fmap))


@pytest.mark.parametrize(("text", "field", "why"), [
    ('[keys]\naction="a"', "task=None", "required"),
    ('task = "moon-landing"\n' + HIL_TOML.split("\n", 2)[2], "task='moon-landing'", "unknown task; known: "),
    ("task = 'none'\nstate = {pose = 'x'}", "keys=None", "required: a [keys] table"),
    ("task = 'none'\nfps = 10\n", "fps=10", "unknown key; known: task, default_source"),
    ("task = 'none'\ndefault_source = 'robot'\n", "default_source='robot'", "unknown action source"),
    ("task = 'none'\n[keys]\naction = 'a'\ndone = 'd'\n[state]\npose='s'", "keys.reward=None", "required"),
    ("task = 'none'\n[keys]\naction = 'a'\nreward = 'r'\ndone = 'd'\nrewrd = 'x'\n[state]\npose='s'",
     "keys.rewrd='x'", "unknown key; known: action, reward, done, truncated"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\nelbow='s'", "state.elbow='s'",
     "unknown state name; known: pose, position"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s[3'", "state.pose='s[3'",
     "must be 'feature', 'feature[i]' or 'feature[a:b]'"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s[4:2]'", "state.pose='s[4:2]'",
     "empty slice [4:2]"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s'\nrel_z='z'", "state.rel_z='z'",
     "component rel_z is mapped twice (also by state.pose)"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\nforce={from='f', scale=0}",
     "state.force.scale=0", "must be a finite non-zero number"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s'\n[action_map]\nvx=-1",
     "action_map.vx=-1", "must be a column index"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s'\n[action_map]\nvx={column=0,"
     "scale=-2}", "action_map.vx.scale=-2", "must be a positive finite number"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\n[state]\npose='s'\n[action_map]\nyaw=3",
     "action_map.yaw=3", "unknown key; known: vx, vy, vz, wz, clip"),
    ("task = 'none'\n[keys]\naction='a'\nreward='r'\ndone='d'\nintervention='i'\naction_source='s'\n[state]\n"
     "pose='s'", "keys.action_source='s'", "not both"),
])
def test_toml_errors_name_file_and_key(tmp_path, text, field, why):
    path = write_map(tmp_path / "bad.toml", text)
    with pytest.raises(FeatureMapError) as err:
        FeatureMap.load(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {field}: ") and why in msg, msg
    assert err.value.path == path


def test_unreadable_files(tmp_path):
    with pytest.raises(FeatureMapError, match=r"path='.*nope.toml': cannot read the feature map"):
        FeatureMap.load(tmp_path / "nope.toml")
    path = write_map(tmp_path / "broken.toml", "task = \n")
    with pytest.raises(FeatureMapError, match=r"broken.toml': not valid TOML: .*line 1"):
        FeatureMap.load(path)


def own_episode(rng: np.random.Generator, steps: int, *, terminated: bool) -> Episode:
    end = np.arange(steps) == steps - 1
    return Episode(meta={"task": "nist-usb"}, t_ns=np.arange(steps + 1, dtype=np.int64) * 50_000_000,
                   pose_rel=rng.normal(size=(steps + 1, 6)) * 0.01,
                   pose_abs=np.tile([0.5, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0], (steps + 1, 1)),
                   velocity=rng.normal(size=(steps + 1, 6)) * 0.01, wrench=rng.normal(size=(steps + 1, 6)),
                   action=rng.uniform(-1, 1, size=(steps, 4)).astype(np.float32),
                   source=np.array([ActionSource.DEMO] * (steps - 2) + [ActionSource.CORRECTION] * 2, np.int8),
                   reward=end.astype(np.float32) * terminated, terminated=end & terminated,
                   truncated=end & (not terminated))


def test_own_dataset_loads_as_before_and_maps_identically(tmp_path):
    """Our datasets still load through load_replay (final states from the sidecar); an identity map reads the
    same rows, only without the final states, so its truncated end is not bootstrapped."""
    rng = np.random.default_rng(2)
    eps = [own_episode(rng, 5, terminated=True), own_episode(rng, 4, terminated=False)]
    root = tmp_path / "ours"
    write_dataset([(e, {}) for e in eps], repo_id="local/ours", root=root, fps=20,
                  action_names=schema.ACTION_NAMES_XYZRZ)
    rt = load_replay("local/ours", root)
    np.testing.assert_allclose(rt.obs.numpy(), np.concatenate([e.state()[:-1] for e in eps]), rtol=1e-6)
    np.testing.assert_allclose(rt.next_obs.numpy()[[4, 8]], [e.state()[-1] for e in eps], rtol=1e-6)
    assert rt.valid.all() and rt.truncated.numpy().tolist() == [False] * 8 + [True]

    identity = {"task": "none", "keys": {"action": schema.ACTION, "reward": schema.REWARD, "done": schema.DONE,
                                         "truncated": schema.TRUNCATED, "action_source": schema.ACTION_SOURCE},
                "state": {"pose": f"{schema.OBS_STATE}[0:6]", "velocity": f"{schema.OBS_STATE}[6:12]",
                          "wrench": f"{schema.OBS_STATE}[12:]"}}
    mapped = load_mapped_replay(root, FeatureMap.from_dict(identity))
    for name in ("obs", "action", "reward", "terminated", "truncated", "source", "episode_index"):
        assert getattr(mapped, name).equal(getattr(rt, name)), name
    inner = [0, 1, 2, 3, 5, 6, 7]
    assert mapped.next_obs[inner].equal(rt.next_obs[inner])
    assert mapped.next_obs[[4, 8]].equal(mapped.obs[[4, 8]])  # no final states without the sidecar
    assert mapped.valid.numpy().tolist() == [True] * 8 + [False]
