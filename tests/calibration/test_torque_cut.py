"""The torque-cut calibration on a reduced grid (2 upshifts x 2 pedals, REDUCED_SEARCH), on a copy of the
reference parameter set with the hand-set stand-in table (so the tests do not depend on whether a calibrated
table has been applied to the reference set; nothing under maps/ is written)."""

import json
import shutil
import threading

import pytest

from rt_worker import cli, paramset
from rt_worker.calibration import REDUCED_SEARCH, CalibrationError, Cancelled, apply, calibrate, read_provenance
from rt_worker.calibration import torque_cut as tc
from rt_worker.params import PARAMS_DIR, ParamError

PEDALS = [0.4, 0.6]
SHIFTS = ["1-2", "2-3"]


STAND_IN = {"_comment": "hand-set stand-in (rows 1-2..5-6)", "pedal": [0.2, 0.4, 0.6, 0.8, 1.0],
            "depth_frac": [[0.3] * 5] * 5, "start_s": [[0.0] * 5] * 5, "ramp_out_s": [[0.1] * 5] * 5}


@pytest.fixture(scope="module")
def param_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("params") / "calib"
    shutil.copytree(PARAMS_DIR / "reference", d)
    (d / "torque_cut.json").write_text(json.dumps(STAND_IN, indent=2) + "\n")
    return d


@pytest.fixture(scope="module")
def pool_result(param_set):
    return calibrate(PEDALS, SHIFTS, param_set=str(param_set), workers=2, search=REDUCED_SEARCH)


def test_calibrated_beats_no_cut_and_stand_in(pool_result):
    w = tc.CostWeights()
    assert [(c["shift"], c["pedal"]) for c in pool_result["cases"]] == [(s, p) for s in SHIFTS for p in PEDALS]
    for c in pool_result["cases"]:
        where = f"{c['shift']} at {c['pedal']}"
        assert c["cost_calibrated"] < c["cost_no_cut"], where
        assert c["cost_calibrated"] < c["cost_standin"], where
        assert c["flare_rpm"] <= w.flare_max_rpm, where
        assert not c["tie_up"] and c["tie_up_nm"] <= c["tie_up_threshold_nm"], where
        assert c["calibrated"]["depth_frac"] > 0.0, where            # a cut pays off on a power-on upshift
        assert abs(c["shift_speed_kmh"] - c["line_speed_kmh"]) < 1.0, where   # shifted at the map's line
        # the case run with the whole calibrated table reproduces what the search found
        assert c["cost_calibrated"] == c["search_best_cost"], where
        assert c["evaluations"] <= REDUCED_SEARCH.max_evals


def test_table_has_the_ecu_format_and_keeps_uncovered_cells(pool_result, param_set):
    base = paramset.load_components(param_set)[1]["torque_cut"]
    t = pool_result["table"]
    assert set(t) == {"pedal", "depth_frac", "start_s", "ramp_out_s"}
    assert t["pedal"] == base["pedal"]            # the grid's pedals are breakpoints already
    cal = {(c["shift"], c["pedal"]): c["calibrated"] for c in pool_result["cases"]}
    for r, shift in enumerate(tc.SHIFTS):
        for j, p in enumerate(t["pedal"]):
            for k in tc.KEYS:
                want = cal[(shift, p)][k] if (shift, p) in cal else base[k][r][j]
                assert t[k][r][j] == want, (shift, p, k)


def test_assemble_adds_grid_pedals_as_breakpoints():
    base = {k: STAND_IN[k] for k in ("pedal", *tc.KEYS)}
    point = {"depth_frac": 0.5, "start_s": 0.01, "ramp_out_s": 0.2}
    t = tc.assemble_table(base, {("3-4", 0.5): point})
    assert t["pedal"] == sorted(base["pedal"] + [0.5])
    j = t["pedal"].index(0.5)
    assert [t[k][2][j] for k in tc.KEYS] == [0.5, 0.01, 0.2]
    assert t["depth_frac"][0][j] == pytest.approx(0.3)          # other rows: the base, interpolated


