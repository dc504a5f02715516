"""requirements.lock: the installed environment is the locked one, and the lock covers shield-data's whole
dependency closure (its extras included), so a dependency added to pyproject.toml without ``make lock``
fails here instead of drifting on the next fresh clone."""

from __future__ import annotations

import importlib.metadata as md
import pathlib
import re

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = pathlib.Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
EXTRAS = ("dev", "ray")
"""The extras scripts/bootstrap.sh installs."""


def read_lock(path: pathlib.Path = LOCK) -> dict[str, str]:
    """Canonical name -> pinned version; every non-comment line must be ``name==version``."""
    pins = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9._-]+)==([^\s;]+)", line)
        assert m, f"{path}:{n}: not a name==version pin: {line!r}"
        pins[canonicalize_name(m[1])] = m[2]
    return pins


def closure(name: str, extras: tuple[str, ...] = ()) -> set[str]:
    """Canonical names of ``name``'s installed dependency closure under this interpreter's markers."""
    seen: set[str] = set()
    todo = [(name, tuple(extras))]
    while todo:
        pkg, ex = todo.pop()
        for raw in md.requires(pkg) or []:
            req = Requirement(raw)
            env = default_environment()
            if req.marker and not any(req.marker.evaluate({**env, "extra": e}) for e in ("", *ex)):
                continue
            dep = canonicalize_name(req.name)
            if dep not in seen:
                seen.add(dep)
                todo.append((req.name, tuple(req.extras)))
    return seen


def test_the_lock_pins_every_package_once_with_an_exact_version() -> None:
    pins = read_lock()
    names = [ln.split("==")[0] for ln in LOCK.read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(names) == len(pins) > 50
    assert "shield-data" not in pins  # the project itself is installed editable, never pinned


def test_the_installed_environment_is_the_locked_one() -> None:
    pins = read_lock()
    deps = closure("shield-data", EXTRAS)
    assert {"torch", "numpy", "lerobot", "pyarrow", "mujoco", "mcap", "rosbags", "rerun-sdk"} <= deps
    missing = sorted(deps - pins.keys())
    assert not missing, f"in shield-data's dependency closure but not in requirements.lock (run make lock): {missing}"
    drifted = {d: (pins[d], md.version(d)) for d in deps if md.version(d).split("+")[0] != pins[d]}
    assert not drifted, f"installed versions differ from requirements.lock (lock, installed): {drifted}"


def test_setup_installs_from_the_lock() -> None:
    boot = (ROOT / "scripts" / "bootstrap.sh").read_text()
    assert re.search(r"pip install [^\n]*-c requirements\.lock", boot)
    assert "requirements.lock" in boot.split("want=")[1].splitlines()[0]  # a changed lock reinstalls
    assert re.search(r"^lock:\n\tbash scripts/lock\.sh$", (ROOT / "Makefile").read_text(), re.M)
