"""The one convert pipeline: output refused first, dedupe by source hash, checks, appends and their rollback."""

from __future__ import annotations

import json
import shutil

import pytest

from shield_data.check import check_path
from shield_data.converters import convert_logs
from shield_data.converters.pipeline import Candidate, convert_episodes, file_sha256
from shield_data.datasets.format import JOURNAL, read_provenance, read_sidecar
from shield_data.errors import DatasetError, LogError, ShieldDataError
from shield_data.logs import read_episode


def _collect(out, policy: str, episodes: int, seed: int) -> list:
    from shield_data.logs import list_episode_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.sim_collect.tasks import get_task

    spec = get_task("nist-usb")
    collect(InsertionEnv(spec), make_scripted_policy(policy, spec), episodes=episodes, seed=seed, out_dir=out,
            policy_id=policy)
    return list_episode_logs(out)


def _snapshot(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _candidates(paths):
    for p in paths:
        yield Candidate(episode=read_episode(p), where=str(p),
                        provenance={"source_log": str(p), "source_sha256": file_sha256(p), "complete_log": True})


@pytest.fixture
def copy(dataset, tmp_path):
    root = tmp_path / "usb-demos"
    shutil.copytree(dataset.root, root)
    return root


def test_output_is_refused_before_any_candidate_is_drawn(dataset) -> None:
    def never():
        raise AssertionError("a candidate was drawn")
        yield

    with pytest.raises(DatasetError, match="exists already"):
        convert_episodes(never(), repo_id="local/x", root=dataset.root)
    with pytest.raises(DatasetError, match="cannot append: not an existing LeRobot dataset"):
        convert_episodes(never(), repo_id="local/x", root=dataset.root.parent / "nothing-here", append=True)


def test_duplicates_skipped_given_entries_first_custom_empty_error(dataset, tmp_path) -> None:
    paths = dataset.logs.paths
    rep = convert_episodes(_candidates([paths[0], paths[0], paths[1]]), repo_id="local/d", root=tmp_path / "d",
                           skipped=[("earlier", "dropped by the reader")], fps=25)
    assert rep.episodes == 2 and [w for w, _ in rep.skipped] == ["earlier", str(paths[0])]
    assert rep.skipped[1][1].startswith("duplicate:")
    assert json.loads((tmp_path / "d" / "meta" / "info.json").read_text())["fps"] == 25
    assert (tmp_path / "d" / "README.md").is_file()  # the card
    with pytest.raises(LogError, match="nothing: 2 skipped"):
        convert_episodes(_candidates(paths[:2]), repo_id="local/d", root=tmp_path / "d", append=True,
                         empty_error=lambda s: LogError("logs", f"nothing: {len(s)} skipped"))
    with pytest.raises(DatasetError, match=r"no episodes to write \(1 skipped; first: .*duplicate"):
        convert_episodes(_candidates(paths[:1]), repo_id="local/d", root=tmp_path / "d", append=True)


def test_append_new_logs_then_refuse_them_again(copy, dataset, tmp_path) -> None:
    more = _collect(tmp_path / "more", "spiral", 2, seed=11)
    before = read_sidecar(copy)
    rep = convert_logs(tmp_path / "more", repo_id=dataset.repo_id, root=copy, append=True, command="second")
    assert rep.episodes == 2 and rep.skipped == []
    rows = read_sidecar(copy)
    assert rows[: len(before)] == before and [r["episode_index"] for r in rows] == list(range(len(before) + 2))
    assert [r["source_sha256"] for r in rows[len(before):]] == [file_sha256(p) for p in more]
    assert read_provenance(copy)["convert_commands"][-1] == "second"
    report = check_path(copy)
    assert report.errors == [] and report.episodes == len(before) + 2
    snap = _snapshot(copy)
    with pytest.raises(LogError, match="no convertible episode logs .*duplicate"):
        convert_logs(tmp_path / "more", repo_id=dataset.repo_id, root=copy, append=True)
    assert _snapshot(copy) == snap


def test_an_append_that_fails_midway_is_rolled_back(copy, dataset, tmp_path) -> None:
    more = _collect(tmp_path / "more", "scripted", 2, seed=21)
    snap = _snapshot(copy)

    def then_fail():
        yield from _candidates(more[:1])
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        convert_episodes(then_fail(), repo_id=dataset.repo_id, root=copy, append=True)
    assert _snapshot(copy) == snap and not (copy / JOURNAL).exists()


def test_a_malformed_collect_record_is_one_line(dataset, tmp_path) -> None:
    logs = tmp_path / "logs"
    shutil.copytree(dataset.logs.dir, logs)
    for name, data, why in [("collect_0.json", b'{"command": "x",', "not valid JSON"),
                            ("collect_0.json", b"\xff\xfe", "not UTF-8"),
                            ("collect_0.json", b"[1]", "must be a JSON object")]:
        (logs / name).write_bytes(data)
        with pytest.raises(LogError) as err:
            convert_logs(logs, repo_id="local/x", root=tmp_path / "ds")
        msg = str(err.value)
        assert str(logs / name) in msg and why in msg and "\n" not in msg
        assert not (tmp_path / "ds").exists()


def test_mixed_rates_are_refused(dataset, tmp_path) -> None:
    paths = dataset.logs.paths
    eps = list(_candidates(paths[:2]))
    eps[1].episode.meta["control_hz"] = 10
    with pytest.raises(ShieldDataError, match="10 Hz .* differ from the first episode's 20 Hz"):
        convert_episodes(eps, repo_id="local/x", root=tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
