"""Timed ABB RAPID export: one module, or a loader module plus numbered part modules.

Every move of the trajectory becomes one instruction that arrives at its row with `\\T:=` the
planned segment time, so the controller runs the timing the planner computed instead of its own.

Which instruction a row gets (row i's segment arrives at row i from row i-1; row 0 is the start):
- row 0: `MoveAbsJ` to its joints at `start_speed` (no time: the robot's current pose is unknown);
- extruding rows: `MoveL` (or `TriggL` where the extruder output changes) to a robtarget with the
  given confdata, zone `zone`;
- travel rows that keep the tool orientation and touch a run (the lift just after a run end, the
  lowering onto a run's first point) are Cartesian: `MoveL`; all other travel rows are the
  timing stage's joint-space transfer: `MoveAbsJ` to a jointtarget. `cartesian_travel`
  overrides the rule.
- a G4 dwell's standstill row (`Trajectory.dwell_s`, `planner.dwell`): `WaitTime \\InPos` for
  its time, so the robot has finished the move before (a `fine` row) when the wait starts;
- zones: `fine` wherever the plan stands still (planned TCP speed 0: run ends and starts the
  timing did not chain, the ends of rest-to-rest travel moves) and at the last row, `zone` /
  `travel_zone` elsewhere. A zone larger than half the adjacent segment is reduced by the
  controller itself (RAPID reference, zonedata), so z1 on 0.3 mm segments is legal.

Extruder modes (signal names from `RapidCell`). Every output change is a trigger on the move's
own path (`TriggL`), never a `SetAO`/`SetDO` between moves: logical instructions run ahead of
the robot, so after a fly-by point they would fire while the nozzle is still extruding.
- "ao": the analog output carries the mean filament rate (e_per_m * length / \\T, mm/s) *
  ao_scale of each group of segments whose rates share one `ao_step` band, so the filament of
  every group is exact and no segment is off by more than the step. It is set by `TriggIO \\Start`
  at distance 0 of the move's own path, so the rate changes where the segment starts. Only moves
  whose rounded value differs from the previous segment carry such a trigger; the others are
  plain `MoveL`, so a constant-speed run costs one line per point.
- "triggspeed": `TriggSpeed` with ScaleValue = filament mm per TCP mm * ao_scale (4 significant
  digits, finer than an analog output resolves), so the output follows the robot's actual TCP
  speed (`\\DipLag` where given); redefined where the ratio changes.
- "do": a digital output, on by a `\\Start` trigger on a run's first segment.
- "none": motion only.
Each run's last segment carries a second trigger (`\\T2`, or the only one) at distance 0 from
its end point that sets the output to 0; these constant triggers (`nps_off`, and `nps_on` of
"do") are defined once at the start of main. Travel rows run with the output at 0 (the timing
stage's retract / unretract rates on travel rows are not exported). Rows that do not move (the
G-code's retract / prime, planner/retract.py) are a `WaitTime \\InPos` of their planned time at
standstill, with the analog output at their (negative for a retract) filament rate, or the
cell's retract / prime digital output high, during it.
Speeddata: one `nps_vN` per distinct commanded feed of the extrusion rows (mm/s), one for all
travel rows (their fastest); `\\T` (the time of the whole move) replaces the speeddata, which
only has to be valid; its orientation speed is raised above the fastest planned reorientation
anyway so the data stays consistent with the plan. Every `\\T` is >= 1 us (positive even where
two planned times round to the same microsecond); ABB documents no smaller bound.
Numbers follow single precision: mm with 3 decimals, quaternions with 6 (re-normalised on the
rounded grid), joints with 4, times in whole microseconds of the plan's clock (so they add up).

Splitting: parts are cut only where the extruder is off and the robot stands (after a `fine`
row), each part as full as `max_lines` allows; the loader double-buffers (`StartLoad \\Dynamic`
of the next part while the current one runs, `WaitLoad`, late-bound call, `UnLoad`). Files are
named by one path string `nps_dir + "STEM_NN.mod"` with `nps_dir` ending in '/' (ABB's
"HOME:/DIR/FILE.MOD" form), the same expression in `StartLoad` and `UnLoad`; the call is ABB's
documented late binding `%"procname"%` (no module prefix), so every part's procedure has a
name of its own (`STEM_NN_run`). Tool, wobj, speeddata and the triggdata live in the main module
(global, not LOCAL) so state carries across parts. A run longer than a module is never cut (the
motion queue would drain at the re-link and the robot stop with the extruder on): its part grows
past `max_lines` and a note says so.

Around the motion: a speed-override check at the start (the times and, in ao / do mode, the
rates hold at 100 % only), an ERROR handler in main that switches the extruder off, and
`nps_extruder_off` for the controller's STOP event routine. Targets whose axis 1, 4 or 6 lies on
a quadrant boundary run under `ConfL \\Off` (`steady_confdata`, `_render_rows`). Extruder values
change only where the rate leaves its `ao_step` band; where a travel meets a bead the zone is at
most z1.
"""
from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .atomic import StagedOutputs
from .errors import InputError
from .progress import Progress
from .retract import standing_rows
from .trajectory import Trajectory

RAPID_MAX_IDENT = 32
RAPID_MAX_STRING = 80
EAX = "[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]"
EXTRUDER_MODES = ("ao", "triggspeed", "do", "none")
# predefined zonedata and speeddata of the controller (RAPID reference, zonedata / speeddata)
ZONES = ("fine", "z0", "z1", "z5", "z10", "z15", "z20", "z30", "z40", "z50", "z60", "z80",
         "z100", "z150", "z200")
SPEEDS = ("v5", "v10", "v20", "v30", "v40", "v50", "v60", "v80", "v100", "v150", "v200", "v300",
          "v400", "v500", "v600", "v800", "v1000", "v1500", "v2000", "v2500", "v3000", "v4000",
          "v5000", "v6000", "v7000", "vmax")
RESERVED = frozenset("""ALIAS AND BACKWARD CASE CONNECT CONST DEFAULT DIV DO ELSE ELSEIF ENDFOR
ENDFUNC ENDIF ENDMODULE ENDPROC ENDRECORD ENDTEST ENDTRAP ENDWHILE ERROR EXIT FALSE FOR FROM FUNC
GOTO IF INOUT LOCAL MOD MODULE NOSTEPIN NOT NOVIEW OR PERS PROC RAISE READONLY RECORD RETRY RETURN
STEP SYSMODULE TEST THEN TO TRAP TRUE TRYNEXT UNDO VAR VIEWONLY WHILE WITH XOR""".split())
# predefined data a program must not redeclare
PREDEFINED = frozenset(n.upper() for n in ("tool0", "wobj0", "load0", "main") + ZONES + SPEEDS)

