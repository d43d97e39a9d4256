"""`til`: the one command line, above both packages. The worker side's commands come from rt_worker.cli; the
ones that need the backend are added here (`til serve`, `til backend-bench`, `til sim --out FILE.mcap`), so
that rt_worker never imports backend."""

from __future__ import annotations

import argparse

from rt_worker import cli


def cmd_sim(args) -> int:
    """`til sim`; with --out the run goes through the worker's loop into the backend's MCAP archive."""
    if not args.out:
        return cli.cmd_sim(args)
    from backend.services.record import record
    from rt_worker import scenario

    if not args.out.endswith(".mcap"):
        raise ValueError(f"--out {args.out}: the archive is an MCAP file (FILE.mcap)")
    sc = scenario.load(args.scenario)
    if args.cycle:
        sc = sc.model_copy(update={"cycle": args.cycle, "profile": None})
    _, result = record(sc, args.out, args.duration)
    return cli.report_sim(args, result)


def build_parser() -> argparse.ArgumentParser:
    from backend import serve

    p, sub = cli.root_parser()
    sim = cli.add_commands(sub)["sim"]
    sim.add_argument("--out", metavar="FILE.mcap", help="also archive the run at the worker's full rate, in the "
                                                       "backend's MCAP format (through the worker's loop)")
    sim.set_defaults(func=cmd_sim)
    serve.add_parser(sub)
    return p


def main(argv=None) -> int:
    return cli.main(argv, build_parser())
