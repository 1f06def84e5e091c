import csv
import math
import os
from pathlib import Path

import numpy as np
import pytest

from firmware_protocol.sim.gait import FourierGait
from movexd.tools.fit.data import CSV_REQUIRED, DataError, load_source

REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path | None:
    for cand in (REPO.parent / "shared" / "data", Path(os.environ.get("MOVEX_SHARED_DATA", ""))):
        if str(cand) and (cand / "normative" / "bovi2011").is_dir():
            return cand
    return None


def write_csv(path: Path, subjects=("s1", "s2"), tasks=("LG", "SA"), n=60, velocities=False,
              mutate=None):
    cols = list(CSV_REQUIRED) + (["hip_velocity_l_rad_s", "hip_velocity_r_rad_s",
                                  "thigh_velocity_r_rad_s"] if velocities else [])
    rows = []
    for si, s in enumerate(subjects):
        for ti, t in enumerate(tasks):
            g = FourierGait(stride_s=1.0 + 0.1 * si + 0.05 * ti, amplitude_scale=1.0 + 0.1 * ti)
            for i in range(n):
                x = g.sample(i / n * g.stride_s)
                r = {"subject": s, "task": t, "stride_time_s": g.stride_s, "phase": i / n,
                     "hip_flexion_l_rad": x.theta_l, "hip_flexion_r_rad": x.theta_r,
                     "thigh_angle_r_rad": x.phi,
                     "hip_moment_l_nm_kg": -0.8 * x.theta_l + 0.05 * x.dtheta_r,
                     "hip_moment_r_nm_kg": -0.8 * x.theta_r + 0.05 * x.dtheta_l}
                if velocities:
                    r.update(hip_velocity_l_rad_s=x.dtheta_l, hip_velocity_r_rad_s=x.dtheta_r,
                             thigh_velocity_r_rad_s=x.dphi)
                rows.append(r)
    if mutate:
        mutate(rows)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    return path


def test_csv_loads_and_differentiates_periodically(tmp_path):
    cycles, info = load_source(f"csv:{write_csv(tmp_path / 'd.csv', n=120)}")
    assert len(cycles) == 4 and info.kind == "csv" and len(info.sha256) == 64
    c = cycles[0]
    g = FourierGait(stride_s=1.0)
    exact = np.array([g.sample(i / 120).dtheta_r for i in range(120)])
    assert np.max(np.abs(c.dtheta_r - exact)) < 1e-3  # 4th-order periodic differences
    assert c.family == "LG" and c.group == "s1"


def test_csv_uses_given_velocities(tmp_path):
    cycles, _ = load_source(f"csv:{write_csv(tmp_path / 'd.csv', velocities=True)}")
    g = FourierGait(stride_s=1.0)
    assert cycles[0].dphi[7] == pytest.approx(g.sample(7 / 60).dphi, abs=1e-12)


def _bad(tmp_path, mutate, **kw) -> DataError:
    p = write_csv(tmp_path / "bad.csv", mutate=mutate, **kw)
    with pytest.raises(DataError) as ei:
        load_source(f"csv:{p}")
    assert "csv:bad.csv" in str(ei.value)
    return ei.value


def test_csv_bad_number_names_row_and_column(tmp_path):
    for bad in ("inf", "abc"):
        def m(rows, bad=bad):
            rows[9]["hip_moment_r_nm_kg"] = bad
        e = _bad(tmp_path, m)
        assert e.row == 11 and "hip_moment_r_nm_kg" in e.message  # header is row 1


def test_missing_samples_are_masked_not_refused(tmp_path):
    """An empty or NaN moment is a missing sample: left out of the fit and the score."""
    from movexd.tools.fit import fitting

    def m(rows):
        rows[9]["hip_moment_r_nm_kg"] = "nan"
        rows[12]["hip_moment_l_nm_kg"] = ""
    cycles, _ = load_source(f"csv:{write_csv(tmp_path / 'd.csv', mutate=m)}")
    c = cycles[0]
    assert not c.valid_r[9] and not c.valid_l[12] and c.valid_r.sum() == c.n - 1
    res = fitting.fit(cycles, fitting.FitConfig(mode="wop", lam=1e-3))
    assert all(np.isfinite(v) for v in res.coefficients.values())
    rows = fitting.score(res.coefficients, cycles, "wop")
    assert len(rows) == len(cycles) and all(np.isfinite(r["sim"]) for r in rows)


def test_csv_static_rows_set_the_standing_zero(tmp_path):
    def m(rows):
        for r in list(rows):
            if r["task"] == "LG" and r["subject"] == "s1":
                rows.append({**r, "task": "static", "hip_flexion_l_rad": 0.1,
                             "hip_flexion_r_rad": 0.12, "thigh_angle_r_rad": 0.02})
    plain, _ = load_source(f"csv:{write_csv(tmp_path / 'a.csv')}")
    cycles, info = load_source(f"csv:{write_csv(tmp_path / 'b.csv', mutate=m)}")
    assert info.reference["method"] == "static trial" and info.reference["as_given"] == ["s2"]
    a, b = plain[0], cycles[0]
    assert b.task == "LG" and {c.task for c in cycles} == {"LG", "SA"}
    assert np.allclose(b.theta_r, a.theta_r - 0.12) and np.allclose(b.phi, a.phi - 0.02)
    assert np.allclose(cycles[2].theta_r, plain[2].theta_r)  # s2: no static rows


