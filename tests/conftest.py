"""Shared fixtures: the paper scenario and its truth (computed once per session)."""

from __future__ import annotations

import pytest

from scenes.config import PAPER_SCENARIO, load_scenario


@pytest.fixture(scope="session")
def paper():
    return load_scenario(PAPER_SCENARIO)


@pytest.fixture(scope="session")
def paper_truth(paper):
    from pipeline.truth import simulate_truth
    return simulate_truth(paper)