# names of the data this writer declares itself
TRIG = "nps_trig"          # redefined where the output value changes
TRIG_ON = "nps_on"         # "do": output on at the start of a run's first segment
TRIG_OFF = "nps_off"       # output 0 at the end of a run's last segment
LOAD_DIR = "nps_dir"
LOAD_SESSIONS = ("nps_load1", "nps_load2")
_PART_HEADER_LINES = 6   # MODULE, 2 comments, PROC, ENDPROC, ENDMODULE
# a part shorter than this may not give the controller time to load the next one (a 20,000-line
# module is read in well under this on a controller's flash disk; the replay test models it)
MIN_PRELOAD_S = 5.0
_ORI_SAME_RAD = math.radians(0.05)  # travel rows turning less than this count as Cartesian
_MAX_SPEEDDATA = 64
_V_ORI_DEG_S = 500        # orientation speed of the predefined speeddata
_REST_M_S = 1e-6          # planned TCP speed below this: the robot stands


@dataclass(frozen=True)
class RapidCell:
    """What the RAPID program needs to know about the cell, in RAPID units (mm, kg)."""

    robot_name: str
    tool_name: str
    tcp_mm: Sequence[float]              # TCP in the tool0 (flange) frame
    tcp_quat_wxyz: Sequence[float]
    tool_mass_kg: float
    tool_cog_mm: Sequence[float]         # centre of gravity in the tool0 frame
    wobj_mm: Sequence[float]             # bed (wobj uframe) in the robot base frame
    wobj_quat_wxyz: Sequence[float]
    wobj_name: str = "wobjBed"
    tool_inertia_kgm2: Sequence[float] = (0.0, 0.0, 0.0)  # ix, iy, iz about the cog
    ao_signal: str = "AO_Extruder"       # controller signals (configured on the controller)
    do_signal: str = "DO_Extruder"
    ao_scale: float = 1.0                # analog value per filament mm/s
    # digital outputs the extruder retracts / primes on while high ([signals]
    # extruder_retract_do, extruder_prime_do); "": the analog output carries a negative / positive
    # rate for the action instead ("ao", "triggspeed"), or the robot only waits ("do", "none")
    retract_do: str = ""
    prime_do: str = ""


# ---- names -------------------------------------------------------------------------------------

def sanitize_identifier(name: str, max_len: int = RAPID_MAX_IDENT, prefix: str = "nps_") -> str:
    """A RAPID identifier from any text: letters, digits, '_', starting with a letter, <= max_len.

    Characters outside [A-Za-z0-9_] become '_' (runs collapsed); a name that does not start with a
    letter, or is a reserved word or predefined data, gets `prefix`. Long names are cut to max_len
    with a short digest of the full name so that different long names stay different.
    """
    s = re.sub(r"[^A-Za-z0-9_]+", "_", str(name)).strip("_")
    s = re.sub(r"_+", "_", s)
    if not s:
        s = prefix.rstrip("_") or "nps"
    if not s[0].isalpha() or s.upper() in RESERVED or s.upper() in PREDEFINED:
        s = prefix + s
    if len(s) > max_len:
        digest = _base36(_crc(name))[:4] if max_len >= 12 else ""
        keep = max_len - (len(digest) + 1 if digest else 0)
        s = s[:keep].rstrip("_") + ("_" + digest if digest else "")
    return s


def _crc(text: str) -> int:
    return zlib.crc32(str(text).encode("utf-8"))


def _base36(v: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    for _ in range(6):
        v, r = divmod(v, 36)
        out += digits[r]
    return out


def _check_signal(name: str, what: str) -> str:
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name or "") or len(name) > RAPID_MAX_IDENT:
        raise InputError(f"{what} '{name}' is not a RAPID identifier (letters, digits, '_', "
                         f"<= {RAPID_MAX_IDENT} characters)")
    return name


def _comment(text: str) -> str:
    """Printable ASCII only, short enough to read on a teach pendant."""
    clean = "".join(c if 32 <= ord(c) < 127 else "?" for c in str(text))
    return clean[:76]


def _rapid_string(text: str, what: str) -> str:
    s = str(text)
    if any(not 32 <= ord(c) < 127 for c in s) or '"' in s or "\\" in s:
        raise InputError(f"{what} '{s}' must be printable ASCII without quotes or backslashes")
    if len(s) > RAPID_MAX_STRING:
        raise InputError(f"{what} '{s}' is longer than the {RAPID_MAX_STRING} characters a "
                         "RAPID string holds")
    return '"' + s + '"'


# ---- numbers -----------------------------------------------------------------------------------

