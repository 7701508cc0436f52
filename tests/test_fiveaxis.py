"""5-axis G-code: machine files, the machine -> part transform, generated 5-axis parts with exact
truth (table-table and head-table, G94 and G93), I J K tool vectors, and refusal without a
machine file."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from planner.cli import main
from planner.errors import InputError
from planner.gcode import parse_gcode_text, read_gcode
from planner.machine import list_machines, load_machine
from planner.pipeline import plan_normals
from planner.synth import make_part
from planner.synth5 import aim, five_axis_gcode


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


# ---- the machine files ---------------------------------------------------------------------------

def test_packaged_machines_load():
    assert {"table_table", "head_table", "s4_core_r_theta", "open5x"} <= set(list_machines())
    m = load_machine("table_table")
    assert m.letters == "BC" and [a.on for a in m.axes] == ["table", "table"]
    assert np.allclose(m.axes[0].point_mm, [0, 0, 50])


def test_table_table_transform_by_hand():
    """B = 30 about Y through (0, 0, 50), C = 90 about Z riding on it: the machine point of a part
    point p is T_B T_C p; reading back gives p, and the nozzle (up) is R^-1 z."""
    m = load_machine("table_table")
    p = np.array([10.0, 5.0, 2.0])
    pivot = np.array([0.0, 0.0, 50.0])
    r = _ry(30) @ _rz(90)
    tip = pivot + _ry(30) @ (_rz(90) @ p - pivot)
    part, up = m.to_part(tip[None], np.array([[30.0, 90.0]]))
    assert np.allclose(part[0], p, atol=1e-12)
    assert np.allclose(up[0], r.T @ [0, 0, 1], atol=1e-12)
    # the same machine with C's sign reversed turns the other way
    assert np.allclose(m.from_part(p[None], np.array([[30.0, 90.0]]))[0], tip)


def test_s4_carriage_transform_matches_s4_slicer_formula():
    """S4_Slicer writes C = theta, X = r - 42 sin(B), Z = z + (cos(B) - 1) 42 for the part point
    (r cos theta, r sin theta, z) (its main.ipynb); the machine file must give that point back,
    with the nozzle tilted by B in the radial plane."""
    m = load_machine("s4_core_r_theta")
    r, theta, z, b = 12.0, 35.0, 4.0, 20.0
    words_x = r - math.sin(math.radians(b)) * 42
    words_z = z + (math.cos(math.radians(b)) - 1) * 42
    part, up = m.to_part(np.array([[words_x, 0.0, words_z]]), np.array([[theta, b]]))
    expect = [r * math.cos(math.radians(theta)), r * math.sin(math.radians(theta)), z]
    assert np.allclose(part[0], expect, atol=1e-9)
    assert math.isclose(_angle_deg(up[0], np.array([0, 0, 1.0])), b, abs_tol=1e-9)


def test_open5x_transform_matches_5axisslicer_angles():
    """5AxisSlicer: U = acos(n_z), V = atan2(n_y, -n_x) puts the normal n up; machine point =
    Ry(U) Rz(V) p. Reading back gives p and the direction n."""
    m = load_machine("open5x")
    n = np.array([0.3, -0.4, 0.8]) / np.linalg.norm([0.3, -0.4, 0.8])
    u, v = math.degrees(math.acos(n[2])), math.degrees(math.atan2(n[1], -n[0]))
    p = np.array([3.0, 4.0, 5.0])
    part, up = m.to_part((_ry(u) @ _rz(v) @ p)[None], np.array([[u, v]]))
    assert np.allclose(part[0], p) and np.allclose(up[0], n)


@pytest.mark.parametrize("text, key, line", [
    ('[[axis]]\nletter = "B"\non = "table"\ndirection = [0, 1]\npoint_mm = [0, 0, 0]\n',
     "'direction' must be a list of 3 numbers", 4),
    ('[[axis]]\nletter = "B"\non = "bed"\ndirection = [0, 1, 0]\npoint_mm = [0, 0, 0]\n',
     "'on' must be", 3),
    ('[[axis]]\nletter = "Q"\non = "table"\ndirection = [0, 1, 0]\npoint_mm = [0, 0, 0]\n',
     "'letter' must be one of", 2),
    ('[[axis]]\nletter = "B"\non = "table"\ndirection = [0, 1, 0]\n', "missing key 'point_mm'", 1),
    ('[[axis]]\nletter = "B"\non = "table"\ndirection = [0, 0, 0]\npoint_mm = [0, 0, 0]\n',
     "must not be zero", 4),
    ('[[axis]]\nletter = "B"\non = "table"\ndirection = [0, 1, 0]\npoint_mm = [0, 0, 0]\n'
     'sign = 2\n', "'sign' must be 1 or -1", 6),
    ('name = "x"\ncolour = 1\n', "unknown key 'colour'", 2),
    ('name = "x"\n', "no rotary axis", None),
    ('[[axis]\n', "bad TOML", 1),
])
def test_bad_machine_file_names_file_line_and_key(tmp_path, capsys, text, key, line):
    f = tmp_path / "m.toml"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        load_machine(str(f))
    assert key in e.value.message and e.value.path == str(f) and e.value.line == line
    # and through the CLI: one line, exit 2
    g = tmp_path / "a.gcode"
    g.write_text("G1 X1 Y1 Z0.2 B5 E1\n")
    assert main(["-q", "normals", str(g), "--machine", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and key in err[0]


# ---- rotary words without, or with the wrong, machine --------------------------------------------

_FIVE = "G21\nG90\nM83\nG1 X0 Y0 Z0.3 F1200\nG1 X10 Y0 Z0.3 E0.5\nG1 X10 Y5 Z0.3 B10 C20 E0.3\n"


def test_rotary_words_without_machine_are_refused_at_their_line(tmp_path, capsys):
    f = tmp_path / "five.gcode"
    f.write_text(_FIVE)
    assert main(["-q", "plan", str(f), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{f}:6:" in err[0]
    assert "B, C" in err[0] and "--machine" in err[0] and "fork" not in err[0]
    assert not (tmp_path / "out").exists()


def test_rotary_word_the_machine_lacks_is_refused():
    with pytest.raises(InputError) as e:
        parse_gcode_text(_FIVE.replace("C20", "A20"), machine=load_machine("table_table"))
    assert e.value.line == 6 and "A words" in e.value.message and "B, C" in e.value.message


def test_ijk_tool_vectors_need_no_machine():
    text = ("G21\nG90\nM83\nG1 X0 Y0 Z0.3 I0 J0 K1 F1200\nG1 X10 Y0 Z0.3 I0 J0.6 K0.8 E0.5\n"
            "G1 X10 Y5 Z0.3 E0.3\n")
    tp = parse_gcode_text(text)
    nr = plan_normals(tp)
    assert np.allclose(nr.normal, [[0, 0, 1], [0, 0.6, 0.8], [0, 0.6, 0.8]])   # modal K


# ---- generated 5-axis parts: exact truth --------------------------------------------------------

@pytest.fixture(scope="module")
def sphere_part():
    return make_part("sphere", "square", size_mm=30.0, centre_mm=(0.0, 0.0))


@pytest.mark.parametrize("machine", ["table_table", "head_table"])
@pytest.mark.parametrize("inverse_time", [False, True], ids=["G94", "G93"])
def test_generated_five_axis_part_reads_back_to_its_three_axis_truth(sphere_part, machine,
                                                                     inverse_time):
    """Every point of the 3-axis part has a 5-axis point within 0.01 mm whose direction is within
    0.2 deg of the exact normal; the extrusion feed (G94) or the extrusion time (G93) is kept."""
    part = sphere_part
    m = load_machine(machine)
    text = five_axis_gcode(part, m, inverse_time)
    assert ("G93" in text) == inverse_time and f" {m.letters[0]}" in text
    tp = parse_gcode_text(text, machine=m)
    nr = plan_normals(tp)
    rows = part.points()
    dist, near = cKDTree(tp.xyz_mm[nr.rows]).query(part.xyz_mm[rows])
    err = _angle_deg(nr.normal[near], part.normal[rows])
    assert dist.max() < 0.01 and err.max() < 0.2
    assert tp.n_layers == parse_gcode_text(part.gcode).n_layers
    tilt = _angle_deg(part.normal[rows], np.array([0, 0, 1.0]))
    assert tilt.max() > 15                   # the part does tilt the nozzle
    seg = np.linalg.norm(np.diff(tp.xyz_mm, axis=0, prepend=tp.xyz_mm[:1]), axis=1)
    seg3 = np.linalg.norm(np.diff(part.xyz_mm, axis=0, prepend=part.xyz_mm[:1]), axis=1)
    ext, ext3 = tp.extrude, part.extrude
    time5 = float((seg[ext] / tp.feed_mm_s[ext]).sum())
    time3 = float((seg3[ext3] / part.feed_mm_s[ext3]).sum())
    assert abs(time5 / time3 - 1) < 1e-3
    assert np.median(np.abs(tp.feed_mm_s[ext] / 30.0 - 1)) < 1e-3


def test_aim_points_the_nozzle_along_the_normal():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(200, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.3
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = rng.uniform(-30, 30, size=(200, 3))
    for name in ("table_table", "head_table", "open5x", "s4_core_r_theta"):
        m = load_machine(name)
        words = aim(m, n)
        part, up = m.to_part(m.from_part(p, words), words)
        assert _angle_deg(up, n).max() < 1e-5 and np.abs(part - p).max() < 1e-9


def test_example_cli_writes_five_axis_file_that_plans(tmp_path, capsys):
    """`nps example --machine` + `nps plan --machine`: PART.csv holds the exact points and normals
    of the part (its --normals-csv), and the plan is feasible."""
    g = tmp_path / "ex5.gcode"
    truth = tmp_path / "truth.csv"
    assert main(["-q", "example", str(g), "--machine", "head_table", "--inverse-time",
                 "--size", "16", "--normals-csv", str(truth)]) == 0
    # a cooling dwell at each layer change: recorded, reported and waited for
    g.write_text(g.read_text().replace("; move to next layer", "G4 P1500\n; move to next layer"))
    assert main(["-q", "plan", str(g), "--machine", "head_table", "-o", str(tmp_path / "o"),
                 "--no-rapid"]) == 0
    import json
    rep = json.loads((tmp_path / "o" / "ex5_report.json").read_text())
    layers = g.read_text().count("; move to next layer")
    assert rep["metrics"]["dwells"] == {"rows": layers, "total_s": 1.5 * layers,
                                        "waited_s": 1.5 * layers}

    def load(p):
        with open(p) as fh:
            return np.array([[float(v) for v in r] for r in list(csv.reader(fh))[1:]])
    got, want = load(tmp_path / "o" / "ex5.csv"), load(truth)
    dist, near = cKDTree(got[:, :3]).query(want[:, :3])
    assert dist.max() < 0.01 and _angle_deg(got[near, 3:], want[:, 3:]).max() < 0.2
    # the trajectory's tool z is -n within the tilt cone (the part tilts less than 40 deg)
    with open(tmp_path / "o" / "ex5_traj.csv") as fh:
        rows = list(csv.DictReader(fh))
    tilt = np.array([float(r["tilt"]) for r in rows if r["extrude"] == "1"])
    assert 5 < tilt.max() < 40


def test_inverse_time_without_machine_is_an_option_error(tmp_path, capsys):
    assert main(["-q", "example", str(tmp_path / "x.gcode"), "--inverse-time"]) == 2
    assert "--machine" in capsys.readouterr().err


def test_partial_tool_vectors_estimate_only_the_rest():
    """I J K from the last layer on: those points keep the file's vector, the earlier ones get
    estimated normals (the planar layers: straight up), and a warning says how many."""
    part = make_part("sphere", "square", size_mm=16.0)
    last = int(part.layer.max())
    text = part.gcode.replace(f"; move to next layer ({last})",
                              f"I0 J0.6 K0.8 ; move to next layer ({last})")
    tp = parse_gcode_text(text)
    nr = plan_normals(tp)
    after = tp.line[nr.rows] > text[:text.index("I0 J0.6")].count("\n") + 1
    assert after.any() and (~after).any()
    assert np.allclose(nr.normal[after], [0, 0.6, 0.8])
    planar = tp.layer[nr.rows] < 4
    assert np.allclose(nr.normal[planar & ~after], [0, 0, 1], atol=1e-6)
    assert any("have no tool direction in the file: estimated" in w for w in nr.warnings)
