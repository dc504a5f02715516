"""Checks of episode logs and datasets: schema, time stamps, NaN/inf, flag consistency, rates, ranges.

``check_path`` dispatches on the input (an ``.mcap`` log, a directory of logs, or a LeRobot dataset) and
returns a ``CheckReport`` whose ``errors`` make ``shield-data check`` exit non-zero.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import ShieldDataError
from shield_data.schema import ActionSource


@dataclasses.dataclass
class Finding:
    level: str  # "error" | "warning" | "info"
    where: str
    check: str
    message: str


@dataclasses.dataclass
class CheckReport:
    """Findings plus summary figures of one checked input."""

    target: str
    findings: list[Finding] = dataclasses.field(default_factory=list)
    episodes: int = 0
    steps: int = 0
    successes: int = 0
    source_counts: dict[str, int] = dataclasses.field(default_factory=lambda: {s.label: 0 for s in ActionSource})
    rate_hz: list[float] = dataclasses.field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    def add(self, level: str, where: object, check: str, message: str) -> None:
        self.findings.append(Finding(level, str(where), check, message))

    def table(self) -> str:
        rate = f"{np.median(self.rate_hz):.2f} Hz" if self.rate_hz else "-"
        succ = f"{self.successes}/{self.episodes}" if self.episodes else "-"
        lines = [f"check {self.target}",
                 f"  episodes {self.episodes}   steps {self.steps}   success {succ}   control rate {rate}",
                 "  steps by source: " + ", ".join(f"{k} {v}" for k, v in self.source_counts.items()),
                 f"  {'level':<8} {'check':<16} {'where':<40} message"]
        if not self.findings:
            lines.append("  (no findings)")
        for f in self.findings:
            where = f.where if len(f.where) <= 40 else "…" + f.where[-39:]
            lines.append(f"  {f.level:<8} {f.check:<16} {where:<40} {f.message}")
        lines.append(f"  {len(self.errors)} errors, {sum(f.level == 'warning' for f in self.findings)} warnings")
        return "\n".join(lines)


def check_episode(ep: Episode, where: str, report: CheckReport, *, action_limit: float = 1.0) -> None:
    """Add the findings of one episode to ``report``."""
    try:
        ep.validate()
    except ValueError as exc:
        report.add("error", where, "shape", str(exc))
        return
    report.episodes += 1
    report.steps += ep.num_steps
    report.successes += int(ep.success)
    for k, v in ep.source_counts().items():
        report.source_counts[k] = report.source_counts.get(k, 0) + v
    if not ep.complete:
        damage = f"; they end at {ep.meta['corrupt_record']}" if "corrupt_record" in ep.meta else ""
        report.add("warning", where, "incomplete", f"log has no footer; {ep.num_steps} steps readable{damage}")
    if ep.num_steps == 0:
        report.add("error", where, "empty", "episode has no control steps")
        return
    t = ep.t_ns.astype(np.int64)
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0])
        report.add("error", where, "time order", f"stamps not increasing at state {k + 1} "
                                                  f"({t[k]} ns -> {t[k + 1]} ns)")
    pos = dt[dt > 0]
    if len(pos):
        med = float(np.median(pos))
        report.rate_hz.append(1e9 / med)
        gaps = np.flatnonzero(dt > 1.5 * med)
        if len(gaps):
            k = int(gaps[0])
            report.add("warning", where, "time gap", f"{len(gaps)} gaps > 1.5x the median period; first after "
                                                     f"state {k}: {dt[k] / 1e6:.1f} ms vs {med / 1e6:.1f} ms")
        hz = ep.meta.get("control_hz")
        if hz and abs(1e9 / med - float(hz)) > 0.05 * float(hz):
            report.add("warning", where, "rate", f"measured {1e9 / med:.2f} Hz, metadata says {hz} Hz")
    for name in ("pose_rel", "velocity", "wrench", "action", "reward"):
        arr = np.asarray(getattr(ep, name), dtype=float)
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            report.add("error", where, "nan/inf", f"{name} has {int(bad.sum())} non-finite values (first row {row})")
    a = np.asarray(ep.action, dtype=float)
    over = np.abs(a) > action_limit + 1e-6
    if over.any():
        row = int(np.argwhere(over)[0][0])
        report.add("error", where, "action range", f"{int(over.sum())} action values outside "
                                                   f"[-{action_limit}, {action_limit}] (first step {row}: "
                                                   f"{a[row].round(3).tolist()})")
    done = ep.terminated | ep.truncated
    if done[:-1].any():
        k = int(np.flatnonzero(done[:-1])[0])
        report.add("error", where, "done flags", f"terminated/truncated at step {k}, before the last step "
                                                 f"{ep.num_steps - 1}")
    if not done[-1] and ep.complete and not ep.meta.get("aborted"):
        report.add("warning", where, "done flags", "last step is neither terminated nor truncated")
    if (ep.terminated & ep.truncated).any():
        report.add("error", where, "done flags", "a step is both terminated and truncated")
    if ep.reward.size and (ep.reward[:-1] > 0).any():
        k = int(np.flatnonzero(ep.reward[:-1] > 0)[0])
        report.add("warning", where, "reward", f"reward {ep.reward[k]} at step {k} before the end (sparse task)")
    success = ep.meta.get("success")
    if success is not None and ep.reward.size and bool(success) != bool(ep.reward[-1] > 0):
        report.add("error", where, "success", f"metadata success={success} but the last reward is {ep.reward[-1]}")
    valid = set(int(s) for s in ActionSource)
    bad_src = sorted(set(np.unique(ep.source).tolist()) - valid)
    if bad_src:
        report.add("error", where, "action source", f"unknown action source values {bad_src}")
    corr = (ep.source == ActionSource.CORRECTION).astype(np.int8)
    if corr.any():
        starts = int(np.sum(np.diff(np.concatenate([[0], corr])) == 1))
        report.add("info", where, "corrections", f"{starts} correction spans, {int(corr.sum())} steps")
        if ep.source[-1] == ActionSource.CORRECTION and not ep.success:
            report.add("warning", where, "corrections", "episode ends inside a correction span without success")
    if ep.meta.get("sim_fault"):
        report.add("error", where, "sim fault", "episode flagged sim_fault; it must not be used as data")


def _topic_stamps(path: pathlib.Path) -> tuple[dict[str, list[int]], bool, bool]:
    """Each topic's message stamps (log times) in file order, whether the file ends in a footer, and whether
    its end metadata says the collector aborted. Read record by record, up to the first broken one (a cut
    record, or a chunk that fails its CRC)."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    stamps: dict[str, list[int]] = {}
    complete = aborted = False
    try:
        with open(path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(0)
            for record in StreamReader(fh, record_size_limit=max(size, 1), validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in topics:
                    stamps.setdefault(topics[record.channel_id], []).append(record.log_time)
                elif isinstance(record, Metadata) and record.name == schema.METADATA_END:
                    aborted = record.metadata.get("aborted") == json.dumps(True)
                elif isinstance(record, Footer):
                    complete = True
    except Exception:  # noqa: BLE001, S110 -- a cut or damaged record ends what is readable (read_episode
        pass  # says why)
    return stamps, complete, aborted


def check_step_gaps(path: pathlib.Path, report: CheckReport) -> None:
    """Control steps without a message on a per-step topic of the log at ``path``.

    With T steps, state (and camera) topics carry t_0..t_T, step topics t_0..t_{T-1} and label topics
    t_1..t_T (docs/log-format.md); the control clock is every stamp one of them carries. A log that ends
    early (no footer, or aborted) may lack the end of its last step, so there only a gap before a topic's
    last message counts.
    """
    from shield_data.logs.messages import topic_camera

    stamps, complete, aborted = _topic_stamps(path)
    offsets = {t: (0, 0) for t in schema.STATE_TOPICS} | {t: (0, 1) for t in schema.STEP_TOPICS} | {
        t: (1, 0) for t in schema.LABEL_TOPICS}
    offsets |= {t: (0, 0) for t in stamps if topic_camera(t) is not None}
    ours = {t: np.asarray(v, dtype=np.int64) for t, v in stamps.items() if t in offsets and v}
    if not ours:
        return
    clock = np.unique(np.concatenate(list(ours.values())))
    for topic, have in ours.items():
        head, tail = offsets[topic]
        missing = np.setdiff1d(clock[head:len(clock) - tail], have)
        if not complete or aborted:
            missing = missing[missing < have.max()]
        if len(missing):
            report.add("error", path, "step gap", f"topic {topic}: {len(missing)} control steps without a "
                                                  f"message, first at stamp {int(missing[0])} ns")


def check_logs(paths: list[pathlib.Path], target: str) -> CheckReport:
    from shield_data.errors import LogError
    from shield_data.logs import read_episode

    report = CheckReport(target=target)
    for p in paths:
        try:
            ep = read_episode(p, allow_incomplete=True)
        except LogError as exc:
            report.add("error", p, "readable", str(exc).replace(f"{p}: ", ""))
            check_step_gaps(p, report)
            continue
        check_step_gaps(p, report)
        missing = [k for k in ("task", "control_hz", "action_names") if k not in ep.meta]
        if missing:
            report.add("warning", p, "metadata", f"episode metadata lacks {missing}")
        check_episode(ep, str(p), report)
    return report


def check_dataset(root: pathlib.Path, repo_id: str | None = None, *, decode_videos: bool = True) -> CheckReport:
    """Check a dataset as it is on disk (``datasets.validate``: info.json, columns, indices, stamps, episodes
    meta, sidecar, videos), then each episode's values as :func:`check_episode` does for logs. Every
    problem is a finding; nothing the checker has not read is vouched for."""
    from shield_data.datasets.format import load_dataset
    from shield_data.datasets.reader import dataset_episode, read_episode_rows
    from shield_data.datasets.validate import validate_dataset

    root = pathlib.Path(root)
    report = CheckReport(target=str(root))
    problems = validate_dataset(root, decode_videos=decode_videos)
    for p in problems:
        report.add(p.level, p.where, p.check, p.message)
    if any(p.blocking for p in problems):
        return report
    try:
        ds = load_dataset(repo_id or f"local/{root.name}", root)
    except ShieldDataError as exc:
        report.add("error", root, "load", str(exc).removeprefix(f"{root}: "))
        return report
    feats = ds.meta.features
    need = [schema.OBS_STATE, schema.ACTION, schema.REWARD, schema.DONE, schema.TRUNCATED, schema.IS_INTERVENTION,
            schema.ACTION_SOURCE]
    missing = [k for k in need if k not in feats]
    if missing:
        report.add("error", root, "features", f"missing features {missing}; has {sorted(feats)}")
        return report
    names = feats[schema.OBS_STATE].get("names")
    if names and list(names) != schema.STATE_NAMES:
        report.add("warning", root, "features", f"observation.state names {names} differ from {schema.STATE_NAMES}")
    try:
        sidecar = read_episode_rows(root)
    except ShieldDataError as exc:
        report.add("error", root, "sidecar", str(exc))
        return report
    for i in range(ds.meta.total_episodes):
        where = f"{root}#episode{i}"
        try:
            ep = dataset_episode(root, i, repo_id, ds=ds, sidecar=sidecar)
        except ShieldDataError as exc:
            report.add("error", where, "readable", str(exc))
            break  # the same cause would repeat for every later episode
        check_episode(ep, where, report)
    return report


def check_path(path: pathlib.Path, *, repo_id: str | None = None) -> CheckReport:
    """Check a log, a log directory or a dataset; raises ShieldDataError if the path is none of them."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ShieldDataError(f"{path}: no such file or directory")
    if path.is_dir() and (path / "meta" / "info.json").is_file():
        return check_dataset(path, repo_id)
    if path.is_dir():
        from shield_data.logs import list_episode_logs

        return check_logs(list_episode_logs(path), str(path))
    return check_logs([path], str(path))
