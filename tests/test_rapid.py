"""RAPID export: grammar, declarations, round trip of every move, splitting, names, atomic writes."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rapid_synth import helix_trajectory  # noqa: E402

from planner.errors import InputError  # noqa: E402
from planner.rapid import (RapidCell, render_rapid, round_quaternions,  # noqa: E402
                           sanitize_identifier, write_rapid)
from planner.rapid_read import RapidSyntaxError, parse_module, read_program  # noqa: E402

CELL = RapidCell(robot_name="IRB 4600-60/2.05", tool_name="tNozzle-30deg", tcp_mm=(12.5, 0, 180.25),
                 tcp_quat_wxyz=(0.9659258, 0, 0.2588190, 0), tool_mass_kg=3.2,
                 tool_cog_mm=(5, 0, 90), wobj_mm=(1500, -20, 350.5),
                 wobj_quat_wxyz=(0.7071068, 0, 0, 0.7071068), wobj_name="bed",
                 ao_scale=0.5)
SIGNALS = (CELL.ao_signal, CELL.do_signal)
IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,31}")


@pytest.fixture(scope="module")
def small():
    return helix_trajectory(n_runs=4, pts_per_run=150, seed=1)


def _read(files):
    return read_program(files, signals=SIGNALS, ao_signal=CELL.ao_signal, do_signal=CELL.do_signal)


def _angle_deg(q1, q2):
    d = np.abs(np.einsum("ij,ij->i", q1 / np.linalg.norm(q1, axis=1, keepdims=True),
                         q2 / np.linalg.norm(q2, axis=1, keepdims=True)))
    return np.degrees(2 * np.arccos(np.clip(d, 0, 1)))


def _row_kinds(traj):
    """Expected instruction family per row from the synthetic travel pattern."""
    ext = traj.extrude.copy()
    ext[0] = False
    nxt = np.append(ext[1:], False)
    prv = np.insert(ext[:-1], 0, False)
    return ext, nxt, prv


@pytest.mark.parametrize("mode", ["ao", "triggspeed", "do", "none"])
def test_single_module_parses_declares_and_round_trips(small, mode):
    traj, conf = small
    files = render_rapid("helix part", traj, CELL, conf, extruder=mode)
    assert list(files) == ["helix part.mod"]
    rd = _read(files)
    assert rd.problems == []
    mod = rd.modules["helix part.mod"]
    assert mod.name == "helix_part"
    # tool and wobj are declared once, PERS and global, with the cell's values
    decl = {d.name: d for d in mod.decls}
    tool = sanitize_identifier(CELL.tool_name)
    assert decl[tool].storage == "PERS" and not decl[tool].local and decl[tool].type == "tooldata"
    assert decl["bed"].storage == "PERS" and decl["bed"].type == "wobjdata"
    tdata, wdata = rd.data[tool.upper()], rd.data["BED"]
    assert np.allclose(tdata[1][0], CELL.tcp_mm, atol=5e-4)
    assert abs(np.linalg.norm(tdata[1][1]) - 1) < 1e-6
    assert tdata[2][0] == pytest.approx(3.2) and np.allclose(tdata[2][1], CELL.tool_cog_mm)
    assert np.allclose(wdata[3][0], CELL.wobj_mm, atol=5e-4)
    assert _angle_deg(np.array([wdata[3][1]]), np.array([CELL.wobj_quat_wxyz]))[0] < 1e-3

    mv = rd.moves
    M = len(traj)
    assert len(mv) == M                       # one move per row, in row order
    ext, nxt, prv = _row_kinds(traj)
    lin = mv.instr != "MoveAbsJ"
    # extrusion rows and the lift/lower rows are Cartesian, the transfer rows joint moves
    assert np.all(lin[ext])
    assert not lin[0]
    travel = ~ext & (np.arange(M) > 0)
    assert np.any(travel & lin) and np.any(travel & ~lin)
    assert np.all(lin[travel & (prv | nxt)])
    # position, orientation and confdata of every robtarget
    err_mm = np.linalg.norm(mv.xyz_mm[lin] - traj.xyz_m[lin] * 1e3, axis=1)
    assert err_mm.max() < 0.005
    assert _angle_deg(mv.quat_wxyz[lin], traj.quat_wxyz[lin]).max() < 0.01
    assert np.array_equal(mv.conf[lin], conf[lin])
    assert np.all(np.abs(np.linalg.norm(mv.quat_wxyz[lin], axis=1) - 1) <= 1e-6)
    # joint targets
    assert np.abs(mv.joints_deg[~lin] - np.degrees(traj.q_rad[~lin])).max() < 1e-4
    # times: each \T is the planned segment time, and they add up
    dt = np.diff(traj.t_s)
    assert np.isnan(mv.t_s[0])
    assert np.abs(mv.t_s[1:] - dt).max() < 1.5e-6
    ext_time = dt[ext[1:]].sum()
    assert abs(mv.t_s[ext].sum() - ext_time) / ext_time < 1e-3
    assert abs(mv.t_s[1:].sum() - (traj.t_s[-1] - traj.t_s[0])) < 1e-6
    # zones: fine at run ends and where a run starts, the small zone inside runs
    run_end = ext & ~(nxt & np.append(traj.run[1:] == traj.run[:-1], False))
    assert np.all(mv.zone[run_end] == "fine")
    assert np.all(mv.zone[np.append(ext[1:] & ~ext[:-1], False)] == "fine")
    assert set(mv.zone[ext & ~run_end]) == {"z1"}
    assert set(mv.tool) == {tool} and set(mv.wobj[lin]) == {"bed"}
    # the speeddata named is the commanded feed (mm/s)
    feeds = {int(round(f * 1e3)) for f in traj.feed_m_s[ext]}
    assert {int(s[len("nps_v"):]) for s in mv.speed[ext]} == feeds
    assert len(set(mv.speed[travel])) == 1
    head = files["helix part.mod"].splitlines()
    assert "    ConfL \\On;" in head[:20] and "    SingArea \\Off;" in head[:20]


def _segment_filament_mm(traj):
    seg_m = np.insert(np.linalg.norm(np.diff(traj.xyz_m, axis=0), axis=1), 0, 0.0)
    return np.where(traj.extrude, traj.e_per_m * seg_m, 0.0)


def test_extruder_signals_follow_the_plan(small):
    traj, conf = small
    ext, _, _ = _row_kinds(traj)
    travel = ~ext & (np.arange(len(traj)) > 0)
    rd = _read(render_rapid("p", traj, CELL, conf, extruder="ao"))
    # each segment's output is its mean filament rate: the filament over its \T
    mv = rd.moves
    want = _segment_filament_mm(traj)[ext] / mv.t_s[ext] * CELL.ao_scale
    assert np.abs(mv.ao[ext] - want).max() <= 5e-5 + 1e-9
    assert np.all(mv.ao[travel] == 0)
    # a constant-rate stretch writes no trigger: fewer TriggL than extrusion moves
    n_trigg = int((rd.moves.instr == "TriggL").sum())
    assert 0 < n_trigg < ext.sum()

    rd = _read(render_rapid("p", traj, CELL, conf, extruder="triggspeed", dip_lag_s=0.04))
    assert np.all(rd.moves.instr[ext] == "TriggL")
    assert np.allclose(rd.moves.speed_scale[ext], traj.e_per_m[ext] / 1e3 * CELL.ao_scale,
                       rtol=5e-4)      # 4 significant digits
    assert np.all(rd.moves.ao[travel] == 0)

    rd = _read(render_rapid("p", traj, CELL, conf, extruder="do"))
    assert np.all(rd.moves.do[ext] == 1) and np.all(rd.moves.do[travel] == 0)

    rd = _read(render_rapid("p", traj, CELL, conf, extruder="none"))
    assert np.all(np.isnan(rd.moves.ao)) and np.all(np.isnan(rd.moves.do))


def test_line_limit_is_exact(small):
    traj, conf = small
    text = render_rapid("p", traj, CELL, conf)["p.mod"]
    n = text.count("\n")
    assert not text.endswith("\n\n") and len(text.splitlines()) == n
    assert list(render_rapid("p", traj, CELL, conf, max_lines=n)) == ["p.mod"]
    split = render_rapid("p", traj, CELL, conf, max_lines=n - 1)
    assert "p_main.mod" in split and "p_01.mod" in split
    assert all(t.count("\n") <= n - 1 for t in split.values())


def _bodies(files, stem):
    """The instruction lines of the parts in load order (the single module: its main body)."""
    lines = []
    for name in sorted(f for f in files if re.fullmatch(re.escape(stem) + r"_\d+\.mod", f)):
        body = files[name].splitlines()
        lines += body[4:-2]
    return lines


def test_large_program_splits_at_travel_and_loads_every_part_in_order():
    traj, conf = helix_trajectory(n_runs=50, pts_per_run=1000, seed=2)
    assert len(traj) > 50_000
    notes: list[str] = []
    files = render_rapid("big-part", traj, CELL, conf, max_lines=2000, notes=notes)
    assert notes == []
    parts = sorted(f for f in files if f != "big-part_main.mod")
    assert len(parts) >= 25 and all(re.fullmatch(r"big-part_\d{2}\.mod", p) for p in parts)
    for name, text in files.items():
        assert text.count("\n") <= 2000, name
    rd = _read(files)
    assert rd.problems == []
    assert [c[0] for c in rd.calls] == parts        # each part loaded and called once, in order
    main = files["big-part_main.mod"]
    assert main.count("StartLoad \\Dynamic") == len(parts) and main.count("UnLoad ") == len(parts)
    assert "PERS tooldata" in main and "PERS tooldata" not in files[parts[0]]
    assert "LOCAL" not in main
    # the parts together are exactly the single-module program's moves
    single = render_rapid("big-part", traj, CELL, conf, max_lines=10**9)["big-part.mod"]
    single_lines = single.splitlines()
    # after the set-up (ConfL, SingArea, SetAO, the override check, TriggIO off), up to the
    # final SetAO before the error handler
    start = single_lines.index("  PROC main()") + 9
    assert single_lines[start - 1].startswith("    TriggIO nps_off")
    end = single_lines.index("  ERROR") - 1
    assert _bodies(files, "big-part") == single_lines[start:end]
    # every cut is between runs, where the robot stands (fine) with the extruder off
    mv = rd.moves
    first = np.flatnonzero(np.append(True, mv.module[1:] != mv.module[:-1]))
    assert first.size == len(parts)
    inside = traj.extrude[first[1:]] & traj.extrude[first[1:] - 1] & (
        traj.run[first[1:]] == traj.run[first[1:] - 1])
    assert not np.any(inside)
    assert np.all(mv.zone[first[1:] - 1] == "fine") and np.all(mv.ao[first[1:] - 1] == 0)
    # and fills the limit reasonably (cuts are at the last travel move that fits)
    sizes = [files[p].count("\n") for p in parts[:-1]]
    assert min(sizes) > 2000 - 1100 - 6
    # round trip holds across parts
    lin = mv.instr != "MoveAbsJ"
    assert np.linalg.norm(mv.xyz_mm[lin] - traj.xyz_m[lin] * 1e3, axis=1).max() < 0.005
    deg = np.degrees(traj.q_rad)[:, [0, 3, 5]]
    clear = np.all(np.abs(deg - 90 * np.round(deg / 90)) >= 0.01, axis=1)  # off a boundary
    assert np.array_equal(mv.conf[lin & clear], conf[lin & clear])
    ext = traj.extrude & (np.arange(len(traj)) > 0)
    ext_time = np.diff(traj.t_s)[ext[1:]].sum()
    assert abs(mv.t_s[ext].sum() - ext_time) / ext_time < 1e-3


def test_a_run_longer_than_the_limit_is_kept_whole_and_reported():
    """A cut inside a run would re-link modules while the robot moves (the motion queue drains,
    the robot stops with the extruder on): the part holding the long run grows instead, and
    the program says so."""
    traj, conf = helix_trajectory(run_lengths=[120, 2500, 80], seed=3)
    notes: list[str] = []
    files = render_rapid("long", traj, CELL, conf, max_lines=1000, notes=notes)
    long = [n for n in notes if "runs longer than a module" in n]
    assert len(long) == 1 and "run 1 runs longer than a module" in long[0]
    # the other note: this synthetic part 1 runs 3.3 s, too short to be sure part 2 is loaded
    assert [n for n in notes if n not in long] == [
        n for n in notes if n.startswith("part 2 loads while part 1 runs")]
    sizes = {f: t.count("\n") for f, t in files.items()}
    assert sum(n > 1000 for n in sizes.values()) == 1
    rd = _read(files)
    assert rd.problems == []
    mv = rd.moves
    assert len(mv) == len(traj)
    # no part starts inside a run: every first move of a part follows a standstill
    first = np.flatnonzero(np.append(True, mv.module[1:] != mv.module[:-1]))[1:]
    assert first.size == len(files) - 2
    assert np.all(mv.zone[first - 1] == "fine")
    assert not np.any(traj.extrude[first] & traj.extrude[first - 1]
                      & (traj.run[first] == traj.run[first - 1]))
    ext = traj.extrude & (np.arange(len(traj)) > 0)
    want = _segment_filament_mm(traj)[ext] / mv.t_s[ext] * CELL.ao_scale
    assert np.allclose(mv.ao[ext], want, rtol=0.0101, atol=6e-5)
    assert np.linalg.norm(mv.xyz_mm[ext] - traj.xyz_m[ext] * 1e3, axis=1).max() < 0.005


def test_identifiers_are_sanitised():
    cases = ["3D-benchy part", "a" * 60, "my part (v2).gcode", "--", "ÄÖÜ vase", "MODULE",
             "tool0", "x", "_under_", "wobj0"]
    for c in cases:
        s = sanitize_identifier(c)
        assert IDENT.fullmatch(s), (c, s)
        assert s.upper() not in {"MODULE", "TOOL0", "WOBJ0"}
    assert sanitize_identifier("3D-benchy part") == "nps_3D_benchy_part"
    assert sanitize_identifier("my part (v2).gcode") == "my_part_v2_gcode"
    long1, long2 = "a" * 40 + "_first", "a" * 40 + "_second"
    assert sanitize_identifier(long1) != sanitize_identifier(long2)
    assert len(sanitize_identifier(long1)) == 32
    assert len(sanitize_identifier("b" * 50, max_len=29)) == 29


def test_long_stem_modules_and_strings_stay_within_limits(small):
    traj, conf = small
    stem = "A very long part name with spaces and-dashes 0123456789"
    files = render_rapid(stem, traj, CELL, conf, max_lines=400, load_dir="HOME:/nps/jobs")
    mods = [parse_module(t, f) for f, t in files.items()]
    names = [m.name for m in mods]
    assert all(IDENT.fullmatch(n) for n in names) and len(set(names)) == len(names)
    assert any(n.endswith("_main") for n in names)
    rd = _read(files)
    assert rd.problems == []
    with pytest.raises(InputError, match="80"):
        render_rapid(stem, traj, CELL, conf, max_lines=400, load_dir="HOME:/" + "d" * 80)
    with pytest.raises(InputError, match="80"):
        render_rapid("p" * 80, traj, CELL, conf, max_lines=400)


def test_quaternions_are_unit_after_rounding():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(200_000, 4))
    qi = round_quaternions(q)
    norm = np.sqrt((qi.astype(np.float64) ** 2).sum(axis=1)) / 1e6
    ours = np.abs(norm - 1)
    assert ours.max() <= 5e-7
    # plain rounding of each component lands further from unit norm
    plain = np.rint(q / np.linalg.norm(q, axis=1, keepdims=True) * 1e6) / 1e6
    plain_err = np.abs(np.linalg.norm(plain, axis=1) - 1)
    assert plain_err.max() > 1.5 * ours.max() and plain_err.mean() > 1.5 * ours.mean()
    # exact zeros of axis-aligned orientations stay exact
    s = np.sqrt(0.5)
    axis = np.array([[s, 0, 0, s], [0, 1, 0, 0], [s, 0, s, 0], [0.9659258, 0, 0.258819, 0]])
    assert np.all(round_quaternions(axis)[axis == 0] == 0)
    assert _angle_deg(qi / 1e6, q).max() < 1e-3


def test_output_is_deterministic_and_written_atomically(small, tmp_path):
    traj, conf = small
    a = render_rapid("p", traj, CELL, conf, max_lines=500)
    b = render_rapid("p", traj, CELL, conf, max_lines=500)
    assert a == b
    paths = write_rapid(tmp_path, "p", traj, CELL, conf, max_lines=500)
    assert sorted(p.name for p in paths) == sorted(a)
    assert all((tmp_path / n).read_text() == t for n, t in a.items())
    # a later single-module run replaces the parts instead of leaving a second program behind,
    # but leaves another part's program alone even when its name looks like one of ours
    write_rapid(tmp_path, "p_02", traj, CELL, conf)
    write_rapid(tmp_path, "p", traj, CELL, conf)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.mod", "p_02.mod"]
    # a failing render writes nothing
    with pytest.raises(InputError):
        write_rapid(tmp_path / "new", "p", traj, CELL, conf, zone="z7")
    assert not (tmp_path / "new").exists() or not any((tmp_path / "new").iterdir())


@pytest.mark.parametrize("kw,msg", [({"extruder": "pwm"}, "extruder"), ({"zone": "z7"}, "zone"),
                                    ({"max_lines": 5}, "max lines")])
def test_bad_options_are_input_errors(small, kw, msg):
    traj, conf = small
    with pytest.raises(InputError, match=msg):
        render_rapid("p", traj, CELL, conf, **kw)


def test_bad_signal_name_is_an_input_error(small):
    traj, conf = small
    from dataclasses import replace
    with pytest.raises(InputError, match="analog output"):
        render_rapid("p", traj, replace(CELL, ao_signal="AO Extruder"), conf)


def test_reader_rejects_what_a_controller_would(small):
    traj, conf = small
    good = render_rapid("p", traj, CELL, conf)["p.mod"]
    assert _read({"p.mod": good}).problems == []

    def problems(text):
        return _read({"p.mod": text}).problems

    # a name used but never declared
    tool = sanitize_identifier(CELL.tool_name)
    assert any(f"{tool} is not declared" in p
               for p in problems(good.replace(f"PERS tooldata {tool} ", "PERS tooldata tOther ")))
    # a signal the controller does not have
    assert any("AO_Extruder is not declared" in p
               for p in read_program({"p.mod": good}, signals=()).problems)
    # too many digits for single precision, identifiers and strings too long
    assert any("single precision" in p for p in problems(good.replace("[3.200,", "[3.2000001,")))
    long_id = "x" * 33
    assert any("identifier longer" in p for p in
               problems(good.replace("SingArea \\Off;", f"SingArea \\Off;\n    {long_id} := 1;")))
    assert any("string longer" in p for p in problems(good.replace('""', '"' + "s" * 81 + '"', 1)))
    # a quaternion that is not unit, a wrong argument count
    bad_q = re.sub(r"\[\[([-0-9.]+),([-0-9.]+),([-0-9.]+)\],\[([-0-9.]+),",
                   lambda m: f"[[{m[1]},{m[2]},{m[3]}],[{float(m[4]) + 1e-4:.6f},",
                   good.split("    MoveL", 1)[1], count=1)
    assert any("norm" in p for p in problems(good.split("    MoveL", 1)[0] + "    MoveL" + bad_q))
    assert any("required arguments" in p for p in problems(good.replace(", z1, ", ", ", 1)))
    # syntax errors stop the reader with the file and line
    with pytest.raises(RapidSyntaxError, match=r"p.mod:\d+"):
        parse_module(good.replace("SingArea \\Off;", "SingArea \\Off"), "p.mod")
    with pytest.raises(RapidSyntaxError):
        parse_module(good.replace("ENDPROC", "ENDPRC"), "p.mod")
    # a late-bound call into a module that was unloaded
    split = render_rapid("p", traj, CELL, conf, max_lines=300)
    main = split["p_main.mod"]
    first_unload = re.search(r"    UnLoad nps_dir \+ \"p_01.mod\";\n", main).group()
    call = re.search(r"    %\"p_01_run\"%;\n", main).group()
    broken = main.replace(first_unload, "").replace(call, first_unload + call)
    split["p_main.mod"] = broken
    assert any("not loaded" in p for p in _read(split).problems)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_independent_grammar_checker_accepts_the_modules(small):
    """Cross-check with the third-party `rapidchecker` grammar (pyparsing) where installed."""
    check = pytest.importorskip("rapidchecker.check")
    traj, conf = helix_trajectory(n_runs=2, pts_per_run=6, seed=4)
    for mode in ("ao", "triggspeed", "do", "none"):
        for max_lines in ((10**6, 40) if mode == "ao" else (10**6,)):
            for name, text in render_rapid("p", traj, CELL, conf, extruder=mode,
                                           max_lines=max_lines).items():
                assert [str(e) for e in check.check_format(text)] == [], (mode, name)
    text = render_rapid("p", traj, CELL, conf)["p.mod"]
    assert check.check_format(text.replace(", fine, ", ", fine ", 1))   # and it can fail


def test_run_ends_the_timing_flies_through_get_a_zone_not_fine(small):
    """Where the timing chained two runs across a short travel the robot does not stop, so the
    program must not stop it either: no `fine` there, and no module cut there."""
    import dataclasses
    traj, conf = small
    ext, nxt, _ = _row_kinds(traj)
    run_end = np.flatnonzero(ext & ~(nxt & np.append(traj.run[1:] == traj.run[:-1], False)))
    flying = run_end[0]
    v = traj.v_m_s.copy()
    v[flying] = 0.02
    moving = dataclasses.replace(traj, v_m_s=v)
    mv = _read(render_rapid("fly", moving, CELL, conf)).moves
    assert mv.zone[flying] == "z1"
    assert all(mv.zone[r] == "fine" for r in run_end[1:])
    # the splitter must not cut where the robot moves: with a tiny budget every legal cut is
    # used, and the row after the flying end never starts a part
    files = render_rapid("fly", moving, CELL, conf, max_lines=120)
    parts = [n for n in files if re.fullmatch(r"fly_\d+\.mod", n)]
    assert len(parts) > 2
    rd = _read(files).moves
    starts = {int(np.flatnonzero(rd.module == p.removesuffix(".mod"))[0]) for p in parts}
    assert flying + 1 not in starts


def _flying(traj):
    """The small trajectory with its first run end chained into the next run (the robot does
    not stop there), as the timing stage does across short travels."""
    import dataclasses
    ext, nxt, _ = _row_kinds(traj)
    run_end = np.flatnonzero(ext & ~(nxt & np.append(traj.run[1:] == traj.run[:-1], False)))
    v = traj.v_m_s.copy()
    v[run_end[0]] = 0.02
    v[run_end[0] + 1] = 0.05          # and the lift after it flies too
    return dataclasses.replace(traj, v_m_s=v), int(run_end[0])


_MOVE = re.compile(r"^\s*(MoveL|MoveAbsJ|TriggL)\b.*,\s*(fine|z\d+)\s*,"
                   r"\s*[A-Za-z]\w*(\\WObj:=\w+)?;$")


@pytest.mark.parametrize("mode", ["ao", "triggspeed", "do"])
def test_extruder_switches_on_the_path_not_between_fly_by_moves(small, mode):
    """A SetAO/SetDO after a fly-by move runs while the robot is still on that move (the program
    pointer runs ahead), so it would stop the extruder early: off must be a trigger at the end
    of the run's last segment, on a trigger at the start of its first."""
    traj, conf = small
    moving, flying = _flying(traj)
    files = render_rapid("fly", moving, CELL, conf, extruder=mode, max_lines=200)
    for name, text in files.items():
        last_zone = "fine"            # the program starts standing
        for line in text.splitlines():
            m = _MOVE.match(line)
            if m:
                last_zone = m.group(2)
            elif re.match(r"\s*Set(AO|DO)\b", line):
                assert last_zone == "fine", (name, line)
    rd = _read(files)
    assert rd.problems == []
    mv = rd.moves
    out = mv.do if mode == "do" else mv.ao
    assert mv.zone[flying] == "z1" and mv.instr[flying] == "TriggL"
    # on (or speed-proportional) during the run's last segment, off from the next move on
    assert out[flying] != 0 and out[flying + 1] == 0
    ext, _, _ = _row_kinds(traj)
    travel = ~ext & (np.arange(len(traj)) > 0)
    assert np.all(out[travel] == 0)
    if mode == "do":
        assert np.all(mv.do[ext] == 1)


