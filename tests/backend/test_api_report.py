"""GET /api/runs/{id}/report on a real short batch run: one self-contained page with every section, the
provenance, units and one SVG plot per main channel group; 404 for an unknown run, 409 while one runs."""

from __future__ import annotations

import re

import pytest

from backend.services.report_plots import PLOTS
from backend.services.runs import software_version
from rt_worker.signals import by_name

SECTIONS = ("identity", "summary", "validity", "events", "plots")


@pytest.fixture(scope="module")
def finished(backend):
    r = backend.client().post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 60})
    assert r.status_code == 201, r.text
    run = backend.wait_run(r.json()["id"], timeout_s=900)
    assert run["state"] == "finished", run["reason"]
    return run


def path_points(svg: str) -> int:
    """The most points of one <path> of the SVG (its move/line commands)."""
    return max(len(re.findall(r"[ML]\s", d)) for d in re.findall(r'<path d="([^"]*)"', svg))


def test_report_of_a_finished_run_has_its_sections_provenance_units_and_plots(backend, finished):
    r = backend.client().get(f"/api/runs/{finished['id']}/report")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/html")
    page = r.text
    assert re.findall(r"<section id='(\w+)'>", page) == list(SECTIONS)
    assert finished["parameter_set_sha256"] in page and len(finished["parameter_set_sha256"]) == 64
    assert f"<th>software version</th><td>{software_version()}</td>" in page
    for text in ("ftp75", "finished".upper(), "end of scenario; at rest", "inprocess", "EPA validity",
                 "half-shaft torque oscillation", "Shift quality", "stopping → finished"):
        assert text in page, text
    s = finished["summary"]
    assert f"{s['distance_km']:.3f} km" in page and f"{s['sim_time_s']:.2f} s" in page
    assert f"{s['cycle']['max_speed_error_kmh']:.2f} km/h" in page
    for it in s["driveline"]["items"]:
        assert f"{it['limit']:.3f} {it['unit']}" in page, it["name"]
    assert s["shifts_detail"] and page.count("up 1→2") == 1 and "jerk p-p [m/s³]" in page
    # self-contained: no script, no stylesheet or image to fetch; links only to ids inside the page
    assert "<script" not in page and "<link" not in page and "<img" not in page
    assert all(ref.startswith("#") for ref in re.findall(r'(?:src|href)="([^"]*)"', page))
    figures = re.findall(r"<figure data-plot='([^']*)'>(.*?)</figure>", page, re.S)
    assert [t for t, _ in figures] == [p[0] for p in PLOTS]
    for (title, quantity, channels, _), (_, svg) in zip(PLOTS, figures, strict=True):
        assert svg.startswith("<svg") and svg.count("<svg") == 1, title
        assert path_points(svg) > 10, title
        assert "simulation time [s]" in svg and all(ch in svg for ch in channels[1:]), title
        assert f"{quantity} [{by_name(channels[0]).unit}]" in svg, title  # e.g. speed [km/h], torque [N m]


def test_report_of_an_unknown_run_is_a_404_and_of_an_active_one_a_409(backend, finished):
    c = backend.client()
    r = c.get("/api/runs/no-such-run/report")
    assert r.status_code == 404 and r.json()["detail"] == "no run 'no-such-run'"
    r = c.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 600})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    try:
        r = c.get(f"/api/runs/{run_id}/report")
        assert r.status_code == 409, r.text
        assert "its archive is written when it ends" in r.json()["detail"]
    finally:
        c.post(f"/api/runs/{run_id}/stop")
        backend.wait_run(run_id)
    assert backend.client(None).get(f"/api/runs/{finished['id']}/report").status_code == 401
