"""--place auto and the bed area: a part a small robot cannot reach at the bed's centre gets a
feasible placement inside the bed; turning a part about the bed normal is a rigid motion."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from planner.cell import load_cell
from planner.cli import main
from planner.gcode import read_gcode
from planner.normals import estimate_normals
from planner.placement import part_extent_mm, rotate_toolpath
from planner.synth import write_example

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def part(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("place") / "cap.gcode"
    write_example(str(f), surface="sphere", outline="u", size_mm=10.0)
    return f


def test_packaged_cells_have_a_bed_area():
    for name in ("irb4600_angled", "irb4600_straight"):
        assert load_cell(name).area_mm == (1600.0, 1200.0)


def test_rotation_about_the_bed_normal_is_rigid(part):
    tp = read_gcode(str(part))
    nr = estimate_normals(tp)
    tpr, nrr = rotate_toolpath(tp, nr, 90.0)
    rows = tp.extrusion_points()
    d0 = np.linalg.norm(np.diff(tp.xyz_mm[rows], axis=0), axis=1)
    d1 = np.linalg.norm(np.diff(tpr.xyz_mm[rows], axis=0), axis=1)
    np.testing.assert_allclose(d1, d0, atol=1e-9)                     # lengths kept
    np.testing.assert_array_equal(tpr.xyz_mm[:, 2], tp.xyz_mm[:, 2])  # heights kept
    # the U is longer one way than the other: a quarter turn swaps its extents
    e0, e90 = part_extent_mm(tp, 0.0), part_extent_mm(tp, 90.0)
    np.testing.assert_allclose(e90, e0[::-1], atol=1e-9)
    np.testing.assert_allclose(np.ptp(tpr.xyz_mm[rows, :2], axis=0), e0[::-1], atol=1e-9)
    # normals turn with the part: x becomes y
    np.testing.assert_allclose(nrr.normal[:, 1], nr.normal[:, 0], atol=1e-12)
    np.testing.assert_allclose(nrr.normal[:, 2], nr.normal[:, 2], atol=0)


def test_place_auto_makes_a_small_robot_reach_the_part(part, tmp_path, capsys):
    # the IRB 1200 (0.9 m reach) cannot reach the bed centre 1.5 m in front of its base
    centre = tmp_path / "centre"
    assert main(["plan", str(part), "--robot", "irb1200", "--no-rapid", "-o", str(centre)]) == 3
    rep_c = json.loads((centre / "cap_report.json").read_text())
    assert rep_c["feasible"] is False and rep_c["metrics"]["unreachable_points"] > 0
    auto = tmp_path / "auto"
    assert main(["plan", str(part), "--robot", "irb1200", "--no-rapid", "--place", "auto",
                 "-o", str(auto)]) == 0
    assert "placement: part centre at" in capsys.readouterr().err
    rep = json.loads((auto / "cap_report.json").read_text())
    assert rep["feasible"] is True and rep["metrics"]["unreachable_points"] == 0
    pl = rep["metrics"]["placement"]
    assert pl["mode"] == "auto" and pl["objective"] == "margin" and pl["candidates"] >= 40
    # on the bed: the part's box inside the 1600 x 1200 mm area about the wobj origin
    tp = read_gcode(str(part))
    half = 0.5 * part_extent_mm(tp, pl["rotation_deg"])
    assert abs(pl["x_mm"]) + half[0] <= 800.0 + 1e-6
    assert abs(pl["y_mm"]) + half[1] <= 600.0 + 1e-6
    # the part sits on the near edge of the bed, towards the robot
    assert pl["x_mm"] < -500.0
    # the plan keeps the margins, and the search's margins are the full plan's within a degree
    o = rep["metrics"]["orient"]
    assert min(o["joint_margin_min_deg"]) >= 5.0 - 1e-6 and o["q5_min_abs_deg"] >= 10.0 - 1e-6
    assert math.isclose(pl["score"]["wrist_deg"], o["q5_min_abs_deg"], abs_tol=1.0)
    # the runners-up are listed, none better than the winner on the objective
    assert pl["runners_up"] and all(r["unreachable"] >= 0 for r in pl["runners_up"])
    assert all(math.floor(r["margin_deg"]) <= math.floor(pl["score"]["margin_deg"])
               for r in pl["runners_up"] if r["unreachable"] == 0)
    # the placement reported is what the plan used
    assert rep["options"]["orient"]["place"] == f"{pl['x_mm']!r},{pl['y_mm']!r}"
    assert rep["options"]["rotate_deg"] == pl["rotation_deg"]


def test_place_auto_needs_a_bed_area(part, tmp_path, capsys):
    text = (ROOT / "models" / "cells" / "irb4600_angled.toml").read_text()
    cell = tmp_path / "nobed.toml"
    cell.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("area_mm")))
    assert main(["plan", str(part), "--cell", str(cell), "--place", "auto",
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{cell}: --place auto needs the bed area" in err
    assert not (tmp_path / "o").exists()


def test_bad_bed_area_names_the_line(tmp_path, capsys):
    text = (ROOT / "models" / "cells" / "irb4600_angled.toml").read_text()
    cell = tmp_path / "badbed.toml"
    cell.write_text(text.replace("area_mm = [1600.0, 1200.0]", "area_mm = [1600.0, -5]"))
    line = 1 + next(i for i, ln in enumerate(cell.read_text().splitlines())
                    if ln.startswith("area_mm"))
    assert main(["fk", "--cell", str(cell), "0", "0", "0", "0", "30", "0"]) == 2
    assert f"{cell}:{line}: area_mm must be two positive sizes" in capsys.readouterr().err


def test_objectives_rank_feasible_first_then_their_measure():
    from planner.placement import Score, _key
    unreachable = Score(0, 0, 0, unreachable=3, joint_margin_deg=80, wrist_deg=80,
                        margin_deg=70, cycle_s=None, within_tol_fraction=None)
    wide_slow = Score(1, 0, 0, unreachable=0, joint_margin_deg=40, wrist_deg=30,
                      margin_deg=20.2, cycle_s=130.0, within_tol_fraction=0.90)
    wide_fast = Score(2, 0, 0, unreachable=0, joint_margin_deg=40, wrist_deg=30,
                      margin_deg=20.7, cycle_s=120.0, within_tol_fraction=0.80)
    tight_fastest = Score(3, 0, 0, unreachable=0, joint_margin_deg=12, wrist_deg=14,
                          margin_deg=4.0, cycle_s=100.0, within_tol_fraction=0.95)
    cands = [unreachable, wide_slow, wide_fast, tight_fastest]

    def best(objective):
        return sorted(cands, key=lambda s: _key(s, objective))[0]
    # margins within the same whole degree tie: the shorter cycle decides
    assert best("margin") is wide_fast
    assert best("cycle") is tight_fastest
    assert best("speed") is tight_fastest
    assert sorted(cands, key=lambda s: _key(s, "speed"))[1] is wide_slow
    assert sorted(cands, key=lambda s: _key(s, "margin"))[-1] is unreachable