def test_fine_exactly_where_the_plan_stands_still(small):
    import dataclasses
    traj, conf = small
    moving, flying = _flying(traj)
    # a rest-to-rest joint transfer also stands at its end (the timing plans travel that way)
    v = moving.v_m_s.copy()
    ext, nxt, prv = _row_kinds(traj)
    transfer = int(np.flatnonzero(~ext & ~nxt & ~prv & (np.arange(len(v)) > 0))[2])
    v[transfer] = 0.0
    moving = dataclasses.replace(moving, v_m_s=v)
    mv = _read(render_rapid("p", moving, CELL, conf)).moves
    assert mv.instr[transfer] == "MoveAbsJ" and mv.zone[transfer] == "fine"
    rest = moving.v_m_s <= 1e-6
    rows = np.arange(1, len(moving) - 1)
    assert np.array_equal(mv.zone[rows] == "fine", rest[rows])
    assert mv.zone[-1] == "fine" and mv.zone[flying] != "fine"


def test_ao_mode_delivers_each_runs_filament(small):
    """Where a run ends standing its last target has TCP speed 0; the output of the last segment
    must still be that segment's mean rate, or the segment is printed dry."""
    traj, conf = small
    rd = _read(render_rapid("p", traj, CELL, conf, extruder="ao"))
    mv = rd.moves
    ext, _, _ = _row_kinds(traj)
    assert np.all(mv.ao[ext] > 0)
    given = np.bincount(traj.run[ext], weights=mv.ao[ext] * mv.t_s[ext] / CELL.ao_scale)
    planned = np.bincount(traj.run[ext], weights=_segment_filament_mm(traj)[ext])
    assert np.abs(given / planned - 1).max() < 1e-3


