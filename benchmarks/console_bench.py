"""Console live-view benchmark: chart updates per second and the page's JS heap over a real-time run.

    python benchmarks/console_bench.py [--duration 60] [--port 0] [--chromium /usr/bin/chromium]

Starts `til serve` on a temporary data folder (its own worker), warms the worker up with a 0.5 s real-time
run (the first run after a change to rt_worker compiles), opens the console in headless Chromium, logs in
with the admin token, starts a real-time ftp75 of --duration s from the page at the default charts, and
samples once a second the page's counters (window.__til.stats: chartUpdates = redraw passes that drew new
buckets) and its JS heap (CDP Performance.getMetrics JSHeapUsedSize; after a forced GC at the start, middle
and end, so garbage not yet collected does not read as growth). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from playwright.sync_api import sync_playwright


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def til_command() -> list[str]:
    exe = Path(sys.executable).parent / "til"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("til")
    if found:
        return [found]
    raise SystemExit("console_bench: the `til` command is not installed (pip install -e .)")


def wait_backend(url: str, data: Path, proc: subprocess.Popen, timeout_s: float = 120) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"console_bench: til serve exited with {proc.returncode}")
        try:
            h = httpx.get(f"{url}/api/health", timeout=2).json()
            token = data / "admin-token"
            if h["worker"]["connected"] and token.exists():
                return token.read_text().strip()
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise SystemExit("console_bench: the backend did not come up")


def wait_run(api: httpx.Client, run_id: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = api.get(f"/api/runs/{run_id}").json()
        if run["state"] in ("finished", "aborted", "faulted", "failed"):
            return run
        time.sleep(0.2)
    raise SystemExit(f"console_bench: run {run_id} did not end in {timeout_s} s")


def heap(cdp, gc: bool = False) -> float:
    if gc:
        cdp.send("HeapProfiler.collectGarbage")
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    return metrics["JSHeapUsedSize"] / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="real-time ftp75 seconds (default 60)")
    ap.add_argument("--port", type=int, default=0, help="backend port (default: a free one)")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()

    data = Path(tempfile.mkdtemp(prefix="til-console-bench-"))
    port = args.port or free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(data / "serve.log", "w")  # noqa: SIM115 - open for the server's whole life
    proc = subprocess.Popen([*til_command(), "serve", "--data", str(data), "--port", str(port)], stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    out: dict = {"duration_s": args.duration, "cpu_count": os.cpu_count()}
    try:
        token = wait_backend(url, data, proc)
        api = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60)
        t0 = time.monotonic()
        r = api.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 0.5})
        r.raise_for_status()
        wait_run(api, r.json()["id"], 900)
        out["warmup_s"] = round(time.monotonic() - t0, 1)

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, headless=True)
            out["chromium"] = browser.version
            page = browser.new_page(viewport={"width": 1600, "height": 1100})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            cdp = page.context.new_cdp_session(page)
            cdp.send("Performance.enable")
            page.goto(f"{url}/#live")
            page.fill("#login-token", token)
            page.click("#login-submit")
            page.wait_for_selector("#link-badge.link-open", timeout=30_000)
            page.select_option("#run-scenario", "ftp75")
            page.check("input[name=run-clock][value=realtime]")
            page.fill("#run-duration", f"{args.duration:g}")
            page.click("#run-start")
            page.wait_for_selector("#live-state[data-state=running]", timeout=300_000)
            out["channels"] = len(page.evaluate("() => window.__til.stats.subscribed"))
            out["charts"] = page.locator("#charts .chart-card").count()

            samples = []
            heap_gc = {"start": heap(cdp, gc=True)}
            start = time.monotonic()
            mid_done = False
            while True:
                time.sleep(1.0)
                st = page.evaluate("() => ({...window.__til.stats, "
                                   "state: document.querySelector('#live-state').dataset.state})")
                samples.append({"t": time.monotonic() - start, "updates": st["chartUpdates"], "frames": st["frames"],
                                "points": st["points"], "heap_mb": heap(cdp), "state": st["state"]})
                if not mid_done and samples[-1]["t"] >= args.duration / 2:
                    heap_gc["middle"] = heap(cdp, gc=True)
                    mid_done = True
                if st["state"] != "running" or samples[-1]["t"] > args.duration + 30:
                    break
            # the last second is the run's end (stopping): its rate is no steady-state figure
            running = [s for s in samples if s["state"] == "running"]
            heap_gc["end"] = heap(cdp, gc=True)
            pairs = list(zip(running, running[1:], strict=False))
            rates = [(b["updates"] - a["updates"]) / (b["t"] - a["t"]) for a, b in pairs]
            frates = [(b["frames"] - a["frames"]) / (b["t"] - a["t"]) for a, b in pairs]
            final = page.evaluate("() => ({...window.__til.stats})")
            run_id = page.locator("#live-run-id").text_content()
            browser.close()

        run = wait_run(api, run_id, 120)
        out.update({
            "updates_per_s_median": round(statistics.median(rates), 1) if rates else None,
            "updates_per_s_p10": round(sorted(rates)[len(rates) // 10], 1) if rates else None,
            "updates_per_s_min": round(min(rates), 1) if rates else None,
            "frames_per_s_median": round(statistics.median(frates), 1) if frates else None,
            "seconds_sampled": len(rates),
            "heap_used_mb_after_gc": {k: round(v, 2) for k, v in heap_gc.items()},
            "heap_used_mb_samples": {"start": round(samples[0]["heap_mb"], 2),
                                     "middle": round(samples[len(samples) // 2]["heap_mb"], 2),
                                     "end": round(samples[-1]["heap_mb"], 2),
                                     "max": round(max(s["heap_mb"] for s in samples), 2)},
            "points_per_series": final["points"],
            "frames_dropped": final["serverFramesDropped"] + final["seqGaps"],
            "page_errors": errors,
            "run": {"id": run["id"], "state": run["state"], "reason": run["reason"],
                    "lateness_p99_us": (run.get("summary") or {}).get("timing", {}).get("p99_us")},
        })
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # its own session: the server and the worker it spawned
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        log.close()
        shutil.rmtree(data, ignore_errors=True)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