def round_quaternions(q: np.ndarray, decimals: int = 6) -> np.ndarray:
    """Unit quaternions on the 10^-decimals grid with | |q| - 1 | under half a grid step.

    Plain rounding of each component leaves the norm off by up to about 1e-6. Here the largest
    component, then the second largest, is nudged by up to two grid steps where that brings the
    integer sum of squares closer to 10^(2 decimals): the largest guarantees the bound (its step
    changes the norm most), the second refines it. Orientation moves by a few 1e-6 rad at most.
    Returns the integer grid values (N, 4) int64: the quaternion is q_int / 10^decimals.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-9):
        raise ValueError("quaternions must be finite and non-zero")
    scale = 10 ** decimals
    qi = np.rint(q / n * scale).astype(np.int64)
    target = scale * scale
    sumsq = (qi * qi).sum(axis=1)
    order = np.argsort(-np.abs(qi), axis=1, kind="stable")
    for rank in range(2):  # smaller components would buy little and blur exact zeros
        j = order[:, rank:rank + 1]
        c = np.take_along_axis(qi, j, axis=1)[:, 0]
        rest = sumsq - c * c
        best_c = c
        best_err = np.abs(sumsq - target)
        for k in (-2, -1, 1, 2):
            cand = c + k
            err = np.abs(rest + cand * cand - target)
            better = err < best_err
            best_c = np.where(better, cand, best_c)
            best_err = np.where(better, err, best_err)
        np.put_along_axis(qi, j, best_c[:, None], axis=1)
        sumsq = rest + best_c * best_c
    return qi


def _sig7_decimals(values: np.ndarray, max_decimals: int) -> np.ndarray:
    """Decimals per value so that no printed number has more than 7 significant digits."""
    mag = np.abs(np.asarray(values, dtype=np.float64))
    int_digits = np.floor(np.log10(np.maximum(mag, 1.0))).astype(np.int64) + 1
    return np.clip(7 - int_digits, 0, max_decimals)


def _sig_decimals(values: np.ndarray, digits: int, max_decimals: int) -> np.ndarray:
    """Decimals per value for `digits` significant digits (at most `max_decimals`, and within
    single precision)."""
    mag = np.abs(np.asarray(values, dtype=np.float64))
    lead = np.floor(np.log10(np.where(mag > 0, mag, 1.0))).astype(np.int64)
    return np.minimum(np.clip(digits - 1 - lead, 0, max_decimals), _sig7_decimals(values, 99))


def _round_to(values: np.ndarray, decimals: np.ndarray) -> np.ndarray:
    scale = 10.0 ** decimals
    return np.rint(np.asarray(values, dtype=np.float64) * scale) / scale


def _num(v: float, decimals: int) -> str:
    """One scalar at single precision (at most 7 significant digits)."""
    d = int(_sig7_decimals(np.array([v]), decimals)[0])
    r = round(float(v), d)
    return f"{0.0 if r == 0 else r:.{d}f}"


def _quat_text(qi: np.ndarray) -> str:
    return ",".join(f"{c / 1e6:.6f}" for c in qi)


# ---- program -----------------------------------------------------------------------------------

@dataclass
class _Rows:
    """Per-row instruction text and line counts; row 0 is the start move."""
    text: np.ndarray          # (M,) object: the row's lines, each ending in '\n'
    lines: np.ndarray         # (M,) int64 lines per row
    legal_cut: np.ndarray     # (M,) bool: a part may start at this row (extruder off before it)
    run: np.ndarray           # (M,) run id of the row (-1 travel)
    notes: list = field(default_factory=list)


def render_rapid(stem: str, traj: Trajectory, cell: RapidCell, confdata: np.ndarray, *,
                 max_lines: int = 20000, extruder: str = "ao", zone: str = "z1",
                 travel_zone: str = "z5", start_speed: str = "v100", load_dir: str = "HOME:",
                 cartesian_travel: np.ndarray | None = None, scale_lag_s: float = 0.0,
                 dip_lag_s: float = 0.0, ao_step: float = 0.01, notes: list[str] | None = None,
                 progress: Progress = None) -> dict[str, str]:
    """The RAPID program for a timed trajectory as {file name: text}; pure, no disk access.

    `confdata` (M, 4) int: cf1, cf4, cf6, cfx of each row's robtarget (the caller computes it from
    the planned joints). Past `max_lines` lines (every line of a module counts) the program is a
    loader `STEM_main.mod` and parts `STEM_01.mod`, ... cut at travel moves; a run that alone
    exceeds the limit is cut inside and a message is appended to `notes`.
    `load_dir` is the controller directory the part modules are copied to.
    """
    opts = _check_options(extruder, zone, travel_zone, start_speed, max_lines)
    M = len(traj)
    if M < 2:
        raise ValueError("a RAPID program needs at least a start row and one move")
    if not traj.timed:
        raise ValueError("the trajectory must be timed (t_s filled) before RAPID export")
    conf = np.asarray(confdata)
    if conf.shape != (M, 4):
        raise ValueError(f"confdata must be ({M}, 4), got {conf.shape}")
    if not np.all(np.isfinite(conf)) or np.any(conf != np.round(conf)):
        raise ValueError("confdata must be integers")
    conf = conf.astype(np.int64)

    base = sanitize_identifier(stem)
    tool = sanitize_identifier(cell.tool_name, prefix="t_")
    wobj = sanitize_identifier(cell.wobj_name, prefix="w_")
    if tool.upper() == wobj.upper():
        wobj = sanitize_identifier(wobj + "_wobj")
    ao = _check_signal(cell.ao_signal, "analog output") if extruder in ("ao", "triggspeed") else ""
    do = _check_signal(cell.do_signal, "digital output") if extruder == "do" else ""
    names = {"tool": tool, "wobj": wobj, "ao": ao, "do": do,
             "retract": _check_signal(cell.retract_do, "retract output") if cell.retract_do
             else "",
             "prime": _check_signal(cell.prime_do, "prime output") if cell.prime_do else ""}

    conf = steady_confdata(conf, np.degrees(np.asarray(traj.q_rad, dtype=np.float64)))
    rows, speeds = _render_rows(traj, conf, names, extruder, opts, cartesian_travel,
                                cell.ao_scale, scale_lag_s, dip_lag_s, ao_step)
    decls = _declarations(cell, tool, wobj, speeds, extruder)
    off = _extruder_off(extruder, names) + [f"    SetDO {names[k]}, 0;" for k in (
        "retract", "prime") if names[k] and extruder != "none"]
    triggers = _constant_triggers(extruder, names, scale_lag_s)
    info = [f"! nps: {_comment(stem)}: {M - 1} moves, robot {_comment(cell.robot_name)}",
            f"! extruder {extruder}; times are the planned segment times (\\T)"]

    # single module: header, declarations, main(), rows, footer
    init = ["    ConfL \\On;", "    SingArea \\Off;"] + off + _override_check() + triggers
    tail = off + _error_handler(off) + ["  ENDPROC"] + _stop_routine(off)
    single_fixed = 1 + len(info) + len(decls) + 1 + len(init) + len(tail) + 1
    total_rows = int(rows.lines.sum())
    if single_fixed + total_rows <= max_lines:
        mod = _module_name(base, "")
        text = "\n".join([f"MODULE {mod}"] + info + decls + ["  PROC main()"] + init) + "\n"
        text += "".join(rows.text.tolist())
        text += "\n".join(tail + ["ENDMODULE"]) + "\n"
        if progress:
            progress(1, 1)
        if notes is not None:
            notes.extend(rows.notes)
        return {f"{stem}.mod": text}

    load_path = _load_path(load_dir)
    bounds, over = _plan_parts(rows, max_lines - _PART_HEADER_LINES)
    # part k + 1 loads while part k runs (StartLoad \\Dynamic at its start); WaitLoad at the
    # boundary waits only for what is left of the load, at a standstill not in the cycle time
    t_plan = np.asarray(traj.t_s, dtype=np.float64)
    part_s = t_plan[bounds[1:] - 1] - t_plan[np.maximum(bounds[:-1] - 1, 0)]
    for k in np.flatnonzero(part_s[:-1] < MIN_PRELOAD_S):
        rows.notes.append(
            f"part {k + 2} loads while part {k + 1} runs, which takes only {part_s[k]:.1f} s "
            f"(under {MIN_PRELOAD_S:g} s): WaitLoad may keep the robot standing there longer "
            f"than planned")
    for k, n in over:
        a, b = int(bounds[k]), int(bounds[k + 1])
        rows.notes.append(
            f"part {k + 1} has {n + _PART_HEADER_LINES} lines, more than --max-lines "
            f"{max_lines}: extrusion run {int(rows.run[a:b][rows.run[a:b] >= 0].max(initial=-1))} "
            f"runs longer than a module without a standstill, so the part is kept whole (a cut "
            f"while the robot moves would stop it with the extruder on); check that the "
            f"controller loads a module this size")
    n_parts = len(bounds) - 1
    width = max(2, len(str(n_parts)))
    files: dict[str, str] = {}
    calls = []
    for k in range(n_parts):
        a, b = int(bounds[k]), int(bounds[k + 1])
        suffix = f"_{k + 1:0{width}d}"
        mod = _module_name(base, suffix)
        proc = _module_name(base, suffix + "_run")
        fname = f"{stem}{suffix}.mod"
        _rapid_string(fname, "part module file name")
        _rapid_string(load_path + fname, "part module path (load directory + file name)")
        second = "! starts where the robot stands, extruder off; tool, wobj, speeds in main"
        head = [f"MODULE {mod}",
                f"! nps: {_comment(stem)} part {k + 1} of {n_parts}: moves {a}..{b - 1}",
                second, f"  PROC {proc}()"]
        text = "\n".join(head) + "\n" + "".join(rows.text[a:b].tolist())
        text += "  ENDPROC\nENDMODULE\n"
        files[fname] = text
        calls.append((fname, mod, proc))
        if progress:
            progress(k + 1, n_parts + 1)

    main_mod = _module_name(base, "_main")
    loader = _loader(calls)
    main = ([f"MODULE {main_mod}"] + info[:1] +
            [f"! loads {n_parts} part modules from {_comment(load_dir)} in turn"] + decls +
            [f"  VAR loadsession {LOAD_SESSIONS[0]};", f"  VAR loadsession {LOAD_SESSIONS[1]};",
             f"  CONST string {LOAD_DIR} := {_rapid_string(load_path, 'load directory')};",
             "  PROC main()"] + init + loader + tail + ["ENDMODULE"])
    if len(main) > max_lines:
        raise InputError(f"--max-lines {max_lines} is too small: the main module alone needs "
                         f"{len(main)} lines for {n_parts} parts")
    main_name = f"{stem}_main.mod"
    _rapid_string(main_name, "main module file name")
    out = {main_name: "\n".join(main) + "\n"}
    out.update(files)
    if progress:
        progress(n_parts + 1, n_parts + 1)
    if notes is not None:
        notes.extend(rows.notes)
    return out


def write_rapid(outdir: str | Path, stem: str, traj: Trajectory, cell: RapidCell,
                confdata: np.ndarray, **options) -> list[Path]:
    """Render and write the modules atomically (all appear together or none); returns the paths.

    Modules of an earlier run with the same stem that this program does not contain (a stale
    `STEM.mod` beside a new `STEM_main.mod`, surplus parts) are removed after the new ones are in
    place, so the directory never holds two programs for the same part.
    """
    outdir = Path(outdir)
    files = render_rapid(stem, traj, cell, confdata, **options)
    staged = StagedOutputs()
    try:
        for name in sorted(files):
            with staged.open(outdir / name, "w") as f:
                f.write(files[name])
        paths = staged.commit()
    except BaseException:
        staged.discard()
        raise
    remove_stale_modules(outdir, stem, set(files))
    return paths


def remove_stale_modules(outdir: str | Path, stem: str, keep: set[str]) -> None:
    """Delete modules this writer made for `stem` earlier (STEM.mod, STEM_main.mod, STEM_NN.mod)
    that are not in `keep`: a folder never holds a program that does not match its report.
    Files another program or another stem wrote are left alone."""
    ours = re.compile(re.escape(stem) + r"(_main|_\d{2,})?\.mod")
    for p in sorted(Path(outdir).iterdir()):
        if p.name not in keep and ours.fullmatch(p.name) and p.is_file() and _written_by_us(p, stem):
            p.unlink()


def _written_by_us(path: Path, stem: str) -> bool:
    """A module this writer made for `stem` (so 'part_02.mod' of another G-code is left alone)."""
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            f.readline()
            second = f.readline()
    except OSError:
        return False
    mark = f"! nps: {_comment(stem)}"
    return second.startswith(mark + ": ") or second.startswith(mark + " part ")


# ---- pieces ------------------------------------------------------------------------------------

def _check_options(extruder, zone, travel_zone, start_speed, max_lines) -> dict:
    if extruder not in EXTRUDER_MODES:
        raise InputError(f"extruder mode '{extruder}' is not one of {', '.join(EXTRUDER_MODES)}")
    for name, z in (("zone", zone), ("travel zone", travel_zone)):
        if z not in ZONES:
            raise InputError(f"{name} '{z}' is not a predefined zonedata ({', '.join(ZONES)})")
    if start_speed not in SPEEDS:
        raise InputError(f"start speed '{start_speed}' is not a predefined speeddata")
    if int(max_lines) < _PART_HEADER_LINES + 4:
        raise InputError(f"max lines {max_lines} is too small for a RAPID module")
    return {"zone": zone, "travel_zone": travel_zone, "start_speed": start_speed}


def _module_name(base: str, suffix: str) -> str:
    return sanitize_identifier(base, max_len=RAPID_MAX_IDENT - len(suffix)) + suffix


def _load_path(load_dir: str) -> str:
    """The directory as the start of a file path: 'HOME:' -> 'HOME:/', 'HOME:/a' -> 'HOME:/a/'.

    ABB names a module file by one path string ("HOME:/DIR/FILE.MOD"); whether `FilePath \\File`
    inserts a separator is not documented, so the writer joins the path itself.
    """
    d = str(load_dir).strip()
    if not d:
        raise InputError("the load directory is empty (e.g. HOME:)")
    return d if d.endswith("/") else d + "/"


def _constant_triggers(extruder: str, names: dict, scale_lag_s: float) -> list[str]:
    """Definitions of the triggers that never change, run once at the start of main."""
    if extruder == "ao":
        return [f"    TriggIO {TRIG_OFF}, 0\\AOp:={names['ao']}, 0;"]
    if extruder == "triggspeed":
        return [f"    TriggSpeed {TRIG_OFF}, 0, {_num(scale_lag_s, 3)}, {names['ao']}, 0;"]
    if extruder == "do":
        return [f"    TriggIO {TRIG_ON}, 0\\Start\\DOp:={names['do']}, 1;",
                f"    TriggIO {TRIG_OFF}, 0\\DOp:={names['do']}, 0;"]
    return []


STOP_ROUTINE = "nps_extruder_off"


def _override_check() -> list[str]:
    """The plan's times and (in ao / do mode) the extruder's rates hold at 100 % speed override
    only: a lower override stretches the motion, not the rate. Refuse to start otherwise."""
    return ["    IF CSpeedOverride() <> 100 THEN",
            '      TPWrite "nps: set the speed override to 100 % and restart";',
            "      EXIT;",
            "    ENDIF"]


def _error_handler(off: list[str]) -> list[str]:
    """An error anywhere in the program (the parts have no handler of their own, so errors
    reach main's) switches the extruder off before the program stops."""
    if not off:
        return []
    return ["  ERROR"] + off + ["    RAISE;"]


def _stop_routine(off: list[str]) -> list[str]:
    """A routine that switches the extruder off, for the controller's STOP / QSTOP event
    routines (system parameters, Controller > Event Routine): a program stop leaves outputs as
    they are otherwise."""
    if not off:
        return []
    return [f"  PROC {STOP_ROUTINE}()"] + off + ["  ENDPROC"]


def _extruder_off(extruder: str, names: dict) -> list[str]:
    if extruder in ("ao", "triggspeed"):
        return [f"    SetAO {names['ao']}, 0;"]
    if extruder == "do":
        return [f"    SetDO {names['do']}, 0;"]
    return []


def _declarations(cell: RapidCell, tool: str, wobj: str, speeds: list[tuple[str, int, int]],
                  extruder: str) -> list[str]:
    tcp = np.asarray(cell.tcp_mm, dtype=np.float64).reshape(3)
    cog = np.asarray(cell.tool_cog_mm, dtype=np.float64).reshape(3)
    inertia = np.asarray(cell.tool_inertia_kgm2, dtype=np.float64).reshape(3)
    wpos = np.asarray(cell.wobj_mm, dtype=np.float64).reshape(3)
    if not cell.tool_mass_kg > 0:
        raise InputError("tool mass must be positive (the controller rejects a tool without load)")
    if np.any(np.abs(np.concatenate([tcp, cog, wpos])) >= 1e4):
        raise InputError("tool and wobj offsets must be under 10 m")
    tq = round_quaternions(cell.tcp_quat_wxyz)[0]
    wq = round_quaternions(cell.wobj_quat_wxyz)[0]
    mm = lambda v: ",".join(_num(c, 3) for c in v)  # noqa: E731
    load = (f"[{_num(cell.tool_mass_kg, 3)},[{mm(cog)}],[1,0,0,0],"
            f"{_num(inertia[0], 6)},{_num(inertia[1], 6)},{_num(inertia[2], 6)}]")
    out = [f"  PERS tooldata {tool} := [TRUE,[[{mm(tcp)}],[{_quat_text(tq)}]],{load}];",
           f"  PERS wobjdata {wobj} := [FALSE,TRUE,\"\",[[{mm(wpos)}],[{_quat_text(wq)}]],"
           "[[0,0,0],[1,0,0,0]]];"]
    out += [f"  CONST speeddata {name} := [{v},{v_ori},5000,1000];" for name, v, v_ori in speeds]
    if extruder in ("ao", "triggspeed"):
        out.append(f"  VAR triggdata {TRIG};")
    if extruder == "do":
        out.append(f"  VAR triggdata {TRIG_ON};")
    if extruder != "none":
        out.append(f"  VAR triggdata {TRIG_OFF};")
    return out


def _loader(calls: list[tuple[str, str, str]]) -> list[str]:
    """Double-buffered loading: the next part loads while the current one runs."""
    s = LOAD_SESSIONS
    path = [f"{LOAD_DIR} + \"{fname}\"" for fname, _, _ in calls]
    out = [f"    StartLoad \\Dynamic, {path[0]}, {s[0]};"]
    for k, (fname, mod, proc) in enumerate(calls):
        out.append(f"    WaitLoad {s[k % 2]};")
        if k + 1 < len(calls):
            out.append(f"    StartLoad \\Dynamic, {path[k + 1]}, {s[(k + 1) % 2]};")
        out.append(f"    %\"{proc}\"%;")
        out.append(f"    UnLoad {path[k]};")
    return out


def _plan_parts(rows: _Rows, budget: int) -> tuple[np.ndarray, list]:
    """Part boundaries (row indices, first 0, last M): greedy fill up to `budget` lines, cut at
    the last row where the robot stands with the extruder off that fits. Where none fits (one
    run longer than a module) the part grows to the next such row: a cut while the robot moves
    would drain the motion queue and stop it with the extruder on. Returns the bounds and the
    (part index, lines) of the parts over the budget."""
    M = rows.lines.size
    if int(rows.lines.max()) > budget:
        raise InputError(f"max lines is too small: one move needs {int(rows.lines.max())} lines")
    cum = np.concatenate(([0], np.cumsum(rows.lines)))
    legal = np.flatnonzero(rows.legal_cut)
    bounds = [0]
    over = []
    s = 0
    while s < M:
        e = int(np.searchsorted(cum, cum[s] + budget, side="right")) - 1  # rows s..e-1 fit
        if e >= M:
            bounds.append(M)
            break
        j = int(np.searchsorted(legal, e, side="right")) - 1
        if j >= 0 and legal[j] > s:
            c = int(legal[j])
        else:
            k = int(np.searchsorted(legal, s, side="right"))
            c = int(legal[k]) if k < legal.size else M
            over.append((len(bounds) - 1, int(cum[c] - cum[s])))
        bounds.append(c)
        s = c
    return np.asarray(bounds, dtype=np.int64), over


def _render_rows(traj: Trajectory, conf: np.ndarray, names: dict, extruder: str, opts: dict,
                 cartesian_travel, ao_scale: float, scale_lag_s: float, dip_lag_s: float,
                 ao_step: float):
    M = len(traj)
    xyz = np.asarray(traj.xyz_m, dtype=np.float64)
    q = np.asarray(traj.quat_wxyz, dtype=np.float64)
    joints = np.asarray(traj.q_rad, dtype=np.float64)
    t = np.asarray(traj.t_s, dtype=np.float64)
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(q)) and np.all(np.isfinite(joints))
            and np.all(np.isfinite(t))):
        raise ValueError("trajectory poses, joints and times must be finite")
    if np.any(np.abs(xyz) >= 10.0):
        raise ValueError("positions must be within 10 m of the wobj origin")
    ext = np.asarray(traj.extrude, dtype=bool).copy()
    ext[0] = False  # row 0 is where the robot starts; nothing arrives there
    run = np.asarray(traj.run, dtype=np.int64)

    nxt_ext = np.append(ext[1:], False)
    prv_ext = np.insert(ext[:-1], 0, False)
    same_run_prev = np.insert(run[1:] == run[:-1], 0, False)
    same_run_next = np.append(run[1:] == run[:-1], False)
    run_start = ext & ~(prv_ext & same_run_prev)
    run_end = ext & ~(nxt_ext & same_run_next)
    at_rest = np.asarray(traj.v_m_s, dtype=float) <= _REST_M_S

    # rows that do not move (the G-code's retract / prime, planner/retract.py) are waits at
    # standstill with their extruder action, not moves; they stand at a run's end or start, so
    # the travel row beyond one touches that run
    stand = standing_rows(traj)
    stand[0] = False
    at_bead = ext | stand
    prv_bead = np.insert(at_bead[:-1], 0, False)
    nxt_bead = np.append(at_bead[1:], False)

    # travel: Cartesian where the tool keeps its orientation and the row touches a run
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    dot = np.abs(np.einsum("ij,ij->i", qn[1:], qn[:-1]))
    turn = np.insert(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)), 0, 0.0)
    same_conf = np.insert(np.all(conf[1:] == conf[:-1], axis=1), 0, False)
    if cartesian_travel is None:
        cart = ~ext & (turn < _ORI_SAME_RAD) & same_conf & (prv_bead | nxt_bead)
    else:
        cart = np.asarray(cartesian_travel, dtype=bool).reshape(M) & ~ext
    cart[0] = False
    cart &= ~stand
    linear = ext | cart           # rows written to a robtarget
    linear_idx = np.flatnonzero(linear)
    joint_idx = np.flatnonzero(~linear)
    joint_idx = joint_idx[(joint_idx > 0) & ~stand[joint_idx]]

    if np.any(np.diff(t) <= 0):
        raise ValueError("t_s must be strictly increasing")
    # times: whole microseconds of the plan's clock, so the \T add up to the planned time
    us = np.rint(t * 1e6).astype(np.int64)
    T_us = np.maximum(np.diff(us), 1)
    T = T_us / 1e6
    T_prec = _sig7_decimals(T, 6)
    T = np.insert(_round_to(T, T_prec), 0, 0.0)
    T_prec = np.insert(T_prec, 0, 6)

    # speeddata: the commanded feed where known, else the segment's mean speed (\T rules anyway)
    seg_mm = np.insert(np.linalg.norm(np.diff(xyz, axis=0), axis=1) * 1e3, 0, 0.0)
    feed = np.asarray(traj.feed_m_s, dtype=np.float64) * 1e3
    mean = seg_mm / np.maximum(T, 1e-6)
    v = np.where(np.isfinite(feed) & (feed > 0), feed, mean)
    v = np.clip(np.rint(v), 1, 7000).astype(np.int64)
    # travel rows are sampled at varying speed: one speeddata (their fastest) serves them all
    travel_rows = ~ext & ~stand
    travel_rows[0] = False
    if travel_rows.any():
        v[travel_rows] = v[travel_rows].max()
    v[0] = 0
    v[stand] = v[np.flatnonzero(stand) - 1]        # no speeddata of their own
    if np.unique(v[1:]).size > _MAX_SPEEDDATA:  # two significant digits keep the list short
        mag = 10.0 ** np.floor(np.log10(np.maximum(v, 1)) - 1)
        v = np.where(v >= 100, (np.rint(v / mag) * mag).astype(np.int64), v)
        v[0] = 0
    uniq, inv = np.unique(v[1:], return_inverse=True)
    speed_names = np.array([f"nps_v{u}" for u in uniq], dtype=object)
    speed = np.empty(M, dtype=object)
    speed[1:] = speed_names[inv]
    # \T replaces the speeddata, but its orientation speed should not contradict the plan
    ori_deg_s = np.degrees(turn[1:]) / T[1:]
    v_ori = max(_V_ORI_DEG_S, int(math.ceil(float(ori_deg_s.max()) + 1e-9)))
    speeds = [(str(n), int(u), v_ori) for n, u in zip(speed_names, uniq)]

    # `fine` exactly where the plan stands still: runs the timing chained across a short travel
    # fly through their ends like any other corner
    fine = at_rest.copy()
    fine[-1] = True
    zone = np.where(fine, "fine", np.where(ext, opts["zone"], opts["travel_zone"])).astype(object)
    # where a travel meets a bead (the arrival at a run's start point, the row after its end) a
    # larger zone would round the bead's first or last millimetres off
    meets = ~ext & (nxt_bead | prv_bead) & ~fine
    zone[meets] = _smaller_zone(opts["travel_zone"], "z1")

    pre = np.full(M, "", dtype=object)
    instr = np.full(M, "MoveL", dtype=object)
    trig = np.full(M, "", dtype=object)     # the trigger arguments after the speed
    n_pre = np.zeros(M, dtype=np.int64)
    idx = np.zeros(0, dtype=np.int64)
    if extruder in ("ao", "triggspeed"):
        e_mm = _on_extrusion(traj.e_per_m, ext, "e_per_m") * seg_mm * 1e-3
        # groups of consecutive segments of one run whose value stays on one step of a
        # geometric grid (ratio 1 + ao_step): a new output value only where it changes by more
        # than the step. Each group's value carries its filament exactly (its filament over its
        # time, or per TCP mm), so no segment is off by more than the step
        denom = T if extruder == "ao" else seg_mm    # per second, or per TCP mm
        per = np.divide(e_mm, denom, out=np.zeros(M), where=denom > 0)
        if ao_step > 0:
            level = np.where(per > 0, np.floor(np.log(np.maximum(per, 1e-300)) /
                                               math.log1p(ao_step)), -1e18)
        else:
            level = per
        start = ext & (run_start | np.insert(level[1:] != level[:-1], 0, True))
        gid = np.cumsum(start) - 1
        sel = ext & (gid >= 0)
        n_g = int(start.sum())
        g_e = np.bincount(gid[sel], weights=e_mm[sel], minlength=n_g)
        g_d = np.bincount(gid[sel], weights=denom[sel], minlength=n_g)
        g_val = np.divide(g_e, g_d, out=np.zeros(n_g), where=g_d > 0) * float(ao_scale)
        val = np.where(sel, g_val[np.maximum(gid, 0)], 0.0)
        idx = np.flatnonzero(start)
        if extruder == "ao":
            # a piecewise-constant output carries each group's mean rate, not the rate at the
            # target: that is 0 where a run ends standing, which would leave the last segment
            # dry, and it overshoots on a segment that accelerates. It is set by a trigger at
            # distance 0 of the move's own path, so it changes where the segment starts
            prec = _sig7_decimals(val, 4)
            val = _round_to(val, prec)
            fmt = f"    TriggIO {TRIG}, 0\\Start\\AOp:={names['ao']}, %.*f;\n\0"
            instr[idx] = "TriggL"
            trig[idx] = f", {TRIG}"
        else:
            prec = _sig_decimals(val, 4, 6)
            val = _round_to(val, prec)
            dip = f"\\DipLag:={_num(dip_lag_s, 3)}" if dip_lag_s > 0 else ""
            fmt = (f"    TriggSpeed {TRIG}, 0\\Start, {_num(scale_lag_s, 3)}, {names['ao']}, %.*f"
                   f"{dip};\n\0")
            instr[ext] = "TriggL"
            trig[ext] = f", {TRIG}"
        pre[idx] = _format_rows(fmt, [prec[idx], val[idx] + 0.0])
    elif extruder == "do":
        instr[run_start] = "TriggL"
        trig[run_start] = f", {TRIG_ON}"
    n_pre[idx] = 1  # each of those rows carries one trigger definition before its move
    # targets on a quadrant boundary run under ConfL \\Off: from the rounded pose the controller
    # may compute the neighbouring quadrant and, under \\On, stop; under \\Off it takes the
    # solution nearest the joints it has, which the plan keeps continuous
    on_edge = linear & _on_quadrant_edge(np.degrees(joints))
    on_edge[0] = False
    edge_start = on_edge & ~np.insert(on_edge[:-1], 0, False)
    edge_end = ~on_edge & np.insert(on_edge[:-1], 0, False)
    pre[edge_start] = "    ConfL \\Off;\n" + pre[edge_start]
    pre[edge_end] = "    ConfL \\On;\n" + pre[edge_end]
    n_pre += edge_start | edge_end
    if extruder != "none":
        # the output goes to 0 where the run's last segment ends, on the path
        with_first = run_end & (trig != "")
        trig[with_first] = trig[with_first] + f"\\T2:={TRIG_OFF}"
        trig[run_end & ~with_first] = f", {TRIG_OFF}"
        instr[run_end] = "TriggL"

    text = np.empty(M, dtype=object)
    # Cartesian moves: one '%' over all rows (C speed), rows separated by NUL, then split
    mm = np.rint(xyz[linear_idx] * 1e6).astype(np.int64) / 1e3
    qi = round_quaternions(q[linear_idx]) / 1e6
    cols = [pre[linear_idx], instr[linear_idx], mm[:, 0], mm[:, 1], mm[:, 2], qi[:, 0], qi[:, 1],
            qi[:, 2], qi[:, 3], conf[linear_idx, 0], conf[linear_idx, 1], conf[linear_idx, 2],
            conf[linear_idx, 3], speed[linear_idx], T_prec[linear_idx], T[linear_idx],
            trig[linear_idx], zone[linear_idx]]
    fmt = ("%s    %s [[%.3f,%.3f,%.3f],[%.6f,%.6f,%.6f,%.6f],[%d,%d,%d,%d]," + EAX +
           "], %s\\T:=%.*f%s, %s, " + names["tool"] + "\\WObj:=" + names["wobj"] + ";\n\0")
    text[linear_idx] = _format_rows(fmt, cols)
    # joint-space travel
    deg = np.rint(np.degrees(joints) * 1e4).astype(np.int64) / 1e4
    if np.any(np.abs(deg) >= 1000):
        raise ValueError("joint angles must be under 1000 deg")
    j = joint_idx
    cols = [pre[j], deg[j, 0], deg[j, 1], deg[j, 2], deg[j, 3], deg[j, 4], deg[j, 5], speed[j],
            T_prec[j], T[j], zone[j]]
    fmt = ("%s    MoveAbsJ [[%.4f,%.4f,%.4f,%.4f,%.4f,%.4f]," + EAX + "], %s\\T:=%.*f, %s, " +
           names["tool"] + ";\n\0")
    text[j] = _format_rows(fmt, cols)
    if traj.dwell_s is not None:
        # a G4 dwell: the row is a copy of the standstill before it; \InPos lets the time count
        # only once the robot stands (the motion finished), so no zone rounds into the wait
        w = np.flatnonzero(np.asarray(traj.dwell_s) > 0)
        w = w[w > 0]
        text[w] = _format_rows("%s    WaitTime \\InPos, %.*f;\n\0", [pre[w], T_prec[w], T[w]])
    d0 = ",".join(f"{c:.4f}" for c in deg[0] + 0.0)
    text[0] = (f"    MoveAbsJ [[{d0}],{EAX}], {opts['start_speed']}, fine, {names['tool']};\n")

    lines = 1 + n_pre
    notes: list[str] = []
    if stand.any():
        text[stand], lines[stand], note = _standstill_text(traj, T, T_prec, stand, names,
                                                           extruder, ao_scale)
        notes += note
    # a part may start only where the robot stands (after a fine row) with the extruder off,
    # not between a run's end and its retract nor between a prime and the bead it is for
    rate = np.asarray(traj.e_rate_mm_s, dtype=np.float64)
    primed = np.insert((stand & (rate > 0))[:-1], 0, False)
    legal = (~ext | run_start) & np.insert(fine[:-1], 0, False) & ~(stand & (rate < 0)) & ~primed
    legal[0] = False
    return _Rows(text=text, lines=lines, legal_cut=legal, run=run, notes=notes), speeds


