"""The project as a user installs it: a wheel built from the source tree, installed (not editable) into a
fresh target directory, runs ``shield-data card DATASET_DIR`` from outside the repository with the card
templates read from the installed package data."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "shield_data")
"""What the wheel is built from (a copy, so the build leaves nothing in the checkout)."""


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False, **kw)
    assert out.returncode == 0, f"{cmd}: {out.stderr[-3000:]}"
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A non-editable install of a freshly built wheel: its target directory (the package's parent)."""
    base = tmp_path_factory.mktemp("packaging")
    src = base / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    _run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(base / "wheel"), str(src)], cwd=base)
    (wheel,) = (base / "wheel").glob("shield_data-*.whl")
    site = base / "site"
    _run([*pip, "install", "--no-deps", "--no-compile", "-q", "--target", str(site), str(wheel)], cwd=base)
    return site


def _env(site: pathlib.Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)
    env.setdefault("MUJOCO_GL", "egl")
    return env


def test_the_wheel_carries_the_card_templates_and_the_scene(installed: pathlib.Path) -> None:
    pkg = installed / "shield_data"
    for rel in ("cards/dataset_card.md", "cards/model_card.md", "sim_collect/insertion.xml", "py.typed"):
        assert (pkg / rel).is_file(), rel
    # one copy of each template: the repository's cards/ is the package's cards/ (a symlink)
    for name in ("dataset_card.md", "model_card.md"):
        assert (REPO / "cards" / name).resolve() == (REPO / "shield_data" / "cards" / name).resolve()
        assert (pkg / "cards" / name).read_bytes() == (REPO / "shield_data" / "cards" / name).read_bytes()


def test_card_runs_from_the_installed_package(installed: pathlib.Path, dataset, tmp_path) -> None:
    from shield_data.converters.card import render_card

    root = tmp_path / "ds" / dataset.root.name
    shutil.copytree(dataset.root, root)
    (root / "README.md").unlink(missing_ok=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = _env(installed)
    probe = ("import shield_data, importlib.resources as r; print(shield_data.__file__); "
             "print(r.files('shield_data').joinpath('cards/model_card.md').read_text()[:40])")
    where = _run([sys.executable, "-c", probe], cwd=outside, env=env).stdout.splitlines()
    assert pathlib.Path(where[0]).resolve().is_relative_to(installed.resolve()), where[0]
    assert where[1].strip()
    script = installed / "bin" / "shield-data"
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "shield_data.cli"]
    out = _run([*cmd, "card", str(root)], cwd=outside, env=env)
    assert "card:" in out.stdout
    text = (root / "README.md").read_text()
    assert text == render_card(root)  # the same template, read from the installed package data
    assert text.startswith("---\nlicense: apache-2.0")
    assert f"# local/{root.name}" in text
    assert f"| episodes | {len(dataset.logs.paths)} |" in text
    assert "{" not in text and "}" not in text  # every field filled
