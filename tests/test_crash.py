"""kill -9 during collect and during convert, then a rerun, gives the same dataset as an uninterrupted run."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from shield_data.datasets import load_replay

SD = str(pathlib.Path(sys.executable).with_name("shield-data"))
EPISODES = "24"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([SD, *args], capture_output=True, text=True, timeout=600)


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"process ended before it could be killed: rc={proc.returncode}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("condition for the kill never came")
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def _same_dataset(a: pathlib.Path, b: pathlib.Path) -> None:
    ra, rb = load_replay(f"local/{a.name}", a), load_replay(f"local/{b.name}", b)
    assert len(ra) == len(rb)
    for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "source", "episode_index"):
        np.testing.assert_array_equal(getattr(ra, f).numpy(), getattr(rb, f).numpy(), err_msg=f)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
    d = tmp_path_factory.mktemp("ref")
    assert _run("collect", "--task", "nist-usb", "--policy", "scripted", "--episodes", EPISODES, "--seed", "3",
                "--out", str(d / "logs")).returncode == 0
    assert _run("convert", str(d / "logs"), "--repo-id", "local/ds", "--root", str(d / "ds")).returncode == 0
    return d / "logs", d / "ds"


def test_kill_during_collect_then_rerun(tmp_path, reference):
    logs = tmp_path / "logs"
    args = ["collect", "--task", "nist-usb", "--policy", "scripted", "--episodes", EPISODES, "--seed", "3",
            "--out", str(logs)]
    proc = subprocess.Popen([SD, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_when(proc, lambda: len(list(logs.glob("*.mcap"))) >= 6)
    n_before = len(list(logs.glob("*.mcap")))
    assert n_before < int(EPISODES)
    rerun = _run(*args)
    assert rerun.returncode == 0, rerun.stderr
    assert len(list(logs.glob("*.mcap"))) == int(EPISODES)
    conv = _run("convert", str(logs), "--repo-id", "local/ds", "--root", str(tmp_path / "ds"))
    assert conv.returncode == 0, conv.stderr
    _same_dataset(tmp_path / "ds", reference[1])


def test_kill_during_convert_then_rerun(tmp_path, reference):
    root = tmp_path / "ds"
    args = ["convert", str(reference[0]), "--repo-id", "local/ds", "--root", str(root)]
    proc = subprocess.Popen([SD, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # kill once lerobot has written the first episode into the temporary dataset directory
    _kill_when(proc, lambda: any(tmp_path.glob(".ds.partial-*/data/*/*.parquet"))
               or any(tmp_path.glob(".ds.partial-*/meta/episodes")))
    assert not root.exists(), "a killed conversion must not leave a dataset under the final name"
    rerun = _run(*args)
    assert rerun.returncode == 0, rerun.stderr
    assert not list(tmp_path.glob(".ds.partial-*"))
    _same_dataset(root, reference[1])