def test_csv_degrees_detected(tmp_path):
    def m(rows):
        for r in rows:
            r["hip_flexion_r_rad"] = math.degrees(r["hip_flexion_r_rad"])
    e = _bad(tmp_path, m)
    assert "degrees" in e.message and e.row is not None


def test_csv_moment_units_detected(tmp_path):
    def m(rows):
        rows[3]["hip_moment_l_nm_kg"] = 60.0
    assert "N*m/kg" in _bad(tmp_path, m).message


def test_csv_missing_column(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("subject,task,phase\ns,LG,0\n")
    with pytest.raises(DataError, match="missing columns") as ei:
        load_source(f"csv:{p}")
    assert ei.value.row == 1


def test_csv_nonuniform_phase_and_bad_spec(tmp_path):
    def m(rows):
        rows[5]["phase"] = rows[5]["phase"] + 0.003
    assert "uniform" in _bad(tmp_path, m).message
    with pytest.raises(DataError, match="KIND:PATH"):
        load_source("xls:foo")


def test_csv_task_with_too_few_samples(tmp_path):
    e = _bad(tmp_path, None, n=4)
    assert "at least 8" in e.message


@pytest.fixture
def pq():
    return pytest.importorskip("pyarrow.parquet", reason="pyarrow not installed (extra 'parquet')")


def _locohub_table(n=150, endpoint=True, contra=False):
    g = FourierGait(stride_s=1.2)
    cols = {k: [] for k in ("subject", "task", "task_id", "task_info", "step", "phase_ipsi",
                            "hip_flexion_angle_ipsi_rad", "thigh_sagittal_angle_ipsi_rad",
                            "hip_flexion_moment_ipsi_Nm_kg", "stride_duration_s")}
    if contra:
        cols["hip_flexion_angle_contra_rad"] = []
        cols["hip_flexion_moment_contra_Nm_kg"] = []
    for subj in ("AB01", "AB02"):
        for step in (1, 2):
            for i in range(n):
                frac = i / (n - 1) if endpoint else i / n
                x = g.sample(frac * g.stride_s)
                cols["subject"].append(subj)
                cols["task"].append("level_walking")
                cols["task_id"].append("level_walking_normal")
                cols["task_info"].append("speed_m_s:1.2")
                cols["step"].append(step)
                cols["phase_ipsi"].append(100.0 * frac)
                cols["hip_flexion_angle_ipsi_rad"].append(x.theta_r)
                cols["thigh_sagittal_angle_ipsi_rad"].append(x.phi)
                cols["hip_flexion_moment_ipsi_Nm_kg"].append(-0.5 * x.theta_r)
                cols["stride_duration_s"].append(g.stride_s)
                if contra:
                    cols["hip_flexion_angle_contra_rad"].append(x.theta_l)
                    cols["hip_flexion_moment_contra_Nm_kg"].append(-0.5 * x.theta_l)
    return cols


def test_locohub_loader(tmp_path, pq):
    import pyarrow as pa

    p = tmp_path / "tiny_phase.parquet"
    pq.write_table(pa.table(_locohub_table()), p)
    cycles, info = load_source(f"locohub:{p}")
    assert [c.subject for c in cycles] == ["AB01", "AB02"] and info.kind == "locohub"
    c = cycles[0]
    assert c.n == 149 and c.family == "LG" and c.task == "level_walking_normal"
    g = FourierGait(stride_s=1.2)
    # standing zero: thigh vertical and the pelvis at its mean in level walking (here the
    # synthetic gait's pelvis mean), so theta moves by that mean and phi keeps its zero
    p0 = g.pelvis_mean_rad
    assert info.reference["method"] == "mean pelvis angle in level walking"
    assert info.reference["theta_offset_deg"]["AB01"] == pytest.approx(np.degrees(p0), abs=1e-3)
    assert c.theta_r[10] == pytest.approx(g.sample(10 / 149 * 1.2).theta_r + p0, abs=1e-12)
    assert c.phi[3] == pytest.approx(g.sample(3 / 149 * 1.2).phi, abs=1e-12)
    # left leg built by the half-cycle shift when contra columns are absent
    assert c.theta_l[0] == pytest.approx(g.sample(0.6).theta_r + p0, abs=1e-9)
    exact = np.array([g.sample(i / 149 * 1.2).dtheta_r for i in range(149)])
    assert np.max(np.abs(c.dtheta_r - exact)) < 1e-3


def test_locohub_errors(tmp_path, pq):
    import pyarrow as pa

    t = _locohub_table()
    del t["hip_flexion_moment_ipsi_Nm_kg"]
    p = tmp_path / "a.parquet"
    pq.write_table(pa.table(t), p)
    with pytest.raises(DataError, match="hip_flexion_moment_ipsi_Nm_kg"):
        load_source(f"locohub:{p}")
    t = _locohub_table()
    t["hip_flexion_angle_ipsi_rad"][17] = float("inf")
    pq.write_table(pa.table(t), p)
    with pytest.raises(DataError) as ei:
        load_source(f"locohub:{p}")
    assert ei.value.row == 17 and "locohub:a.parquet" in str(ei.value)
    t = _locohub_table()
    del t["stride_duration_s"]
    pq.write_table(pa.table(t), p)
    with pytest.raises(DataError, match="stride_duration_s"):
        load_source(f"locohub:{p}")


def test_locohub_missing_samples_are_masked(tmp_path, pq):
    """Real LocoHub files have gaps (NaN): the cycle keeps them as NaN, masked out."""
    import pyarrow as pa

    t = _locohub_table(contra=True)
    for i in range(20, 40):  # AB01 step 1: moment missing over part of the stride
        t["hip_flexion_moment_ipsi_Nm_kg"][i] = float("nan")
    t["hip_flexion_angle_contra_rad"][5] = None
    p = tmp_path / "gaps.parquet"
    pq.write_table(pa.table(t), p)
    cycles, _ = load_source(f"locohub:{p}")
    c = cycles[0]
    # two strides averaged sample by sample over those present: nothing missing in the mean
    assert np.all(np.isfinite(c.y_r)) and np.all(np.isfinite(c.theta_l))
    t2 = _locohub_table(contra=True)
    for i in list(range(20, 40)) + [150 + k for k in range(20, 40)]:  # both strides
        t2["hip_flexion_moment_ipsi_Nm_kg"][i] = float("nan")
    pq.write_table(pa.table(t2), p)
    c = load_source(f"locohub:{p}")[0][0]
    assert np.isnan(c.y_r[20:40]).all() and not c.valid_r[20:40].any() and c.valid_r[40:].all()


def test_locohub_csv_form_equals_parquet(tmp_path, pq):
    import csv as csvmod

    import pyarrow as pa

    t = _locohub_table(contra=True)
    pq.write_table(pa.table(t), tmp_path / "x.parquet")
    with (tmp_path / "x.csv").open("w", newline="") as f:
        w = csvmod.writer(f)
        w.writerow(list(t))
        for row in zip(*t.values(), strict=True):
            w.writerow(row)
    a = load_source(f"locohub:{tmp_path / 'x.parquet'}")[0]
    b = load_source(f"locohub:{tmp_path / 'x.csv'}")[0]
    assert np.allclose(a[0].theta_r, b[0].theta_r) and np.allclose(a[1].y_l, b[1].y_l)


@pytest.mark.skipif(shared_data() is None, reason="shared data not found: ../shared/data beside "
                    "the repo, or MOVEX_SHARED_DATA")
def test_camargo_loads_as_it_comes():
    d = shared_data() / "normative" / "camargo2021"
    names = ("level_walking", "stair_ascent", "stair_descent", "incline_walking",
             "decline_walking")
    from movexd.tools.fit.data import load_sources

    cycles, infos = load_sources([f"locohub:{d / f'gt21_{n}.csv'}" for n in names])
    assert len(cycles) == 50 and len({c.subject for c in cycles}) == 10
    assert {c.family for c in cycles} == {"LG", "SA", "SD", "RA", "RD"}
    ref = infos[1].reference  # the stair file is zeroed from the level-walking file
    assert ref["method"] == "mean pelvis angle in level walking" and "no_level_walking" not in ref
    ra = next(c for c in cycles if c.family == "RA")
    assert ra.valid_l.all() and 0.3 < ra.valid_r.mean() < 0.7  # ipsi moment missing early on
    sa = next(c for c in cycles if c.family == "SA")
    assert sa.valid_r.all() and sa.valid_l.mean() < 0.6 and sa.closed
    lg = next(c for c in cycles if c.family == "LG")
    assert lg.y_r[0] < 0 < lg.y_r[len(lg.y_r) // 2]  # extension at heel strike, flexion later


@pytest.mark.skipif(shared_data() is None, reason="shared data not found: ../shared/data beside "
                    "the repo, or MOVEX_SHARED_DATA")
def test_bovi_conventions():
    cycles, info = load_source(f"bovi2011:{shared_data() / 'normative' / 'bovi2011'}")
    assert len(cycles) == 18 and {c.group for c in cycles} == {"Young", "Adult"}
    # standing zero: the adults' mean pelvic tilt in natural walking, about 9 deg anterior
    assert info.reference["method"] == "mean pelvic tilt in natural walking"
    assert -10.0 < info.reference["theta_offset_deg"]["Adult"] < -8.0
    lg = next(c for c in cycles if c.group == "Adult" and c.task == "LG-N")
    # flexion-positive torque: extension in early stance, flexion in late stance / pre-swing
    assert lg.y_r[5] < 0 < lg.y_r[55]
    assert lg.theta_r[0] > 0.4 and lg.theta_r[50] < 0.0
    assert np.all(np.abs(lg.theta_l - np.roll(lg.theta_r, -50)) == 0)
    assert 2.5 < np.max(np.abs(lg.dtheta_r)) < 4.5  # rad/s, from the 1.10 s stride
