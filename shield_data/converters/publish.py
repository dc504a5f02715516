"""Publish a checked LeRobot dataset to the Hugging Face Hub, the way ``LeRobotDataset.push_to_hub`` does.

``publish`` refuses a dataset the checker finds errors in, writes a fresh dataset card (``README.md``), then
creates the dataset repo, uploads the folder in one ``upload_folder`` call and tags the commit with lerobot's
codebase version (loaders fetch that tag). Every failure of the network, the token or the Hub comes back as
one ``PublishError`` with a one-line message; HTTP connects and reads are bounded so a dead network fails
in seconds rather than hanging.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
from collections.abc import Iterator

from shield_data.datasets.format import JOURNAL as _JOURNAL
from shield_data.datasets.format import read_info
from shield_data.errors import ConfigError, ShieldDataError

IGNORE_PATTERNS = ("images/", ".*", "*/.*")
"""Never uploaded: lerobot's temporary ``images/`` and hidden files (temp files, journals) at any depth."""

CONNECT_TIMEOUT_S = 10.0
READ_TIMEOUT_S = 60.0
_TOKEN_HINT = "run `hf auth login` or pass --token / set HF_TOKEN"


class PublishError(ShieldDataError):
    """The dataset was not (fully) published: refused by the checker, or the network, token or Hub failed."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(message.split()))  # one line, whatever the cause's text holds


@dataclasses.dataclass
class PublishReport:
    """What ``publish`` pushed and where it landed."""

    repo_id: str
    endpoint: str
    url: str
    revision: str
    tag: str
    commit_oid: str
    commit_url: str
    private: bool | None
    user: str
    files: list[str]
    size_bytes: int
    episodes: int
    frames: int
    warnings: int

    def summary(self) -> str:
        vis = {True: "private", False: "public", None: "visibility unknown"}[self.private]
        return (f"published {self.episodes} episodes, {self.frames} frames ({len(self.files)} files, "
                f"{self.size_bytes / 1e6:.2f} MB) to {self.url} ({vis}) as {self.user}, branch {self.revision}, "
                f"tag {self.tag}; commit {self.commit_oid[:12]}")


def publish(root: pathlib.Path, repo_id: str, *, private: bool = False, token: str | None = None,
            endpoint: str | None = None, revision: str | None = None,
            connect_timeout_s: float = CONNECT_TIMEOUT_S, read_timeout_s: float = READ_TIMEOUT_S) -> PublishReport:
    """Check ``root``, write its card and push it to the Hub as the dataset repo ``repo_id``.

    Args:
        root: a LeRobot dataset directory written by shield-data.
        repo_id: ``namespace/name`` of the dataset repo; created if absent.
        private: create the repo private. An existing public repo is refused rather than published into.
        token: Hugging Face token; default: ``HF_TOKEN`` or the token saved by ``hf auth login``.
        endpoint: Hub URL; default: ``HF_ENDPOINT`` or https://huggingface.co.
        revision: branch to push to (created from ``main`` if absent); default ``main``.
        connect_timeout_s: bound on connecting to the Hub.
        read_timeout_s: bound on waiting for each answer of the Hub.

    Returns:
        A ``PublishReport``.

    Raises:
        ConfigError: ``repo_id`` is not a valid ``namespace/name``.
        PublishError: the checker found errors, no token is found, or the network, token or Hub failed.
    """
    from huggingface_hub import HfApi, constants, get_token
    from huggingface_hub.utils import HFValidationError, filter_repo_objects, validate_repo_id

    root = pathlib.Path(root)
    if repo_id.count("/") != 1:
        raise ConfigError("repo_id", repo_id, "must look like 'namespace/name' (e.g. alice/usb-demos)")
    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise ConfigError("repo_id", repo_id, str(exc).splitlines()[0]) from None

    # 1. Local refusals, before any request.
    tag, frames, episodes, warnings = _check(root)
    token = token or get_token()
    if not token:
        raise PublishError(f"no Hugging Face token: {_TOKEN_HINT}")
    endpoint = (endpoint or os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")

    from shield_data.converters.card import write_card

    write_card(root, repo_id)
    files = list(filter_repo_objects(sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()),
                                     ignore_patterns=list(IGNORE_PATTERNS)))
    size = sum((root / f).stat().st_size for f in files)

    # 2. The Hub, in lerobot's order: repo, (branch), folder, tag.
    api = HfApi(endpoint=endpoint, token=token)
    where = f"datasets/{repo_id}"
    with _bounded_http(connect_timeout_s, read_timeout_s), _hub_errors(endpoint, where) as step:
        step("check the token")
        user = api.whoami(token)["name"]
        step("create the repo")
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        step("read the repo")
        is_private = api.repo_info(repo_id, repo_type="dataset").private
        if private and is_private is False:
            raise PublishError(f"{endpoint}/{where} already exists and is public, so private=True cannot keep the "
                               "data private: make the repo private on the Hub first, or publish without --private")
        if revision:
            step(f"create branch {revision!r}")
            api.create_branch(repo_id, branch=revision, repo_type="dataset", exist_ok=True)
        step("upload the dataset")
        commit = api.upload_folder(repo_id=repo_id, folder_path=root, repo_type="dataset", revision=revision,
                                   ignore_patterns=list(IGNORE_PATTERNS),
                                   commit_message=f"Upload shield-data dataset ({episodes} episodes, {frames} frames)")
        step(f"tag the upload {tag}")
        from huggingface_hub.errors import RevisionNotFoundError

        with contextlib.suppress(RevisionNotFoundError):
            api.delete_tag(repo_id, tag=tag, repo_type="dataset")
        api.create_tag(repo_id, tag=tag, revision=revision, repo_type="dataset")

    return PublishReport(repo_id=repo_id, endpoint=endpoint, url=f"{endpoint}/{where}", revision=revision or "main",
                         tag=tag, commit_oid=commit.oid, commit_url=commit.commit_url, private=is_private, user=user,
                         files=files, size_bytes=size, episodes=episodes, frames=frames, warnings=warnings)


def _check(root: pathlib.Path) -> tuple[str, int, int, int]:
    """Refuse what must not be published; (tag, frames, episodes, warnings) of a dataset that may be."""
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    from shield_data.check import check_path

    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise PublishError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    if (root / _JOURNAL).exists():
        raise PublishError(f"{root}: an append to this dataset was interrupted ({_JOURNAL} exists); rerun "
                           "`shield-data convert --append` to finish or roll it back before publishing")
    try:
        info = read_info(root)
    except ShieldDataError as exc:
        raise PublishError(f"not publishing: {exc}") from exc
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise PublishError(f"{root}: dataset format {info.get('codebase_version')!r} differs from lerobot's "
                           f"{CODEBASE_VERSION!r}, the tag loaders fetch; convert the dataset again")
    try:
        report = check_path(root)
    except ShieldDataError as exc:
        raise PublishError(f"{root}: not publishing, the checker cannot read the dataset: {exc}") from exc
    if report.errors:
        first = report.errors[0]
        raise PublishError(f"{root}: not publishing, the checker found {len(report.errors)} error(s); first: "
                           f"{first.where}: {first.check}: {first.message} (run `shield-data check {root}`)")
    warnings = sum(f.level == "warning" for f in report.findings)
    return CODEBASE_VERSION, int(info.get("total_frames", report.steps)), report.episodes, warnings


@contextlib.contextmanager
def _bounded_http(connect_s: float, read_s: float) -> Iterator[None]:
    """Give huggingface_hub's shared httpx client finite timeouts (its default is none) for the duration."""
    import httpx
    from huggingface_hub import set_client_factory
    from huggingface_hub.utils import _http

    previous = getattr(_http, "_GLOBAL_CLIENT_FACTORY", _http.default_client_factory)

    def factory() -> httpx.Client:
        client = previous()
        client.timeout = httpx.Timeout(read_s, connect=connect_s, pool=connect_s)
        return client

    set_client_factory(factory)
    try:
        yield
    finally:
        set_client_factory(previous)


