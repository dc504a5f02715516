"""Socket geometry -> MJCF: every task's scene text is byte-identical to the golden hashes taken before the
socket code left ``tasks.py``, each scene compiles, and the sockets keep their own validation."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

import mujoco
import pytest

from shield_data.errors import ConfigError
from shield_data.sim_collect import sockets, tasks
from shield_data.sim_collect.tasks import TASKS, apply_condition, supported_pairs

GOLDEN = json.loads((pathlib.Path(__file__).parent / "data" / "scene_mjcf_sha256.json").read_text())
"""sha256 of ``TaskSpec.mjcf()`` per task-condition (and per task with its socket's chamfer set to 0)."""


def _scenes() -> dict[str, str]:
    out = {}
    for name, condition in supported_pairs():
        spec = apply_condition(TASKS[name], condition)
        out[f"{name}-{condition}"] = spec.mjcf()
        if condition == "perturbation":
            flat = spec.replace(socket=dataclasses.replace(spec.socket, chamfer=0.0))
            out[f"{name}-nochamfer"] = flat.mjcf()
    return out


def test_every_scene_is_byte_identical_to_the_golden_text() -> None:
    scenes = _scenes()
    assert sorted(scenes) == sorted(GOLDEN)
    changed = [k for k, xml in scenes.items() if hashlib.sha256(xml.encode()).hexdigest() != GOLDEN[k]]
    assert not changed, f"scene MJCF changed for {changed}"


def test_every_scene_compiles_with_its_sockets() -> None:
    for key, xml in _scenes().items():
        m = mujoco.MjModel.from_xml_string(xml)
        assert m.geom("socket_floor").id >= 0, key
        assert m.geom("plug").id >= 0, key


def test_tasks_reexports_the_socket_classes() -> None:
    assert tasks.RectSocket is sockets.RectSocket
    assert tasks.PolygonSocket is sockets.PolygonSocket
    assert tasks.RoundKeyedSocket is sockets.RoundKeyedSocket
    assert isinstance(tasks.USB_A, sockets.RectSocket)


@pytest.mark.parametrize(
    "make",
    [
        lambda: sockets.RectSocket(clearance=0.0),
        lambda: sockets.RectSocket(depth=0.0),
        lambda: sockets.PolygonSocket(outline=((0.0, 0.0), (0.0, 0.01), (0.01, 0.0))),  # clockwise
        lambda: sockets.PolygonSocket(outline=((0.0, 0.0), (0.01, 0.0))),
    ],
)
def test_bad_socket_geometry_is_a_config_error(make) -> None:
    with pytest.raises(ConfigError):
        make()


def test_mjcf_number_formats() -> None:
    assert sockets.fmt_g7([0.1 + 0.2, 1]) == "0.3 1"
    assert sockets.fmt_g17([0.1 + 0.2]) == "0.30000000000000004"