def _standstill_text(traj: Trajectory, T: np.ndarray, T_prec: np.ndarray, stand: np.ndarray,
                     names: dict, extruder: str, ao_scale: float):
    """Lines of the rows that do not move: a wait at standstill (`WaitTime \\InPos`, the
    planned time) with the row's extruder action around it: the retract / prime output high, or
    the analog output at the row's filament rate (< 0 retracts), set back to 0 after the wait.
    The move before stands (`fine`), so these run while the robot stands."""
    idx = np.flatnonzero(stand)
    rate = np.asarray(traj.e_rate_mm_s, dtype=np.float64)[idx]
    waits = _format_rows("    WaitTime \\InPos, %.*f;\n\0", [T_prec[idx], T[idx]])
    sig = np.where(rate < 0, names["retract"], np.where(rate > 0, names["prime"], ""))
    by_signal = (rate != 0) & (sig != "") & (extruder != "none")
    by_ao = (rate != 0) & ~by_signal & (extruder in ("ao", "triggspeed"))
    on = np.full(idx.size, "", dtype=object)
    off = np.full(idx.size, "", dtype=object)
    on[by_signal] = "    SetDO " + sig[by_signal].astype(object) + ", 1;\n"
    off[by_signal] = "    SetDO " + sig[by_signal].astype(object) + ", 0;\n"
    if by_ao.any():
        value = rate[by_ao] * ao_scale
        prec = _sig7_decimals(value, 4)
        on[by_ao] = _format_rows(f"    SetAO {names['ao']}, %.*f;\n\0",
                                 [prec, _round_to(value, prec) + 0.0])
        off[by_ao] = f"    SetAO {names['ao']}, 0;\n"
    text = on + waits + off
    lines = 1 + 2 * (by_signal | by_ao).astype(np.int64)
    bare = int(((rate != 0) & ~by_signal & ~by_ao).sum()) if extruder != "none" else 0
    notes = []
    if bare:
        notes.append(f"{bare} retract / prime actions of the G-code are waits without an "
                     f"extruder action: name extruder_retract_do / extruder_prime_do in the cell's "
                     f"[signals] for '{extruder}' mode")
    return text, lines, notes


