"""Publishing to the Hub through huggingface_hub, against a local stand-in of the Hub API; refusals and failures."""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import time

import pytest
from hub_standin import HubStandIn, hub_standin_fixture  # noqa: F401  (the hub_standin fixture)

from shield_data import schema
from shield_data.converters.publish import PublishError, publish
from shield_data.errors import ConfigError


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """Two scripted episodes collected in sim and converted to a LeRobot dataset (read-only)."""
    from shield_data.converters import convert_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.sim_collect.tasks import get_task

    base = tmp_path_factory.mktemp("publish")
    spec = get_task("nist-usb")
    collect(InsertionEnv(spec), make_scripted_policy("scripted", spec), episodes=2, seed=0, out_dir=base / "logs",
            policy_id="scripted")
    convert_logs(base / "logs", repo_id="local/usb-demos", root=base / "usb-demos")
    return base / "usb-demos"


@pytest.fixture
def ds(source: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    """A private copy of ``source`` (publishing writes its README.md)."""
    return pathlib.Path(shutil.copytree(source, tmp_path / "usb-demos"))


@pytest.fixture(autouse=True)
def no_ambient_hub(monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path) -> None:
    """No token, endpoint or offline flag leaks in from the environment or ~/.cache/huggingface."""
    from huggingface_hub import constants

    for var in ("HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "HF_OIDC_RESOURCE", "HF_ENDPOINT", "HF_HUB_OFFLINE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(constants, "HF_TOKEN_PATH", str(tmp_path / "no-token"))


def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def test_publish_uploads_dataset_card_and_tag(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    from huggingface_hub.utils import _http
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    factory = _http._GLOBAL_CLIENT_FACTORY
    repo_id = f"{hub_standin.user}/usb-demos"
    rep = publish(ds, repo_id, token=hub_standin.token, endpoint=hub_standin.url)

    repo = hub_standin.repo(repo_id)
    files = repo.files["main"]
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", schema.SHIELD_EPISODES_FILE, "README.md"):
        assert files[rel] == (ds / rel).read_bytes(), rel
    assert sorted(files) == rep.files
    assert not [p for p in files if p.startswith(("images/", ".")) or "/." in p]
    card = files["README.md"].decode()  # refreshed for the Hub repo id, not convert's local/usb-demos
    assert card.startswith("---\n") and f"# {repo_id}" in card and "| episodes | 2 |" in card
    assert not re.search(r"\{[a-z_]+(:[^}]*)?\}", card)  # every template field was filled
    assert len(json.loads(files["meta/info.json"])["features"]) >= 7

    assert repo.tags == {CODEBASE_VERSION: repo.heads["main"]} and rep.tag == CODEBASE_VERSION
    assert rep.commit_oid == repo.heads["main"] and rep.commit_url.endswith(rep.commit_oid)
    assert (rep.repo_id, rep.revision, rep.user, rep.private) == (repo_id, "main", hub_standin.user, False)
    assert rep.url == f"{hub_standin.url}/datasets/{repo_id}" and rep.episodes == 2 and rep.frames > 0
    assert rep.size_bytes == sum((ds / f).stat().st_size for f in rep.files)
    assert "2 episodes" in rep.summary()
    assert len(repo.commits) == 1 and "2 episodes" in repo.commits[0].summary
    assert _http._GLOBAL_CLIENT_FACTORY is factory  # the bounded-timeout client factory was taken back

    # Publishing again: nothing changed, so no new commit; the tag is moved (deleted and re-created) like lerobot.
    again = publish(ds, repo_id, token=hub_standin.token, endpoint=hub_standin.url)
    assert len(repo.commits) == 1 and again.commit_oid == rep.commit_oid
    assert repo.tags == {CODEBASE_VERSION: repo.heads["main"]}
    assert ("DELETE", f"/api/datasets/{repo_id}/tag/{CODEBASE_VERSION}") in hub_standin.requests


def test_private_branch_and_environment(ds: pathlib.Path, hub_standin: HubStandIn,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_TOKEN", hub_standin.token)
    monkeypatch.setenv("HF_ENDPOINT", hub_standin.url)
    repo_id = f"{hub_standin.user}/usb-private"
    rep = publish(ds, repo_id, private=True, revision="shield")
    repo = hub_standin.repo(repo_id)
    assert repo.private and rep.private is True and rep.endpoint == hub_standin.url
    assert "meta/info.json" in repo.files["shield"] and repo.files["main"] == {}
    assert repo.tags[rep.tag] == repo.heads["shield"] == rep.commit_oid and rep.revision == "shield"


def test_refuses_private_into_existing_public_repo(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    repo_id = f"{hub_standin.user}/usb-public"
    publish(ds, repo_id, token=hub_standin.token, endpoint=hub_standin.url)
    with pytest.raises(PublishError) as exc:
        publish(ds, repo_id, private=True, token=hub_standin.token, endpoint=hub_standin.url)
    assert "already exists and is public" in one_line(exc)
    assert len(hub_standin.repo(repo_id).commits) == 1


def test_no_token(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    with pytest.raises(PublishError) as exc:
        publish(ds, "someone/usb-demos", endpoint=hub_standin.url)
    assert one_line(exc) == "no Hugging Face token: run `hf auth login` or pass --token / set HF_TOKEN"
    assert hub_standin.requests == []


def test_unreachable_endpoint_fails_fast(ds: pathlib.Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(PublishError) as exc:
        publish(ds, "someone/usb-demos", token="hf_anything", endpoint="http://127.0.0.1:9")
    assert time.monotonic() - t0 < 10
    msg = one_line(exc)
    assert msg.startswith("cannot reach the Hugging Face Hub at http://127.0.0.1:9: ")
    assert msg.endswith("check the network or set --endpoint")


def test_silent_endpoint_times_out(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    hub_standin.hang.set()
    t0 = time.monotonic()
    with pytest.raises(PublishError) as exc:
        publish(ds, "someone/usb-demos", token=hub_standin.token, endpoint=hub_standin.url, read_timeout_s=0.5)
    assert time.monotonic() - t0 < 10
    assert "no answer in time while trying to check the token (ReadTimeout)" in one_line(exc)


def test_rejected_token(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    with pytest.raises(PublishError) as exc:
        publish(ds, f"{hub_standin.user}/usb-demos", token="hf_wrong", endpoint=hub_standin.url)
    msg = one_line(exc)
    assert "rejected the token (HTTP 401" in msg and msg.endswith("or pass --token / set HF_TOKEN")
    assert hub_standin.repos == {}


def test_namespace_without_write_access(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    with pytest.raises(PublishError) as exc:
        publish(ds, "someone-else/usb-demos", token=hub_standin.token, endpoint=hub_standin.url)
    msg = one_line(exc)
    assert "may not write to datasets/someone-else/usb-demos" in msg and "HTTP 403" in msg
    assert "create the repo" in msg and hub_standin.repos == {}


def test_hub_server_error(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    hub_standin.force_status = 500
    t0 = time.monotonic()
    with pytest.raises(PublishError) as exc:
        publish(ds, f"{hub_standin.user}/usb-demos", token=hub_standin.token, endpoint=hub_standin.url)
    assert time.monotonic() - t0 < 10
    assert "failed to check the token for datasets/" in one_line(exc) and "HTTP 500" in str(exc.value)


def test_checker_errors_refuse_before_any_request(ds: pathlib.Path, hub_standin: HubStandIn) -> None:
    side = ds / schema.SHIELD_EPISODES_FILE
    rows = [json.loads(line) for line in side.read_text().splitlines() if line.strip()]
    rows[0]["success"] = not rows[0]["success"]  # the sidecar now disagrees with the episode's last reward
    side.write_text("".join(json.dumps(r) + "\n" for r in rows))
    card = (ds / "README.md").read_text()  # written by convert_logs for local/usb-demos
    with pytest.raises(PublishError) as exc:
        publish(ds, f"{hub_standin.user}/usb-demos", token=hub_standin.token, endpoint=hub_standin.url)
    msg = one_line(exc)
    assert "not publishing, the checker found 1 error(s)" in msg and "#episode0: success: " in msg
    assert hub_standin.requests == [] and (ds / "README.md").read_text() == card


def test_local_refusals(ds: pathlib.Path, tmp_path: pathlib.Path) -> None:
    with pytest.raises(ConfigError, match="repo_id"):
        publish(ds, "no-namespace", token="hf_x")
    with pytest.raises(PublishError, match="no meta/info.json"):
        publish(tmp_path, "someone/x", token="hf_x")
    (ds / ".shield-append-journal").mkdir()
    with pytest.raises(PublishError, match="append to this dataset was interrupted"):
        publish(ds, "someone/x", token="hf_x")
