"""`til etp synth` and `til etp identify` (the parser and the two commands)."""

from __future__ import annotations

import json
import sys
import time


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_synth(args) -> int:
    from rt_worker.etp import rig

    t0 = time.perf_counter()
    settings = rig.RigSettings(cycles=args.cycles, seed=args.seed)

    def progress(i, n, name):
        if sys.stderr.isatty() or i == n or i % 20 == 0:
            _say(f"  [{i:3d}/{n}] {name}")

    paths = rig.synth_campaign(args.out, args.format, settings, progress=progress)
    size = sum(p.stat().st_size for p in paths) / 1e6
    print(f"wrote {len(paths)} recordings ({size:.0f} MB, {args.format}) to {args.out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_identify(args) -> int:
    from rt_worker.etp import pipeline

    t0 = time.perf_counter()
    result = pipeline.identify_directory(args.data_dir, args.params, skip_bad=args.skip_bad,
                                         progress=None if args.json else _say)
    pipeline.write_outputs(result, args.out, args.report)
    wall = time.perf_counter() - t0
    res = result.provenance["residuals"]
    held = res["held_out"]
    out = {
        "map": str(args.out), "report": args.report, "n_basis": result.fit_summary["n_basis"],
        "points_fit": sum(1 for p in result.points if p.role == "fit" and p.misfire_cylinder == 0),
        "points_held_out": held["points"],
        "points_misfire": sum(1 for p in result.points if p.misfire_cylinder > 0),
        "points_rejected": len(result.rejected),
        "nrmse_held_out": {"max": held.get("nrmse_max"), "mean": held.get("nrmse_mean"),
                           "worst_point": held.get("worst_point")},
        "order_amplitude_error": held.get("order_amplitude_error"),
        "order_phase_error_deg": held.get("order_phase_error_deg"),
        "nrmse_fit": {"max": res["fit_points"].get("nrmse_max"), "mean": res["fit_points"].get("nrmse_mean")},
        "nrmse_misfire_held_out": {"max": res["misfire_held_out"].get("nrmse_max"),
                                   "mean": res["misfire_held_out"].get("nrmse_mean")},
        "wall_time_s": round(wall, 2),
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"wrote {args.out}: {out['n_basis']} basis maps from {out['points_fit']} fit points "
          f"(+{out['points_misfire']} misfire recordings) in {wall:.1f} s")
    if held["points"]:
        print(f"  held out ({held['points']} points): NRMSE max {100 * held['nrmse_max']:.2f} %, "
              f"mean {100 * held['nrmse_mean']:.2f} % (worst {held['worst_point']})")
        for o in ("2", "4", "6"):
            a, p = held["order_amplitude_error"][o], held["order_phase_error_deg"][o]
            print(f"  order {o}: amplitude error max {100 * a['max']:.2f} %, phase error max {p['max']:.2f} deg "
                  f"({a['points_judged']} points with a significant order {o})")
    for r in result.rejected:
        print(f"  left out: {r}")
    if args.report:
        print(f"  report: {args.report}")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("etp", help="engine torque pulse: stand-in data, identification of the crank-angle maps")
    etp = p.add_subparsers(dest="etp_command", required=True)
    s = etp.add_parser("synth", help="write the measurement stand-in's recordings (100 kHz, one file a point)")
    s.add_argument("--out", default="data/etp-standin", help="directory to write (default: %(default)s)")
    s.add_argument("--format", choices=("mf4", "csv"), default="mf4")
    s.add_argument("--cycles", type=int, default=12, help="whole 720-deg cycles per recording")
    s.add_argument("--seed", type=int, default=2026)
    s.set_defaults(func=cmd_synth)
    s = etp.add_parser("identify", help="identify ETP maps from a directory of recordings (CSV or MF4)")
    s.add_argument("data_dir")
    s.add_argument("--out", required=True, metavar="MAP.json", help="map file to write (the bench model's format)")
    s.add_argument("--report", metavar="FILE.png", help="draw measured vs reconstructed at held-out points")
    s.add_argument("--params", default="reference", help="parameter set giving the engine geometry")
    s.add_argument("--skip-bad", action="store_true", help="leave rejected recordings out instead of stopping")
    s.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    s.set_defaults(func=cmd_identify)
    s = etp.add_parser("bench", help="measure the wall time of identifying the full stand-in campaign")
    s.add_argument("--repeats", type=int, default=3)
    s.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    """Wall time of `til etp identify --report` on the full default campaign: synth once, identify
    `repeats` times, median (the first run finds less of the files in the page cache)."""
    import statistics
    import tempfile

    from rt_worker.benchmark import machine_info
    from rt_worker.etp import pipeline, rig

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = rig.synth_campaign(f"{tmp}/data", "mf4")
        synth_s = time.perf_counter() - t0
        walls = []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            result = pipeline.identify_directory(f"{tmp}/data")
            pipeline.write_outputs(result, f"{tmp}/maps.json", f"{tmp}/report.png")
            walls.append(time.perf_counter() - t0)
            _say(f"  identify run {i + 1}/{args.repeats}: {walls[-1]:.2f} s")
    figures = {
        "etp_recordings": len(paths),
        "etp_synth_s": round(synth_s, 2),
        "etp_identify_wall_s_median": round(statistics.median(walls), 2),
        "etp_identify_wall_s_runs": [round(w, 2) for w in walls],
        "etp_held_out_nrmse_max": round(result.provenance["residuals"]["held_out"]["nrmse_max"], 4),
        "machine": machine_info(),
    }
    print(json.dumps(figures, indent=2))
    return 0
