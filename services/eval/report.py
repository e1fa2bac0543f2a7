"""Aggregate evaluation episodes into the paper's tables: SR, SPL, soft SPL, distance to goal and
localization error per method and category, with bootstrapped confidence intervals; JSON, Markdown and
plots.

Input is one :class:`EpisodeResult` per (method, episode); nothing here runs an episode.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np


@dataclasses.dataclass
class EpisodeResult:
    """What one method did on one episode (SI units; errors NaN where undefined)."""

    method: str
    episode_id: str
    scene_id: str
    category: str
    success: float  # 0 or 1
    spl: float
    soft_spl: float
    distance_to_goal_m: float
    num_steps: int
    path_length_m: float
    geodesic_m: float
    loc_position_error_m: float = math.nan
    loc_rotation_error_deg: float = math.nan
    correct_instance: float = math.nan  # 1 if the chosen region holds the goal object
    localize_ms: float = math.nan
    timings_ms: dict[str, float] = dataclasses.field(default_factory=dict)

    def check(self) -> "EpisodeResult":
        """Consistency that holds for any honest episode (raises ValueError otherwise)."""
        if self.success not in (0.0, 1.0):
            raise ValueError(f"{self.episode_id}: success must be 0 or 1")
        if not 0.0 <= self.spl <= self.success + 1e-9:
            raise ValueError(f"{self.episode_id}: SPL {self.spl} outside [0, success]")
        if not 0.0 <= self.soft_spl <= 1.0 + 1e-9:
            raise ValueError(f"{self.episode_id}: soft SPL {self.soft_spl} outside [0, 1]")
        return self


METRICS = ("success", "spl", "soft_spl", "distance_to_goal_m", "loc_position_error_m",
           "loc_rotation_error_deg", "correct_instance", "localize_ms")
MEDIANS = {"loc_position_error_m", "loc_rotation_error_deg", "localize_ms"}


def bootstrap_ci(values: Sequence[float], stat=np.mean, n_boot: int = 2000, alpha: float = 0.05,
                 seed: int = 0) -> tuple[float, float, float]:
    """``(estimate, low, high)`` of ``stat`` over finite ``values`` with a percentile bootstrap."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    est = float(stat(v))
    if v.size == 1:
        return (est, est, est)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, (n_boot, v.size))
    boots = np.apply_along_axis(stat, 1, v[idx]) if stat is not np.mean else v[idx].mean(axis=1)
    lo, hi = np.quantile(boots, [alpha / 2, 1 - alpha / 2])
    return (est, float(lo), float(hi))


def summarize(results: Iterable[EpisodeResult]) -> dict:
    """``{method: {"overall": {...}, "per_category": {cat: {...}}, "n": int}}``, each metric as
    ``{"value", "ci_low", "ci_high"}`` (means; medians for errors and latency)."""
    by_method: dict[str, list[EpisodeResult]] = defaultdict(list)
    for r in results:
        by_method[r.method].append(r.check())
    out: dict = {}
    for method, rs in by_method.items():
        def agg(items: list[EpisodeResult]) -> dict:
            d = {"n": len(items)}
            for m in METRICS:
                est, lo, hi = bootstrap_ci([getattr(r, m) for r in items], np.median if m in MEDIANS else np.mean)
                d[m] = {"value": est, "ci_low": lo, "ci_high": hi}
            stages: dict[str, list[float]] = defaultdict(list)
            for r in items:
                for k, v in r.timings_ms.items():
                    stages[k].append(v)
            d["timings_ms_median"] = {k: float(np.median(v)) for k, v in stages.items()}
            return d

        cats: dict[str, list[EpisodeResult]] = defaultdict(list)
        for r in rs:
            cats[r.category].append(r)
        out[method] = {"overall": agg(rs), "per_category": {c: agg(v) for c, v in sorted(cats.items())}, "n": len(rs)}
    return out


def _fmt(m: dict, digits: int = 3) -> str:
    if not np.isfinite(m["value"]):
        return "-"
    return f"{m['value']:.{digits}f} [{m['ci_low']:.{digits}f}, {m['ci_high']:.{digits}f}]"


