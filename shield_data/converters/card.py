"""Dataset cards: fill ``cards/dataset_card.md`` from the dataset itself and write it as ``README.md``."""

from __future__ import annotations

import pathlib

import numpy as np

from shield_data import schema
from shield_data.card_templates import card_template
from shield_data.datasets.format import (
    PROVENANCE_FILE,
    column,
    load_dataset,
    read_provenance,
    read_sidecar,
    table_of,
)
from shield_data.errors import DatasetError
from shield_data.files import write_atomic
from shield_data.sim_collect.observation import MODALITIES

__all__ = ["PROVENANCE_FILE", "card_fields", "card_template", "render_card", "write_card"]


def card_fields(root: pathlib.Path, repo_id: str | None = None) -> dict:
    """The figures a card reports, computed from the dataset's columns and sidecar."""
    root = pathlib.Path(root)
    ds = load_dataset(repo_id or f"local/{root.name}", root)
    table = table_of(ds)
    side = read_sidecar(root)
    n_ep, n_frames, fps = ds.meta.total_episodes, ds.meta.total_frames, ds.meta.fps
    src = column(table, schema.ACTION_SOURCE, root).reshape(-1) if schema.ACTION_SOURCE in table.column_names \
        else np.zeros(n_frames, np.int64)
    ep_idx = column(table, "episode_index", root).reshape(-1)
    counts = {s.label: int(np.sum(src == s.value)) for s in schema.ActionSource}
    with_corr = len(np.unique(ep_idx[src == schema.ActionSource.CORRECTION]))
    succ = [row.get("success") for row in side if row.get("success") is not None]
    rate = f"{sum(succ)}/{len(succ)} ({100 * sum(succ) / len(succ):.1f}%)" if succ else "unknown"
    tasks = sorted(set(ds.meta.tasks.index) if hasattr(ds.meta.tasks, "index") else [])
    sources = sorted({row.get("source", "sim") for row in side}) or ["unknown"]
    names = list(ds.meta.features[schema.OBS_STATE].get("names") or [])
    mods = [m for m, spec in MODALITIES.items() if not spec.image and all(n in names for n in spec.state_names())]
    prov = read_provenance(root)
    how = []
    for c in prov.get("collect", []):
        if c.get("command"):
            how.append(f"    {c['command']}")
    if prov.get("convert_command"):
        how.append(f"    {prov['convert_command']}")
    how_made = ("Made with:\n\n" + "\n".join(how)) if how else "Made with `shield-data convert` (commands not recorded)."
    rows = []
    for key, ft in ds.meta.features.items():
        rows.append(f"| `{key}` | {ft['dtype']} | {tuple(ft['shape'])} | {_MEANING.get(key, '')} |")
    return {
        "repo_id": repo_id or f"local/{root.name}", "codebase_version": ds.meta.info.get("codebase_version", "v3.0")
        if isinstance(ds.meta.info, dict) else getattr(ds.meta.info, "codebase_version", "v3.0"),
        "episodes": n_ep, "frames": n_frames, "fps": fps, "hours": n_frames / fps / 3600.0,
        "success_rate": rate, "tasks": "; ".join(tasks) or "unknown", "sources": ", ".join(sources),
        "source_tag": "simulation" if sources == ["sim"] else "real-robot" if sources == ["real"] else "mixed",
        "modalities": ", ".join(mods) or "custom", "source_counts": ", ".join(f"{k} {v}" for k, v in counts.items()),
        "episodes_with_corrections": with_corr, "feature_rows": "\n".join(rows), "state_names": ", ".join(names),
        "how_made": how_made,
    }


_MEANING = {
    schema.OBS_STATE: "relative TCP pose, TCP twist, wrist wrench",
    schema.ACTION: "normalised Cartesian TCP velocity in [-1, 1]",
    schema.REWARD: "sparse reward of the transition",
    schema.DONE: "episode ended after this step",
    schema.TRUNCATED: "ended by time limit or fault, not a terminal state",
    schema.IS_INTERVENTION: "a human (or scripted stand-in) chose the action",
    schema.ACTION_SOURCE: "0 agent, 1 demo, 2 correction",
}


def render_card(root: pathlib.Path, repo_id: str | None = None) -> str:
    return card_template("dataset_card.md").format(**card_fields(root, repo_id))


def write_card(root: pathlib.Path, repo_id: str | None = None) -> pathlib.Path:
    """Write the filled card as the dataset's ``README.md`` (the Hub's dataset card)."""
    root = pathlib.Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise DatasetError(root, "not a LeRobot dataset (no meta/info.json)")
    out = root / "README.md"
    write_atomic(out, render_card(root, repo_id))
    return out
