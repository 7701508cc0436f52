"""The command line as a user meets it: one-line errors with file and line, exit 2, nothing
half-written; warnings for odd but valid input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "dome_square.gcode"
HEAD = "G21\nG90\nM82\nG92 E0\n"


def _run(capsys, args):
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip().splitlines()


@pytest.mark.parametrize("content, line, words", [
    (HEAD + "G1 X1.2.3 Y4 E1\n", 5, "X1.2.3"),
    (HEAD + "G1 X10 Y10 E1\nG1 Xabc Y4 E2\n", 6, "X"),
    (HEAD + "G1 X10 Y10 E1\nG1 X nan Y4 E2\n", 6, ""),
    (HEAD + "G1 X10 Y10 E1\nG1 X1000000000 Y4 E2\n", 6, ""),
    (HEAD + "G1 X10 Y10 Z5\n", None, "extrusion"),
    (HEAD + "G1 X10 Y10 F600\nG1 E2\nG1 E4\n", None, "2 positive E steps, all at a standstill"),
    ("", None, "empty"),
])
@pytest.mark.parametrize("command", ["normals", "plan"])
def test_bad_gcode_one_line_exit_2_nothing_written(tmp_path, capsys, content, line, words,
                                                   command):
    src = tmp_path / "part.gcode"
    src.write_text(content)
    out = tmp_path / "out"
    args = [command, str(src), "-o", str(out / "part.csv" if command == "normals" else out)]
    rc, _, err = _run(capsys, args)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("nps: error: "), err
    assert str(src) in err[0]
    if line is not None:
        assert f"{src}:{line}:" in err[0]
    assert words.lower() in err[0].lower()
    assert not out.exists() or not any(out.iterdir())


def test_binary_and_missing_files(tmp_path, capsys):
    b = tmp_path / "blob.gcode"
    b.write_bytes(bytes(range(256)) * 20)
    rc, _, err = _run(capsys, ["normals", str(b)])
    assert rc == 2 and len(err) == 1 and str(b) in err[0]
    rc, _, err = _run(capsys, ["plan", str(tmp_path / "nope.gcode")])
    assert rc == 2 and len(err) == 1 and "nope.gcode" in err[0]


def test_single_line_layer_gets_a_normal_and_a_warning(tmp_path, capsys):
    """A layer that is a single straight line is valid input: no Delaunay crash."""
    src = tmp_path / "line.gcode"
    src.write_text(HEAD + "G1 Z0.3 F600 ; move to next layer (0)\n"
                   "G1 X10 Y10 F1200\nG1 X20 Y10 E1 ; perimeter\nG1 X30 Y10 Z0.5 E2 ; perimeter\n")
    out = tmp_path / "line.csv"
    rc, _, err = _run(capsys, ["normals", str(src), "-o", str(out)])
    assert rc == 0
    rows = out.read_text().splitlines()
    assert rows[0] == "x,y,z,i,j,k" and len(rows) == 4
    assert any("warning" in e for e in err)


def test_normals_csv_of_the_example(tmp_path, capsys):
    out = tmp_path / "dome.csv"
    rc, _, err = _run(capsys, ["normals", str(EXAMPLE), "-o", str(out)])
    assert rc == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "x,y,z,i,j,k" and len(lines) == 15897 + 1


def test_flared_vase_example_and_its_normals(tmp_path, capsys):
    """`nps example --vase` writes the vase and its exact deposition directions; `nps normals` on
    the G-code finds them: the wall leans out 20 deg and so does n."""
    g, exact, got = tmp_path / "vase.gcode", tmp_path / "exact.csv", tmp_path / "vase.csv"
    rc, _, _ = _run(capsys, ["example", str(g), "--vase", "flared", "--size", "24",
                             "--normals-csv", str(exact)])
    assert rc == 0
    rc, _, err = _run(capsys, ["normals", str(g), "-o", str(got)])
    assert rc == 0 and any("walls or spirals" in e for e in err)
    a = np.loadtxt(exact, delimiter=",", skiprows=1)
    b = np.loadtxt(got, delimiter=",", skiprows=1)
    assert np.allclose(a[:, :3], b[:, :3])
    wall = a[:, 2] > 2.0                                     # above the solid bottom's first mm
    lean = np.degrees(np.arccos(a[wall, 5]))
    assert wall.sum() > 5000 and np.allclose(lean, 20.0, atol=0.2)
    err_deg = np.degrees(np.arccos(np.clip(np.sum(a[:, 3:] * b[:, 3:], axis=1), -1, 1)))
    assert np.median(err_deg[wall]) < 0.2 and err_deg[wall].max() < 2.0


def test_help_and_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("nps ")
    with pytest.raises(SystemExit) as e:
        main(["plan", "--help"])
    assert e.value.code == 0 and "--max-tilt" in capsys.readouterr().out


def test_unknown_command_and_missing_argument(capsys):
    rc, _, err = _run(capsys, ["frobnicate"])
    assert rc == 2 and len(err) == 1 and err[0].startswith("nps: error:")
    rc, _, err = _run(capsys, ["plan"])
    assert rc == 2 and len(err) == 1 and err[0].startswith("nps: error:")


def test_workers_option_is_checked_before_planning(tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = _run(capsys, ["plan", str(EXAMPLE), "-o", str(out), "--workers", "0"])
    assert rc == 2 and len(err) == 1 and "--workers must be at least 1" in err[0]
    rc, _, err = _run(capsys, ["plan", str(EXAMPLE), "-o", str(out), "--workers", "2",
                               "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2 and len(err) == 1 and "give one of them" in err[0]
    assert not out.exists()
