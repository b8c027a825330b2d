"""The data-scaling curve from the committed scaling evals (docs/results/scaling)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dtxd.experiments.scaling import plot, points

pytestmark = pytest.mark.batch  # computation only: no clock, no time bound

SCALING = Path(__file__).resolve().parents[1] / "docs" / "results" / "scaling"


def test_the_curve_has_one_point_per_model_and_plots(tmp_path: Path) -> None:
    curves = points(sorted(SCALING.iterdir()))
    assert set(curves) == {(f"1-, {p} planner", t) for p in ("paper", "ready") for t in ("constant", "random")}
    for pts in curves.values():
        assert [m for m, _ in pts] == [5.0, 15.0, 30.0]  # 1, 3 and 6 runs of 4500 steps at 15 Hz
        assert all(0 <= v["f1"][0] <= 1 and v["score"][0] >= 0 for _, v in pts)
    plot(curves, tmp_path / "scaling.png")
    assert (tmp_path / "scaling.png").stat().st_size > 10_000