def test_apply_writes_atomically_a_table_the_loader_reads(pool_result, param_set, tmp_path):
    target = tmp_path / "torque_cut.json"
    path = apply(pool_result, out=target)
    assert path == target
    assert not list(tmp_path.glob(".*tmp"))                       # no temp file left behind
    doc = json.loads(target.read_text())
    for k in ("pedal", *tc.KEYS):
        assert doc[k] == pool_result["table"][k]
    prov = read_provenance(target)
    assert prov["tool"] == "til calibrate torque-cut" and prov["date"] and prov["software"]["version"]
    assert prov["search"]["max_evals"] == REDUCED_SEARCH.max_evals
    assert [(c["shift"], c["pedal"]) for c in prov["cases"]] == [(s, p) for s in SHIFTS for p in PEDALS]
    # the parameter loader takes the written file as the set's table
    set2 = tmp_path / "set2"
    shutil.copytree(param_set, set2)
    shutil.copy(target, set2 / "torque_cut.json")
    cut = paramset.load(set2).model.cut
    assert cut.depth_frac.tolist() == pool_result["table"]["depth_frac"]


def test_write_failure_leaves_the_file(tmp_path):
    target = tmp_path / "torque_cut.json"
    target.write_text(json.dumps(STAND_IN))
    before = target.read_bytes()
    bad = {**STAND_IN, "depth_frac": [[1.5] * 5] * 5}                 # out of the ECU's range
    with pytest.raises(ParamError):
        tc.write_table(bad, target, {"tool": "test"})
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["torque_cut.json"]


def test_failed_calibration_leaves_the_table(param_set, capsys):
    table = param_set / "torque_cut.json"
    before = table.read_bytes()
    # pedal 0: a power-off upshift, the TCU never asks for a cut
    with pytest.raises(CalibrationError, match="power-off"):
        calibrate([0.0, 0.4], ["1-2"], param_set=str(param_set), workers=1, search=REDUCED_SEARCH)
    rc = cli.main(["calibrate", "torque-cut", "--pedals", "0.0", "--shifts", "1-2", "--workers", "1",
                   "--search", "reduced", "--params", str(param_set)])
    assert rc == 1 and "power-off" in capsys.readouterr().err
    assert table.read_bytes() == before


@pytest.mark.parametrize("how", ["event", "callable", "before"])
def test_cancelled_calibration_leaves_the_table(param_set, how):
    table = param_set / "torque_cut.json"
    before = table.read_bytes()
    stop = threading.Event()
    seen = []

    def progress(done, total):
        seen.append((done, total))
        stop.set()                     # cancel once the first case is done

    if how == "before":
        stop.set()
    cancel = stop if how != "callable" else stop.is_set
    with pytest.raises(Cancelled):
        calibrate(PEDALS, SHIFTS, param_set=str(param_set), workers=2, search=REDUCED_SEARCH, progress=progress,
                  cancel=cancel)
    assert table.read_bytes() == before
    assert len(seen) == (0 if how == "before" else 1)
    assert not list(param_set.glob(".*tmp"))


def test_dask_gives_the_same_table(pool_result, param_set):
    import distributed  # a dependency: the test must not skip where it is missing

    seen = []
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as cl:
        r = calibrate(PEDALS, SHIFTS, param_set=str(param_set), cluster=cl, search=REDUCED_SEARCH,
                      progress=lambda d, n: seen.append((d, n)))
    assert r["engine"].startswith("dask:")
    assert json.dumps(r["table"]) == json.dumps(pool_result["table"])     # bit-identical floats
    assert [c["cost_calibrated"] for c in r["cases"]] == [c["cost_calibrated"] for c in pool_result["cases"]]
    assert seen[-1] == (4, 4)


