"""The README's claims, one per row, read from the committed results of ``benchmarks/`` (``benchmarks/results/*.json``).

Each kind of results file has a reader (:data:`READERS`, by file stem) that picks what the file claims. A file
that carries its own ``claims`` list (objects with ``setting``, ``k``, ``n`` and optionally ``note``, ``time``,
``hardware``, ``date``) is read as it is. Any other file, and every sub-directory (a running experiment's
``learn_cell/`` units, say), is skipped. Every figure of a claim comes from its file.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import statistics
from collections.abc import Callable, Sequence
from typing import Any

from shield_data.errors import ShieldDataError
from shield_data.experiments.layout import read_json


class ClaimError(ShieldDataError):
    """A results file of a known kind lacks what its reader needs (names the file and the field)."""

    def __init__(self, path: object, why: str) -> None:
        self.path = path
        super().__init__(f"{path}: {why}")


@dataclasses.dataclass(frozen=True)
class Claim:
    """One row of the README's results table."""

    setting: str
    """what was run, in words."""
    k: int | None
    """held-out successes (None: the claim is not a success rate)."""
    n: int | None
    """held-out episodes."""
    note: str = ""
    """after the rate: the worst run's or seed's k/n."""
    time: str = "—"
    hardware: str = "—"
    date: str = "—"
    source: str = ""
    """the results file, relative to the README's directory."""


def ratio(text: str) -> tuple[int, int]:
    """``"194/200"`` -> ``(194, 200)``: the k/n strings the results files hold."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if m is None:
        raise ValueError(f"not a k/n count: {text!r}")
    return int(m.group(1)), int(m.group(2))


def _span(values: Sequence[float], unit: str) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.0f} {unit}" if round(lo) == round(hi) else f"{lo:.0f}–{hi:.0f} {unit}"


def _seeds(seeds: Sequence[int]) -> str:
    """``0, 1, 2, 3`` -> ``0–3``; otherwise listed."""
    if len(seeds) > 2 and list(seeds) == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def _pooled(setting: str, counts: Sequence[tuple[int, int]], worst: str, **kw: str) -> Claim:
    """A claim over several runs: the pooled k/n, and the worst run's k/n as its note."""
    k, n = sum(c[0] for c in counts), sum(c[1] for c in counts)
    low = min(counts, key=lambda c: (c[0] / c[1], c[0]))
    note = f"worst {worst} {low[0]}/{low[1]}" if len(counts) > 1 else ""
    return Claim(setting, k, n, note=note, **kw)


# ---------------------------------------------------------------------------------------------- readers
def demo_runs(d: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs of ``make demo``'s preset as it is: one training seed and two validation rounds (the earlier
    runs of ``demo_preset.json`` trained two seeds, or validated once)."""
    return [r for r in d["runs"] if r.get("train_seeds") == 1 and r.get("validation_rounds") == 2]


def demo_claims(d: dict[str, Any]) -> list[Claim]:
    """``benchmarks/results/demo_preset.json``: the preset's trained actors, and the spiral on the same
    held-out episodes."""
    runs = demo_runs(d)
    seeds = _seeds(sorted({r["demo_seed"] for r in runs}))
    where = {"hardware": d.get("box", "—"), "date": d.get("date", "—")}
    trained = _pooled(f"`make demo`: DDPGfD on nist-usb, pose + F/T, floating plug; {len(runs)} runs of the "
                      f"preset (demo seeds {seeds})", [(r["k"], r["n"]) for r in runs], "run",
                      time=_span([r["training_s"] for r in runs], "s of training"), **where)
    spiral = _pooled("the spiral search (the vendors' baseline) on the same held-out episodes",
                     [ratio(r["spiral"]) for r in runs], "run", **where)
    return [trained, spiral]


def _latest_protocol(d: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The last protocol of ``later_protocols`` whose runs are recorded per seed."""
    protocols = [(name, p) for name, p in d.get("later_protocols", {}).items()
                 if isinstance(p, dict) and any(isinstance(p.get(f), list) for f in ("seeds", "seeds_first"))]
    if not protocols:
        raise KeyError("later_protocols")
    return protocols[-1]


