"""Markdown tables laid out like the paper's: precision at K, best F1 / PR AUC, rotation error, runtime."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["markdown_tables"]


def _pct(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}%"


def _num(v, fmt: str = ".3f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _rows(results: dict[str, Any]):
    for name, m in results["methods"].items():
        yield name, m, m.get("unavailable")


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown_tables(results: dict[str, Any]) -> str:
    """The paper's four tables (plus runtime and the tuned Lowe ratios) as one markdown document.

    Unavailable methods keep their row, with the reason in place of numbers.
    """
    meta = results.get("meta", {})
    ks, pose_ks = meta.get("ks", []), meta.get("pose_ks", [])
    parts = ["# Evaluation"]
    info = [f"{k}: {meta[k]}" for k in ("split", "num_pairs", "checkpoint", "machine") if k in meta]
    if info:
        parts.append("; ".join(info))
    for note in ("aggregation", "pr_auc_rule", "pose_failure_rule", "fps_rule", "weights_note"):
        if note in meta:
            parts.append(f"- {note.replace('_', ' ')}: {meta[note]}")

    parts.append("## Precision for a given number of features")
    rows = []
    for name, m, na in _rows(results):
        rows.append([name] + ([na] * len(ks) if na else [_pct(m["precision_at_k"][str(k)]) for k in ks]))
    parts.append(_table(["Algorithm"] + [f"{k} features" for k in ks], rows))

    parts.append("## Best F1-score and PR AUC")
    rows = []
    for name, m, na in _rows(results):
        rows.append([name, na, na] if na else [name, _pct(m["best_f1"]), _pct(m["pr_auc"])])
    parts.append(_table(["Algorithm", "Best F1-score", "PR AUC"], rows))

    for k in pose_ks:
        parts.append(f"## Pose estimation bias and std dev. for the best K={k} features")
        rows = []
        for name, m, na in _rows(results):
            if na:
                rows.append([name, na, na, na])
                continue
            r = m["rotation_error"][str(k)]
            rows.append([name, _num(r["mean"]), _num(r["std"]), f"{r['failures']}/{m['num_pairs']}"])
        parts.append(_table(["Algorithm", "Error [rad]", "Standard deviation [rad]", "No pose"], rows))

    parts.append("## Runtime")
    rows = []
    for name, m, na in _rows(results):
        if na:
            rows.append([name] + [na] * 5)
            continue
        t = m["timing_ms"]
        rows.append(
            [
                name,
                _num(m["fps"], ".1f"),
                _num(t["detect_describe"], ".1f"),
                _num(t["match"], ".1f"),
                _num(t["pose"], ".1f"),
                _num(m["lowe_ratio"], ".2f"),
            ]
        )
    header = ["Algorithm", "Framerate (fps)", "Detect+describe [ms]", "Match [ms]", "Pose [ms]", "Lowe ratio"]
    parts.append(_table(header, rows))

    counts = meta.get("pixel_counts", [])
    parts.append("## Median pixel error [px] against the number of matches")
    rows = []
    for name, m, na in _rows(results):
        rows.append(
            [name]
            + ([na] * len(counts) if na else [_num(m["median_pixel_error"][str(n)], ".2f") for n in counts])
        )
    parts.append(_table(["Algorithm"] + [str(n) for n in counts], rows))
    return "\n\n".join(parts) + "\n"