@contextlib.contextmanager
def _hub_errors(endpoint: str, where: str) -> Iterator:
    """Turn network, token and Hub failures inside the block into a one-line ``PublishError``.

    Yields ``step(name)``, which names what the block is doing for the message.
    """
    import httpx
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled

    doing = ["contact the Hub"]
    unreachable = f"cannot reach the Hugging Face Hub at {endpoint}"
    try:
        yield lambda name: doing.__setitem__(0, name)
    except OfflineModeIsEnabled:
        raise PublishError(f"{unreachable}: offline mode is on (HF_HUB_OFFLINE); unset it to publish") from None
    except httpx.TimeoutException as exc:
        raise PublishError(f"{unreachable}: no answer in time while trying to {doing[0]} ({type(exc).__name__}); "
                           "check the network or set --endpoint") from None
    except (httpx.TransportError, ConnectionError) as exc:
        raise PublishError(f"{unreachable}: {_reason(exc)}; check the network or set --endpoint") from None
    except HfHubHTTPError as exc:
        code = exc.response.status_code if exc.response is not None else None
        detail = _server_message(exc)
        if code == 401:
            raise PublishError(f"the Hugging Face Hub at {endpoint} rejected the token (HTTP 401{detail}) while "
                               f"trying to {doing[0]}: {_TOKEN_HINT}") from None
        if code == 403:
            raise PublishError(f"the token may not write to {where} on {endpoint} (HTTP 403{detail}) while trying "
                               f"to {doing[0]}: use a token with write access to that namespace; {_TOKEN_HINT}") \
                from None
        if code == 404 and doing[0] == "check the token":  # the first request: no Hub API answers there
            raise PublishError(f"{endpoint} does not answer like a Hugging Face Hub (HTTP 404 for /api/whoami-v2"
                               f"{detail}); check --endpoint / HF_ENDPOINT") from None
        raise PublishError(f"the Hugging Face Hub at {endpoint} failed to {doing[0]} for {where}: HTTP {code}"
                           f"{detail}") from None
    except ValueError as exc:
        if str(exc).startswith("Invalid metadata in README.md"):  # the Hub's YAML check of the card
            raise PublishError(f"the Hub rejected the dataset card README.md of {where}: {exc}") from None
        raise


def _reason(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:200]


def _server_message(exc) -> str:
    msg = (getattr(exc, "server_message", None) or "").strip()
    return f": {msg.splitlines()[0][:200]}" if msg else ""