def markdown(summary: dict, order: Sequence[str] | None = None, title: str = "") -> str:
    """Tables shaped like the paper's: methods x (SR, SPL), then the extra metrics and per category."""
    methods = [m for m in (order or summary) if m in summary]
    lines = [f"### {title}" if title else "", "", "| Method | SR | SPL | soft SPL | DTG (m) | loc. err (m) | "
             "loc. err (deg) | correct instance | localize (ms) | n |", "|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        o = summary[m]["overall"]
        lines.append(f"| {m} | {_fmt(o['success'])} | {_fmt(o['spl'])} | {_fmt(o['soft_spl'])} | "
                     f"{_fmt(o['distance_to_goal_m'], 2)} | {_fmt(o['loc_position_error_m'], 2)} | "
                     f"{_fmt(o['loc_rotation_error_deg'], 1)} | {_fmt(o['correct_instance'], 2)} | "
                     f"{_fmt(o['localize_ms'], 0)} | {o['n']} |")
    cats = sorted({c for m in methods for c in summary[m]["per_category"]})
    if cats:
        lines += ["", "SR / SPL per category:", "", "| Method | " + " | ".join(cats) + " |",
                  "|---|" + "---|" * len(cats)]
        for m in methods:
            pc = summary[m]["per_category"]
            cells = [f"{pc[c]['success']['value']:.2f} / {pc[c]['spl']['value']:.2f}" if c in pc else "-" for c in cats]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines).strip() + "\n"


REAL_COLUMNS = ("position_error_m_median", "rotation_error_deg_median", "localize_ms_median", "n")


def _num(v, digits: int) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "-"
    return f"{f:.{digits}f}" if math.isfinite(f) else "-"


def real_markdown(real: Sequence[dict], order: Sequence[str] | None = None) -> str:
    """The localization table on real recordings, one row per (recording, method): what
    ``services.eval.localization_bench.run_real_bench`` returns for each recording (``{"dataset",
    "frames", "methods": {m: {"position_error_m_median", "rotation_error_deg_median",
    "localize_ms_median", "n", ...}}}``), or ``{"dataset", "error"}`` for one that failed."""
    if not real:
        return ""
    lines = ["### Goal-image localization on real RGB-D recordings", "",
             "Every held-out frame of a recording is a goal image; the map is built from the other frames. "
             "Errors are medians against the recording's own camera pose.", "",
             "| Recording | frames | Method | position err (m) | rotation err (deg) | localize (ms) | n |",
             "|---|---|---|---|---|---|---|"]
    notes = []
    for r in real:
        name = str(r.get("dataset", "?"))
        if "error" in r:
            notes.append(f"- {name}: not evaluated ({r['error']})")
            continue
        ms = r.get("methods", {})
        names = [m for m in (order or ms) if m in ms] + [m for m in ms if order and m not in order]
        for m in names:
            v = ms[m]
            lines.append(f"| {name} | {r.get('frames', '-')} | {m} | {_num(v.get('position_error_m_median'), 2)} | "
                         f"{_num(v.get('rotation_error_deg_median'), 1)} | {_num(v.get('localize_ms_median'), 0)} | "
                         f"{v.get('n', '-')} |")
    if notes:
        lines += [""] + notes
    return "\n".join(lines) + "\n"


def cost_markdown(cost: dict | None) -> str:
    """The run's cost: median seconds per home (by stage) and per (episode, method)."""
    if not cost or not cost.get("homes"):
        return ""
    return ("### Cost\n\n| homes | explore (s) | map + lift + train (s) | episodes (s) | per method-episode (s) | "
            "home total (s) | run total (min) |\n|---|---|---|---|---|---|---|\n"
            f"| {cost['homes']} | {_num(cost.get('explore_s'), 0)} | {_num(cost.get('map_lift_train_s'), 0)} | "
            f"{_num(cost.get('episodes_s'), 0)} | {_num(cost.get('per_method_episode_s'), 1)} | "
            f"{_num(cost.get('total_s'), 0)} | {_num(cost.get('sum_total_s', math.nan) / 60.0, 1)} |\n\n"
            "Medians over the homes (the map is built once per home; every method runs on it).\n")


