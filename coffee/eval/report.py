"""Markdown tables laid out like the paper's: precision at K, best F1 / PR AUC, rotation error, runtime."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["PAPER_NAMES", "PAPER_RESULTS", "markdown_tables"]

# The paper's reported figures (its tables 2-5), for the methods evaluated here too: the authors' data at
# 1024 px and their trained model, so they sit beside this package's numbers as the bar, not as a
# measurement on the same frames.
PAPER_RESULTS: dict[str, dict[str, Any]] = {
    "COFFEE": {
        "precision_at_k": {100: 0.825, 200: 0.775, 500: 0.681},
        "best_f1": 0.547,
        "pr_auc": 0.542,
        "rotation_error": {100: (0.029, 0.018), 2000: (0.034, 0.027)},
        "fps": 70.4,
    },
    "SIFT": {
        "precision_at_k": {100: 0.174, 200: 0.148, 500: 0.108},
        "best_f1": 0.091,
        "pr_auc": 0.028,
        "rotation_error": {100: (0.29, 0.37), 2000: (0.12, 0.099)},
        "fps": 82.0,
    },
    "ORB": {
        "precision_at_k": {100: 0.052, 200: 0.043, 500: 0.031},
        "best_f1": 0.035,
        "pr_auc": 0.007,
        "rotation_error": {100: (0.81, 0.96), 2000: (0.41, 0.54)},
        "fps": 227.0,
    },
    "AKAZE": {
        "precision_at_k": {100: 0.094, 200: 0.080, 500: 0.051},
        "best_f1": 0.025,
        "pr_auc": 0.002,
        "rotation_error": {100: (0.41, 0.48), 2000: (0.20, 0.12)},
        "fps": 179.0,
    },
    "DISK": {
        "precision_at_k": {100: 0.675, 200: 0.574, 500: 0.413},
        "best_f1": 0.208,
        "pr_auc": 0.122,
        "rotation_error": {100: (0.20, 0.29), 2000: (0.088, 0.080)},
        "fps": 10.3,
    },
}
PAPER_SUFFIX = " (paper)"
# Our row -> the paper's row it is read against, where the names differ: the paper matched DISK's
# descriptors by nearest neighbours with a Lowe ratio, i.e. our DISK+MNN (not DISK+LightGlue).
PAPER_NAMES: dict[str, str] = {"DISK+MNN": "DISK"}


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


def _paper_rows(results: dict[str, Any]):
    """The paper's figures for the methods of ``results`` that the paper reports, in the same order."""
    for name in results["methods"]:
        paper = PAPER_NAMES.get(name, name)
        if paper in PAPER_RESULTS:
            yield paper + PAPER_SUFFIX, PAPER_RESULTS[paper]


def markdown_tables(results: dict[str, Any], paper: bool = True) -> str:
    """The paper's four tables (plus runtime and the tuned Lowe ratios) as one markdown document.

    Unavailable methods keep their row, with the reason in place of numbers. With ``paper``, each table
    ends with the paper's own figures for the same methods (rows marked "(paper)"; blank where the paper
    reports nothing).
    """
    meta = results.get("meta", {})
    ks, pose_ks = meta.get("ks", []), meta.get("pose_ks", [])
    paper_rows = list(_paper_rows(results)) if paper else []
    parts = ["# Evaluation"]
    info = [f"{k}: {meta[k]}" for k in ("split", "num_pairs", "checkpoint", "machine") if k in meta]
    if info:
        parts.append("; ".join(info))
    if paper_rows:
        parts.append(
            "Rows marked (paper) are the figures the paper reports on the authors' data (1024 px, their "
            "trained model, a Titan RTX GPU for the frame rates): the bar, not a measurement on these frames."
            + "".join(
                f" {paper} (paper) is read against {ours}: the paper matched {paper} by nearest "
                "neighbours with a Lowe ratio."
                for ours, paper in PAPER_NAMES.items()
                if ours in results["methods"]
            )
        )
    notes = ("aggregation", "pr_auc_rule", "pose_failure_rule", "fps_rule", "weights_note", "tuning_note")
    for note in notes:
        if note in meta:
            parts.append(f"- {note.replace('_', ' ')}: {meta[note]}")

    parts.append("## Precision for a given number of features")
    rows = []
    for name, m, na in _rows(results):
        rows.append([name] + ([na] * len(ks) if na else [_pct(m["precision_at_k"][str(k)]) for k in ks]))
    for name, m in paper_rows:
        rows.append([name] + [_pct(m["precision_at_k"].get(int(k))) for k in ks])
    parts.append(_table(["Algorithm"] + [f"{k} features" for k in ks], rows))

    parts.append(
        "## Precision by reprojection for a given number of features\n\n"
        "A match is correct when its frame-1 position (the keypoint, or where the method's match "
        "refinement moved it) lies within the ground-truth threshold of the reprojection of its frame-0 "
        "keypoint, without G's one partner per keypoint (which calls a neighbour's partner wrong where "
        "keypoints crowd closer than the threshold). Not in the paper."
    )
    rows = []
    for name, m, na in _rows(results):
        pr = m.get("precision_at_k_reprojection", {})  # absent from runs written before it existed
        rows.append([name] + ([na] * len(ks) if na else [_pct(pr.get(str(k))) for k in ks]))
    parts.append(_table(["Algorithm"] + [f"{k} features" for k in ks], rows))

    parts.append("## Best F1-score and PR AUC")
    rows = []
    for name, m, na in _rows(results):
        rows.append([name, na, na] if na else [name, _pct(m["best_f1"]), _pct(m["pr_auc"])])
    rows += [[name, _pct(m["best_f1"]), _pct(m["pr_auc"])] for name, m in paper_rows]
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
        for name, m in paper_rows:
            mean, std = m["rotation_error"].get(int(k), (None, None))
            rows.append([name, _num(mean), _num(std), ""])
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
    rows += [[name, _num(m["fps"], ".1f"), "", "", "", ""] for name, m in paper_rows]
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