def test_cli_json(param_set, tmp_path, capsys):
    out, png = tmp_path / "cut.json", tmp_path / "report.png"
    before = (param_set / "torque_cut.json").read_bytes()
    rc = cli.main(["calibrate", "torque-cut", "--pedals", "0.6", "--shifts", "2-3", "--workers", "1", "--search",
                   "reduced", "--params", str(param_set), "--out", str(out), "--report", str(png), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    for k in ("wall_time_s", "cases", "table", "per_shift", "written", "engine"):
        assert k in res
    (case,) = res["cases"]
    for k in ("shift", "pedal", "cost_no_cut", "cost_standin", "cost_calibrated", "flare_rpm", "tie_up", "calibrated"):
        assert k in case
    assert (case["shift"], case["pedal"]) == ("2-3", 0.6)
    assert res["written"] == str(out) and json.loads(out.read_text())["pedal"] == res["table"]["pedal"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (param_set / "torque_cut.json").read_bytes() == before    # --out: the set's table untouched


def test_cli_rejects_a_bad_grid(capsys):
    assert cli.main(["calibrate", "torque-cut", "--shifts", "6-7", "--dry-run"]) == 2
    assert "shifts" in capsys.readouterr().err
    assert cli.main(["calibrate", "torque-cut", "--pedals", "1.5", "--dry-run"]) == 2


def test_cost_punishes_flare_and_tie_up_hard():
    w = tc.CostWeights()
    ref = {"torque_nm": 500.0, "energy_j": 5000.0, "duration_s": 1.0}
    m = {"dip_nm": 50.0, "overshoot_nm": 50.0, "jerk_pp_mps3": 20.0, "clutch_energy_j": 5000.0, "duration_s": 1.0,
         "cut_recovery_s": 0.0, "flare_rpm": 0.0, "tie_up_nm": 0.0, "tie_up_threshold_nm": 125.0}
    c0, terms = tc.shift_cost(m, ref, w)
    assert c0 == pytest.approx(0.2 + 0.2 + 2.0 + 1.0 + 1.0)
    c_flare, _ = tc.shift_cost({**m, "flare_rpm": 2 * w.flare_max_rpm}, ref, w)
    c_tie, _ = tc.shift_cost({**m, "tie_up_nm": 250.0}, ref, w)
    # past its threshold either costs more than the whole of a bad-but-clean shift
    worse, _ = tc.shift_cost({**m, "dip_nm": 500.0, "overshoot_nm": 500.0, "jerk_pp_mps3": 100.0}, ref, w)
    assert c_flare > worse + 50 and c_tie > worse + 50


def test_search_runs_resume_the_shift_bit_for_bit(param_set):
    """The search continues a copy of the run up to the shift; it must be the run from t = 0 exactly."""
    import copy

    import numpy as np

    case = tc._Case(str(param_set), "2-3", 0.6, REDUCED_SEARCH)
    for depth, ramp in ((0.0, 0.0), (0.55, 0.2), (1.0, 0.6)):
        t = copy.deepcopy(case.table)
        t["depth_frac"][1], t["ramp_out_s"][1] = [depth] * 5, [ramp] * 5
        a, b = case.run(t, keep_trace=True), case.run(t, keep_trace=True, resume=True)
        ta, tb = a.pop("_trace"), b.pop("_trace")
        assert a == b
        assert np.array_equal(ta.view(np.float64), tb.view(np.float64), equal_nan=True)


def test_every_upshift_beats_no_cut_and_stand_in_without_flare_or_tie_up(param_set):
    """All five upshifts with the full search, at the two ends of the low-to-mid pedal range where the start-up
    ringing and the weak hand-over torque made it hardest (the full 5 x 5 grid is the benchmark's)."""
    w = tc.CostWeights()
    r = calibrate([0.2, 0.8], None, param_set=str(param_set), workers=2)
    assert sorted({c["shift"] for c in r["cases"]}) == ["1-2", "2-3", "3-4", "4-5", "5-6"]
    for c in r["cases"]:
        where = f"{c['shift']} at {c['pedal']}"
        assert c["cost_calibrated"] < c["cost_no_cut"] and c["cost_calibrated"] < c["cost_standin"], where
        assert c["flare_rpm"] <= w.flare_max_rpm and not c["tie_up"], where
