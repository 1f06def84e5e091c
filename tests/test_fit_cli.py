import json

import numpy as np
import pytest
import yaml

from movexd.controller import basis, load_controller
from movexd.tools.fit.cli import main
from tests.test_fit_data import write_csv


@pytest.fixture
def data(tmp_path):
    return write_csv(tmp_path / "gait.csv", subjects=("s1", "s2", "s3"), tasks=("LG", "SA"))


def test_fit_cv_evaluate_plot(tmp_path, data, capsys):
    out = tmp_path / "wop.yaml"
    rc = main(["fit", "--data", f"csv:{data}", "--mode", "wop", "--out", str(out), "--lam",
               "1e-3", "--quiet"])
    assert rc == 0
    spec = load_controller(out)
    assert spec.mode == "wop" and not spec.needs_imu
    prov = spec.provenance
    assert prov["lam"] == 1e-3 and prov["data"][0]["source"] == "csv:gait.csv"
    assert set(prov["cv"]["per_task"]) == {"LG", "SA"} and prov["cv"]["folds"] == ["s1", "s2", "s3"]
    assert str(tmp_path) not in out.read_text()  # no absolute paths in the file
    # only nonzero terms are written, with the basis library's version and the git commit
    doc = yaml.safe_load(out.read_text())
    assert all(v != 0.0 for v in doc["terms"].values()) and len(doc["terms"]) == len(spec.nonzero)
    assert prov["basis_version"] == basis.BASIS_VERSION and prov["git_commit"]
    assert prov["data"][0]["standing_zero"]["method"] == "as given"
    capsys.readouterr()

    js = tmp_path / "cv.json"
    assert main(["cv", "--data", f"csv:{data}", "--mode", "both", "--lam", "1e-3", "--json",
                 str(js), "--quiet"]) == 0
    table = capsys.readouterr().out
    assert ("| Task | SIM PHI | SIM PHI (paper) | SIM WOP | SIM WOP (paper) | VAF PHI | "
            "VAF PHI (paper) | VAF WOP | VAF WOP (paper) |") in table
    assert "| LG (paper: LG 1.0) | " in table and "86.5 (7.9)" in table
    doc = json.loads(js.read_text())
    assert doc["modes"]["wop"]["per_task"]["LG"]["n_folds"] == 3
    assert set(doc["modes"]["wop"]["per_task"]["LG"]) >= {"sim_mean", "sim_sd", "vaf_mean",
                                                          "vaf_sd"}
    assert doc["modes"]["phi"]["per_task"]["SA"]["vaf_mean"] > 90  # torque is in the basis span
    assert doc["table1"]["SA"]["paper"]["phi"]["sim_mean"] == 86.2
    assert doc["table1"]["SA"]["meets_floor"]["phi"] == {"sim": True, "vaf": True}

    ej = tmp_path / "ev.json"
    assert main(["evaluate", "--controller", str(out), "--data", f"csv:{data}", "--json",
                 str(ej)]) == 0
    assert json.loads(ej.read_text())["per_task"]["LG"]["n"] == 3

    png = tmp_path / "fig.png"
    assert main(["plot", "--data", f"csv:{data}", "--controller", str(out), "--out",
                 str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_data_errors_are_reported_not_raised(tmp_path, capsys):
    def m(rows):
        rows[4]["thigh_angle_r_rad"] = "abc"
    bad = write_csv(tmp_path / "bad.csv", mutate=m)
    rc = main(["cv", "--data", f"csv:{bad}", "--mode", "wop", "--lam", "1e-3"])
    err = capsys.readouterr().err
    assert rc == 2 and "csv:bad.csv: row 6" in err and "thigh_angle_r_rad" in err
    assert "Traceback" not in err


def test_bad_arguments(tmp_path, data, capsys):
    assert main(["cv", "--data", f"csv:{data}", "--mode", "wop", "--lam", "-1"]) == 2
    assert "--lam" in capsys.readouterr().err
    assert main(["cv", "--data", f"csv:{data}", "--mode", "wop", "--tasks", "XX"]) == 2
    assert "families present: LG, SA" in capsys.readouterr().err


def test_nested_cv_chooses_inside_each_training_fold(tmp_path, capsys):
    """--lam cv runs nested leave-one-subject-out: each outer fold reports the configuration
    its own inner selection chose, on the training subjects only."""
    data = write_csv(tmp_path / "g.csv", subjects=("s1", "s2", "s3", "s4"), tasks=("LG", "SA"))
    js = tmp_path / "cv.json"
    assert main(["cv", "--data", f"csv:{data}", "--mode", "wop", "--json", str(js),
                 "--quiet", "--stairs-weight", "1"]) == 0
    doc = json.loads(js.read_text())["modes"]["wop"]
    assert doc["nested"] and [c["held_out"] for c in doc["chosen_per_fold"]] == [
        "s1", "s2", "s3", "s4"]
    # 4 outer folds x (3 inner folds x 9 Lambda) + 4 outer fits
    assert doc["fits"] == 4 * 3 * 9 + 4
    assert set(doc["per_task"]) == {"LG", "SA"}


def test_passivity_report_layout(tmp_path, data, capsys):
    out = tmp_path / "wop.yaml"
    assert main(["fit", "--data", f"csv:{data}", "--mode", "wop", "--out", str(out), "--lam",
                 "1e-3", "--quiet"]) == 0
    js = tmp_path / "p.json"
    assert main(["passivity", "--controller", str(out), "--data", f"csv:{data}", "--loops",
                 "30", "--json", str(js)]) == 0
    doc = json.loads(js.read_text())
    assert len(doc["standing_u_nm_kg"]) == 2
    assert set(doc["random_loops"]) >= {"n", "worst_j_per_kg", "mean_j_per_kg"}
    assert doc["random_loops"]["n"] == 30
    assert set(doc["data_cycles"]) == {"LG", "SA"}
    ts = doc["through_safety"]
    assert set(ts) >= {"loa_mass_kg", "worst_j", "tank_capacity_j"}
    # a passive controller (here with damping): its lossless part does no net work on closed
    # loops, the damping only absorbs, and through the safety layer everything saturation adds
    # is in the tanks' books
    rl = doc["random_loops"]
    assert rl["worst_j_per_kg"] <= 1e-9 and rl["by_class"]["diss"]["mean_j_per_kg"] < 0
    assert max(rl["by_class"][k]["max_abs_j_per_kg"] for k in ("cons", "gyro")) < 1e-9
    assert ts["worst_j"] <= ts["tank_capacity_j"] and ts["worst_unaccounted_j"] < 1e-6
    assert np.all(np.abs(doc["standing_u_nm_kg"]) < 1e-12)
    assert "through the safety layer" in capsys.readouterr().out


def test_try_train_adds_a_source_only_if_it_raises_the_score(tmp_path, capsys):
    data = write_csv(tmp_path / "g.csv", subjects=("s1", "s2", "s3"), tasks=("LG", "SA"))
    extra = write_csv(tmp_path / "x.csv", subjects=("x1",), tasks=("LG",))
    out = tmp_path / "w.yaml"
    assert main(["fit", "--data", f"csv:{data}", "--try-train", f"csv:{extra}", "--mode", "wop",
                 "--out", str(out), "--quiet", "--stairs-weight", "1"]) == 0
    t = load_controller(out).provenance["try_train"]
    assert t["added"] == (t["score_with"] > t["score_without"])
    assert t["sources"][0]["source"] == "csv:x.csv"
    folds = load_controller(out).provenance["cv"]["folds"]
    assert folds == ["s1", "s2", "s3"]  # the extra source is never held out


def test_plot_panels_follow_fig2():
    from movexd.tools.fit.plot import _rank

    tasks = [("stair_descent", "SD"), ("level_walking", "LG"), ("stair_ascent", "SA"),
             ("decline_walking", "RD"), ("incline_walking", "RA"), ("TOE", "TOE")]
    ordered = [t for t, f in sorted(tasks, key=lambda x: _rank(*x))]
    assert ordered == ["level_walking", "incline_walking", "decline_walking", "stair_ascent",
                       "stair_descent", "TOE"]
