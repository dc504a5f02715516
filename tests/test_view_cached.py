"""``shield-data view user/name`` reads a dataset from the LeRobot cache (HF_LEROBOT_HOME)."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys


def test_view_a_cached_dataset_by_repo_id(tmp_path, dataset):
    home = tmp_path / "hf_lerobot"
    shutil.copytree(dataset.root, home / "me" / "cached")
    env = {**os.environ, "HF_LEROBOT_HOME": str(home), "HF_HUB_OFFLINE": "1"}
    sd = pathlib.Path(sys.executable).with_name("shield-data")
    out = tmp_path / "cached.rrd"
    p = subprocess.run([str(sd), "view", "me/cached", "--episode", "0", "--save", str(out)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    assert out.stat().st_size > 0