def _smaller_zone(a: str, b: str) -> str:
    return a if ZONES.index(a) <= ZONES.index(b) else b


QUADRANT_TOL_DEG = 0.01   # far more than rounding the pose to 3 / 6 decimals moves a joint


def _on_quadrant_edge(joints_deg: np.ndarray, tol_deg: float = QUADRANT_TOL_DEG) -> np.ndarray:
    """Rows whose axis 1, 4 or 6 is within tol_deg of a multiple of 90 deg."""
    a = np.asarray(joints_deg, dtype=np.float64)[:, [0, 3, 5]]
    return np.any(np.abs(a - 90.0 * np.round(a / 90.0)) < tol_deg, axis=1)


def steady_confdata(conf: np.ndarray, joints_deg: np.ndarray, tol_deg: float = QUADRANT_TOL_DEG
                    ) -> np.ndarray:
    """confdata with no target on a quadrant boundary: where axis 1, 4 or 6 is within `tol_deg`
    of a multiple of 90 deg (q1 = 0, q4 = 180, q6 = 0 on a symmetric pose), the printed pose
    rounded to 3 / 6 decimals may put the controller's own solution on either side, and under
    ConfL \\On a quadrant other than the programmed one stops the robot. Such a target takes the
    quadrant of the nearest target before it (else after it) that is clear of the boundary and
    within 45 deg of it on that axis, i.e. the side the robot is coming from (or going to).
    The writer also runs such targets under ConfL \\Off (see `_render_rows`)."""
    conf = np.array(conf, dtype=np.int64, copy=True)
    q = np.asarray(joints_deg, dtype=np.float64)
    n = len(conf)
    rows = np.arange(n)
    for col, axis in ((0, 0), (1, 3), (2, 5)):
        a = q[:, axis]
        near = np.abs(a - 90.0 * np.round(a / 90.0)) < tol_deg
        if not near.any():
            continue
        clear = np.where(~near, rows, -1)
        before = np.maximum.accumulate(clear)
        after = np.minimum.accumulate(np.where(~near, rows, n)[::-1])[::-1]
        take = np.full(n, -1)
        ok_b = near & (before >= 0)
        ok_b[ok_b] = np.abs(a[before[ok_b]] - a[ok_b]) < 45.0
        take[ok_b] = before[ok_b]
        ok_a = near & ~ok_b & (after < n)
        ok_a[ok_a] = np.abs(a[after[ok_a]] - a[ok_a]) < 45.0
        take[ok_a] = after[ok_a]
        sel = take >= 0
        conf[sel, col] = conf[take[sel], col]
    return conf


def _on_extrusion(values, ext: np.ndarray, what: str) -> np.ndarray:
    """A per-row rate that only matters on extruding rows (travel rows may hold NaN)."""
    v = np.where(ext, np.asarray(values, dtype=np.float64), 0.0)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be finite on extruding rows")
    return v


def _format_rows(fmt: str, columns: list) -> np.ndarray:
    """Apply a one-row format (ending in NUL) to every row of the columns; (n,) object array."""
    n = len(columns[0]) if columns else 0
    out = np.empty(n, dtype=object)
    if n == 0:
        return out
    table = np.empty((n, len(columns)), dtype=object)
    for k, c in enumerate(columns):
        table[:, k] = c
    pieces = ((fmt * n) % tuple(table.ravel().tolist())).split("\0")
    out[:] = pieces[:n]
    return out
