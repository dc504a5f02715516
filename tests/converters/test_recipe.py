"""Recipes rebuild a dataset exactly; bad recipes get errors naming the file and field."""

from __future__ import annotations

import numpy as np
import pytest

from shield_data.converters.recipe import build, load_recipe
from shield_data.datasets import load_replay
from shield_data.errors import ConfigError, DatasetError

RECIPE = """
[dataset]
repo_id = "local/r"
root = "{root}"

[[collect]]
task = "nist-usb"
policy = "scripted"
episodes = 2
seed = 4

[[collect]]
task = "nist-usb"
policy = "spiral"
episodes = 1
seed = 5
epsilon = [0.001, 0.001, 0.0005, 0.0]
"""


def test_rebuild_is_exact(tmp_path):
    roots = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.toml"
        path.write_text(RECIPE.format(root=tmp_path / name / "ds"))
        rep = build(load_recipe(path))
        assert rep.episodes == 3
        roots.append(tmp_path / name / "ds")
    ra, rb = (load_replay("local/r", r) for r in roots)
    for f in ("obs", "action", "reward", "terminated", "truncated", "source", "episode_index"):
        np.testing.assert_array_equal(getattr(ra, f).numpy(), getattr(rb, f).numpy(), err_msg=f)
    assert (roots[0] / "meta" / "shield_recipe.toml").read_text() == (tmp_path / "a.toml").read_text()
    with pytest.raises(DatasetError, match="exists already"):
        build(load_recipe(tmp_path / "a.toml"))


@pytest.mark.parametrize("text, field", [
    ("[dataset]\nroot='x'\n[[collect]]\ntask='nist-usb'\npolicy='scripted'\nepisodes=1\nseed=0\n", "repo_id"),
    ("[dataset]\nrepo_id='a/b'\nroot='x'\n", "collect"),
    ("[dataset]\nrepo_id='a/b'\nroot='x'\n[[collect]]\ntask='nist-usb'\npolicy='scripted'\nepisodes=1\nseed=0\n"
     "condition='upside-down'\n", "condition"),
    ("[dataset]\nrepo_id='a/b'\nroot='x'\n[[collect]]\ntask='nist-usb'\npolicy='scripted'\nepisodes=1\nseed=0\n"
     "bogus=1\n", "bogus"),
    ("not toml [", "not valid TOML"),
])
def test_bad_recipes(tmp_path, text, field):
    path = tmp_path / "r.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=field):
        load_recipe(path)


def test_existing_logs_are_refused_and_kept(tmp_path):
    """The logs directory beside the dataset may hold someone's data: build refuses it, deletes nothing."""
    path = tmp_path / "r.toml"
    path.write_text(RECIPE.format(root=tmp_path / "ds"))
    logs = tmp_path / "ds.logs"
    logs.mkdir()
    (logs / "episode_000000.mcap").write_bytes(b"precious")
    with pytest.raises(DatasetError, match="ds.logs: exists already"):
        build(load_recipe(path))
    assert (logs / "episode_000000.mcap").read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.logs", "r.toml"]


def test_logs_not_kept_and_failed_builds_leave_nothing(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(RECIPE.format(root=tmp_path / "ds").replace("[dataset]\n", "[dataset]\nkeep_logs = false\n")
                    .replace("episodes = 2", "episodes = 1"))
    rep = build(load_recipe(path))
    assert rep.episodes == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["ds", "r.toml"]
    bad = tmp_path / "bad.toml"
    bad.write_text(RECIPE.format(root=tmp_path / "bad").replace("episodes = 2", "episodes = 1"))
    recipe = load_recipe(bad)
    recipe.collect[1].episodes = 0  # the second run fails after the first has written its logs
    with pytest.raises(ConfigError, match="episodes"):
        build(recipe)
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad.logs").exists()


def test_recipe_policies_resolve_through_the_given_resolver(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(RECIPE.format(root=tmp_path / "ds").replace('policy = "spiral"', 'policy = "runs/best"'))
    recipe = load_recipe(path)
    with pytest.raises(ConfigError, match="collect.policy='runs/best'"):  # the default: shipped policies only
        build(recipe)
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ds.logs").exists()  # refused before any run
    from shield_data.errors import PolicyError
    from shield_data.training.acting.policy import resolve_policy

    with pytest.raises(PolicyError, match="runs/best"):  # the CLI's resolver: run directories too
        build(recipe, resolve_policy=resolve_policy)
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ds.logs").exists()
