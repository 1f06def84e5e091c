"""The paper's published figures that movex-fit reports beside its own (Zhang et al., ACC 2023).

Table I: leave-one-subject-out SIM and VAF [%], mean (SD), on 10 Camargo 2021 subjects. The
paper fitted per condition; the Camargo copy we have pools conditions per task, so each family
is compared with the row the issue set as its floor: LG with LG 1.0, RA with RA 5.2, RD with
RD 5.2 (the other rows are kept for reference).
"""

from __future__ import annotations

# row -> mode -> (SIM mean, SIM SD, VAF mean, VAF SD)
TABLE1: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "LG 1.0": {"phi": (86.5, 7.9, 71.4, 17.7), "wop": (82.7, 8.0, 62.9, 22.1)},
    "LG 1.45": {"phi": (91.5, 2.5, 82.5, 4.8), "wop": (89.9, 3.3, 79.0, 6.1)},
    "RA 5.2": {"phi": (87.3, 8.5, 71.2, 12.1), "wop": (83.6, 9.3, 63.5, 14.9)},
    "RA 11": {"phi": (89.7, 3.9, 73.8, 9.1), "wop": (86.2, 5.6, 71.0, 13.3)},
    "RD 5.2": {"phi": (84.7, 5.7, 70.7, 12.8), "wop": (81.3, 6.5, 64.9, 16.1)},
    "RD 11": {"phi": (74.6, 11.6, 52.3, 13.5), "wop": (72.0, 12.7, 57.8, 9.8)},
    "SA": {"phi": (86.2, 11.4, 62.5, 20.7), "wop": (80.4, 15.2, 47.2, 35.5)},
    "SD": {"phi": (65.6, 16.8, 55.6, 22.6), "wop": (59.4, 11.0, 45.6, 21.3)},
}
# family -> the Table I row it is held to
FLOOR_ROW = {"LG": "LG 1.0", "SA": "SA", "SD": "SD", "RA": "RA 5.2", "RD": "RD 5.2"}
# the task order of the paper's Fig. 2 caption
FIG2_ORDER = ("LG", "RA", "RD", "SA", "SD")


def beside(summary_by_mode: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict]:
    """Per family: our mean (SD) per mode beside the paper's Table I row, and the floor check
    (ours >= paper mean, for SIM and VAF, per mode)."""
    out: dict[str, dict] = {}
    for fam, row in FLOOR_ROW.items():
        entry: dict = {"paper_row": row, "paper": {}, "ours": {}, "meets_floor": {}}
        for mode, summary in summary_by_mode.items():
            p = TABLE1[row][mode]
            entry["paper"][mode] = {"sim_mean": p[0], "sim_sd": p[1], "vaf_mean": p[2],
                                    "vaf_sd": p[3]}
            s = summary.get(fam)
            if s is None:
                continue
            entry["ours"][mode] = {k: s[k] for k in ("sim_mean", "sim_sd", "vaf_mean", "vaf_sd")}
            entry["meets_floor"][mode] = {"sim": s["sim_mean"] >= p[0],
                                          "vaf": s["vaf_mean"] >= p[2]}
        out[fam] = entry
    return out
