"""`til calibrate torque-cut` and `til calibrate bench` (the parser and the commands; heavy imports are lazy)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time

EXIT_FAILED = 1
EXIT_CANCELLED = 130


def _err(msg: str) -> None:
    print(f"til: error: {msg}", file=sys.stderr)


def cmd_torque_cut(args) -> int:
    from rt_worker.calibration import batch, report
    from rt_worker.calibration import torque_cut as tc

    t0 = time.perf_counter()
    search = tc.REDUCED_SEARCH if args.search == "reduced" else tc.SearchSettings()
    if args.max_evals is not None:
        search = dataclasses.replace(search, max_evals=args.max_evals)
    try:
        result = tc.calibrate(args.pedals, args.shifts, param_set=args.params, workers=args.workers,
                              cluster=args.cluster, progress=batch.stderr_progress, search=search)
        if args.report:
            report.write_report(result, args.report)
        # a result is data: written only where --out says (maps/params/<set>/ is source, often read-only)
        written = tc.apply(result, out=args.out) if args.out and not args.dry_run else None
    except tc.CalibrationError as e:
        _err(f"{e} (the table was not written)")
        return EXIT_FAILED
    except (batch.Cancelled, KeyboardInterrupt):
        _err("calibration cancelled (the table was not written)")
        return EXIT_CANCELLED
    out = {"wall_time_s": round(time.perf_counter() - t0, 2),
           "calibration_wall_time_s": round(result["wall_time_s"], 2),
           "engine": result["engine"], "parameter_set": result["parameter_set"],
           "written": str(written) if written else None, "report": args.report,
           "pedals": result["pedals"], "shifts": result["shifts"], "cases": result["cases"],
           "per_shift": result["per_shift"], "table": result["table"]}
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=False))
        return 0
    print("\n".join(report.summary_lines(result)))
    print(f"  table: {written}" if written else
          f"  table: not written (give --out PATH; --out maps/params/{args.params}/torque_cut.json replaces the set's)")
    if args.report:
        print(f"  report: {args.report}")
    return 0


def cmd_bench(args) -> int:
    from rt_worker.calibration.benchmark import run_benchmark

    figures = run_benchmark(workers=args.workers, dask=not args.no_dask, micro_tasks=args.micro_tasks)
    print(json.dumps(figures, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in figures.items()))
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="calibration jobs over batches of simulations (ECU torque cut)")
    cal = p.add_subparsers(dest="calibrate_command", required=True)
    s = cal.add_parser("torque-cut", help="calibrate the ECU's upshift torque cut (depth, start, ramp-out per "
                                          "shift and pedal); the table is written only with --out")
    s.add_argument("--pedals", type=float, nargs="+", metavar="P",
                   help="pedal grid 0..1 (default: the table's pedal breakpoints)")
    s.add_argument("--shifts", nargs="+", metavar="G-H", help="upshifts 1-2 .. 5-6 (default: all five)")
    eng = s.add_mutually_exclusive_group()
    eng.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    eng.add_argument("--cluster", metavar="ADDRESS", help="run on a Dask scheduler, e.g. tcp://HOST:8786")
    s.add_argument("--params", default="reference", metavar="SET",
                   help="parameter set (name under maps/params or a folder; default: %(default)s)")
    s.add_argument("--out", metavar="PATH", help="write the table here (atomically). Without it nothing is "
                                                 "written: the result is printed and the table not applied. "
                                                 "--out maps/params/SET/torque_cut.json replaces the set's table "
                                                 "in the source tree; a backend applies results as overlays in "
                                                 "its data folder (POST /api/calibrations/{id}/apply)")
    s.add_argument("--dry-run", action="store_true", help="calibrate and report, write no table, not even to --out")
    s.add_argument("--report", metavar="FILE.png", help="draw the report figure")
    s.add_argument("--search", choices=("full", "reduced"), default="full",
                   help="search size: full (default) or reduced (a quick check)")
    s.add_argument("--max-evals", type=int, help="simulations per case (overrides the search's budget)")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.set_defaults(func=cmd_torque_cut)
    s = cal.add_parser("bench", help="time a full torque-cut calibration on 1 and 2 local workers and through "
                                     "a Dask LocalCluster")
    s.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local pool sizes to time")
    s.add_argument("--no-dask", action="store_true", help="skip the Dask figures")
    s.add_argument("--micro-tasks", type=int, default=200, help="tiny tasks for the per-task overhead figures")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_bench)
