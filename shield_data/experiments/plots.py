"""The results directory's plots (PNG bytes): per connector the sweeps of the trained actors against the spiral,
and the cycle-time histogram of the selected actors."""

from __future__ import annotations

import io
from typing import Any

from shield_data.experiments.tables import mm


def _png(fig: Any) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _ring_curve(sweep: dict[str, Any]) -> tuple[list[float], list[float]]:
    rings: dict[float, list[float]] = {}
    for p in sweep["points"]:
        rings.setdefault(round(p["ring_m"] * 1e3, 6), []).append(p["successes"] / max(p["attempts"], 1))
    xs = sorted(rings)
    return xs, [sum(rings[x]) / len(rings[x]) for x in xs]


def plot_sweeps(cells: list[dict[str, Any]]) -> dict[str, bytes]:
    """Per connector: success per grid ring against the ring's offset, the trained actors against the spiral
    (from the sweep JSONs); ``{file name: PNG bytes}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[str, list[tuple[str, dict[str, Any], str]]] = {}
    for c in cells:
        for who, sw in c.get("sweep", {}).items():
            label = (f"spiral, {c['cell']['condition']}" if who == "spiral"
                     else f"trained {c['cell']['modality']}, {c['cell']['condition']}")
            curves.setdefault(c["cell"]["task"], []).append((label, sw, "--" if who == "spiral" else "-"))
    out = {}
    for task, items in sorted(curves.items()):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for label, sw, ls in sorted(items, key=lambda t: t[0]):
            xs, ys = _ring_curve(sw)
            best = sw.get("largest_solved_m")
            ax.step(xs, ys, where="mid", ls=ls, marker="o", **({"color": "black"} if ls == "--" else {}),
                    label=f"{label} (largest solved {mm(best)})")
        ax.set_xlabel("grid ring max(|x|, |y|) (mm)")
        ax.set_ylabel("success rate per ring")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"{task}: vendor protocol, trained actor vs spiral")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        out[f"sweep_{task}.png"] = _png(fig)
    return out


def plot_cycle_times(cells: list[dict[str, Any]]) -> bytes:
    """A histogram of the held-out successful insertion times of each training cell's selected actor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    any_times = False
    for c in (c for c in cells if c["table"] != "ablation"):  # the ablations' actors are in tables.md
        times = c.get("insertion_times_s") or []
        if times:
            any_times = True
            ax.hist(times, bins=20, histtype="step", label=f"{c['name']} ({len(times)})")
    if any_times:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no successful held-out insertions yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("insertion time of successful held-out episodes (s)")
    ax.set_ylabel("episodes")
    ax.set_title("cycle time, selected actor per cell")
    fig.tight_layout()
    return _png(fig)
