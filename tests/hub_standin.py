"""A local stand-in for the Hugging Face Hub HTTP API, enough for ``HfApi`` to create, upload to and tag a repo.

It answers what huggingface_hub 1.x sends for ``whoami``, ``create_repo``, ``repo_info``, ``upload_folder``
(``validate-yaml``, ``preupload``, the ndjson ``commit``), ``create_branch``, ``create_tag`` and ``delete_tag``.
Every file is declared ``uploadMode: "regular"``, so its content arrives inline (base64) in the commit and no
LFS or Xet transfer is ever attempted. Committed files are kept in memory per repo and branch for tests to read.

Use the ``hub_standin`` fixture (import ``hub_standin_fixture`` into a test module), pass ``endpoint=hub.url`` and ``token=hub.token``.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import http.server
import json
import re
import threading
import urllib.parse
from collections.abc import Iterator
from typing import ClassVar

import pytest

TOKEN = "hf_standin_write_token"
USER = "standin-user"


def git_blob_oid(data: bytes) -> str:
    """The git SHA-1 of a blob, which the Hub reports as the ``oid`` of a regular file."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclasses.dataclass
class Commit:
    oid: str
    branch: str
    summary: str
    description: str
    added: list[str]
    deleted: list[str]


@dataclasses.dataclass
class Repo:
    """One repo on the stand-in: files per branch, commits, the commit each branch and tag points at."""

    repo_type: str
    repo_id: str
    private: bool
    files: dict[str, dict[str, bytes]] = dataclasses.field(default_factory=lambda: {"main": {}})
    heads: dict[str, str] = dataclasses.field(default_factory=dict)
    tags: dict[str, str] = dataclasses.field(default_factory=dict)
    commits: list[Commit] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        self.heads.setdefault("main", hashlib.sha1(f"init {self.repo_id}".encode()).hexdigest())

    def resolve(self, rev: str) -> str | None:
        """A branch name, tag name or commit oid -> the branch whose files it names (None if unknown)."""
        if rev in self.files:
            return rev
        oid = self.tags.get(rev, rev)
        return next((b for b, head in self.heads.items() if head == oid), None)


