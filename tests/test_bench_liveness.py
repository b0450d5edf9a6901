"""The liveness benchmark's bookkeeping (tools/bench_liveness.py): which runs count as
reachable depends on the time each run was given, and the CLI refuses a bad duration."""

from __future__ import annotations

import pytest

from tools import bench_liveness as bl


def _row(run: int, tf: float | None, bound: float, duration: float | None) -> dict:
    r = {
        "run": run,
        "time_to_formation_s": tf,
        "ratio": None if tf is None else tf / bound,
        "ratio_axis": None if tf is None else tf / bound,
        "lower_bound_axis_s": bound,
        "recoveries": 1,
        "collisions": 0,
        "obstacle_intrusions": 0,
    }
    if duration is not None:
        r["duration_s"] = duration
    return r


def test_a_run_given_more_time_than_its_bound_counts_as_reachable():
    # bound 110 s: out of reach in the default 90 s, reachable in 150 s
    rows = [_row(0, 40.0, 30.0, None), _row(1, None, 110.0, None)]
    s = bl.summarize_rows(rows)
    assert (s["reachable"], s["completion_reachable"], s["never"]) == (1, 1.0, [1])
    rows = [_row(0, 40.0, 30.0, 150.0), _row(1, None, 110.0, 150.0)]
    s = bl.summarize_rows(rows)
    assert (s["reachable"], s["completion_reachable"]) == (2, 0.5)
    # the hold must fit too: 148.5 + 2 s is past 150 s
    s = bl.summarize_rows([_row(2, None, 148.5, 150.0)])
    assert s["reachable"] == 0


@pytest.mark.parametrize("bad", ["0", "-5", "nan"])
def test_the_cli_refuses_a_duration_that_is_not_a_positive_time(bad, capsys):
    with pytest.raises(SystemExit) as e:
        bl.main(["--runs", "0:1", "--duration", bad])
    assert e.value.code == 2
    assert "--duration" in capsys.readouterr().err
