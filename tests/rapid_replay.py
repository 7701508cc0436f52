"""A small RAPID interpreter for the tests, written apart from planner/rapid_read.py: it executes
the modules the writer produces in program order, one statement per line, the way a controller
would run them, and records what the robot and the extruder do.

What it knows: `ConfL`, `SingArea`, `SetAO` / `SetDO`, `IF CSpeedOverride() <> N THEN ... ENDIF`
with `TPWrite` and `EXIT`, `TriggIO` (`\\Start`, `\\AOp`, `\\DOp`), `TriggSpeed`, `StartLoad
\\Dynamic`, `WaitLoad`, `UnLoad`, late-bound calls `%"proc"%`, `MoveL`, `TriggL` (with `\\T2`),
`MoveAbsJ`, `WaitTime \\InPos` (recorded as a step of its own, instr "WaitTime", with the outputs
during it), string data (`CONST string`), and a PROC's ERROR section (kept, not run). The robot
stands after a move whose zone is `fine`; any other zone means the next move is blended into it
while the program runs ahead, so a loader instruction there happens while the robot moves.
`load_s`: how long loading a part takes; a `WaitLoad` reached earlier than that after its
`StartLoad` (on the program's clock: the \\T and waits run since) waits the rest, recorded in
`load_waits`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

_NUM = r"-?\d+(?:\.\d+)?(?:[Ee][+-]?\d+)?"
_ROBT = re.compile(rf"\[\[({_NUM}),({_NUM}),({_NUM})\],\[({_NUM}),({_NUM}),({_NUM}),({_NUM})\],"
                   r"\[(-?\d+),(-?\d+),(-?\d+),(-?\d+)\],\[[^\]]*\]\]")
_JOINT = re.compile(rf"\[\[({_NUM}),({_NUM}),({_NUM}),({_NUM}),({_NUM}),({_NUM})\],\[[^\]]*\]\]")
_T = re.compile(rf"\\T:=({_NUM})")


@dataclass
class Move:
    instr: str
    xyz_mm: tuple | None
    quat: tuple | None
    conf: tuple | None
    joints_deg: tuple | None
    t_s: float | None
    zone: str
    ao: float                 # analog output while the move runs (nan: never set)
    do: float
    speed_scale: float        # TriggSpeed scale in force (nan: none)
    confl_on: bool
    module: str
    signals: dict = field(default_factory=dict)   # every SetDO / SetAO output by name


@dataclass
class Replay:
    moves: list = field(default_factory=list)
    messages: list = field(default_factory=list)
    moving_boundaries: list = field(default_factory=list)   # loader steps while the robot moves
    io_while_moving: list = field(default_factory=list)     # SetAO / SetDO between fly-by moves
    calls: list = field(default_factory=list)
    error_handlers: dict = field(default_factory=dict)      # proc -> its ERROR lines
    load_waits: list = field(default_factory=list)  # (session, s waited, moves before) per WaitLoad
    waits_while_moving: list = field(default_factory=list)  # WaitTime after a fly-by move
    exited: bool = False


class _Module:
    def __init__(self, file: str, text: str):
        self.file = file
        lines = [ln.strip() for ln in text.splitlines()]
        self.name = lines[0].split()[1]
        self.procs: dict[str, list[str]] = {}
        self.errors: dict[str, list[str]] = {}
        self.strings: dict[str, str] = {}
        cur = None
        in_error = False
        for ln in lines[1:]:
            if not ln or ln.startswith("!"):
                continue
            m = re.match(r'(?:CONST|VAR|PERS) string (\w+) := "(.*)";', ln)
            if m:
                self.strings[m.group(1)] = m.group(2)
            if ln.startswith("PROC "):
                cur = ln.split()[1].split("(")[0]
                self.procs[cur] = []
                in_error = False
            elif ln == "ENDPROC":
                cur = None
            elif ln == "ERROR" and cur:
                in_error = True
                self.errors[cur] = []
            elif cur:
                (self.errors[cur] if in_error else self.procs[cur]).append(ln)


def replay(files: dict[str, str], ao_signal: str, do_signal: str = "",
           speed_override: float = 100.0, load_s: float = 0.0) -> Replay:
    mods = {f: _Module(f, t) for f, t in files.items()}
    entry = next(m for m in mods.values() if "main" in m.procs)
    out = Replay()
    for m in mods.values():
        for p, lines in m.errors.items():
            out.error_handlers[p] = lines
    st = dict(confl=True, ao=np.nan, do=np.nan, scale=np.nan, standing=True, clock=0.0)
    signals: dict[str, float] = {}
    load_start: dict[str, float] = {}
    trig: dict[str, tuple] = {}
    sessions: dict[str, str] = {}
    loading: set[str] = set()
    loaded = {entry.name}
    by_file = {f.upper(): m for f, m in mods.items()}
    strings = dict(entry.strings)

    def path_value(expr: str) -> str:
        parts = [p.strip() for p in expr.split("+")]
        return "".join(p[1:-1] if p.startswith('"') else strings[p] for p in parts)

    def module_of(path: str) -> _Module:
        return by_file[path.replace(":", "/").split("/")[-1].upper()]

    def boundary(what: str):
        if not st["standing"]:
            out.moving_boundaries.append((what, len(out.moves)))

    def fire(name: str):
        kind, sig, value = trig[name][:3]
        if kind == "speed":
            st["scale"] = value
            st["ao"] = 0.0 if value == 0 else np.nan
        elif sig == ao_signal:
            st["ao"] = value
        elif sig == do_signal:
            st["do"] = value

    def execute(mod: _Module, lines: list[str]):
        skip = 0
        for ln in lines:
            if out.exited:
                return
            if skip:
                skip += ln.startswith("IF ")
                skip -= ln == "ENDIF"
                continue
            m = re.match(r"IF CSpeedOverride\(\) <> (\d+) THEN", ln)
            if m:
                if speed_override == float(m.group(1)):
                    skip = 1
                continue
            if ln == "ENDIF":
                continue
            if ln.startswith("TPWrite "):
                out.messages.append(ln[len("TPWrite "):].strip(' ";'))
            elif ln == "EXIT;":
                out.exited = True
            elif ln.startswith("ConfL "):
                st["confl"] = "\\On" in ln
            elif ln.startswith("SingArea "):
                pass
            elif ln.startswith(("SetAO ", "SetDO ")):
                sig, val = [x.strip() for x in ln[6:].rstrip(";").split(",")]
                if not st["standing"]:
                    out.io_while_moving.append((ln, len(out.moves)))
                signals[sig] = float(val)
                if sig == ao_signal and ln.startswith("SetAO"):
                    st["ao"] = float(val)
                elif sig == do_signal and ln.startswith("SetDO"):
                    st["do"] = float(val)
            elif ln.startswith("WaitTime "):
                # WaitTime \InPos: the robot finishes its motion, then stands for the time
                m = re.fullmatch(rf"WaitTime (\\InPos, )?({_NUM});", ln)
                assert m, f"{mod.file}: WaitTime not understood: {ln}"
                if not st["standing"]:
                    out.waits_while_moving.append(len(out.moves))
                out.moves.append(Move("WaitTime", None, None, None, None, float(m.group(2)),
                                      "fine" if m.group(1) else "", st["ao"], st["do"],
                                      st["scale"], st["confl"], mod.name, dict(signals)))
                st["clock"] += float(m.group(2))
                st["standing"] = st["standing"] or bool(m.group(1))
            elif ln.startswith("TriggIO "):
                m = re.match(rf"TriggIO (\w+), 0(\\Start)?\\(AOp|DOp):=(\w+), ({_NUM});", ln)
                trig[m.group(1)] = ("io", m.group(4), float(m.group(5)), bool(m.group(2)))
            elif ln.startswith("TriggSpeed "):
                m = re.match(rf"TriggSpeed (\w+), 0(\\Start)?, ({_NUM}), (\w+), ({_NUM})", ln)
                trig[m.group(1)] = ("speed", m.group(4), float(m.group(5)), bool(m.group(2)))
            elif ln.startswith("StartLoad "):
                m = re.match(r"StartLoad \\Dynamic, (.+), (\w+);", ln)
                target = module_of(path_value(m.group(1)))
                sessions[m.group(2)] = target.name
                load_start[m.group(2)] = st["clock"]
                loading.add(target.name)
            elif ln.startswith("WaitLoad "):
                boundary("WaitLoad")
                session = ln.split()[1].rstrip(";")
                name = sessions.pop(session)
                waited = max(0.0, load_s - (st["clock"] - load_start.pop(session)))
                out.load_waits.append((session, waited, len(out.moves)))
                st["clock"] += waited
                loading.discard(name)
                loaded.add(name)
            elif ln.startswith("UnLoad "):
                boundary("UnLoad")
                loaded.discard(module_of(path_value(ln[len("UnLoad "):].rstrip(";"))).name)
            elif ln.startswith('%"'):
                boundary("call")
                proc = ln[2:ln.index('"', 2)]
                owner = [m for m in mods.values() if m.name in loaded and proc in m.procs]
                assert len(owner) == 1, f"{proc}: {len(owner)} loaded modules hold it"
                out.calls.append(owner[0].file)
                execute(owner[0], owner[0].procs[proc])
            elif ln.startswith(("MoveL ", "TriggL ", "MoveAbsJ ")):
                move(mod, ln)
            else:
                raise AssertionError(f"{mod.file}: the replay does not know: {ln}")

    def move(mod: _Module, ln: str):
        instr = ln.split()[0]
        t = _T.search(ln)
        after = ln[ln.rindex("]") + 1:]
        args = [a.strip() for a in after.split(",")]
        names = []
        if instr == "TriggL":
            names = [args[2].split("\\")[0]]
            names += re.findall(r"\\T\d:=(\w+)", after)
            zone = args[3]
        else:
            zone = args[2]
        for n in names:
            if trig[n][3]:
                fire(n)
        if instr == "MoveAbsJ":
            j = tuple(float(x) for x in _JOINT.search(ln).groups())
            xyz = quat = conf = None
        else:
            g = _ROBT.search(ln).groups()
            xyz = tuple(float(x) for x in g[:3])
            quat = tuple(float(x) for x in g[3:7])
            conf = tuple(int(x) for x in g[7:])
            j = None
        out.moves.append(Move(instr, xyz, quat, conf, j, float(t.group(1)) if t else None,
                              zone, st["ao"], st["do"], st["scale"], st["confl"], mod.name,
                              dict(signals)))
        st["clock"] += float(t.group(1)) if t else 0.0
        for n in names:
            if not trig[n][3]:
                fire(n)
        st["standing"] = zone == "fine"

    execute(entry, entry.procs["main"])
    return out
