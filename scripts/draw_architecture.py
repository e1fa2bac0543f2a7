"""Draws docs/architecture.png: the services, the Zenoh keys between them and the data flow.

    python scripts/draw_architecture.py [--out docs/architecture.png]

The edges name the keys of ``shared/keys.py`` (``api_schemas/keys.json`` lists them all); edit EDGES
when a service starts talking over a new key.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

# Box centres (x, y) in a 16 x 9 canvas, left to right in pipeline order.
BOXES = {
    "robot / sim": (1.6, 6.8),
    "mapping": (5.2, 6.8),
    "lifting": (8.6, 6.8),
    "localization": (12.2, 6.8),
    "planning": (5.2, 2.6),
    "gateway": (11.4, 2.6),
    "client (REST)": (15.0, 4.7),
    "map directory": (8.6, 4.7),
}
# (from, to, label): who calls or publishes to whom over gsm/v1/... keys.
EDGES = [
    ("robot / sim", "mapping", "robot/{id}/rgbd, state"),
    ("mapping", "lifting", "map/{id}/updated"),
    ("lifting", "localization", "map/{id}/progress"),
    ("mapping", "map directory", "PLY, keyframes"),
    ("lifting", "map directory", "lifted field"),
    ("localization", "map directory", "scorer weights"),
    ("map directory", "planning", "Gaussians, keyframes"),
    ("planning", "robot / sim", "robot/{id}/cmd_vel"),
    ("gateway", "localization", "map/{id}/localize"),
    ("gateway", "planning", "map/{id}/plan, robot/{id}/navigate, explore"),
    ("gateway", "mapping", "maps, map/{id}/info, finalize, gaussians"),
    ("client (REST)", "gateway", "POST /v1/maps/{id}/goals ..."),
]


def draw(out: Path) -> None:
    fig, ax = plt.subplots(figsize=(16, 9), dpi=100)
    ax.set_xlim(0, 16.6)
    ax.set_ylim(0.8, 8.4)
    ax.axis("off")
    patches = {}
    for name, (x, y) in BOXES.items():
        store = name == "map directory"
        patches[name] = ax.add_patch(FancyBboxPatch((x - 1.25, y - 0.45), 2.5, 0.9, boxstyle="round,pad=0.05",
                                    fc="#f3e9d2" if store else "#dce8f5", ec="#333", lw=1.4))
        ax.text(x, y, name, ha="center", va="center", fontsize=13, weight="bold")
    for a, b, label in EDGES:
        (x0, y0), (x1, y1) = BOXES[a], BOXES[b]
        ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=16, lw=1.2,
                                     color="#555", patchA=patches[a], patchB=patches[b],
                                     shrinkA=2, shrinkB=2, connectionstyle="arc3,rad=0.08"))
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.18, label, ha="center", va="bottom", fontsize=9, color="#224",
                bbox=dict(fc="white", ec="none", alpha=0.8, pad=1))
    ax.text(0.2, 8.2, "GauScoreMap: services on Eclipse Zenoh (keys under gsm/v1/), one map directory per map",
            fontsize=14, weight="bold")
    ax.text(0.2, 1.0, "Every query may answer a typed ErrorReply; every service serves service/{name}/{instance}/health "
            "and holds alive/{name}/{instance}.", fontsize=10, color="#444")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "architecture.png")
    draw(p.parse_args().out)


if __name__ == "__main__":
    main()
