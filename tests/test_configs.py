"""Every scenario shipped in configs/ loads, designs its sets and passes the pre-flight check."""

from pathlib import Path

import pytest

from companion.config import load_scenario
from companion.preflight import preflight
from companion.sets import design_sets

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


def test_the_configs_directory_is_not_empty():
    assert len(CONFIGS) >= 8


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_config_is_flyable(path):
    s = load_scenario(path)
    preflight(s, design_sets(s))  # raises UnsafeScenarioError on a start it cannot fly
