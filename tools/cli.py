"""The ``formation`` console command: one subcommand per operator task.

Each subcommand lives in its own module with a ``main(argv) -> int``; modules are imported only
when their subcommand runs, so ``formation companion`` never imports plotting or cvxpy.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("tools.demo", "fly the embedded paper scenario in-process and write plots"),
    "sets": ("tools.sets_cmd", "LQR gain, invariant set Xi, Xi_v bounds, protection zone"),
    "sim": ("tools.sim_cmd", "in-process team simulation -> summary.json, plots"),
    "sitl": ("tools.sitl_cmd", "SITL emulator for every vehicle of a config"),
    "companion": ("tools.companion_cmd", "one companion process against an autopilot"),
    "launch": ("tools.launch_cmd", "SITL + one companion process per vehicle over MAVLink"),
    "replay": ("tools.replay_cmd", "re-emit or re-run a recorded tlog"),
    "report": ("tools.report_cmd", "plots and animation from a run directory or tlogs"),
    "bench": ("tools.bench", "benchmarks (see BENCHMARKS.md)"),
    "montecarlo": ("tools.montecarlo_cmd", "randomized campaigns"),
}


def _usage() -> str:
    lines = ["usage: formation <command> [options]", "", "commands:"]
    for name, (_, help_) in SUBCOMMANDS.items():
        lines.append(f"  {name:<11} {help_}")
    lines.append("")
    lines.append("formation <command> --help shows a command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"formation: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
