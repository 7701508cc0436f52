"""Read back and check RAPID programs of the kind `planner.rapid` writes.

A tokeniser and recursive-descent parser for a RAPID subset (MODULE/ENDMODULE, PROC/ENDPROC,
PERS/CONST/VAR declarations, procedure calls with required, optional `\\Name:=value` and switch
`\\Name` arguments, late-bound calls `%expr%`, assignments, aggregates `[...]`, strings, `!`
comments), plus a small interpreter that follows the main module's loader, runs the part
modules and collects every move with its target, time, zone and the extruder output in force.

Useful to users too: `read_program("out_dir")` tells what the controller will be asked to do,
and `RapidReading.problems` lists what a controller would reject (undeclared names, identifiers
over 32 characters, strings over 80, numbers beyond single precision, non-unit quaternions,
wrong argument counts, calls into modules that are not loaded, a procedure name that two loaded
modules share, a `\\T` that is not positive, triggdata or loadsession not declared VAR, module
paths over 80 characters or an `UnLoad` path that differs from its `StartLoad`).

Triggers: `TriggIO` / `TriggSpeed` at distance 0 with `\\Start` act where the move starts,
without it where the move ends (distance from the end point); a `TriggL` applies all of its
triggers (`Trigg_1`, `\\T2`..`\\T8`).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

MAX_IDENT = 32
MAX_STRING = 80


class RapidSyntaxError(ValueError):
    def __init__(self, message: str, file: str = "", line: int = 0):
        super().__init__(f"{file}:{line}: {message}")
        self.file, self.line, self.message = file, line, message


# ---- tokens ------------------------------------------------------------------------------------

# blanks are absorbed in front of each token; the last group catches any stray character
_TOKEN = re.compile(r"""[ \t\r]*(?:
    (![^\n]*)
  | ("(?:[^"\\\n]|""|\\\\|\\[0-9A-Fa-f]{2})*")
  | ((?:\d+\.?\d*|\.\d+)(?:[Ee][+-]?\d+)?)
  | ([A-Za-z][A-Za-z0-9_]*)
  | (:=|<>|<=|>=|[\\,;\[\]()%+\-*/:=<>.{}])
  | (\S))""", re.X)
_KINDS = (None, "comment", "str", "num", "id", "op", "bad")

KEYWORDS = frozenset("""MODULE ENDMODULE PROC ENDPROC LOCAL PERS CONST VAR TRUE FALSE AND OR
XOR NOT DIV MOD IF THEN ELSE ENDIF FOR WHILE ENDFOR ENDWHILE RETURN ERROR RAISE""".split())


# a token is a plain tuple (kind, text, line): kind 'id', 'kw', 'num', 'str', 'op' or 'eof'
Token = tuple


def tokenize(text: str, file: str = "") -> list[Token]:
    """Tokens of a module; comments and blanks dropped. Raises RapidSyntaxError on a stray char."""
    out: list[Token] = []
    append = out.append
    finditer = _TOKEN.finditer
    kinds = _KINDS
    keywords = KEYWORDS
    for lineno, line in enumerate(text.split("\n"), start=1):
        for m in finditer(line):
            k = m.lastindex
            if k == 1:
                continue
            tok = m.group(k)
            if k == 4:
                up = tok.upper()
                if up in keywords:
                    append(("kw", up, lineno))
                    continue
            elif k == 6:
                raise RapidSyntaxError(f"unexpected character {tok!r}", file, lineno)
            append((kinds[k], tok, lineno))
    append(("eof", "", text.count("\n") + 1))
    return out


# ---- syntax tree -------------------------------------------------------------------------------

class Ident(str):
    """A name used as a value (data reference); a str subclass so it compares by text."""
    __slots__ = ()


@dataclass
class Arg:
    name: str | None        # None for a required (positional) argument
    value: object           # None for a switch
    line: int


@dataclass
class Call:
    name: str | None        # procedure name; None for a late-bound call
    late: object            # the expression between % %, or None
    args: list
    line: int


@dataclass
class Assign:
    target: str
    value: object
    line: int


@dataclass
class Decl:
    storage: str            # PERS, CONST, VAR
    local: bool
    type: str
    name: str
    value: object
    line: int


@dataclass
class If:
    cond: object
    then: list
    other: list
    line: int


@dataclass
class Proc:
    name: str
    local: bool
    decls: list
    body: list
    line: int
    error: list = field(default_factory=list)   # the ERROR handler's statements


def _flat(statements: list):
    """Every statement, those inside IF blocks included, in order."""
    for st in statements:
        if isinstance(st, If):
            yield from _flat(st.then)
            yield from _flat(st.other)
        else:
            yield st


@dataclass
class Module:
    name: str
    file: str
    decls: list = field(default_factory=list)
    procs: list = field(default_factory=list)
    tokens: list = field(default_factory=list)


class _Parser:
    def __init__(self, tokens: list[Token], file: str):
        self.t = tokens
        self.i = 0
        self.file = file

    def err(self, msg: str, tok: Token | None = None):
        tok = tok or self.t[self.i]
        raise RapidSyntaxError(f"{msg} (at {tok[1] or 'end of file'!r})", self.file, tok[2])

    def peek(self) -> Token:
        return self.t[self.i]

    def take(self) -> Token:
        tok = self.t[self.i]
        self.i += 1
        return tok

    def expect(self, kind: str, text: str | None = None) -> Token:
        tok = self.t[self.i]
        if tok[0] != kind or (text is not None and tok[1] != text):
            self.err(f"expected {text or kind}")
        self.i += 1
        return tok

    def at(self, kind: str, text: str | None = None) -> bool:
        tok = self.t[self.i]
        return tok[0] == kind and (text is None or tok[1] == text)

    # module := MODULE id ['(' attrs ')'] {decl | proc} ENDMODULE
    def module(self) -> Module:
        self.expect("kw", "MODULE")
        mod = Module(self.expect("id")[1], self.file)
        if self.at("op", "("):
            while not self.at("op", ")"):
                if self.at("eof"):
                    self.err("unclosed module attribute list")
                self.take()
            self.take()
        while not self.at("kw", "ENDMODULE"):
            local = False
            if self.at("kw", "LOCAL"):
                self.take()
                local = True
            tok = self.peek()
            if tok[0] == "kw" and tok[1] in ("PERS", "CONST", "VAR"):
                mod.decls.append(self.decl(local))
            elif tok[0] == "kw" and tok[1] == "PROC":
                mod.procs.append(self.proc(local))
            else:
                self.err("expected a declaration, PROC or ENDMODULE")
        self.take()
        if not self.at("eof"):
            self.err("text after ENDMODULE")
        return mod

    def decl(self, local: bool) -> Decl:
        storage = self.take()[1]
        typ = self.expect("id")
        name = self.expect("id")
        if self.at("op", "{"):
            self.err("arrays are not part of the subset this reader knows")
        value = None
        if self.at("op", ":="):
            self.take()
            value = self.expr()
        elif storage == "CONST":
            self.err("a CONST needs a value")
        self.expect("op", ";")
        return Decl(storage, local, typ[1], name[1], value, typ[2])

    def proc(self, local: bool) -> Proc:
        line = self.take()[2]
        name = self.expect("id")[1]
        self.expect("op", "(")
        if not self.at("op", ")"):
            self.err("procedure parameters are not part of the subset this reader knows")
        self.expect("op", ")")
        decls, body = [], []
        while self.peek()[0] == "kw" and self.peek()[1] in ("PERS", "CONST", "VAR"):
            decls.append(self.decl(False))
        while not self.at("kw", "ENDPROC") and not self.at("kw", "ERROR"):
            body.append(self.statement())
        error = []
        if self.at("kw", "ERROR"):
            self.take()
            while not self.at("kw", "ENDPROC"):
                error.append(self.statement())
        self.take()
        return Proc(name, local, decls, body, line, error)

    def statement(self):
        tok = self.peek()
        if tok[0] == "kw" and tok[1] == "IF":
            self.take()
            cond = self.expr()
            self.expect("kw", "THEN")
            then, other = [], []
            while not (self.at("kw", "ELSE") or self.at("kw", "ENDIF")):
                if self.at("eof") or self.at("kw", "ENDPROC"):
                    self.err("IF without ENDIF")
                then.append(self.statement())
            if self.at("kw", "ELSE"):
                self.take()
                while not self.at("kw", "ENDIF"):
                    if self.at("eof") or self.at("kw", "ENDPROC"):
                        self.err("IF without ENDIF")
                    other.append(self.statement())
            self.take()
            return If(cond, then, other, tok[2])
        if tok[0] == "kw" and tok[1] == "RAISE":
            self.take()
            self.expect("op", ";")
            return Call("RAISE", None, [], tok[2])
        if tok[0] == "op" and tok[1] == "%":
            self.take()
            late = self.expr()
            self.expect("op", "%")
            args = self.args()
            self.expect("op", ";")
            return Call(None, late, args, tok[2])
        if tok[0] != "id":
            self.err("expected an instruction")
        self.take()
        if self.at("op", ":="):
            self.take()
            value = self.expr()
            self.expect("op", ";")
            return Assign(tok[1], value, tok[2])
        args = self.args()
        self.expect("op", ";")
        return Call(tok[1], None, args, tok[2])

    # args := [arg {[','] optarg | ',' arg}]; a required argument after the first needs a comma
    def args(self) -> list[Arg]:
        out: list[Arg] = []
        if self.at("op", ";"):
            return out
        first = True
        while True:
            comma = False
            if not first:
                if self.at("op", ","):
                    self.take()
                    comma = True
                elif not self.at("op", "\\"):
                    return out
            if self.at("op", "\\"):
                line = self.take()[2]
                name = self.expect("id")[1]
                value = None
                if self.at("op", ":="):
                    self.take()
                    value = self.expr()
                out.append(Arg(name, value, line))
            else:
                if not first and not comma:
                    self.err("missing ',' before an argument")
                line = self.peek()[2]
                out.append(Arg(None, self.expr(), line))
            first = False

    # expr := sum [('=' | '<>' | '<' | '>' | '<=' | '>=') sum]
    def expr(self):
        left = self.sum()
        tok = self.t[self.i]
        if tok[0] == "op" and tok[1] in ("=", "<>", "<", ">", "<=", ">="):
            self.i += 1
            return ("cmp", tok[1], left, self.sum())
        return left

    # sum := term {('+'|'-'|'*'|'/') term}
    def sum(self):
        left = self.term()
        tok = self.t[self.i]
        while tok[0] == "op" and tok[1] in ("+", "-", "*", "/"):
            self.i += 1
            left = _binary(tok[1], left, self.term())
            tok = self.t[self.i]
        return left

    def term(self):
        t = self.t
        tok = t[self.i]
        self.i += 1
        kind = tok[0]
        if kind == "num":
            return float(tok[1])
        if kind == "id":
            if t[self.i][0] == "op" and t[self.i][1] == "(":   # a function call
                self.i += 1
                args = []
                while not self.at("op", ")"):
                    args.append(self.expr())
                    if not self.at("op", ")"):
                        self.expect("op", ",")
                self.i += 1
                return ("call", tok[1], args)
            return Ident(tok[1])
        if kind == "op":
            text = tok[1]
            if text == "[":
                items = []
                if t[self.i][1] == "]" and t[self.i][0] == "op":
                    self.err("empty aggregate")
                while True:
                    nt = t[self.i]
                    after = t[self.i + 1]
                    # plain numbers are most of what a program holds: skip the general path
                    if nt[0] == "num" and after[0] == "op" and after[1] in (",", "]"):
                        items.append(float(nt[1]))
                        self.i += 1
                    else:
                        items.append(self.expr())
                    sep = t[self.i]
                    if sep[0] == "op" and sep[1] == ",":
                        self.i += 1
                        continue
                    self.expect("op", "]")
                    return items
            if text == "-":
                v = self.term()
                return -v if isinstance(v, float) else ("neg", v)
            if text == "+":
                return self.term()
            if text == "(":
                v = self.expr()
                self.expect("op", ")")
                return v
        if kind == "str":
            return _unquote(tok[1])
        if kind == "kw" and tok[1] in ("TRUE", "FALSE"):
            return tok[1] == "TRUE"
        self.i -= 1
        self.err("expected a value")


def _unquote(text: str) -> str:
    body = text[1:-1].replace('""', '"')
    return re.sub(r"\\(\\|[0-9A-Fa-f]{2})",
                  lambda m: "\\" if m.group(1) == "\\" else chr(int(m.group(1), 16)), body)


def _binary(op: str, a, b):
    if isinstance(a, float) and isinstance(b, float):
        return {"+": a + b, "-": a - b, "*": a * b, "/": a / b if b else float("nan")}[op]
    if op == "+" and type(a) is str and type(b) is str:
        return a + b
    return (op, a, b)


def parse_module(text: str, file: str = "") -> Module:
    """Parse one module; raises RapidSyntaxError with the file and line of the first error."""
    tokens = tokenize(text, file)
    mod = _Parser(tokens, file).module()
    mod.tokens = tokens
    return mod


# ---- instruction signatures (required argument count, optional names, switch names) -----------

_TRIG_T = {f"T{k}" for k in range(2, 9)}
_TRIG_T_UPPER = frozenset(t.upper() for t in _TRIG_T)
SIGNATURES: dict[str, tuple[int, set, set]] = {
    "MOVEL": (4, {"ID", "V", "T", "Z", "INPOS", "WOBJ", "CORR", "TLOAD"}, {"CONC"}),
    "MOVEABSJ": (4, {"ID", "V", "T", "Z", "INPOS", "WOBJ", "TLOAD"}, {"CONC", "NOEOFFS"}),
    "TRIGGL": (5, {"ID", "T", "INPOS", "WOBJ", "CORR", "TLOAD"} | {t.upper() for t in _TRIG_T},
               {"CONC"}),
    "TRIGGIO": (3, {"DOP", "GOP", "AOP", "PROCID", "DODELAY", "AORAMP"}, {"START", "TIME"}),
    "TRIGGSPEED": (5, {"DIPLAG", "ERRDO", "INHIB"}, {"START"}),
    "SETAO": (2, set(), set()),
    "SETDO": (2, {"SDELAY"}, {"SYNC"}),
    "CONFL": (0, set(), {"ON", "OFF"}),
    "CONFJ": (0, set(), {"ON", "OFF"}),
    "SINGAREA": (0, set(), {"WRIST", "LOCKAXIS4", "OFF"}),
    "STARTLOAD": (2, {"FILE"}, {"DYNAMIC"}),
    "WAITLOAD": (1, {"UNLOADPATH", "UNLOADFILE"}, {"CHECKREF"}),
    "LOAD": (1, {"FILE"}, {"DYNAMIC", "CHECKREF"}),
    "UNLOAD": (1, {"FILE"}, {"ERRIFCHANGED", "SAVE"}),
    "TPWRITE": (1, {"NUM", "BOOL", "POS", "ORIENT", "DNUM"}, set()),
    "EXIT": (0, set(), set()),
    "WAITTIME": (1, set(), {"INPOS"}),
    "RAISE": (0, set(), set()),
}
# functions a program may call, with their argument count
FUNCTIONS = {"CSPEEDOVERRIDE": 0}
# data types that can only be variables (RAPID reference: triggdata, loadsession)
VAR_ONLY = frozenset(("triggdata", "loadsession"))
# data the controller predefines
PREDEFINED = {n.upper() for n in ("tool0", "wobj0", "load0", "fine", "vmax")}
PREDEFINED |= {f"Z{z}" for z in (0, 1, 5, 10, 15, 20, 30, 40, 50, 60, 80, 100, 150, 200)}
PREDEFINED |= {f"V{v}" for v in (5, 10, 20, 30, 40, 50, 60, 80, 100, 150, 200, 300, 400, 500,
                                 600, 800, 1000, 1500, 2000, 2500, 3000, 4000, 5000, 6000, 7000)}


# ---- reading a program -------------------------------------------------------------------------

@dataclass
class RapidMoves:
    """Every move the program commands, in execution order."""
    instr: np.ndarray        # (N,) str: MoveL, TriggL, MoveAbsJ, WaitTime (a wait, no target)
    xyz_mm: np.ndarray       # (N, 3) robtarget position (nan for MoveAbsJ)
    quat_wxyz: np.ndarray    # (N, 4) robtarget orientation (nan for MoveAbsJ)
    conf: np.ndarray         # (N, 4) int confdata (0 for MoveAbsJ)
    joints_deg: np.ndarray   # (N, 6) jointtarget (nan for robtargets)
    t_s: np.ndarray          # (N,) \T time of the move (nan where not given)
    speed: np.ndarray        # (N,) speeddata name
    zone: np.ndarray         # (N,) zonedata name
    tool: np.ndarray         # (N,) tool name
    wobj: np.ndarray         # (N,) wobj name ('' when not given)
    ao: np.ndarray           # (N,) the analog output's value during the move (nan if never set)
    do: np.ndarray           # (N,) the digital output's value during the move (nan if never set)
    speed_scale: np.ndarray  # (N,) TriggSpeed scale of a TriggL (nan otherwise)
    module: np.ndarray       # (N,) module the move is in
    line: np.ndarray         # (N,) source line

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class RapidReading:
    moves: RapidMoves
    modules: dict            # file name -> Module
    entry: str               # file with PROC main
    calls: list              # (file, module, proc) of each late-bound call, in order
    data: dict               # upper-case name -> evaluated value of the entry module's data
    problems: list           # what a controller would reject
    messages: list = field(default_factory=list)  # what the program wrote to the pendant


def read_program(files: Mapping[str, str] | str | Path, *, signals: tuple[str, ...] = (),
                 ao_signal: str | None = None, do_signal: str | None = None,
                 speed_override: float = 100.0) -> RapidReading:
    """Parse, check and run a program: a {file name: text} mapping, a directory or a .mod file.

    `signals`: I/O signal names configured on the controller (they are not declared in RAPID).
    `ao_signal` / `do_signal`: the outputs whose values are recorded per move. `speed_override`:
    the percentage `CSpeedOverride()` returns.
    Raises RapidSyntaxError when a module does not parse; other findings go to `problems`.
    """
    if not isinstance(files, Mapping):
        p = Path(files)
        paths = sorted(p.glob("*.mod")) if p.is_dir() else [p]
        files = {q.name: q.read_text(encoding="ascii") for q in paths}
    modules = {name: parse_module(text, name) for name, text in files.items()}
    problems: list[str] = []
    for name, mod in modules.items():
        problems += _lexical_problems(name, mod.tokens)
    entries = [f for f, m in modules.items() if any(p.name.upper() == "MAIN" for p in m.procs)]
    if len(entries) != 1:
        raise RapidSyntaxError(f"expected one module with PROC main, found {len(entries)}")
    entry = entries[0]
    names = [m.name.upper() for m in modules.values()]
    if len(set(names)) != len(names):
        problems.append("two modules share a name")
    problems += _declaration_problems(modules, entry, signals)
    run = _Runner(modules, entry, ao_signal, do_signal, problems, speed_override)
    run.run()
    return RapidReading(run.moves(), modules, entry, run.calls, run.global_data, problems,
                        run.messages)


def _significant_digits(text: str) -> int:
    mant = re.split(r"[Ee]", text)[0]
    digits = mant.replace(".", "").lstrip("0")
    if "." in mant:
        return len(digits)          # trailing zeros after the point are significant in print
    return len(digits.rstrip("0")) or 1


def _lexical_problems(file: str, tokens: list[Token]) -> list[str]:
    out = []
    for tok in tokens:
        if tok[0] == "id" and len(tok[1]) > MAX_IDENT:
            out.append(f"{file}:{tok[2]}: identifier longer than {MAX_IDENT}: {tok[1]}")
        elif tok[0] == "str" and len(_unquote(tok[1])) > MAX_STRING:
            out.append(f"{file}:{tok[2]}: string longer than {MAX_STRING} characters")
        elif tok[0] == "num" and len(tok[1]) > 7 and _significant_digits(tok[1]) > 7:
            out.append(f"{file}:{tok[2]}: {tok[1]} has more digits than single precision")
    return out


def _idents(value, out: list):
    if isinstance(value, Ident):
        out.append(value)
    elif isinstance(value, tuple) and value and value[0] == "call":
        _idents(value[2], out)
    elif isinstance(value, tuple) and value and value[0] == "cmp":
        _idents(value[2:], out)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _idents(v, out)


def _calls(value, out: list):
    """Function calls inside an expression."""
    if isinstance(value, tuple) and value and value[0] == "call":
        out.append(value)
        _calls(value[2], out)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _calls(v, out)


def _declaration_problems(modules: dict, entry: str, signals) -> list[str]:
    out = []
    sig = {s.upper() for s in signals}
    main_global = {d.name.upper() for d in modules[entry].decls if not d.local}
    procs = {p.name.upper() for m in modules.values() for p in m.procs}
    for file, mod in modules.items():
        own = {d.name.upper() for d in mod.decls}
        for d in mod.decls:
            if d.name.upper() in PREDEFINED or d.name.upper() in sig:
                out.append(f"{file}:{d.line}: {d.name} redeclares predefined data or a signal")
            if d.type.lower() in VAR_ONLY and d.storage != "VAR":
                out.append(f"{file}:{d.line}: {d.type} {d.name} must be declared VAR")
            if file != entry and d.name.upper() in main_global:
                out.append(f"{file}:{d.line}: {d.name} is declared in the main module too")
        visible = own | main_global | PREDEFINED | sig
        for p in mod.procs:
            local = visible | {d.name.upper() for d in p.decls}
            for st in list(_flat(p.body)) + list(_flat(p.error)) + [
                    If(c.cond, [], [], c.line) for c in _ifs(p.body + p.error)]:
                used: list = []
                if isinstance(st, If):
                    funcs: list = []
                    _calls(st.cond, funcs)
                    for fn in funcs:
                        if fn[1].upper() not in FUNCTIONS:
                            out.append(f"{file}:{st.line}: unknown function {fn[1]}")
                        elif len(fn[2]) != FUNCTIONS[fn[1].upper()]:
                            out.append(f"{file}:{st.line}: {fn[1]} takes "
                                       f"{FUNCTIONS[fn[1].upper()]} arguments")
                    _idents(st.cond, used)
                    for name in used:
                        if name.upper() not in local:
                            out.append(f"{file}:{st.line}: {name} is not declared")
                    continue
                if isinstance(st, Call):
                    if st.name is not None:
                        key = st.name.upper()
                        if key in SIGNATURES:
                            out += _signature_problems(file, st)
                        elif key not in procs:
                            out.append(f"{file}:{st.line}: unknown instruction {st.name}")
                    for a in st.args:
                        _idents(a.value, used)
                    _idents(st.late, used)
                else:
                    used.append(Ident(st.target))
                    _idents(st.value, used)
                for name in used:
                    if name.upper() not in local:
                        out.append(f"{file}:{st.line}: {name} is not declared")
        for d in mod.decls:
            used = []
            _idents(d.value, used)
            for name in used:
                if name.upper() not in visible:
                    out.append(f"{file}:{d.line}: {name} is not declared")
    return out


def _ifs(statements: list):
    for st in statements:
        if isinstance(st, If):
            yield st
            yield from _ifs(st.then + st.other)


def _signature_problems(file: str, st: Call) -> list[str]:
    n_req, opt, sw = SIGNATURES[st.name.upper()]
    req = [a for a in st.args if a.name is None]
    out = []
    if len(req) != n_req:
        out.append(f"{file}:{st.line}: {st.name} takes {n_req} required arguments, got {len(req)}")
    for a in st.args:
        if a.name is None:
            continue
        key = a.name.upper()
        if a.value is None and key not in sw:
            out.append(f"{file}:{st.line}: {st.name} has no switch \\{a.name}")
        elif a.value is not None and key not in opt:
            out.append(f"{file}:{st.line}: {st.name} has no optional argument \\{a.name}")
    return out


class _Runner:
    """Follows the main procedure: loader instructions, late-bound calls, moves, I/O."""

    def __init__(self, modules, entry, ao_signal, do_signal, problems, speed_override=100.0):
        self.modules = modules
        self.by_name = {m.name.upper(): (f, m) for f, m in modules.items()}
        self.entry = entry
        self.ao_sig = ao_signal.upper() if ao_signal else None
        self.do_sig = do_signal.upper() if do_signal else None
        self.problems = problems
        self.loaded = {modules[entry].name.upper()}
        self.sessions: dict[str, str] = {}
        self.calls: list = []
        self.global_data = self._data(modules[entry])
        self.io: dict[str, float] = {}
        self.trig: dict[str, tuple] = {}
        self.scale = np.nan                      # TriggSpeed scale in force
        self.load_paths: dict[str, str] = {}     # module -> path it was loaded from
        self.rows: list[tuple] = []
        self.depth = 0
        self.exited = False
        self.messages: list[str] = []            # TPWrite texts, in order
        self.speed_override = speed_override

    def _data(self, mod: Module) -> dict:
        env = {}
        for d in mod.decls:
            env[d.name.upper()] = self._eval(d.value, env)
        return env

    def _eval(self, v, env):
        if isinstance(v, Ident):
            key = v.upper()
            if key in env:
                return env[key]
            if key in self.global_data:
                return self.global_data[key]
            return v
        if isinstance(v, list):
            return [self._eval(x, env) for x in v]
        if isinstance(v, tuple):
            if v[0] == "call":
                if v[1].upper() == "CSPEEDOVERRIDE":
                    return float(self.speed_override)
                return v
            if v[0] == "cmp":
                a, b = self._eval(v[2], env), self._eval(v[3], env)
                if not (isinstance(a, float) and isinstance(b, float)):
                    return v
                return {"=": a == b, "<>": a != b, "<": a < b, ">": a > b, "<=": a <= b,
                        ">=": a >= b}[v[1]]
            if v[0] == "neg":
                x = self._eval(v[1], env)
                return -x if isinstance(x, float) else ("neg", x)
            a, b = self._eval(v[1], env), self._eval(v[2], env)
            return _binary(v[0], a, b)
        return v

    def run(self):
        mod = self.modules[self.entry]
        main = next(p for p in mod.procs if p.name.upper() == "MAIN")
        self._exec(self.entry, mod, main, self.global_data)
        for f, m in self.modules.items():
            if f != self.entry and not any(c[0] == f for c in self.calls):
                self.problems.append(f"{f}: module is never called")

    def _path_of(self, file, env, st) -> str:
        """The path a Load/StartLoad/UnLoad names: FilePath, joined with \\File where given."""
        req = [a for a in st.args if a.name is None]
        path = self._eval(req[0].value, env) if req else ""
        name = next((self._eval(a.value, env) for a in st.args
                     if a.name and a.name.upper() == "FILE"), "")
        if type(path) is not str or type(name) is not str:
            self.problems.append(f"{file}:{st.line}: {st.name} needs string paths")
            return ""
        for text in (path, name):
            if len(text) > MAX_STRING:
                self.problems.append(f"{file}:{st.line}: {st.name} path longer than {MAX_STRING} "
                                     "characters (a RAPID string holds no more)")
        return path + ("\\" + name if name else "")   # '\\' marks the undocumented join

    def _file_of(self, file, env, st) -> tuple[str, str]:
        """(path as written, file name) of a Load/StartLoad/UnLoad."""
        path = self._path_of(file, env, st)
        return path, path.replace(":", "/").replace("\\", "/").split("/")[-1]

    def _exec(self, file: str, mod: Module, proc: Proc, env: dict):
        self.depth += 1
        if self.depth > 20:
            self.problems.append(f"{file}: calls nested too deep")
            return
        env = dict(env)
        if file != self.entry:
            env.update(self._data(mod))
        for d in proc.decls:
            env[d.name.upper()] = self._eval(d.value, env)
        self._block(file, mod, proc.body, env)
        self.depth -= 1

    def _block(self, file: str, mod: Module, statements: list, env: dict):
        for st in statements:
            if self.exited:
                return
            if isinstance(st, If):
                cond = self._eval(st.cond, env)
                if not isinstance(cond, bool):
                    self.problems.append(f"{file}:{st.line}: IF condition is not a bool")
                    continue
                self._block(file, mod, st.then if cond else st.other, env)
                continue
            if isinstance(st, Assign):
                env[st.target.upper()] = self._eval(st.value, env)
                continue
            if st.name is None:
                self._late(file, st, env)
                continue
            key = st.name.upper()
            fn = getattr(self, "_i_" + key.lower(), None)
            if key in SIGNATURES and _signature_problems(file, st):
                continue          # reported by the static check; nothing sensible to run
            if fn is not None:
                fn(file, st, env)
            elif key in ("CONFL", "CONFJ", "SINGAREA"):
                pass
            else:
                target = self._find_proc(st.name)
                if target is None:
                    self.problems.append(f"{file}:{st.line}: call of unknown {st.name}")
                else:
                    self._exec(target[0], target[1], target[2], self.global_data)

    def _i_exit(self, file, st, env):
        self.exited = True

    def _i_tpwrite(self, file, st, env):
        self.messages.append(str(self._req(st, env)[0]))

    def _find_proc(self, name: str, module: str | None = None):
        for key in ([module.upper()] if module else list(self.loaded)):
            if key not in self.loaded or key not in self.by_name:
                continue
            f, m = self.by_name[key]
            for p in m.procs:
                if p.name.upper() == name.upper():
                    return f, m, p
        return None

    def _late(self, file, st, env):
        target = self._eval(st.late, env)
        if not isinstance(target, str) or isinstance(target, Ident):
            self.problems.append(f"{file}:{st.line}: late binding needs a string")
            return
        mod_name, _, proc = target.rpartition(":")
        if mod_name:
            # ABB documents late binding by procedure name (%"routine_b"%, %"proc"+..%) only
            self.problems.append(f"{file}:{st.line}: {target}: module-qualified late binding "
                                 "is not a documented RAPID form")
        if mod_name and mod_name.upper() not in self.loaded:
            self.problems.append(f"{file}:{st.line}: {target}: module {mod_name} is not loaded")
            return
        if not mod_name:
            owners = [m for m in self.loaded if m in self.by_name and any(
                p.name.upper() == proc.upper() for p in self.by_name[m][1].procs)]
            if len(owners) > 1:
                self.problems.append(f"{file}:{st.line}: {target}: procedure name is in "
                                     f"{len(owners)} loaded modules")
        found = self._find_proc(proc, mod_name or None)
        if found is None:
            self.problems.append(f"{file}:{st.line}: {target}: no such procedure "
                                 "(its module is not loaded)")
            return
        self.calls.append((found[0], found[1].name, found[2].name))
        self._exec(found[0], found[1], found[2], self.global_data)

    def _load_file(self, file, st, fname):
        mods = [m for f, m in self.modules.items() if f.upper() == fname.upper()]
        if not mods:
            self.problems.append(f"{file}:{st.line}: {fname} is not among the program's files")
            return None
        return mods[0].name.upper()

    def _i_startload(self, file, st, env):
        path, fname = self._file_of(file, env, st)
        session = [a for a in st.args if a.name is None][-1].value
        name = self._load_file(file, st, fname)
        if name:
            self.sessions[str(session).upper()] = name
            self.load_paths[name] = path

    def _i_waitload(self, file, st, env):
        session = str([a for a in st.args if a.name is None][0].value).upper()
        if session not in self.sessions:
            self.problems.append(f"{file}:{st.line}: WaitLoad of a session never started")
            return
        self.loaded.add(self.sessions.pop(session))

    def _i_load(self, file, st, env):
        path, fname = self._file_of(file, env, st)
        name = self._load_file(file, st, fname)
        if name:
            self.loaded.add(name)
            self.load_paths[name] = path

    def _i_unload(self, file, st, env):
        path, fname = self._file_of(file, env, st)
        name = self._load_file(file, st, fname)
        if name and name in self.loaded:
            self.loaded.discard(name)
            if self.load_paths.get(name, path) != path:
                self.problems.append(f"{file}:{st.line}: UnLoad names {path!r}, the module was "
                                     f"loaded from {self.load_paths[name]!r}")
        elif name:
            self.problems.append(f"{file}:{st.line}: UnLoad of a module that is not loaded")

    def _req(self, st, env):
        return [self._eval(a.value, env) for a in st.args if a.name is None]

    def _opt(self, st, env):
        return {a.name.upper(): (self._eval(a.value, env) if a.value is not None else True)
                for a in st.args if a.name is not None}

    def _i_setao(self, file, st, env):
        req = [a.value for a in st.args if a.name is None]
        self.io[str(req[0]).upper()] = float(self._eval(req[1], env))

    _i_setdo = _i_setao

    def _i_triggio(self, file, st, env):
        req, opt = self._req(st, env), self._opt(st, env)
        sig = next((str(v).upper() for k, v in ((a.name.upper(), a.value) for a in st.args
                                                 if a.name) if k in ("AOP", "DOP", "GOP")), "")
        if float(req[1]) != 0.0 or "TIME" in opt:
            self.problems.append(f"{file}:{st.line}: only TriggIO at distance 0 is read")
        self.trig[str(st.args[0].value).upper()] = ("io", sig, float(req[2]), "START" in opt)

    def _i_triggspeed(self, file, st, env):
        req, opt = self._req(st, env), self._opt(st, env)
        sig = str(st.args[[i for i, a in enumerate(st.args) if a.name is None][3]].value).upper()
        if float(req[1]) != 0.0:
            self.problems.append(f"{file}:{st.line}: only TriggSpeed at distance 0 is read")
        self.trig[str(st.args[0].value).upper()] = ("speed", sig, float(req[4]), "START" in opt)

    def _fire(self, trig: tuple):
        kind, sig, value, _ = trig
        if kind == "io":
            self.io[sig] = value
        else:
            self.scale = value
            self.io[sig] = 0.0 if value == 0 else np.nan   # proportional to the actual speed

    def _record(self, file, st, env, instr, target, speed, zone, tool, opt, scale):
        xyz = quat = conf = joints = None
        t = opt.get("T")
        if t is not None and not (isinstance(t, float) and t > 0):
            self.problems.append(f"{file}:{st.line}: \\T must be a positive time, got {t}")
        if instr == "MoveAbsJ":
            if not _shape(target, (6, 6)):
                self.problems.append(f"{file}:{st.line}: jointtarget must be [[6 axes],[6 eax]]")
                return
            joints = target[0]
        else:
            if not _shape(target, (3, 4, 4, 6)):
                self.problems.append(f"{file}:{st.line}: robtarget must be [[x,y,z],[q1..q4],"
                                     "[cf1,cf4,cf6,cfx],[6 eax]]")
                return
            xyz, quat, conf = target[0], target[1], target[2]
            norm = float(np.linalg.norm(quat))
            if abs(norm - 1.0) > 1e-6:
                self.problems.append(f"{file}:{st.line}: quaternion norm {norm:.9f} is not 1")
            if any(c != int(c) for c in conf):
                self.problems.append(f"{file}:{st.line}: confdata must be integers")
        wobj = next((str(a.value) for a in st.args if a.name and a.name.upper() == "WOBJ"), "")
        ao = self.io.get(self.ao_sig, np.nan) if self.ao_sig else np.nan
        do = self.io.get(self.do_sig, np.nan) if self.do_sig else np.nan
        self.rows.append((instr, xyz, quat, conf, joints, float(opt.get("T", np.nan)),
                          str(speed), str(zone), str(tool), wobj, ao, do,
                          scale, self.modules[file].name, st.line))

    def _i_movel(self, file, st, env):
        req, opt = self._req(st, env), self._opt(st, env)
        raw = [a.value for a in st.args if a.name is None]
        self._record(file, st, env, "MoveL", req[0], raw[1], raw[2], raw[3], opt, np.nan)

    def _i_moveabsj(self, file, st, env):
        req, opt = self._req(st, env), self._opt(st, env)
        raw = [a.value for a in st.args if a.name is None]
        self._record(file, st, env, "MoveAbsJ", req[0], raw[1], raw[2], raw[3], opt, np.nan)

    def _i_waittime(self, file, st, env):
        """A wait (a G4 dwell, a retract or prime at standstill): a step of its own (instr
        WaitTime, no target; zone "inpos" after \\InPos) with its time and the outputs during it,
        so that the steps' times add up to the program's."""
        t = self._req(st, env)[0]
        if not (isinstance(t, float) and t >= 0):
            self.problems.append(f"{file}:{st.line}: WaitTime needs a time >= 0, got {t}")
            return
        ao = self.io.get(self.ao_sig, np.nan) if self.ao_sig else np.nan
        do = self.io.get(self.do_sig, np.nan) if self.do_sig else np.nan
        inpos = "INPOS" in self._opt(st, env)
        self.rows.append(("WaitTime", None, None, None, None, t, "", "inpos" if inpos else "",
                          "", "", ao, do, np.nan, self.modules[file].name, st.line))

    def _i_triggl(self, file, st, env):
        req, opt = self._req(st, env), self._opt(st, env)
        raw = [a.value for a in st.args if a.name is None]
        names = [raw[2]] + [a.value for a in st.args
                            if a.name and a.name.upper() in _TRIG_T_UPPER]
        trigs = []
        for n in names:
            trig = self.trig.get(str(n).upper())
            if trig is None:
                self.problems.append(f"{file}:{st.line}: TriggL with undefined trigger {n}")
            else:
                trigs.append(trig)
        for trig in trigs:
            if trig[3]:
                self._fire(trig)              # at the start of this move's path
        self._record(file, st, env, "TriggL", req[0], raw[1], raw[3], raw[4], opt, self.scale)
        for trig in trigs:
            if not trig[3]:
                self._fire(trig)              # at its end point

    def moves(self) -> RapidMoves:
        n = len(self.rows)
        cols = list(zip(*self.rows)) if n else [()] * 15
        f = lambda c, k: np.array([v if v is not None else [np.nan] * k for v in c],  # noqa
                                  dtype=np.float64).reshape(n, k)
        return RapidMoves(
            instr=np.array(cols[0], dtype=object), xyz_mm=f(cols[1], 3), quat_wxyz=f(cols[2], 4),
            conf=np.nan_to_num(f(cols[3], 4)).astype(np.int64), joints_deg=f(cols[4], 6),
            t_s=np.array(cols[5], dtype=np.float64), speed=np.array(cols[6], dtype=object),
            zone=np.array(cols[7], dtype=object), tool=np.array(cols[8], dtype=object),
            wobj=np.array(cols[9], dtype=object), ao=np.array(cols[10], dtype=np.float64),
            do=np.array(cols[11], dtype=np.float64),
            speed_scale=np.array(cols[12], dtype=np.float64),
            module=np.array(cols[13], dtype=object), line=np.array(cols[14], dtype=np.int64))


def _shape(value, lens: tuple[int, ...]) -> bool:
    if not isinstance(value, list) or len(value) != len(lens):
        return False
    return all(isinstance(v, list) and len(v) == k and all(isinstance(x, float) for x in v)
               for v, k in zip(value, lens))
