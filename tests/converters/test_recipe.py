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
