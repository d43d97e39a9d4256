"""`til worker` and `til bench-server` (the parser and the commands)."""

from __future__ import annotations

import json
import sys


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"bench address must be HOST:PORT, got {text!r}")
    return host, int(port)


def _bench_address(args):
    """The UDP bench server's address and the file of the key shared with it."""
    from rt_worker.worker.udp_bench import DEFAULT_ADDRESS, BenchAddress

    host, port = _addr(args.bench_address) if args.bench_address else DEFAULT_ADDRESS[:2]
    return BenchAddress(host, port, args.bench_key_file or DEFAULT_ADDRESS.key_file)


def _peer(text: str | None):
    """--peer HOST[:PORT] as (IPv4 address, port or None): the one sender the bench server hears."""
    if text is None:
        return None
    import socket

    host, colon, port = text.rpartition(":") if ":" in text else (text, "", "")
    if not host or (colon and not port.isdigit()):
        raise ValueError(f"--peer must be HOST or HOST:PORT, got {text!r}")
    try:
        return socket.gethostbyname(host), int(port) if port else None
    except OSError as e:
        raise ValueError(f"--peer {text}: cannot resolve {host!r} ({e})") from None


def cmd_worker(args) -> int:
    from rt_worker.worker import process

    if args.serve:
        from rt_worker.worker import link_keys

        if not args.keys:
            raise ValueError("til worker --serve: give --keys DIR (the backend's worker-keys folder; made there "
                             "on first start): without them anyone could command the bench")
        if args.parent_pid is not None:
            process.die_with_parent(args.parent_pid)
        keys = link_keys.ensure(args.keys)
        with process.InstanceLock(args.lock_file or keys.folder / "worker.lock"):
            server = process.Server(args.command_address, args.trace_address, args.watchdog, args.can,
                                    _bench_address(args), keys=keys)
            print(f"til worker: commands on {server.commands.address}, trace on {args.trace_address} (CURVE, "
                  f"keys in {keys.folder})", file=sys.stderr, flush=True)
            server.serve_forever(args.parent_pid)
        return 0
    if not args.scenario:
        raise ValueError("til worker: give --scenario NAME_OR_FILE (or --serve to take commands from a backend)")
    summary = process.run_standalone(args.scenario, args.clock, args.duration, args.bench, args.can,
                                     _bench_address(args), args.max_lost)
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        t = summary["timing"]
        print(f"{summary['scenario']}: {summary['state']} after {summary['sim_time_s']:.1f} s "
              f"({summary['clock']} clock, {summary['bench']} bench); last event: {summary['events'][-1]['reason']}")
        if summary["clock"] == "realtime":
            print(f"  lateness p50 {t['p50_us']:.0f} us, p99 {t['p99_us']:.0f} us, p99.9 {t['p999_us']:.0f} us, "
                  f"max {t['max_us']:.0f} us, overruns {t['overruns']} of {t['ticks']} ticks")
        print(f"  CAN: ECU {summary['can']['ecu']}, TCU {summary['can']['tcu']}")
    return 0 if summary["state"] == "finished" else 1


def cmd_bench_server(args) -> int:
    from rt_worker.worker import udp_bench
    from rt_worker.worker.can_bus import BusConfig

    can = BusConfig.parse(args.can)
    if args.can_port is not None:
        can = BusConfig(can.interface, can.channel, {**can.options, "port": args.can_port})
    return udp_bench.main(_addr(args.address), args.key_file or udp_bench.DEFAULT_KEY_FILE, can, _peer(args.peer),
                          args.drop_after_ticks, args.link_timeout)


def cmd_worker_bench(args) -> int:
    from rt_worker.worker.benchmark import run_benchmark

    print(json.dumps(run_benchmark(args.duration, args.baseline, args.max_lost), indent=2, default=float))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("worker", help="the real-time worker: one scenario standalone, or --serve a backend")
    s.add_argument("--scenario", help="library name or scenario YAML file (standalone)")
    s.add_argument("--clock", choices=("realtime", "stepped", "batch"), default="realtime",
                   help="realtime: paced at 250 us; stepped: the same loop unpaced; batch: as fast as possible")
    s.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    s.add_argument("--bench", default="inprocess", metavar="NAME",
                   help="bench adapter: inprocess (the simulated plant here), udp (til bench-server or a gateway "
                        "speaking docs/bench-protocol.md), or one an installed package registers in the "
                        "'til.benches' entry-point group")
    s.add_argument("--bench-address", help="HOST:PORT of `til bench-server` (default 127.0.0.1:47600)")
    s.add_argument("--bench-key-file", help="a copy of the bench server's link key (default data/bench.key)")
    s.add_argument("--can", metavar="INTERFACE[:CHANNEL][,KEY=VALUE...]",
                   help="CAN bus for ECU<->TCU, any python-can interface by name, with can.Bus's options: "
                        "socketcan:can0, pcan:PCAN_USBBUS1,bitrate=500000, vector:0,bitrate=500000, kvaser:0, "
                        "udp_multicast (default: virtual in-process; udp_multicast with --bench udp)")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("--serve", action="store_true", help="take commands from a backend over ZeroMQ")
    s.add_argument("--command-address", default="tcp://127.0.0.1:5555")
    s.add_argument("--trace-address", default="tcp://127.0.0.1:5556")
    s.add_argument("--max-lost", type=int, default=8, help="UDP bench replies lost in a row before a fault")
    s.add_argument("--keys", help="--serve: folder of the link's CURVE keys (made if missing; til serve makes "
                                  "DATA/worker-keys); only the backend's key is let in")
    s.add_argument("--lock-file", help="--serve: one worker per lock file (default KEYS/worker.lock)")
    s.add_argument("--parent-pid", type=int, help="--serve: exit (after a safe stop) when this process dies")
    s.add_argument("--watchdog", type=float, default=0.5, help="safe stop after this many seconds without a "
                                                               "message from the backend during a run")
    s.set_defaults(func=cmd_worker)
    s = sub.add_parser("bench-server", help="the SimulatedBench behind a UDP link (and the TCU's CAN node)")
    s.add_argument("--address", default="127.0.0.1:47600", help="HOST:PORT to listen on")
    s.add_argument("--key-file", help="the link key shared with the worker, made (mode 0600) if missing "
                                      "(default data/bench.key)")
    s.add_argument("--peer", help="HOST[:PORT]: the only address heard (default: any key holder between runs, "
                                  "during a run the one that set it up)")
    s.add_argument("--can", default="udp_multicast", metavar="INTERFACE[:CHANNEL][,KEY=VALUE...]",
                   help="the TCU's CAN bus, as til worker --can (never taken from the network)")
    s.add_argument("--can-port", type=int, help="udp_multicast's UDP port (default python-can's)")
    s.add_argument("--drop-after-ticks", type=int, help="fault injection: stop answering after N ticks of a run")
    s.add_argument("--link-timeout", type=float, default=0.2, help="drop a run after this many seconds without "
                                                                   "a tick (the drives' communication-loss reaction)")
    s.set_defaults(func=cmd_bench_server)
    s = sub.add_parser("worker-bench", help="lateness of 60 s real-time FTP-75 runs (in-process and UDP bench)")
    s.add_argument("--duration", type=float, default=60.0, help="real-time seconds per run")
    s.add_argument("--baseline", type=float, default=20.0, help="seconds of the no-work pacing baseline")
    s.add_argument("--max-lost", type=int, default=4000, help="UDP replies lost in a row before a fault")
    s.set_defaults(func=cmd_worker_bench)
