import json

import pytest

from movexd.controller import load_controller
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
    capsys.readouterr()

    js = tmp_path / "cv.json"
    assert main(["cv", "--data", f"csv:{data}", "--mode", "both", "--lam", "1e-3", "--json",
                 str(js), "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "| Task | SIM PHI [%] | SIM WOP [%] | VAF PHI [%] | VAF WOP [%] |" in table
    doc = json.loads(js.read_text())
    assert doc["modes"]["wop"]["per_task"]["LG"]["n_folds"] == 3
    assert doc["modes"]["phi"]["per_task"]["SA"]["vaf_mean"] > 90  # torque is in the basis span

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
