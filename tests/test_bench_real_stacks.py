"""The real-stack benchmark's bookkeeping (the flights themselves need real SITL builds)."""

from companion.config import load_scenario
from tools.bench_real_stacks import _median_time, _seeded


def test_seeded_config_changes_only_the_seed(tmp_path):
    base = load_scenario("configs/launch_three_px4.toml")
    path = _seeded("configs/launch_three_px4.toml", base.sim.seed + 4, tmp_path)
    got = load_scenario(path)
    assert got.sim.seed == base.sim.seed + 4
    for part in ("plant", "model", "formation", "rhc", "vehicles"):
        assert repr(getattr(got, part)) == repr(getattr(base, part)), part


def test_median_counts_a_run_that_never_formed_as_late():
    runs = [{"time_to_formation_s": 20.0}, {"time_to_formation_s": None}]
    runs.append({"time_to_formation_s": 30.0})
    assert _median_time(runs) == 30.0
    assert _median_time(runs[1:2] * 3) is None  # most never formed: no median time
    assert _median_time([{"error": "no summary"}]) is None
