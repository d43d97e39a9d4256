"""`til serve`: the backend (uvicorn) with its worker; the console at http://HOST:PORT/."""

from __future__ import annotations


def cmd_serve(args) -> int:
    import uvicorn

    from backend.app import create_app
    from backend.settings import Settings

    overrides = {k: v for k, v in {
        "data_dir": args.data, "port": args.port, "host": args.host,
        "worker_command_address": args.worker_command_address, "worker_trace_address": args.worker_trace_address,
        "rerun_live": args.rerun_live or None, "database_url": args.database_url,
    }.items() if v is not None}
    if bool(args.worker_command_address) != bool(args.worker_trace_address):
        raise ValueError("til serve: give both --worker-command-address and --worker-trace-address, or neither")
    settings = Settings(**overrides)
    print(f"til serve: data in {settings.data_dir.resolve()}, console at http://{settings.host}:{settings.port}/",
          flush=True)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")
    return 0


def cmd_bench(args) -> int:
    import json

    from backend.benchmark import run_benchmark

    print(json.dumps(run_benchmark(args.live, args.archive, not args.no_full_ftp75), indent=2))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("serve", help="the backend: REST API, live WebSocket, archives, console; spawns the worker")
    s.add_argument("--data", help="data folder: catalog, run archives, admin token (default ./data)")
    s.add_argument("--port", type=int, help="HTTP port (default 8000)")
    s.add_argument("--host", help="bind address (default 127.0.0.1)")
    s.add_argument("--database-url", help="SQLAlchemy URL (default: sqlite in the data folder)")
    s.add_argument("--worker-command-address", help="a remote worker's command socket (tcp://HOST:5555); "
                                                    "default: spawn a worker here")
    s.add_argument("--worker-trace-address", help="the remote worker's trace socket (tcp://HOST:5556)")
    s.add_argument("--rerun-live", action="store_true", help="stream runs to a rerun server on 127.0.0.1 as well")
    s.set_defaults(func=cmd_serve)
    s = sub.add_parser("backend-bench", help="archive cost and size, live latency, API latency under load")
    s.add_argument("--live", type=float, default=30.0, help="seconds of each real-time run with WebSocket clients")
    s.add_argument("--archive", type=float, default=30.0, help="simulated seconds for the archive cost")
    s.add_argument("--no-full-ftp75", action="store_true", help="skip archiving the whole FTP-75 (size figure)")
    s.set_defaults(func=cmd_bench)
