"""Parameters as data: a typo or a value out of range is an error naming the file, key and range."""

import json
import shutil

import pytest

from rt_worker import paramset
from rt_worker.params import PARAMS_DIR, ParamError


@pytest.fixture
def copy_set(tmp_path):
    dst = tmp_path / "variant"
    shutil.copytree(PARAMS_DIR / "reference", dst)
    return dst


def edit(folder, stem, fn):
    path = folder / f"{stem}.json"
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))
    return path


def test_reference_set_loads():
    ps = paramset.load("reference")
    assert ps.model.engine.inertia_kg_m2 == 0.18
    assert len(ps.sha256) == 64


def test_unknown_key_is_an_error(copy_set):
    path = edit(copy_set, "engine", lambda d: d.update(inertia_kgm2=0.2))
    with pytest.raises(ParamError, match=f"{path}.*unknown key 'inertia_kgm2'"):
        paramset.load(copy_set)


def test_missing_key_is_an_error(copy_set):
    path = edit(copy_set, "vehicle", lambda d: d.pop("mass_kg"))
    with pytest.raises(ParamError, match=f"{path}.*missing key 'mass_kg'"):
        paramset.load(copy_set)


def test_out_of_range_names_range(copy_set):
    path = edit(copy_set, "gearbox", lambda d: d.update(final_drive=12.0))
    with pytest.raises(ParamError, match=rf"{path}.*'final_drive' = 12.*allowed \[1.5, 8\]"):
        paramset.load(copy_set)


def test_table_entry_out_of_range(copy_set):
    path = edit(copy_set, "engine", lambda d: d["full_load_torque_nm"].__setitem__(3, -5))
    with pytest.raises(ParamError, match=rf"{path}.*'full_load_torque_nm'\[3\] = -5"):
        paramset.load(copy_set)


def test_override_validated():
    with pytest.raises(ParamError, match="out of range"):
        paramset.load("reference", {"engine.inertia_kg_m2": 50.0})
    with pytest.raises(ParamError, match="unknown key"):
        paramset.load("reference", {"engine.inertia": 0.2})