def homes_markdown(homes: Sequence[dict], results: Sequence[EpisodeResult], order: Sequence[str] | None = None) -> str:
    """One row per home (a scanned mesh in its own row): kind, rooms, exploration coverage (explored
    free area / reachable free floor) and each method's SR / SPL / correct instance on its episodes."""
    if not homes:
        return ""
    methods = list(order or sorted({r.method for r in results}))
    lines = ["### Per home", "", "| home | kind | rooms | coverage (seen / reachable floor, m2) | explore steps | "
             "keyframes (frames, dropped) | Gaussians | "
             + "goals seen | " + " | ".join(f"{m} SR / SPL / inst" for m in methods) + " |",
             "|---|---|---|---|---|---|---|---|" + "---|" * len(methods)]
    for h in homes:
        cov = h.get("coverage")
        cov_s = "-" if cov is None else (f"{_num(cov, 2)} ({_num(h.get('seen_floor_m2'), 1)} / "
                                         f"{_num(h.get('reachable_floor_m2'), 1)})")
        cells = []
        for m in methods:
            rs = [r for r in results if r.scene_id == h.get("scene_id") and r.method == m]
            if not rs:
                cells.append("-")
                continue
            inst = [r.correct_instance for r in rs if r.correct_instance is not None and math.isfinite(r.correct_instance)]
            cells.append(f"{np.mean([r.success for r in rs]):.2f} / {np.mean([r.spl for r in rs]):.2f} / "
                         f"{np.mean(inst) if inst else math.nan:.2f} (n={len(rs)})")
        gv = h.get("goal_views") or {}
        seen = f"{sum(v > 0 for v in gv.values())}/{len(gv)}" if gv else "-"
        steps = (h.get("exploration") or {}).get("steps", "-")
        kf = f"{h.get('n_keyframes', '-')} ({h.get('frames_received', '-')}, {h.get('frames_dropped', '-')})"
        lines.append(f"| {h.get('scene_id')} | {h.get('kind', 'generated')} | {h.get('rooms') or '-'} | {cov_s} | "
                     f"{steps} | {kf} | {h.get('n_gaussians', '-')} | {seen} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


CPU_PROCESSES = ("sim", "mapping", "lifting", "localization", "planning", "gateway", "eval")


def cpu_markdown(homes: Sequence[dict]) -> str:
    """CPU seconds (user + system) of each home's processes, by stage and by process (``cpu_s`` of
    its record); homes recorded without them are left out."""
    rows = [h for h in homes if h.get("cpu_s")]
    if not rows:
        return ""
    stages = list(dict.fromkeys(k for h in rows for k in h["cpu_s"]))
    lines = ["### CPU seconds per home", "", "| home | " + " | ".join(stages) + " | " + " | ".join(CPU_PROCESSES)
             + " | total |", "|---|" + "---|" * (len(stages) + len(CPU_PROCESSES) + 1)]
    for h in rows:
        c = h["cpu_s"]
        by_stage = [sum(c.get(st, {}).values()) for st in stages]
        by_proc = [sum(c[st].get(p, 0.0) for st in c) for p in CPU_PROCESSES]
        lines.append(f"| {h.get('scene_id')} | " + " | ".join(f"{v:.0f}" for v in by_stage) + " | "
                     + " | ".join(f"{v:.0f}" for v in by_proc) + f" | {sum(by_stage):.0f} |")
    return "\n".join(lines) + "\n"


# The paper's ablations: each removes one part of GauScoreMap, so each should score a lower SR
ABLATIONS = ("no_global", "no_local", "no_finetune")


def targets(summary: dict, ours: str = "gauscoremap", peer: str = "gaussnav") -> list[dict]:
    """The benchmark's targets, each ``{"target", "measured", "met", "short_by"}``, for the methods that
    ran: SR >= 0.80 and SPL >= 0.60 for ours; ours beats the peer on SR at a lower localization time;
    each ablation (a removed part) has a lower SR than ours."""
    def val(m: str, k: str) -> float:
        return float(summary[m]["overall"][k]["value"])

    rows: list[dict] = []
    if ours not in summary:
        return rows
    sr, spl = val(ours, "success"), val(ours, "spl")
    rows.append({"target": f"{ours} SR >= 0.80", "measured": f"{sr:.3f}", "met": sr >= 0.80,
                 "short_by": f"{max(0.0, 0.80 - sr):.3f}"})
    rows.append({"target": f"{ours} SPL >= 0.60", "measured": f"{spl:.3f}", "met": spl >= 0.60,
                 "short_by": f"{max(0.0, 0.60 - spl):.3f}"})
    if peer in summary:
        psr, ms, pms = val(peer, "success"), val(ours, "localize_ms"), val(peer, "localize_ms")
        rows.append({"target": f"{ours} SR > {peer} SR", "measured": f"{sr:.3f} vs {psr:.3f}", "met": sr > psr,
                     "short_by": f"{max(0.0, psr - sr):.3f}"})
        rows.append({"target": f"{ours} localizes faster than {peer} (median ms)", "measured": f"{ms:.0f} vs {pms:.0f}",
                     "met": ms < pms, "short_by": f"{max(0.0, ms - pms):.0f} ms"})
    for ab in ABLATIONS:
        if ab in summary:
            asr = val(ab, "success")
            rows.append({"target": f"{ab} SR < {ours} SR (the removed part costs success)",
                         "measured": f"{asr:.3f} vs {sr:.3f}", "met": asr < sr, "short_by": f"{max(0.0, asr - sr):.3f}"})
    return rows


def targets_markdown(rows: Sequence[dict]) -> str:
    if not rows:
        return ""
    lines = ["### Targets", "", "| target | measured | met | short by |", "|---|---|---|---|"]
    lines += [f"| {r['target']} | {r['measured']} | {'yes' if r['met'] else '**no**'} | "
              f"{'-' if r['met'] else r['short_by']} |" for r in rows]
    return "\n".join(lines) + "\n"


def write_report(results: list[EpisodeResult], out_dir: Path, order: Sequence[str] | None = None,
                 title: str = "Instance ImageNav on generated homes", extra: dict | None = None,
                 real: Sequence[dict] | None = None) -> dict:
    """Write ``report.json``, ``report.md``, ``episodes.jsonl`` and plots into ``out_dir``; ``real``
    adds the localization results on real recordings (see :func:`real_markdown`) beside them."""
    from shared.fsutil import atomic_write_bytes, json_default

    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    atomic_write_bytes(out_dir / "episodes.jsonl",
                       "".join(json.dumps(dataclasses.asdict(r)) + "\n" for r in results).encode())
    report = {"title": title, "summary": summary, "targets": targets(summary), **(extra or {})}
    if real is not None:
        report["real"] = list(real)
    md = markdown(summary, order, title) if results else f"### {title}\n\nNo episodes.\n"
    for part in (targets_markdown(report["targets"]), cost_markdown(report.get("cost")),
                 real_markdown(real or [], order)):
        if part:
            md += "\n" + part
    atomic_write_bytes(out_dir / "report.json", json.dumps(report, indent=2, allow_nan=True, default=json_default).encode())
    atomic_write_bytes(out_dir / "report.md", md.encode())
    if results:
        plot(summary, results, out_dir, order)
    return report


def plot(summary: dict, results: list[EpisodeResult], out_dir: Path, order: Sequence[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in (order or summary) if m in summary]
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(methods)), 4))
    x = np.arange(len(methods))
    for i, (metric, label) in enumerate((("success", "SR"), ("spl", "SPL"))):
        vals = [summary[m]["overall"][metric] for m in methods]
        est = np.array([v["value"] for v in vals])
        err = np.array([[v["value"] - v["ci_low"] for v in vals], [v["ci_high"] - v["value"] for v in vals]])
        ax.bar(x + (i - 0.5) * 0.38, est, 0.38, yerr=err, capsize=3, label=label)
    ax.set_xticks(x, methods, rotation=25, ha="right")
    ax.set_ylim(0, 1)
    ax.set_ylabel("rate")
    ax.legend()
    ax.set_title("SR and SPL per method (95% bootstrap CI)")
    fig.tight_layout()
    fig.savefig(out_dir / "sr_spl.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, metric, unit in ((axes[0], "loc_position_error_m", "m"), (axes[1], "loc_rotation_error_deg", "deg")):
        for m in methods:
            v = np.array([getattr(r, metric) for r in results if r.method == m])
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=20, histtype="step", label=m)
        ax.set_xlabel(f"{metric} ({unit})")
        ax.set_ylabel("episodes")
    if axes[1].get_legend_handles_labels()[0]:
        axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=120)
    plt.close(fig)
