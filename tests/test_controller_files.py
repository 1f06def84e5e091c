import math
from pathlib import Path

import pytest
import yaml

from movexd.controller import ControllerFileError, ControllerSpec, load_controller
from movexd.controller.files import save_controller, to_document

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "config" / "controllers"


def _write(tmp_path, doc, name="c.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _doc(mode="wop", **terms):
    spec = ControllerSpec(mode, {"c_lin": -0.5, "g_lin": 0.1, **terms}, {"note": "test"})
    return to_document(spec)


def test_round_trip_is_exact(tmp_path):
    spec = ControllerSpec("phi", {"c_lin": 0.1 + 0.2, "p_sing": -1 / 3, "d_visc": -0.01},
                          {"tool": "test"})
    p = tmp_path / "x.yaml"
    save_controller(spec, p, header="hello")
    back = load_controller(p)
    assert back.coefficients["c_lin"] == 0.1 + 0.2 and back.coefficients["p_sing"] == -1 / 3
    assert back.mode == "phi" and back.needs_imu and back.provenance == {"tool": "test"}
    assert p.read_text().startswith("# hello")


def _error(tmp_path, doc) -> ControllerFileError:
    p = _write(tmp_path, doc)
    with pytest.raises(ControllerFileError) as ei:
        load_controller(p)
    assert str(p) in str(ei.value)
    return ei.value


def test_unknown_basis_name(tmp_path):
    doc = _doc()
    doc["terms"]["c_bogus"] = 1.0
    e = _error(tmp_path, doc)
    assert e.key == "terms.c_bogus" and "allowed" in e.problem and "c_lin" in e.problem


def test_nan_coefficient(tmp_path):
    doc = _doc()
    doc["terms"]["c_lin"] = math.nan
    e = _error(tmp_path, doc)
    assert e.key == "terms.c_lin" and "finite" in e.problem


def test_phi_term_in_wop_file(tmp_path):
    doc = _doc()
    doc["terms"]["p_sing"] = 0.2
    e = _error(tmp_path, doc)
    assert e.key == "terms.p_sing" and "wop" in e.problem and "IMU" in e.problem


@pytest.mark.parametrize("key", ["mode", "terms", "units", "provenance", "format"])
def test_missing_field(tmp_path, key):
    doc = _doc()
    del doc[key]
    e = _error(tmp_path, doc)
    assert e.key == key and "missing" in e.problem


def test_positive_damping_rejected(tmp_path):
    doc = _doc()
    doc["terms"]["d_visc"] = 0.3
    e = _error(tmp_path, doc)
    assert e.key == "terms.d_visc" and "<= 0" in e.problem


def test_wrong_units_and_conventions(tmp_path):
    doc = _doc()
    doc["units"]["angle"] = "deg"
    assert _error(tmp_path, doc).key == "units.angle"
    doc = _doc()
    doc["conventions"]["flexion_positive"] = False
    assert _error(tmp_path, doc).key == "conventions.flexion_positive"


def test_bad_mode_and_non_number(tmp_path):
    doc = _doc()
    doc["mode"] = "both"
    assert "allowed: wop, phi" in str(_error(tmp_path, doc))
    doc = _doc()
    doc["terms"]["c_lin"] = "0.5"
    assert _error(tmp_path, doc).key == "terms.c_lin"


def test_unreadable_and_invalid_yaml(tmp_path):
    with pytest.raises(ControllerFileError, match="cannot read"):
        load_controller(tmp_path / "absent.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("mode: [unclosed\n")
    with pytest.raises(ControllerFileError, match="YAML"):
        load_controller(p)


@pytest.mark.parametrize("mode", ["wop", "phi"])
def test_shipped_controllers_load_with_provenance(mode):
    spec = load_controller(SHIPPED / f"{mode}.yaml")
    assert spec.mode == mode
    assert spec.needs_imu == (mode == "phi")
    prov = spec.provenance
    for key in ("tool", "created", "data", "tasks", "weights", "lam", "solver", "cv",
                "basis_version", "git_commit", "energy"):
        assert key in prov, key
    # fitted on the paper's own source, the 10 Camargo subjects, zeroed standing straight
    assert {d["kind"] for d in prov["data"]} == {"locohub"} and len(prov["data"]) == 5
    assert all(len(d["sha256"]) == 64 for d in prov["data"])
    assert prov["data"][0]["standing_zero"]["method"] == "mean pelvis angle in level walking"
    assert len(prov["cv"]["folds"]) == 10 and prov["cv"]["nested"]
    assert set(prov["cv"]["per_task"]) >= {"LG", "SA", "SD", "RA", "RD"}
    assert {"level_walking", "stair_ascent", "stair_descent"} <= set(prov["tasks"])
    assert prov["try_train"]["rule"].startswith("added only if")
    assert len(spec.nonzero) >= 3
    # the file lists only its nonzero terms; the loader fills in the rest as zero
    doc = yaml.safe_load((SHIPPED / f"{mode}.yaml").read_text())
    assert set(doc["terms"]) == set(spec.nonzero)
    u_l, u_r = spec.compile()(0.3, -0.1, 1.0, -1.0, 0.2, 1.2)[:2]
    assert math.isfinite(u_l) and math.isfinite(u_r) and abs(u_l) < 5 and abs(u_r) < 5


@pytest.mark.parametrize("mode", ["wop", "phi"])
def test_shipped_controllers_give_no_torque_standing_straight(mode):
    """theta = phi = 0 is standing straight, as the daemon's standing calibration zeroes it;
    there (no motion) the shipped controllers must give |u| <= 0.01 N*m/kg (the W0 aim)."""
    spec = load_controller(SHIPPED / f"{mode}.yaml")
    u_l, u_r = spec.compile()(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:2]
    assert abs(u_l) <= 0.01 and abs(u_r) <= 0.01
    ul, ur = spec.evaluate_many(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert abs(ul[0]) <= 0.01 and abs(ur[0]) <= 0.01


def test_file_with_only_nonzero_terms_loads_missing_as_zero(tmp_path):
    doc = _doc()
    doc["terms"] = {"c_sindiff": 0.3}
    spec = load_controller(_write(tmp_path, doc))
    assert spec.coefficients["c_sindiff"] == 0.3 and spec.coefficients["c_lin"] == 0.0
    assert spec.nonzero == {"c_sindiff": 0.3}


def test_saved_file_lists_only_nonzero_terms(tmp_path):
    spec = ControllerSpec("wop", {"c_lin": -0.5, "g_lin": 0.0, "c_sq": 0.0}, {"note": "x"})
    p = tmp_path / "s.yaml"
    save_controller(spec, p)
    assert yaml.safe_load(p.read_text())["terms"] == {"c_lin": -0.5}
    assert load_controller(p).coefficients["g_lin"] == 0.0