def _main_and_parts(files):
    main = next(t for f, t in files.items() if f.endswith("_main.mod"))
    return main, {f: t for f, t in files.items() if not f.endswith("_main.mod")}


def test_loader_uses_the_documented_load_and_late_binding_forms(small):
    traj, conf = small
    for load_dir, prefix in (("HOME:", "HOME:/"), ("HOME:/nps/jobs", "HOME:/nps/jobs/"),
                             ("HOME:/nps/", "HOME:/nps/")):
        files = render_rapid("p", traj, CELL, conf, max_lines=300, load_dir=load_dir)
        main, parts = _main_and_parts(files)
        assert "\\File" not in main
        calls = re.findall(r'%"([^"]*)"%', main)
        assert len(calls) == len(parts) and len(set(calls)) == len(calls)
        assert all(":" not in c and IDENT.fullmatch(c) for c in calls)
        # every part's procedure name is its own, and it is what the loader calls
        procs = [re.search(r"PROC (\w+)\(\)", t).group(1) for t in parts.values()]
        assert sorted(procs) == sorted(calls)
        rd = _read(files)
        assert rd.problems == []
        assert rd.data["NPS_DIR"] == prefix
        assert [c[0] for c in rd.calls] == sorted(parts)
        # StartLoad and UnLoad name each file by the same path expression
        starts = re.findall(r"StartLoad \\Dynamic, (nps_dir \+ \"[^\"]+\"), nps_load\d;", main)
        unloads = re.findall(r"UnLoad (nps_dir \+ \"[^\"]+\");", main)
        assert starts == unloads and len(starts) == len(parts)
        assert [s.split('"')[1] for s in starts] == sorted(parts)
        # double buffering: part k+1 starts loading before part k is called, and a session is
        # started again only after its WaitLoad
        lines = main.splitlines()
        at = {ln.strip(): i for i, ln in enumerate(lines)}
        for k in range(len(parts) - 1):
            nxt = next(i for i, ln in enumerate(lines) if "StartLoad" in ln and
                       sorted(parts)[k + 1] in ln)
            assert nxt < at[f'%"{calls[k]}"%;']
        sessions = [re.search(r"(StartLoad|WaitLoad).*?(nps_load\d)", ln).groups()
                    for ln in lines if "Load " in ln and "UnLoad" not in ln]
        for name in ("nps_load1", "nps_load2"):
            kinds = [k for k, sname in sessions if sname == name]
            assert kinds == ["StartLoad", "WaitLoad"] * (len(kinds) // 2)
    # a path the controller's 80-character strings cannot hold is refused before writing
    with pytest.raises(InputError, match="80"):
        render_rapid("p", traj, CELL, conf, max_lines=300, load_dir="HOME:/" + "d" * 70)


def test_reader_flags_undocumented_or_ambiguous_late_binding(small):
    traj, conf = small
    files = render_rapid("p", traj, CELL, conf, max_lines=300)
    main, parts = _main_and_parts(files)
    qualified = dict(files)
    qualified["p_main.mod"] = main.replace('%"p_01_run"%', '%"p_01:p_01_run"%')
    assert any("module-qualified" in p for p in _read(qualified).problems)
    # two loaded modules with the same procedure name: the late-bound call is ambiguous
    clash = dict(files)
    clash["p_02.mod"] = files["p_02.mod"].replace("PROC p_02_run()", "PROC p_01_run()")
    clash["p_main.mod"] = main.replace('%"p_02_run"%', '%"p_01_run"%').replace(
        '    UnLoad nps_dir + "p_01.mod";\n', "", 1)
    clash["p_main.mod"] = clash["p_main.mod"].replace(
        '    %"p_01_run"%;\n    UnLoad nps_dir + "p_02.mod";',
        '    %"p_01_run"%;\n    UnLoad nps_dir + "p_02.mod";\n    UnLoad nps_dir + "p_01.mod";', 1)
    assert any("2 loaded modules" in p for p in _read(clash).problems)
    # an UnLoad that names the file differently from its StartLoad
    other = dict(files)
    other["p_main.mod"] = main.replace('UnLoad nps_dir + "p_01.mod"',
                                       'UnLoad "HOME:" \\File:="p_01.mod"', 1)
    assert any("was loaded from" in p for p in _read(other).problems)


def test_triggers_are_variables_and_dip_lag_is_written_only_when_given(small):
    traj, conf = small
    text = render_rapid("p", traj, CELL, conf, extruder="triggspeed")["p.mod"]
    assert "DipLag" not in text and "VAR triggdata nps_trig;" in text
    assert "TriggSpeed nps_off, 0, 0.000, AO_Extruder, 0;" in text
    lagged = render_rapid("p", traj, CELL, conf, extruder="triggspeed", dip_lag_s=0.04)["p.mod"]
    assert "\\DipLag:=0.040;" in lagged
    assert _read({"p.mod": text}).problems == []
    assert any("must be declared VAR" in p for p in _read(
        {"p.mod": text.replace("VAR triggdata nps_off;", "PERS triggdata nps_off;")}).problems)


def test_every_time_is_positive_even_for_coincident_plan_times(small):
    import dataclasses
    traj, conf = small
    t = traj.t_s.copy()
    k = 5
    t[k] = t[k - 1] + 3e-7               # two planned times inside one microsecond
    files = render_rapid("p", dataclasses.replace(traj, t_s=t), CELL, conf)
    rd = _read(files)
    assert rd.problems == []
    assert np.nanmin(rd.moves.t_s) >= 1e-6 and rd.moves.t_s[k] == pytest.approx(1e-6)
    zero = files["p.mod"].replace("\\T:=", "\\T:=0*", 1)
    assert any("positive time" in p for p in _read({"p.mod": zero}).problems)


def test_speeddata_orientation_speed_covers_the_planned_reorientation(small):
    import dataclasses
    traj, conf = small
    text = render_rapid("p", traj, CELL, conf)["p.mod"]
    assert set(re.findall(r"speeddata \w+ := \[\d+,(\d+),5000,1000\]", text)) == {"500"}
    # a fast turn of the tool on one travel segment: 90 deg in its planned time
    q = traj.quat_wxyz.copy()
    k = int(np.flatnonzero(~traj.extrude[1:])[3]) + 1
    half = np.radians(45)
    turn = np.array([np.cos(half), 0, 0, np.sin(half)])
    w1, v1, w2, v2 = turn[0], turn[1:], q[k - 1, 0], q[k - 1, 1:]
    q[k] = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    rate = 90.0 / (traj.t_s[k] - traj.t_s[k - 1])
    assert rate > 500
    text = render_rapid("p", dataclasses.replace(traj, quat_wxyz=q), CELL, conf)["p.mod"]
    v_ori = {int(v) for v in re.findall(r"speeddata \w+ := \[\d+,(\d+),5000,1000\]", text)}
    assert len(v_ori) == 1 and v_ori.pop() >= max(500, rate)
