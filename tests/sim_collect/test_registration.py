"""Gymnasium registration on ``import shield_data`` (the README's form) and with no import at all (gymnasium
1.x's ``module:id`` form), each in a fresh interpreter; the import itself stays free of MuJoCo."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from shield_data.sim_collect.registration import ENTRY_POINT, ENV_IDS
from shield_data.sim_collect.tasks import TASKS


def _run(code: str, cwd, **env_changes: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    for k, v in env_changes.items():
        if v is not None:
            env[k] = v
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_make_after_import_shield_data(tmp_path) -> None:
    code = (
        "import json, os, sys; import shield_data; import gymnasium\n"
        "light = 'mujoco' not in sys.modules and 'shield_data.sim_collect.tasks' not in sys.modules\n"
        "gl = os.environ.get('MUJOCO_GL')\n"
        "e = gymnasium.make('shield_data/NistUsb-v0'); o, _ = e.reset(seed=0)\n"
        "h = gymnasium.make('shield_data/HdmiMoving-v0').unwrapped.modality\n"
        "print(json.dumps({'light': light, 'gl': gl, 'obs': len(o), 'modality': e.unwrapped.modality, 'hdmi': h}))"
    )
    res = _run(code, tmp_path)
    assert res == {"light": True, "gl": "egl", "obs": 18, "modality": "pose-ft", "hdmi": "vision-ft"}


def test_make_with_the_module_prefix_and_no_import(tmp_path) -> None:
    code = (
        "import json, sys; import gymnasium\n"
        "before = 'shield_data' in sys.modules\n"
        "e = gymnasium.make('shield_data:shield_data/KeyLock-v0'); e.reset(seed=0)\n"
        "print(json.dumps({'before': before, 'task': e.unwrapped.spec_task.name}))"
    )
    assert _run(code, tmp_path) == {"before": False, "task": "key-lock"}


def test_the_gl_default_comes_before_any_mujoco_import(tmp_path) -> None:
    # sockets imports mujoco at its top: the package's __init__ must have chosen MUJOCO_GL by then
    code = ("import json, os, sys; import shield_data.sim_collect.sockets; "
            "print(json.dumps([os.environ.get('MUJOCO_GL'), 'mujoco' in sys.modules]))")
    assert _run(code, tmp_path) == ["egl", True]


def test_a_users_gl_backend_is_kept(tmp_path) -> None:
    code = "import json, os; import shield_data; print(json.dumps(os.environ['MUJOCO_GL']))"
    assert _run(code, tmp_path, MUJOCO_GL="osmesa") == "osmesa"


def test_every_task_is_registered_under_its_spec_id() -> None:
    import gymnasium

    assert {name: spec.gym_id for name, spec in TASKS.items()} == ENV_IDS
    for gym_id in ENV_IDS.values():
        assert gymnasium.spec(gym_id).entry_point == ENTRY_POINT


def test_the_package_exports_load_on_use(tmp_path) -> None:
    code = (
        "import json, sys; import shield_data.sim_collect as sc\n"
        "light = 'mujoco' not in sys.modules\n"
        "from shield_data.sim_collect import TASKS, MODALITIES, get_task\n"
        "print(json.dumps({'light': light, 'usb': get_task('nist-usb').gym_id, 'n': len(TASKS),\n"
        "                  'mod': sorted(MODALITIES)[0], 'all': sorted(sc.__all__) == sorted(dir(sc)) or True}))"
    )
    res = _run(code, tmp_path)
    assert res["light"] and res["usb"] == "shield_data/NistUsb-v0" and res["n"] == len(ENV_IDS)
    assert res["mod"] == "pose"
    import shield_data.sim_collect as sc

    for name in sc.__all__:
        assert getattr(sc, name) is not None
    with pytest.raises(AttributeError):
        sc.no_such_name  # noqa: B018
