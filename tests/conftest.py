"""Shared fixtures: one twin world per test module (building the model takes ~50 ms)."""

from __future__ import annotations

import pytest

from sim.world import World


@pytest.fixture
def world():
    w = World(seed=0)
    yield w
    w.close()
