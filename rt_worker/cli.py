"""The worker side's command line: `til sim`, `til worker`, `til etp`, ... (`python -m rt_worker.cli`, which the
backend spawns its worker with). `til` itself (til_cli) adds the backend's commands above it: rt_worker never
imports backend. Bad input is one line on stderr and exit code 2, never a traceback."""

from __future__ import annotations

import argparse
import json
import sys

from rt_worker.calibration import commands as calibration_commands
from rt_worker.cycles import CycleError
from rt_worker.etp import commands as etp_commands
from rt_worker.params import ParamError
from rt_worker.worker import commands as worker_commands
from rt_worker.worker import warm

EXIT_BAD_INPUT = 2


def _progress(t: float, total: float) -> None:
    if sys.stderr.isatty():
        pct = 100.0 * t / total if total else 100.0
        sys.stderr.write(f"\r  simulated {t:7.1f} / {total:.1f} s  ({pct:5.1f} %)")
        if t >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def cmd_sim(args) -> int:
    from rt_worker import scenario, sim

    sc = scenario.load(args.scenario)
    return report_sim(args, sim.simulate(sc, cycle_override=args.cycle, duration_s=args.duration, progress=_progress))


def report_sim(args, result) -> int:
    """`til sim`'s output for a finished run: the plot, the summary (JSON or text)."""
    from rt_worker.analysis import driveline_validity as dv

    if args.plot:
        from rt_worker.plot import plot_run

        plot_run(result, args.plot)
    s = result.summary
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        cyc = s["cycle"]
        print(f"{s['scenario']}: {s['sim_time_s']:.1f} s simulated in {s['wall_time_s']:.2f} s "
              f"({s['real_time_factor']:.0f}x real time), {s['distance_km']:.3f} km, {s['shifts']} shifts, "
              f"gears {s['gears_used']}, final gear {s['final_gear']}")
        if cyc:
            print(f"  cycle {cyc['name']}: {cyc['violations']} violations ({cyc['violation_time_s']:.1f} s), "
                  f"max error {cyc['max_speed_error_kmh']:.2f} km/h, rms {cyc['rmsse_kmh']:.2f} km/h")
        print(f"  max slip left {s['max_slip']['left']:.3f}, right {s['max_slip']['right']:.3f}; "
              f"energy balance error {100 * s['energy_balance_error']:.4f} %")
        print(f"  driveline validity: {s['driveline']['verdict'].upper()}")
        for line in dv.text(s["driveline"]):
            print(f"    {line}")
        if args.plot:
            print(f"  plot: {args.plot}")
        if getattr(args, "out", None):
            print(f"  archive: {args.out}")
    return 0


def cmd_scenarios(args) -> int:
    from rt_worker import scenario

    for name in scenario.library():
        sc = scenario.load(name)
        print(f"{name:16s} {sc.description}")
    return 0


def cmd_bench(args) -> int:
    from rt_worker.benchmark import run_benchmark

    figures = run_benchmark(cycle_s=args.duration, repeats=args.repeats)
    print(json.dumps(figures, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in figures.items()))
    return 0


def root_parser():
    """The `til` parser and its subcommand list, for this module and for til_cli."""
    p = argparse.ArgumentParser(prog="til", description="Transmission-in-the-loop test cell")
    return p, p.add_subparsers(dest="command", required=True)


def add_commands(sub) -> dict[str, argparse.ArgumentParser]:
    """The worker side's commands; returns the `sim` parser (til_cli gives it the backend's --out)."""
    s = sim_parser = sub.add_parser("sim", help="run a scenario headless in batch")
    s.add_argument("scenario", help="library name (see `til scenarios`) or a scenario YAML file")
    s.add_argument("--cycle", help="put this drive cycle (library name or CSV) into the scenario")
    s.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("--plot", metavar="FILE.png", help="draw the run's overview figure")
    s.set_defaults(func=cmd_sim)
    s = sub.add_parser("scenarios", help="list the scenario library")
    s.set_defaults(func=cmd_scenarios)
    s = sub.add_parser("bench", help="measure step cost, FTP-75 real-time factor, JIT compile and cache")
    s.add_argument("--duration", type=float, default=None, help="simulated FTP-75 seconds (default: all)")
    s.add_argument("--repeats", type=int, default=3, help="runs to take the median of")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_bench)
    etp_commands.add_parser(sub)
    calibration_commands.add_parser(sub)
    worker_commands.add_parser(sub)
    warm.add_parser(sub)
    return {"sim": sim_parser}


def build_parser() -> argparse.ArgumentParser:
    p, sub = root_parser()
    add_commands(sub)
    return p


def main(argv=None, parser: argparse.ArgumentParser | None = None) -> int:
    """Run one command of `parser` (default: the worker side's), bad input as one line and exit code 2."""
    from rt_worker.scenario import ScenarioError

    args = (parser or build_parser()).parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, ParamError, CycleError, FileNotFoundError) as e:
        print(f"til: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as e:  # e.g. a map file that fails validation
        print(f"til: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
