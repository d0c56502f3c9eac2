"""Fixtures shared by the bench tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def refine_calls(monkeypatch) -> list[bool]:
    """Every pose solve's ``refine`` argument, in call order: COFFEE's (``coffee.pipeline``) and the
    baselines' (``coffee.eval.pose_runs``), the solver itself still running."""
    from coffee.geometry import pose

    calls: list[bool] = []
    real = pose.estimate_relative_pose

    def spy(*args, **kwargs):
        calls.append(kwargs.get("refine", False))
        return real(*args, **kwargs)

    monkeypatch.setattr("coffee.pipeline.estimate_relative_pose", spy)
    monkeypatch.setattr("coffee.eval.pose_runs.estimate_relative_pose", spy)
    return calls