def learn_3mm_claims(d: dict[str, Any]) -> list[Claim]:
    """``benchmarks/results/learn_3mm.json``: its latest protocol (each seed's first run) and the straight
    plunge on the same resets."""
    name, p = _latest_protocol(d)
    seeds: dict[int, dict[str, Any]] = {}
    for field in ("seeds", "seeds_first", "seeds_after"):  # a seed run again later: its first run counts
        for s in p.get(field) or []:
            seeds.setdefault(s["seed"], s)
    runs = [seeds[s] for s in sorted(seeds)]
    eps = d["epsilon"]
    where = f"±{1e3 * eps[0]:g} mm (x, y)"
    robot = f"{d['robot']}, sensor noise {'on' if d['sensor_noise'] else 'off'}"
    demos = str(d["demos"]).split(" (")[0]
    trained = _pooled(f"DDPGfD at {where}: {d['task']}, {d['modality']}, {robot}; {demos}; "
                      f"{d['cpu_minutes_budget']:g} CPU-min budget; protocol {name.split('_')[0]}, seeds "
                      f"{_seeds(sorted(seeds))} (each seed's first run)", [(r["k"], r["n"]) for r in runs], "seed",
                      time=_span([r["cpu_s"] for r in runs], "CPU-s of training"), hardware=d.get("box", "—"),
                      date=p.get("date", d.get("date", "—")))
    plunge = _pooled(f"a straight plunge (no search) on the same {where} resets",
                     [ratio(v) for v in d["plunge"].values()], "block", hardware=d.get("box", "—"),
                     date=d.get("date", "—"))
    return [trained, plunge]


def listed_claims(d: dict[str, Any]) -> list[Claim]:
    """A results file's own ``claims`` list."""
    fields = {f.name for f in dataclasses.fields(Claim)} - {"source"}
    return [Claim(**{k: v for k, v in c.items() if k in fields}) for c in d["claims"]]


READERS: dict[str, Callable[[dict[str, Any]], list[Claim]]] = {"demo_preset": demo_claims,
                                                                "learn_3mm": learn_3mm_claims}
"""The reader of each kind of results file (by its stem)."""


def read_claims(results: pathlib.Path, relative_to: pathlib.Path) -> list[Claim]:
    """Every claim of the results files directly in ``results``, in file-name order; ``source`` is each file's
    path relative to ``relative_to`` (the README's directory).

    Raises:
        ClaimError: a known file lacks a field its reader needs.
    """
    import os

    out: list[Claim] = []
    for path in sorted(pathlib.Path(results).glob("*.json")):
        d = read_json(path)
        reader = READERS.get(path.stem)
        if reader is None and isinstance(d, dict) and isinstance(d.get("claims"), list):
            reader = listed_claims
        if reader is None:
            continue  # a kind of result with no reader: not claimed in the README
        try:
            claims = reader(d)
        except (KeyError, TypeError, ValueError) as exc:
            raise ClaimError(path, f"not the shape its reader ({reader.__name__}) reads: {exc!r}") from None
        src = pathlib.Path(os.path.relpath(path, relative_to)).as_posix()
        out += [dataclasses.replace(c, source=src) for c in claims]
    return out


def demo_expectation(results: pathlib.Path) -> dict[str, Any] | None:
    """What ``make demo`` should end with, from ``results/demo_preset.json``'s runs of the preset: the range
    of held-out k/n and the median and range of training minutes (None: no such file)."""
    path = pathlib.Path(results) / "demo_preset.json"
    if not path.is_file():
        return None
    runs = demo_runs(read_json(path))
    minutes = [r["training_s"] / 60 for r in runs]
    return {"runs": len(runs), "k": (min(r["k"] for r in runs), max(r["k"] for r in runs)), "n": runs[0]["n"],
            "median_min": statistics.median(minutes), "min_min": min(minutes), "max_min": max(minutes)}