class HubStandIn:
    """The stand-in's state and its server. ``requests`` records ``(method, path)`` of every request."""

    def __init__(self, *, token: str = TOKEN, user: str = USER) -> None:
        self.token, self.user = token, user
        self.repos: dict[str, Repo] = {}  # key: "datasets/user/name"
        self.requests: list[tuple[str, str]] = []
        self.force_status: int | None = None  # answer every request with this HTTP status (error injection)
        self.hang = threading.Event()  # while set, requests are accepted but never answered
        self._release = threading.Event()
        self._lock = threading.Lock()
        self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler_class(self))
        self._server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}"
        self._thread = threading.Thread(target=self._server.serve_forever, name="hub-standin", daemon=True)

    def start(self) -> HubStandIn:
        self._thread.start()
        return self

    def close(self) -> None:
        self._release.set()
        self._server.shutdown()
        self._server.server_close()

    def repo(self, repo_id: str, repo_type: str = "dataset") -> Repo:
        return self.repos[f"{repo_type}s/{repo_id}"]

    # -------------------------------------------------------------------------------------------- routing
    _ROUTES: ClassVar[list[tuple[str, str, str]]] = [
        ("GET", r"/api/whoami-v2", "whoami"),
        ("POST", r"/api/repos/create", "create_repo"),
        ("POST", r"/api/validate-yaml", "validate_yaml"),
        ("GET", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)(?:/revision/(?P<rev>[^/]+))?",
         "repo_info"),
        ("POST", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)/preupload/(?P<rev>[^/]+)",
         "preupload"),
        ("POST", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)/commit/(?P<rev>[^/]+)", "commit"),
        ("POST", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)/branch/(?P<rev>[^/]+)", "branch"),
        ("POST", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)/tag/(?P<rev>[^/]+)", "tag"),
        ("DELETE", r"/api/(?P<kind>models|datasets|spaces)/(?P<repo>[^/]+/[^/]+)/tag/(?P<rev>[^/]+)",
         "delete_tag"),
    ]

    def handle(self, method: str, path: str, headers, body: bytes) -> tuple[int, dict, dict | None]:
        """(status, extra headers, JSON body) for one request."""
        with self._lock:
            self.requests.append((method, path))
        if self.force_status is not None:
            return self.force_status, {}, {"error": f"stand-in forced HTTP {self.force_status}"}
        if headers.get("Authorization") != f"Bearer {self.token}":
            msg = "Invalid credentials in Authorization header"
            return 401, {"X-Error-Message": msg}, {"error": msg}
        for m, pattern, name in self._ROUTES:
            match = re.fullmatch(pattern, path)
            if m == method and match:
                args = {k: urllib.parse.unquote(v) for k, v in match.groupdict().items() if v is not None}
                with self._lock:
                    return getattr(self, f"_{name}")(body, **args)
        return 404, {}, {"error": f"stand-in has no route for {method} {path}"}

    @staticmethod
    def _not_found(what: str, code: str) -> tuple[int, dict, dict]:
        return 404, {"X-Error-Code": code, "X-Error-Message": what}, {"error": what}

    def _get(self, kind: str, repo: str) -> Repo | None:
        return self.repos.get(f"{kind}/{repo}")

    # ------------------------------------------------------------------------------------------ endpoints
    def _whoami(self, body: bytes) -> tuple[int, dict, dict]:
        return 200, {}, {"type": "user", "name": self.user, "fullname": "Stand In", "orgs": [],
                         "auth": {"type": "access_token", "accessToken": {"displayName": "standin", "role": "write"}}}

    def _create_repo(self, body: bytes) -> tuple[int, dict, dict]:
        req = json.loads(body)
        namespace = req.get("organization") or self.user
        if namespace != self.user:
            return 403, {}, {"error": f"You don't have the rights to create a {req.get('type')} under the namespace "
                                      f"\"{namespace}\""}
        repo_type = req.get("type") or "model"
        repo_id = f"{namespace}/{req['name']}"
        key = f"{repo_type}s/{repo_id}"
        url = f"{self.url}/{'' if repo_type == 'model' else repo_type + 's/'}{repo_id}"
        if key in self.repos:
            return 409, {}, {"error": f"You already created this {repo_type} repo", "url": url}
        self.repos[key] = Repo(repo_type, repo_id, private=req.get("visibility") == "private")
        return 200, {}, {"url": url, "name": repo_id}

    def _validate_yaml(self, body: bytes) -> tuple[int, dict, dict]:
        import yaml

        content = json.loads(body)["content"]
        if content.startswith("---"):
            front = content.split("---", 2)[1]
            try:
                yaml.safe_load(front)
            except yaml.YAMLError as exc:
                return 400, {}, {"errors": [{"message": str(exc)}], "warnings": []}
        return 200, {}, {"errors": [], "warnings": []}

    def _repo_info(self, body: bytes, kind: str, repo: str, rev: str = "main") -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        branch = r.resolve(rev)
        if branch is None:
            return self._not_found("Invalid rev id", "RevisionNotFound")
        return 200, {}, {"id": r.repo_id, "sha": r.heads[branch], "private": r.private,
                         "siblings": [{"rfilename": p} for p in sorted(r.files[branch])]}

    def _preupload(self, body: bytes, kind: str, repo: str, rev: str) -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        have = r.files.get(r.resolve(rev) or "", {})
        files = [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False,
                  "oid": git_blob_oid(have[f["path"]]) if f["path"] in have else None}
                 for f in json.loads(body)["files"]]
        return 200, {}, {"files": files, "commitOid": r.heads.get(r.resolve(rev) or "main")}

    def _commit(self, body: bytes, kind: str, repo: str, rev: str) -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        if rev not in r.files:
            return self._not_found(f"Invalid rev id: {rev}", "RevisionNotFound")
        header: dict = {}
        staged = dict(r.files[rev])
        added, deleted = [], []
        for line in body.splitlines():
            if not line.strip():
                continue
            item = json.loads(line)
            key, value = item["key"], item["value"]
            if key == "header":
                header = value
            elif key == "file":
                if value.get("encoding") != "base64":
                    return 400, {}, {"error": f"unsupported encoding {value.get('encoding')!r}"}
                staged[value["path"]] = base64.b64decode(value["content"])
                added.append(value["path"])
            elif key == "deletedFile":
                staged.pop(value["path"], None)
                deleted.append(value["path"])
            elif key == "deletedFolder":
                prefix = value["path"].rstrip("/") + "/"
                for p in [p for p in staged if p.startswith(prefix)]:
                    staged.pop(p)
                deleted.append(value["path"])
            else:  # lfsFile: the stand-in never asks for LFS, so receiving one is a client bug
                return 400, {}, {"error": f"stand-in does not accept {key!r} operations"}
        if not header.get("summary"):
            return 400, {}, {"error": "commit header with a summary is required"}
        oid = hashlib.sha1(f"{r.heads[rev]}{header}{sorted(added)}{sorted(deleted)}{len(r.commits)}"
                           .encode()).hexdigest()
        r.files[rev], r.heads[rev] = staged, oid
        r.commits.append(Commit(oid, rev, header["summary"], header.get("description", ""), added, deleted))
        prefix = "" if r.repo_type == "model" else f"{r.repo_type}s/"
        return 200, {}, {"success": True, "commitOid": oid, "commitUrl": f"{self.url}/{prefix}{r.repo_id}/commit/{oid}",
                         "pullRequestUrl": None}

    def _branch(self, body: bytes, kind: str, repo: str, rev: str) -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        if rev in r.files:
            return 409, {}, {"error": f"Reference refs/heads/{rev} already exists"}
        start = r.resolve((json.loads(body or b"{}") or {}).get("startingPoint") or "main")
        if start is None:
            return self._not_found("Invalid starting point", "RevisionNotFound")
        r.files[rev], r.heads[rev] = dict(r.files[start]), r.heads[start]
        return 200, {}, {}

    def _tag(self, body: bytes, kind: str, repo: str, rev: str) -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        tag = json.loads(body)["tag"]
        if tag in r.tags:
            return 409, {}, {"error": f"Tag {tag} already exists"}
        branch = r.resolve(rev)
        if branch is None:
            return self._not_found(f"Invalid rev id: {rev}", "RevisionNotFound")
        r.tags[tag] = r.heads[branch]
        return 200, {}, {}

    def _delete_tag(self, body: bytes, kind: str, repo: str, rev: str) -> tuple[int, dict, dict]:
        r = self._get(kind, repo)
        if r is None:
            return self._not_found("Repository not found", "RepoNotFound")
        if rev not in r.tags:
            return self._not_found(f"Invalid rev id: {rev}", "RevisionNotFound")
        del r.tags[rev]
        return 200, {}, {}


def _handler_class(hub: HubStandIn) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, format: str, *args) -> None:  # keep test output quiet
            pass

        def _body(self) -> bytes:
            if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                out = b""
                while (size := int(self.rfile.readline().split(b";")[0], 16)) > 0:
                    out += self.rfile.read(size)
                    self.rfile.readline()
                self.rfile.readline()
                return out
            return self.rfile.read(int(self.headers.get("Content-Length") or 0))

        def _serve(self) -> None:
            body = self._body()
            if hub.hang.is_set():
                hub._release.wait(60)
                return
            path = urllib.parse.urlsplit(self.path).path
            status, headers, payload = hub.handle(self.command, path, self.headers, body)
            data = json.dumps(payload).encode() if payload is not None else b""
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            for k, v in headers.items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(data)

        do_GET = do_POST = do_PUT = do_DELETE = do_HEAD = _serve

    return Handler


@pytest.fixture(name="hub_standin")
def hub_standin_fixture() -> Iterator[HubStandIn]:
    """A fresh, running Hub stand-in on 127.0.0.1 (free port); closed after the test."""
    hub = HubStandIn().start()
    try:
        yield hub
    finally:
        hub.close()
