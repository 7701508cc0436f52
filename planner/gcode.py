"""Streaming, vectorised G-code reader -> Toolpath.

The file is read in blocks of whole lines. Each block is parsed over its bytes: comments go in one
regex pass, bytes are classed by `bytes.translate`, the command word of every line is found with
numpy, and all numbers are parsed by one `np.fromstring` call. Only compact per-command arrays
survive a block; comment texts are kept once each (hashed), with the lines they occur on. Modal
state (G90/G91, M82/M83, G20/G21, G92 offsets, feed) is then carried forward with cumulative numpy
operations (forward fill by `np.maximum.accumulate` of indices, anchored cumulative sums), so a
million-line file never becomes a million Python objects.

Choices a user may need to know:
- Row 0 is a synthetic start row at the machine origin (0, 0, 0), line 0, so every move has a start.
- G92 shifts the logical frame but not the nozzle: xyz_mm is the physical position (continuous
  across G92). G28 homes the named axes (all when none) to 0 and clears their G92 offsets.
- E is relative when M83 or G91 is active (Marlin 1.x: G90 does not undo M83).
- G2/G3 arcs (XY plane, I/J or R) are split into chords within ARC_TOL_MM; every chord is a row
  with the arc's source line, its E spread evenly along the arc.
- Layers come from the dialect's layer comments (rows before the first marker: layer -1). Files
  without markers get layers inferred from Z (see `_infer_layers`); a tiny leading prime line is
  then layer -1 and every other row before the first layer belongs to layer 0.
- Extruding rows before the first layer get the role "purge"; non-extruding rows are "travel",
  or "wipe" when they move in XY while retracting.
- Z drops (a known bug of the non-planar Slic3r fork: a move inside the print goes to the bed,
  below min(0.15 mm, half the lowest layer's Z), while its layer's median extrusion Z is more than
  1 mm up; at most 4 such rows in a row, the moves around them up in the layer; 3-axis files)
  are reported in Toolpath.warnings with their lines and left as they are; with
  fix_z_drops=True their Z is set to the layer's median extrusion Z and the warning says so.
- Lines end at LF, CRLF or a lone CR (classic Mac files), as for the firmware. UTF-8 (with or
  without a byte-order mark) and UTF-16/32 with a byte-order mark are read; files that are
  something else (gzip, ZIP/3MF, binary .bgcode, STL, other binary data) get one message that says
  what they are, from the first block, without reading the rest.
- 5-axis files: rotary words (A B C U V W) need a Machine (planner/machine.py): every row is
  turned into the part frame and Toolpath.tool_dir holds the nozzle's direction (extrusion moves
  that turn a rotary axis are cut into pieces of at most ROT_STEP_DEG); without one the first
  rotary word is an error. I J K on G0/G1 are a part-frame tool vector (modal). G93 inverse-time
  feeds become speeds from the move's part-frame length; G94 switches back.
- Klipper macro lines (a multi-letter word first) are skipped with one summary warning;
  SET_GCODE_OFFSET Z= / Z_ADJUST= shift the Z of the following moves. G4 dwells are kept in
  Toolpath.dwell_s (seconds after the move before them; planner.dwell makes them waits). With no M82/M83 command anywhere but
  "M83" inside a header comment (a lost newline), E is read as relative, with a warning.
- Firmware retraction: G10 (without P: with P it sets tool offsets or temperatures) and G11 are
  kept in Toolpath.firmware_retract (+1 a retraction, -1 a prime after the move before them);
  the firmware's length is not in the file (M207 is not read): planner/retract.py uses the
  planner's retract length for it.
- Not interpreted: tool changes (T, no tool offsets: a file using two tools or more gets a warning), G2/G3 turn counts (P), G2/G3 outside the XY plane (an error),
  exponents in numbers ("X1e5" reads as X1 E5, as Marlin reads it), a ';' inside a '( )' comment
  ends nothing for the code but starts the text used for role comments.
"""
from __future__ import annotations

import codecs
import math
import os
import re
import warnings as _warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError
from .progress import Progress
from .toolpath import ROLE_INDEX, Toolpath, runs_from_extrude

if TYPE_CHECKING:                      # the reader only calls a Machine it is given
    from .machine import Machine

ARC_TOL_MM = 0.01          # max chord error when arcs are linearised
MAX_COORD_MM = 1e5         # |X|, |Y|, |Z|, |I|, |J|, |R| above this is absurd
MAX_EF = 1e9               # E and F values above this are absurd
BLOCK_BYTES = 8 << 20      # bytes read per block (whole lines)
_MOVE_EPS_MM = 1e-6        # a move shorter than this does not move
_E_EPS_MM = 1e-9           # an E step below this is no step
ROT_STEP_DEG = 1.0         # largest rotary turn of one piece of a split 5-axis extrusion move
_WIDE_TURN_DEG = 90.0      # an extrusion move that turns more than this gets a warning

# ---- command table -----------------------------------------------------------------------------

# kinds of the events kept from a block
(K_G0, K_G1, K_G2, K_G3, K_HOME, K_SETPOS, K_CONT, K_INCH, K_MM, K_ABS, K_REL,
 K_EABS, K_EREL, K_PLANE_XY, K_PLANE_OTHER, K_BADUNITS, K_DWELL, K_INVTIME, K_PERMIN,
 K_ZOFF_SET, K_ZOFF_ADJ) = range(21)
K_FW_RETRACT, K_FW_PRIME = 21, 22      # firmware retraction G10 / G11
_MOTION = (K_G0, K_G1, K_G2, K_G3)
_PARAM_KINDS = (K_G0, K_G1, K_G2, K_G3, K_HOME, K_SETPOS, K_CONT, K_DWELL, K_FW_RETRACT)

_COMMANDS: dict[tuple[str, int], int] = {
    ("G", 0): K_G0, ("G", 1): K_G1, ("G", 2): K_G2, ("G", 3): K_G3,
    ("G", 28): K_HOME, ("G", 92): K_SETPOS,
    ("G", 20): K_INCH, ("G", 21): K_MM, ("G", 70): K_BADUNITS, ("G", 71): K_BADUNITS,
    ("G", 90): K_ABS, ("G", 91): K_REL, ("M", 82): K_EABS, ("M", 83): K_EREL,
    ("G", 17): K_PLANE_XY, ("G", 18): K_PLANE_OTHER, ("G", 19): K_PLANE_OTHER,
    ("G", 4): K_DWELL, ("G", 93): K_INVTIME, ("G", 94): K_PERMIN,
    ("G", 10): K_FW_RETRACT, ("G", 11): K_FW_PRIME,
}
# the parameter letters we use, in column order: K is the tool vector's third component (I J K
# on G0/G1), P and S a dwell's time (G4), A..W the rotary axes (5-axis files)
_AXES = "XYZEFIJRKPSABCUVW"
_COL = {c: i for i, c in enumerate(_AXES)}
CX, CY, CZ, CE, CF, CI, CJ, CR, CK, CP, CS = range(11)
C_ROT = tuple(range(11, 17))            # A B C U V W
_LENGTH_COLS = np.array([c in "XYZEIJRK" for c in _AXES])   # G20 scales these (F: per mode)

# command number -> kind for the letters G and M, built from _COMMANDS
_CMD_LUT = np.full((2, 100), -1, dtype=np.int16)   # row 0: G, row 1: M
for (_l, _n), _k in _COMMANDS.items():
    _CMD_LUT[0 if _l == "G" else 1, _n] = _k
# byte classes (after upper-casing)
_B = np.arange(256)
_IS_LETTER = (_B >= 65) & (_B <= 90)
_IS_NUM = ((_B >= 48) & (_B <= 57)) | (_B == 46) | (_B == 45) | (_B == 43)
_IS_CTRL = (_B < 32) & ~np.isin(_B, (9, 10, 11, 12, 13))
_IS_TEXT_ASCII = ((_B >= 32) & (_B < 127)) | np.isin(_B, (9, 10, 13))
_NUMBER_ONLY = bytes(bytearray(c if _IS_NUM[c] else 32 for c in range(256)))
_TEXT_BYTES = bytes(int(c) for c in _B[~_IS_CTRL])
# bytes.translate tables (one C pass over a block): upper case with blanks as ' ', and classes
_CODE_TABLE = bytes(bytearray(32 if c in (9, 11, 12, 13) else
                              (c - 32 if 97 <= c <= 122 else c) for c in range(256)))
_C_BLANK, _C_DIGIT, _C_DOT, _C_SIGN, _C_LETTER, _C_OTHER = 0, 1, 2, 3, 4, 5
_CLASS_TABLE = bytes(bytearray(
    _C_DIGIT if 48 <= c <= 57 else _C_DOT if c == 46 else _C_SIGN if c in (43, 45) else
    _C_LETTER if 65 <= c <= 90 else _C_BLANK if c in (10, 32) else _C_OTHER for c in range(256)))
_LETTER_COL = np.full(256, -1, dtype=np.int8)
for _c, _i in _COL.items():
    _LETTER_COL[ord(_c)] = _i

# ---- dialect tables ----------------------------------------------------------------------------
# Comment texts are matched upper-case, stripped, without the leading ';'.


@dataclass(frozen=True)
class Dialect:
    name: str
    header: str                      # regex searched in the file's first bytes
    layer: str                       # fullmatch regex of a layer-change comment
    type_prefix: str = ""            # modal role comments, e.g. "TYPE:" (value looked up in types)
    types: dict = field(default_factory=dict)
    line_roles: dict = field(default_factory=dict)   # role comment at the end of a move line


_SLIC3R_LINE_ROLES = {
    "SKIRT": "skirt", "BRIM": "brim",
    "PERIMETER": "perimeter", "EXTERNAL PERIMETER": "external perimeter",
    "OVERHANG PERIMETER": "external perimeter",
    "INFILL": "infill", "SOLID INFILL": "solid infill",
    "TOP INFILL": "top solid infill", "TOP SOLID INFILL": "top solid infill",
    "INFILL (BRIDGE)": "bridge infill", "BRIDGE INFILL": "bridge infill",
    "GAP FILL": "gap fill",
    "SUPPORT MATERIAL": "support material",
    "SUPPORT MATERIAL INTERFACE": "support material interface",
    "WIPE AND RETRACT": "wipe", "WIPE": "wipe",
}
_PRUSA_TYPES = {
    "PERIMETER": "perimeter", "EXTERNAL PERIMETER": "external perimeter",
    "OVERHANG PERIMETER": "external perimeter",
    "INTERNAL INFILL": "infill", "SOLID INFILL": "solid infill",
    "TOP SOLID INFILL": "top solid infill", "BRIDGE INFILL": "bridge infill",
    "GAP FILL": "gap fill", "SKIRT": "skirt", "SKIRT/BRIM": "skirt", "BRIM": "brim",
    "SUPPORT MATERIAL": "support material",
    "SUPPORT MATERIAL INTERFACE": "support material interface",
    "WIPE TOWER": "purge", "CUSTOM": "unknown",
    # OrcaSlicer / Bambu Studio names
    "OUTER WALL": "external perimeter", "INNER WALL": "perimeter",
    "OVERHANG WALL": "external perimeter", "SPARSE INFILL": "infill",
    "INTERNAL SOLID INFILL": "solid infill", "TOP SURFACE": "top solid infill",
    "BOTTOM SURFACE": "solid infill", "BRIDGE": "bridge infill", "SUPPORT": "support material",
    "SUPPORT INTERFACE": "support material interface", "PRIME TOWER": "purge",
}
_CURA_TYPES = {
    "WALL-OUTER": "external perimeter", "WALL-INNER": "perimeter",
    "SKIN": "solid infill", "FILL": "infill", "SKIRT": "skirt",
    "SUPPORT": "support material", "SUPPORT-INFILL": "support material",
    "SUPPORT-INTERFACE": "support material interface", "SUPPORT-ROOF": "support material interface",
    "SUPPORT-FLOOR": "support material interface", "PRIME-TOWER": "purge",
}

DIALECTS: tuple[Dialect, ...] = (
    Dialect("prusaslicer", r"GENERATED BY (PRUSASLICER|SUPERSLICER|ORCASLICER|BAMBUSTUDIO)",
            r"LAYER_CHANGE", "TYPE:", _PRUSA_TYPES, _SLIC3R_LINE_ROLES),
    Dialect("cura", r"CURA_STEAMENGINE|GENERATED WITH CURA", r"LAYER:\s*-?\d+", "TYPE:",
            _CURA_TYPES),
    Dialect("slic3r", r"GENERATED BY SLIC3R", r"MOVE TO NEXT LAYER \(\d+\)", "", {},
            _SLIC3R_LINE_ROLES),
)
# comments that show the Slic3r output came from the non-planar fork
_NONPLANAR_HINTS = re.compile(r"NONPLANAR_LAYERS = [1-9]|MOVE (UP BEFORE|DOWN AFTER) MOVING")

# ---- small numpy helpers -----------------------------------------------------------------------


def _ffill_index(has: np.ndarray) -> np.ndarray:
    """Index of the last True at or before each position, -1 where none yet."""
    idx = np.where(has, np.arange(has.size), -1)
    return np.maximum.accumulate(idx) if idx.size else idx


def _ffill(has: np.ndarray, values: np.ndarray, initial):
    idx = _ffill_index(has)
    out = np.asarray(values)[np.maximum(idx, 0)]
    return np.where(idx >= 0, out, initial)


def _anchored_cumsum(anchor: np.ndarray, anchor_value: np.ndarray, delta: np.ndarray,
                     initial: float = 0.0) -> np.ndarray:
    """value[i] = anchor_value at the last anchor <= i (initial if none) + deltas after it.

    Anchors are exact (not recomputed through the running sum)."""
    c = np.cumsum(np.where(anchor, 0.0, delta))
    idx = _ffill_index(anchor)
    base = np.where(idx >= 0, anchor_value[np.maximum(idx, 0)] - c[np.maximum(idx, 0)], initial)
    return np.where(anchor, anchor_value, base + c)


def _intervals_mask(n: int, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Boolean mask of length n, True on [starts[k], ends[k]).

    Intervals must not overlap; starts are unique and so are ends (an end may equal a start)."""
    d = np.zeros(n + 1, dtype=np.int8)
    d[starts] += 1
    d[ends] -= 1
    return np.cumsum(d[:n], dtype=np.int8) > 0


_NUMBER = re.compile(rb"[-+]?(\d+\.?\d*|\.\d+)")


def _fromstring(buf: bytes) -> np.ndarray | None:
    """All whitespace-separated numbers of buf, None when some text is not a number."""
    with _warnings.catch_warnings(record=True) as caught:
        _warnings.simplefilter("always")
        try:
            values = np.fromstring(buf, dtype=np.float64, sep=" ")
        except ValueError:
            return None
    # numpy warns (and stops) where the text is not a number
    if any("could not be read" in str(w.message) for w in caught):
        return None
    return values


def _first_malformed(buf: bytes, rs: np.ndarray, re_: np.ndarray) -> int:
    """Index of the first run that is not a number (error path only)."""
    for k in range(rs.size):
        if not _NUMBER.fullmatch(buf, int(rs[k]), int(re_[k])):
            return k
    return 0


# a '(' comment (to the first ')' or the end of the line), or ';' / '*' (checksum) to the end
_COMMENT_RE = re.compile(rb"\([^)\n]*\)?|[;*][^\n]*")


def _strip_comments(block: bytes, a: np.ndarray, nl: np.ndarray) -> bytes:
    """block with every comment blanked: `;` or `*` (checksum) to the end of the line, `( )`.
    A mask over the bytes, so lengths and positions stay (the regex substitution over a whole
    block costs a third of the reading on slicer files, which comment every line); only lines
    with a `(` outside a `;` comment go through the regex, and a block full of them (CAM files
    writing `( )` comments on every line) goes through it whole."""
    starts = np.flatnonzero((a == 59) | (a == 42))
    opens = np.flatnonzero(a == 40)
    if starts.size == 0 and opens.size == 0:
        return block
    inside = np.zeros(a.size, bool)
    if starts.size:
        line = np.searchsorted(nl, starts)
        first = starts[np.concatenate(([True], line[1:] != line[:-1]))]
        ends = np.append(nl, a.size)[np.searchsorted(nl, first)]   # one per line: no repeats
        edge = np.zeros(a.size + 1, np.int8)
        edge[first] = 1
        edge[ends] -= 1                                        # a line's newline ends its comment
        inside = np.cumsum(edge[:-1], dtype=np.int8).view(bool)   # 0 or 1: one comment per line
    opens = opens[~inside[opens]]
    if opens.size:
        lines = np.unique(np.searchsorted(nl, opens))
        if lines.size > max(64, nl.size // 64):
            return _COMMENT_RE.sub(b" ", block)
        line_end = np.append(nl, a.size)
        line_start = np.concatenate(([0], nl + 1))
        for li in lines.tolist():
            s, e = int(line_start[li]), int(line_end[li])
            inside[s:e] = False
            for m in _COMMENT_RE.finditer(block, s, e):
                inside[m.start():m.end()] = True
    return np.where(inside, np.uint8(32), a).tobytes()


def _bad_word(block: bytes, pos: int) -> str:
    """Message for the malformed word that starts with the letter at pos."""
    m = re.match(rb"[A-Za-z]([^\s;(*]{0,24})", block[pos:pos + 26])
    if not m:
        return "malformed number"
    tail = m.group(1).decode("latin-1")
    word = m.group(0).decode("latin-1")
    if re.match(r"[-+]?(nan|inf)", tail, re.I):
        return f"not a finite number {word!r}"
    return f"malformed number {word!r}" if tail else f"missing number after {word!r}"


# ---- one block of lines ------------------------------------------------------------------------

# a macro line: two or more letters / underscores before anything else (G1, M104, T0 have a digit)
_MACRO_RE = re.compile(rb" *([A-Z][A-Z_][A-Z0-9_]*)([^\n]*)")
_LOST_M83 = re.compile(r";[^\n]*\SM83\b")    # "...FOR PLAM83 ; relative extrusion"
_OFFSET_ARG_RE = re.compile(rb"\b(Z|Z_ADJUST) *= *([-+0-9.]+)")

_HASH_K = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                    0x27D4EB2F165667C5, 0x94D049BB133111EB], dtype=np.uint64)
_WIN = 32  # bytes of a comment kept for matching (longer ones are marked truncated)


class _Reader:
    """Accumulates compact arrays block by block, then builds the Toolpath."""

    def __init__(self, source: str, machine: Machine | None = None):
        self.source = source
        self.machine = machine
        self.lines = 0
        self.header = ""
        self.ev_line: list[np.ndarray] = []
        self.ev_kind: list[np.ndarray] = []
        self.ev_val: list[np.ndarray] = []
        self.com_line: list[np.ndarray] = []
        self.com_id: list[np.ndarray] = []
        self.texts: list[str] = []
        self._text_id: dict[bytes, int] = {}
        self.blank = True
        self.macros: dict[str, list[int]] = {}     # macro name -> [count, first line]
        self.tool_line: list[np.ndarray] = []      # T<n> commands: line, tool number
        self.tool_num: list[np.ndarray] = []
        self.notes: list[str] = []                 # warnings found while converting

    def error(self, message: str, line: int | None) -> InputError:
        return InputError(message, self.source, line)

    # .. block parsing ..........................................................................
    def feed(self, block: bytes) -> None:
        """Parse whole lines (block ends with b'\\n')."""
        if not block:
            return
        l0 = self.lines
        if self.blank and block.strip():
            self.blank = False
        if len(self.header) < 4096:     # the slicer's name is in the first lines
            self.header += block[:4096 - len(self.header)].decode("latin-1").upper()
        a = np.frombuffer(block, dtype=np.uint8)
        nl_raw = np.flatnonzero(a == 10)
        nlines = nl_raw.size
        self.lines += nlines

        # not text: NUL bytes, or many control characters
        if len(block.translate(None, _TEXT_BYTES)) != 0:     # bytes that text does not have
            bad = np.flatnonzero(_IS_CTRL[a])
            nul = bad[a[bad] == 0]
            if nul.size or bad.size > max(8, a.size // 1000):
                first = nul[0] if nul.size else bad[0]
                raise self.error("not a text G-code file (binary data, e.g. NUL bytes)",
                                 l0 + int(np.searchsorted(nl_raw, first)) + 1)

        # the code: comments out, upper case, blanks as ' '; byte positions below are in this text
        text = _strip_comments(block, a, nl_raw)
        code = np.frombuffer(text.translate(_CODE_TABLE), dtype=np.uint8)
        nl = np.flatnonzero(code == 10)
        line_len = np.diff(nl, prepend=-1)
        line_start = nl - line_len + 1
        line_id = np.repeat(np.arange(nlines, dtype=np.int32), line_len)   # line of each byte

        # command word per line: the first letter that is not N, if a number follows it
        cls = np.frombuffer(code.tobytes().translate(_CLASS_TABLE), dtype=np.uint8)
        lpos = np.flatnonzero(cls == _C_LETTER)
        codep = np.concatenate((code, np.full(8, 32, dtype=np.uint8)))
        lline = line_id[lpos]
        nn = code[lpos] != ord("N")
        cpos, cline = lpos[nn], lline[nn]
        firstl = np.concatenate(([True], cline[1:] != cline[:-1]))[:cpos.size]
        cpos, cline = cpos[firstl], cline[firstl]
        cletter = code[cpos]
        nxt = codep[cpos[:, None] + np.arange(1, 6)]
        isd = (nxt >= 48) & (nxt <= 57)
        ndig = np.cumprod(isd, axis=1).sum(axis=1)
        pw = 10 ** np.arange(4, -1, -1)
        digits = np.where(np.arange(5) < ndig[:, None], nxt.astype(np.int64) - 48, 0)
        num = (digits * pw).sum(axis=1) // (10 ** (5 - np.maximum(ndig, 1)))
        after = nxt[np.arange(nxt.shape[0]), np.minimum(ndig, 4)]
        plain = (ndig > 0) & (ndig <= 2) & (after != 46)       # G1, G92; not G1.1, G123
        kind = np.full(cpos.size, -1, dtype=np.int16)
        g, m = plain & (cletter == 71), plain & (cletter == 77)
        kind[g] = _CMD_LUT[0, num[g]]
        kind[m] = _CMD_LUT[1, num[m]]
        cont = (_LETTER_COL[cletter] >= 0) & _IS_NUM[nxt[:, 0]]   # "X10 Y5", "F1800": modal
        kind[cont] = K_CONT
        tool = plain & (cletter == 84)
        if tool.any():
            self.tool_line.append(cline[tool].astype(np.int64) + l0 + 1)
            self.tool_num.append(num[tool])
        keep = kind >= 0
        ev_line, ev_kind = cline[keep], kind[keep].astype(np.int8)
        if (ev_kind == K_BADUNITS).any():
            k = int(np.flatnonzero(ev_kind == K_BADUNITS)[0])
            raise self.error(f"unknown units {self._word_at(text, cpos[keep][k])} "
                             "(only G20 inches and G21 mm are supported)", l0 + int(ev_line[k]) + 1)

        # parameters of the motion / G92 / G28 lines
        is_param = np.isin(ev_kind, _PARAM_KINDS)
        vals = np.full((ev_line.size, len(_AXES)), np.nan)
        if is_param.any():
            self._parse_params(text, code, cls, line_id, nl, line_start, lpos, lline,
                               ev_line, is_param, ev_kind, vals, l0)

        ev_line = ev_line.astype(np.int64) + l0 + 1
        # macro lines: the first letter of the line followed by a letter or '_' (G1, M104, T0
        # have a digit there); the regex then reads only those few lines
        first_letter = lpos[np.concatenate(([True], lline[1:] != lline[:-1]))] if lpos.size \
            else lpos
        follow = codep[first_letter + 1]
        cand = first_letter[_IS_LETTER[follow] | (follow == 95)]
        m_line, m_kind, m_val = self._macros(code, cand, line_id, nl, l0)
        if m_line.size:
            # a macro line has no command word, so its events only need slotting in by line
            ev_line = np.concatenate((ev_line, m_line))
            ev_kind = np.concatenate((ev_kind, m_kind))
            vals = np.vstack((vals, m_val))
            order = np.argsort(ev_line, kind="stable")
            ev_line, ev_kind, vals = ev_line[order], ev_kind[order], vals[order]
        self.ev_line.append(ev_line)
        self.ev_kind.append(ev_kind)
        self.ev_val.append(vals)
        semi = np.flatnonzero(a == 59)
        if semi.size:
            self._comments(np.frombuffer(block.upper(), dtype=np.uint8), semi, nl_raw, l0)

    def _macros(self, code: np.ndarray, cand: np.ndarray, line_id: np.ndarray, nl: np.ndarray,
                l0: int):
        """Klipper-style macro lines (a word of two or more letters / underscores first, e.g.
        PRINT_START, SET_PRESSURE_ADVANCE) among the candidate first letters `cand`: counted for
        one summary warning; SET_GCODE_OFFSET's Z= (set) and Z_ADJUST= (add) become Z-offset
        events (line, kind, values)."""
        lines, kinds, zs = [], [], []
        for pos in cand.tolist():
            li = int(line_id[pos])
            start = int(nl[li - 1]) + 1 if li > 0 else 0
            m = _MACRO_RE.fullmatch(code[start:int(nl[li])].tobytes())
            if m is None:                       # something before the word: not a macro line
                continue
            name = m.group(1).decode("latin-1")
            ln = l0 + li + 1
            seen = self.macros.setdefault(name, [0, ln])
            seen[0] += 1
            if name == "SET_GCODE_OFFSET":
                for key, v in _OFFSET_ARG_RE.findall(m.group(2)):
                    try:
                        z = float(v)
                    except ValueError:
                        raise self.error(f"SET_GCODE_OFFSET: malformed number {v.decode()!r}",
                                         ln) from None
                    lines.append(ln)
                    kinds.append(K_ZOFF_SET if key == b"Z" else K_ZOFF_ADJ)
                    zs.append(z)
        val = np.full((len(zs), len(_AXES)), np.nan)
        val[:, CZ] = zs
        return np.array(lines, np.int64), np.array(kinds, np.int8), val

    def _word_at(self, block: bytes, pos: int) -> str:
        m = re.match(rb"[A-Za-z][^\sA-Za-z;(*]*", block[pos:pos + 40])
        return m.group(0).decode("latin-1") if m else block[pos:pos + 1].decode("latin-1")

    def _parse_params(self, block, code, cls, line_id, nl, line_start, lpos, lline, ev_line,
                      is_param, ev_kind, vals, l0):
        """Numbers of the motion / G92 / G28 lines into vals (event x column), NaN = absent."""
        pline = ev_line[is_param]
        line_is_param = np.zeros(nl.size + 1, bool)
        line_is_param[pline] = True
        ev_of_line = np.zeros(nl.size + 1, np.int64)
        ev_of_line[pline] = np.flatnonzero(is_param)
        err: list[tuple[int, int, str]] = []   # (line, byte, message)
        # characters that have no place on a motion line
        other = np.flatnonzero(cls == _C_OTHER)
        other = other[line_is_param[line_id[other]]]
        if other.size:
            p = int(other[0])
            ch = block[p:p + 1].decode("latin-1")
            err.append((int(line_id[p]), p, f"unexpected character {ch!r} in a motion command"))
        # every run of number characters, and the letter before it
        isnum = (cls - np.uint8(1)) < 3          # digit, '.', sign
        prev = np.concatenate(([False], isnum[:-1]))
        nxt = np.concatenate((isnum[1:], [False]))
        rs = np.flatnonzero(isnum & ~prev)
        re_ = np.flatnonzero(isnum & ~nxt) + 1
        rline = line_id[rs]
        rparam = line_is_param[rline]
        rletter = code[rs - 1]                   # on a parameter line rs >= 1 (its command)
        orphan = rparam & ~_IS_LETTER[rletter]
        if orphan.any():
            k = int(np.flatnonzero(orphan)[0])
            err.append((int(rline[k]), int(rs[k]), "number without a letter "
                        f"{block[rs[k]:re_[k]].decode('latin-1')!r} (space inside a word?)"))
        # known letters without a number (G28 names its axes bare)
        on_param = line_is_param[lline]
        wpos, wline = lpos[on_param], lline[on_param]
        wcol = _LETTER_COL[code[wpos]]
        known = wcol >= 0
        wpos, wline, wcol = wpos[known], wline[known], wcol[known]
        wev = ev_of_line[wline]
        home = ev_kind[wev] == K_HOME
        novalue = ~isnum[wpos + 1] & ~home
        if novalue.any():
            k = int(np.flatnonzero(novalue)[0])
            err.append((int(wline[k]), int(wpos[k]), _bad_word(block, int(wpos[k]))))
        # parse every run at once; text on ignored lines ("M117 v1.2.3") may spoil that, then
        # blank those lines and parse again
        numbuf = code.tobytes().translate(_NUMBER_ONLY)
        values = _fromstring(numbuf)
        if values is None or values.size != rs.size:
            numbuf = np.where(_intervals_mask(code.size, line_start[pline], nl[pline]),
                              np.frombuffer(numbuf, np.uint8), np.uint8(32)).tobytes()
            rs, re_, rline, rletter = rs[rparam], re_[rparam], rline[rparam], rletter[rparam]
            rparam = np.ones(rs.size, bool)
            values = _fromstring(numbuf)
            # a run that is not one number ("1.2.3", "1-2", "-") parses short, long or not at all
            if values is None or values.size != rs.size:
                k = _first_malformed(numbuf, rs, re_)
                err.append((int(rline[k]), int(rs[k]) - 1, _bad_word(block, int(rs[k]) - 1)))
        if err:
            ln, _, msg = min(err)
            raise self.error(msg, l0 + ln + 1)
        vals[wev[home], wcol[home]] = 0.0        # G28: the axes it homes

        col = _LETTER_COL[rletter]
        use = np.flatnonzero(rparam & (col >= 0))
        ev = ev_of_line[rline[use]]
        use = use[ev_kind[ev] != K_HOME]
        ev, c, v = ev_of_line[rline[use]], col[use], values[use]
        vals[ev, c] = v
        lim = np.where(np.isin(c, (CE, CF, CP, CS)), MAX_EF, MAX_COORD_MM)
        absurd = ~(np.abs(v) <= lim)
        if absurd.any():
            k = int(np.flatnonzero(absurd)[0])
            p = int(rs[use[k]]) - 1
            raise self.error(f"absurd value {self._word_at(block, p)!r} "
                             f"(|value| > {lim[k]:g})", l0 + int(rline[use[k]]) + 1)

    def _comments(self, up, semi, nl, l0):
        sl = np.searchsorted(nl, semi)
        first = np.concatenate(([True], sl[1:] != sl[:-1]))
        semi, sl = semi[first], sl[first]
        end = nl[sl]
        start = semi + 1
        upp = np.concatenate((up, np.zeros(_WIN + 2, np.uint8)))
        for _ in range(4):   # skip a few leading blanks
            sp = (upp[start] == 32) | (upp[start] == 9)
            start = np.where(sp & (start < end), start + 1, start)
        length = end - start
        win = np.lib.stride_tricks.sliding_window_view(upp, _WIN)[start]
        win[np.arange(_WIN) >= length[:, None]] = 0
        trunc = (length > _WIN).astype(np.uint64)
        words = win.view(np.uint64).reshape(-1, 4)
        with np.errstate(over="ignore"):
            h = (words * _HASH_K[:4]).sum(axis=1, dtype=np.uint64) + trunc * _HASH_K[4]
        uh, rep, inv = np.unique(h, return_index=True, return_inverse=True)
        inv = inv.ravel()
        if not ((words == words[rep[inv]]).all() and (trunc == trunc[rep[inv]]).all()):
            # a hash collision: fall back to exact keys
            keyed = np.concatenate((win, trunc[:, None].astype(np.uint8)), axis=1)
            _, rep, inv = np.unique(keyed.view(f"S{_WIN + 1}").ravel(), return_index=True,
                                    return_inverse=True)
            inv = inv.ravel()
        gid = np.empty(rep.size, dtype=np.int32)
        for j, r in enumerate(rep):
            key = win[r].tobytes().rstrip(b"\0") + (b"\x01" if trunc[r] else b"")
            t = self._text_id.get(key)
            if t is None:
                t = len(self.texts)
                self._text_id[key] = t
                text = win[r].tobytes().rstrip(b"\0").decode("latin-1").strip()
                self.texts.append(text + ("\u2026" if trunc[r] else ""))
            gid[j] = t
        self.com_line.append(sl.astype(np.int64) + l0 + 1)
        self.com_id.append(gid[inv])

    # .. the whole file .........................................................................
    def finish(self, fix_z_drops: bool = False) -> Toolpath:
        warn: list[str] = []
        if not self.ev_line:
            raise self.error("no G-code moves in file", None)
        line = np.concatenate(self.ev_line)
        kind = np.concatenate(self.ev_kind)
        val = np.concatenate(self.ev_val)
        com_line = np.concatenate(self.com_line) if self.com_line else np.zeros(0, np.int64)
        com_id = np.concatenate(self.com_id) if self.com_id else np.zeros(0, np.int32)

        # modal state
        scale = _ffill(np.isin(kind, (K_INCH, K_MM)), np.where(kind == K_INCH, 25.4, 1.0), 1.0)
        g91 = _ffill(np.isin(kind, (K_ABS, K_REL)), kind == K_REL, False)
        e_mode = np.isin(kind, (K_EABS, K_EREL))
        # a header that lost a newline can swallow "M83" into a comment (S4_Slicer's sample);
        # with no E mode command anywhere, E is read as the slicer meant it, and said so
        lost_m83 = not e_mode.any() and _LOST_M83.search(self.header) is not None
        if lost_m83:
            warn.append("E read as relative: the file has no M82/M83 command, but 'M83' stands "
                        "inside a comment near its start (a lost newline?)")
        m83 = _ffill(e_mode, kind == K_EREL, lost_m83)
        inv_time = _ffill(np.isin(kind, (K_INVTIME, K_PERMIN)), kind == K_INVTIME, False)
        e_rel = g91 | m83
        motion_kind = _ffill(np.isin(kind, _MOTION), kind, K_G1)
        kind = np.where(kind == K_CONT, motion_kind, kind)
        plane_other = _ffill(np.isin(kind, (K_PLANE_XY, K_PLANE_OTHER)), kind == K_PLANE_OTHER,
                             False)
        is_arc = np.isin(kind, (K_G2, K_G3))
        if (is_arc & plane_other).any():
            k = int(np.flatnonzero(is_arc & plane_other)[0])
            raise self.error("arcs are supported in the XY plane only (G17)", int(line[k]))
        # G20 scales lengths, and F only where it is a speed (G93's F is 1 / minutes)
        if (scale != 1.0).any():
            val[:, _LENGTH_COLS] *= scale[:, None]
            val[:, CF] *= np.where(inv_time, 1.0, scale)
        present = ~np.isnan(val)
        is_move = np.isin(kind, _MOTION)
        home = kind == K_HOME
        setpos = kind == K_SETPOS
        rot_cols = [c for c in C_ROT if present[:, c].any()]
        pos_cols = [CX, CY, CZ] + rot_cols
        set_all = setpos & ~present[:, pos_cols + [CE]].any(axis=1)   # bare G92: all to 0
        bare_home = home & ~present[:, pos_cols].any(axis=1)

        # positions (and rotary angles): logical (as written) + G92 offset = physical
        pos = np.empty((line.size, len(pos_cols)))
        for j, ax in enumerate(pos_cols):
            v = np.nan_to_num(val[:, ax])
            has = present[:, ax]
            homed = home & (has | bare_home)
            anchor = (is_move & has & ~g91) | (setpos & has) | set_all | homed
            anchor_val = np.where(homed | set_all, 0.0, v)
            delta = np.where(is_move & has & g91, v, 0.0)
            logical = _anchored_cumsum(anchor, anchor_val, delta)
            before = np.concatenate(([0.0], logical[:-1]))
            shifted = (setpos & has) | set_all
            if shifted.any():
                jump = np.where(shifted, before - logical, 0.0)
                logical = logical + _anchored_cumsum(homed, np.zeros(line.size), jump)
            pos[:, j] = logical
        xyz = pos[:, :3]
        zoff_set, zoff_adj = kind == K_ZOFF_SET, kind == K_ZOFF_ADJ
        if (zoff_set | zoff_adj).any():
            # Klipper's SET_GCODE_OFFSET: every later move ends that much higher
            xyz[:, 2] += _anchored_cumsum(zoff_set, np.nan_to_num(val[:, CZ]),
                                          np.where(zoff_adj, np.nan_to_num(val[:, CZ]), 0.0))
        ve = np.nan_to_num(val[:, CE])
        has_e = present[:, CE]
        e_anchor = (is_move & has_e & ~e_rel) | (setpos & has_e) | set_all
        e_log = _anchored_cumsum(e_anchor, np.where(set_all, 0.0, ve),
                                 np.where(is_move & has_e & e_rel, ve, 0.0))
        e_before = np.concatenate(([0.0], e_log[:-1]))
        e_step = np.where(is_move & has_e, np.where(e_rel, ve, ve - e_before), 0.0)
        has_f = is_move & present[:, CF]
        feed = _ffill(has_f & ~inv_time, val[:, CF], 0.0) / 60.0
        inv_f = _ffill(has_f & inv_time, val[:, CF], np.nan)      # moves per minute (G93)
        # a rapid (G0) needs no F under G93: without one it keeps the last mm/min feed
        rapid = kind == K_G0
        inv_f = np.where(rapid & ~has_f, np.nan, inv_f)
        if (is_move & ~rapid & inv_time & np.isnan(inv_f)).any():
            k = int(np.flatnonzero(is_move & ~rapid & inv_time & np.isnan(inv_f))[0])
            raise self.error("inverse-time feed (G93) without F on the move", int(line[k]))
        # I J K on a straight move: the tool vector in the part frame (modal, like every word)
        lin = np.isin(kind, (K_G0, K_G1))
        has_ijk = lin & present[:, [CI, CJ, CK]].any(axis=1)
        # firmware retraction; a G10 with P sets tool offsets or temperatures (RepRapFirmware,
        # LinuxCNC), not a retraction
        fw = ((kind == K_FW_RETRACT) & ~present[:, CP]) | (kind == K_FW_PRIME)
        self.fw_line = line[fw]
        self.fw_sign = np.where(kind[fw] == K_FW_RETRACT, 1, -1).astype(np.int16)
        dwell = kind == K_DWELL
        self.dwell_line = line[dwell]
        self.dwell_s = np.where(present[dwell, CP], np.nan_to_num(val[dwell, CP]) / 1000.0,
                                np.nan_to_num(val[dwell, CS]))

        # rows: moves that name an axis or E, and homing
        row_ev = np.flatnonzero((is_move & present[:, [CX, CY, CZ, CE, CI, CJ, CR, CK] + rot_cols]
                                 .any(axis=1)) | home)
        if not row_ev.size:
            raise self.error("no G-code moves in file", None)
        r_xyz = np.vstack((np.zeros((1, 3)), xyz[row_ev]))
        r_e = np.concatenate(([0.0], e_step[row_ev]))
        r_feed = np.concatenate(([0.0], feed[row_ev]))
        r_line = np.concatenate(([0], line[row_ev]))
        r_zword = np.concatenate(([False], present[row_ev, CZ]))   # the line names Z
        r_inv = np.concatenate(([np.nan], np.where(inv_time[row_ev], inv_f[row_ev], np.nan)))
        r_ang = np.vstack((np.zeros((1, len(rot_cols))), pos[row_ev, 3:]))
        r_ijk = None
        if has_ijk.any():
            comp = [_ffill(has_ijk & present[:, c], val[:, c], 0.0) for c in (CI, CJ, CK)]
            seen = np.maximum.accumulate(has_ijk)
            vec = np.where(seen[:, None], np.stack(comp, axis=1), np.nan)
            r_ijk = np.vstack((np.full((1, 3), np.nan), vec[row_ev]))
        r_grp = np.arange(r_line.size)           # the move each row comes from (arcs split)
        far = ~(np.abs(r_xyz) <= MAX_COORD_MM).all(axis=1)
        if far.any():
            k = int(np.flatnonzero(far)[0])
            raise self.error(f"absurd position {r_xyz[k].round(3).tolist()} mm "
                             f"(|coordinate| > {MAX_COORD_MM:g} mm)", int(r_line[k]))
        self._check_rotary(rot_cols, present, line, has_ijk)
        arcs = np.flatnonzero(np.isin(kind[row_ev], (K_G2, K_G3))) + 1
        if arcs.size:
            av, ap = val[row_ev[arcs - 1]], present[row_ev[arcs - 1]]
            no_centre = ~(ap[:, CI] | ap[:, CJ] | ap[:, CR])
            r_form = ap[:, CR] & ~(ap[:, CI] | ap[:, CJ])
            chord = np.hypot(*(r_xyz[arcs, :2] - r_xyz[arcs - 1, :2]).T)
            bad_r = r_form & ((chord < _MOVE_EPS_MM) |
                              (np.abs(np.nan_to_num(av[:, CR])) < chord / 2 - ARC_TOL_MM))
            turning = (np.abs(r_ang[arcs] - r_ang[arcs - 1]) > 1e-9).any(axis=1)
            for bad, msg in ((no_centre, "arc without I/J or R"),
                             (bad_r, "arc radius R is smaller than half the chord "
                                     "(or the R-form arc ends where it starts)"),
                             (turning, "an arc (G2/G3) that turns a rotary axis is not "
                                       "supported: write it as G1 moves")):
                if bad.any():
                    raise self.error(msg, int(r_line[arcs[np.flatnonzero(bad)[0]]]))
            r_xyz, r_e, r_feed, r_line, r_zword, src = self._expand_arcs(
                arcs, kind[row_ev[arcs - 1]] == K_G2, val[row_ev[arcs - 1]],
                present[row_ev[arcs - 1]], r_xyz, r_e, r_feed, r_line, r_zword)
            r_inv, r_ang, r_grp = r_inv[src], r_ang[src], r_grp[src]
            r_ijk = None if r_ijk is None else r_ijk[src]
        tool_dir = None
        if rot_cols:
            r_xyz, tool_dir, r_e, r_feed, r_line, r_zword, r_inv, r_grp = self._to_part(
                rot_cols, r_xyz, r_ang, r_e, r_feed, r_line, r_zword, r_inv, r_grp)
        elif r_ijk is not None:
            norm = np.linalg.norm(r_ijk, axis=1)
            if (norm < 1e-9).any():
                k = int(np.flatnonzero(norm < 1e-9)[0])
                raise self.error("tool vector I J K is zero", int(r_line[k]))
            tool_dir = r_ijk / norm[:, None]
        if np.isfinite(r_inv).any():
            # G93: the move takes 1/F minutes, so its speed is its length (relative to the part)
            # times F; every piece of a split move runs at the whole move's speed
            seg = np.linalg.norm(np.diff(r_xyz, axis=0, prepend=r_xyz[:1]), axis=1)
            length = np.bincount(r_grp, seg, minlength=int(r_grp.max()) + 1)[r_grp]
            r_feed = np.where(np.isfinite(r_inv), length * np.nan_to_num(r_inv) / 60.0, r_feed)
        r_e[np.abs(r_e) < _E_EPS_MM] = 0.0
        # comments -> dialect, layers, roles
        dialect = self._dialect()
        texts = self.texts          # stored upper case
        layer_re = re.compile(dialect.layer) if dialect else None
        is_layer_text = np.array([bool(layer_re and layer_re.fullmatch(t)) for t in texts], bool)
        marker_lines = com_line[is_layer_text[com_id]] if com_id.size else com_line[:0]

        d = np.diff(r_xyz, axis=0, prepend=r_xyz[:1])
        moved_xy = np.hypot(d[:, 0], d[:, 1]) > _MOVE_EPS_MM
        moved = moved_xy | (np.abs(d[:, 2]) > _MOVE_EPS_MM)
        extrude = moved & (r_e > 0.0)
        if not extrude.any():
            still = int(((r_e > 0.0) & ~moved).sum())
            why = (f"{still} positive E steps, all at a standstill: primes in place" if still
                   else "no move with a positive E step")
            raise self.error(f"no extrusion moves in file ({why})", None)

        if marker_lines.size:
            layer = (np.searchsorted(marker_lines, r_line, side="right") - 1).astype(np.int32)
        else:
            layer = _infer_layers(r_xyz[:, 2], extrude, moved_xy, r_e)
            warn.append(f"no layer comments: {int(layer.max()) + 1} layers inferred from Z")

        name = dialect.name if dialect else "unknown"
        if name == "slic3r" and any(_NONPLANAR_HINTS.search(t) for t in texts):
            name = "slic3r-nonplanar"

        drops, zref = _z_drops(r_xyz[:, 2], layer, extrude)
        if tool_dir is not None:
            drops = drops[:0]       # the fork's bug is a 3-axis one
        if drops.size:
            # report the moves that command the low Z; rows after them only stay down there
            went = drops[r_zword[drops]] if r_zword[drops].any() else drops
            stay = drops.size - went.size
            shown = ", ".join(str(int(x)) for x in r_line[went[:20]])
            more = f" and {went.size - 20} more" if went.size > 20 else ""
            what = ("their Z set to the layer's median Z (fix_z_drops)" if fix_z_drops else
                    "left as they are (fix_z_drops=True sets them to the layer's Z)")
            if stay:
                what = f"{stay} following rows stay at that Z; " + what
            warn.append(f"Z drop: {went.size} moves ({int(extrude[went].sum())} extrusions, "
                        f"{int((~extrude[went]).sum())} travels) go to Z "
                        f"{r_xyz[went, 2].min():.3f}, far below their layer, at lines "
                        f"{shown}{more}; {what}")
            if fix_z_drops:
                r_xyz[drops, 2] = zref[drops]
                d = np.diff(r_xyz, axis=0, prepend=r_xyz[:1])
                moved = moved_xy | (np.abs(d[:, 2]) > _MOVE_EPS_MM)
                extrude = moved & (r_e > 0.0)
        role = self._roles(dialect, texts, com_line, com_id, r_line, extrude, moved_xy, r_e,
                           layer)
        # a move to where the nozzle already is, pushing no filament, does nothing; some slicers
        # write thousands (`G1 X.. Y.. Z.. E0` repeats), and as rows they would cut extrusion runs
        # into pieces the robot must stop between
        keep = moved | (r_e != 0.0)
        if tool_dir is not None:
            # a turn on the spot re-aims the nozzle: the row keeps its new direction
            turned = np.any(np.abs(np.diff(tool_dir, axis=0, prepend=tool_dir[:1])) > 1e-9, axis=1)
            keep |= turned & ~np.isnan(tool_dir).any(axis=1)
        keep[0] = True
        if not keep.all():
            r_xyz, r_e, r_feed, layer, role, extrude, r_line = (
                a[keep] for a in (r_xyz, r_e, r_feed, layer, role, extrude, r_line))
            tool_dir = None if tool_dir is None else tool_dir[keep]
        dwell_s = None
        if self.dwell_line.size:
            # a dwell waits where the last move before it ended
            at = np.maximum(np.searchsorted(r_line, self.dwell_line, side="right") - 1, 0)
            dwell_s = np.zeros(r_line.size)
            np.add.at(dwell_s, at, self.dwell_s)
            warn.append(f"G4 dwells: {self.dwell_line.size} ({float(self.dwell_s.sum()):.3g} s in "
                        f"all, first at line {int(self.dwell_line[0])}): the robot stands still for "
                        f"them in the timed plan")
        firmware = None
        if self.fw_line.size:
            # the firmware retracts / primes where the last move before it ended
            at = np.maximum(np.searchsorted(r_line, self.fw_line, side="right") - 1, 0)
            firmware = np.zeros(r_line.size, np.int16)
            np.add.at(firmware, at, self.fw_sign)
        warn.extend(self._macro_warnings())
        warn.extend(self._tool_change_warnings())
        warn.extend(self.notes)
        if self.machine is not None and not rot_cols:
            warn.append(f"machine '{self.machine.name}' given, but the file has no rotary words "
                        f"({', '.join(self.machine.letters)}): read as a 3-axis file")
        if tool_dir is not None:
            warn.append(self._direction_note(tool_dir, extrude))
        return Toolpath(
            xyz_mm=r_xyz, e_mm=r_e, feed_mm_s=r_feed, layer=layer,
            role=role.astype(np.int16), extrude=extrude, run=runs_from_extrude(extrude),
            line=r_line.astype(np.int64), source=self.source, dialect=name,
            warnings=tuple(warn), tool_dir=tool_dir, dwell_s=dwell_s,
            firmware_retract=firmware)

    def _tool_change_warnings(self) -> list[str]:
        """A multi-tool file (an MMU or tool changer print) is planned with the one nozzle of
        the cell: its tools' offsets and extruders are not switched."""
        if not self.tool_line:
            return []
        line, num = np.concatenate(self.tool_line), np.concatenate(self.tool_num)
        tools = np.unique(num)
        if tools.size < 2:
            return []
        first = int(line[np.argmax(num != num[0])])
        return [f"tool changes: {', '.join(f'T{int(t)}' for t in tools)} (the first change at "
                f"line {first}): planned with the cell's one nozzle; tool offsets and extruders "
                f"are not switched"]

    def _macro_warnings(self) -> list[str]:
        if not self.macros:
            return []
        names = sorted(self.macros, key=lambda k: self.macros[k][1])
        count = sum(c for c, _ in self.macros.values())
        shown = ", ".join(f"{k} x{self.macros[k][0]}" for k in names[:8])
        more = f" and {len(names) - 8} more" if len(names) > 8 else ""
        offset = (" (SET_GCODE_OFFSET Z applied to the following moves)"
                  if "SET_GCODE_OFFSET" in self.macros else "")
        return [f"macros skipped: {count} lines ({shown}{more}; first at line "
                f"{self.macros[names[0]][1]}){offset}"]

    def _direction_note(self, tool_dir: np.ndarray, extrude: np.ndarray) -> str:
        how = (f"machine '{self.machine.name}'" if self.machine is not None else
               "I J K tool vectors")
        up = tool_dir[extrude]
        given = ~np.isnan(up).any(axis=1)
        tilt = np.degrees(np.arccos(np.clip(up[given, 2], -1, 1)))
        return (f"tool directions from the file ({how}): {int(given.sum()):,} of {up.shape[0]:,} "
                f"extrusion moves, tilt from vertical max {tilt.max() if tilt.size else 0:.1f} deg")

    def _check_rotary(self, rot_cols, present, line, has_ijk) -> None:
        """Rotary words need the machine's geometry, and must name its axes."""
        if not rot_cols:
            return
        letters = [_AXES[c] for c in rot_cols]
        at = {a: int(line[np.flatnonzero(present[:, c])[0]]) for a, c in zip(letters, rot_cols)}
        first = min(at.values())
        if self.machine is None:
            raise self.error(f"rotary axis words {', '.join(letters)} (a 5-axis file): give the "
                             f"printer's axes with --machine FILE (README: 'Five-axis G-code')",
                             first)
        missing = [a for a in letters if a not in self.machine.letters]
        if missing:
            raise self.error(f"{', '.join(missing)} words, but machine '{self.machine.name}' has "
                             f"the axes {', '.join(self.machine.letters)}", at[missing[0]])
        if has_ijk.any():
            raise self.error("I J K tool vectors and rotary words in one file: the direction "
                             "must come from one of them", int(line[np.flatnonzero(has_ijk)[0]]))

    def _to_part(self, rot_cols, xyz, ang, e, feed, line, zword, inv, grp):
        """Machine words -> part frame (DESIGN.md, 5-axis input). The machine moves its axes
        together in straight lines, so the tip's path relative to the part curves where a rotary
        axis turns: extrusion moves are cut into pieces that turn at most ROT_STEP_DEG each."""
        turn = np.abs(np.diff(ang, axis=0, prepend=ang[:1])).max(axis=1)
        wide = np.flatnonzero((e > 0) & (turn > _WIDE_TURN_DEG))
        if wide.size:
            # the file's own way of printing (S4_Slicer swings C through the centre), but a user
            # should know why such beads come out long and fast
            self.notes.append(f"{wide.size} extrusion moves turn a rotary axis more than "
                              f"{_WIDE_TURN_DEG:g} deg (up to {turn[wide].max():.0f} deg, first at "
                              f"line {int(line[wide[0]])}): printed along the arc that turn "
                              f"sweeps relative to the part")
        counts = np.where(e > 0, np.ceil(turn / ROT_STEP_DEG), 1).clip(1, 10_000).astype(np.int64)
        if (counts > 1).any():
            src = np.repeat(np.arange(counts.size), counts)
            k = np.arange(src.size) - np.repeat(np.cumsum(counts) - counts, counts) + 1
            t = (k / counts[src])[:, None]
            prev = np.maximum(src - 1, 0)
            xyz = xyz[prev] + (xyz[src] - xyz[prev]) * t
            ang = ang[prev] + (ang[src] - ang[prev]) * t
            e, feed, line, zword, inv, grp = ((e / counts)[src], feed[src], line[src],
                                              zword[src], inv[src], grp[src])
        full = np.zeros((xyz.shape[0], len(self.machine.axes)))
        for j, c in enumerate(rot_cols):
            full[:, self.machine.letters.index(_AXES[c])] = ang[:, j]
        part, up = self.machine.to_part(xyz, full)
        return part, up, e, feed, line, zword, inv, grp

    def _dialect(self) -> Dialect | None:
        for d in DIALECTS:
            if re.search(d.header, self.header):
                return d
        # no known header: the first dialect whose layer comments occur (texts are upper case)
        for d in DIALECTS:
            r = re.compile(d.layer)
            if any(r.fullmatch(t) for t in self.texts):
                return d
        return None

    def _roles(self, dialect, texts, com_line, com_id, r_line, extrude, moved_xy, r_e, layer):
        n = r_line.size
        role = np.full(n, ROLE_INDEX["unknown"], dtype=np.int16)
        if dialect is not None and com_id.size:
            line_role = np.array([ROLE_INDEX[dialect.line_roles[t]] if t in dialect.line_roles
                                  else -1 for t in texts], dtype=np.int16)
            pre = dialect.type_prefix
            type_role = np.array(
                [ROLE_INDEX[dialect.types.get(t[len(pre):].strip(), "unknown")]
                 if pre and t.startswith(pre) else -1 for t in texts], dtype=np.int16)
            # per-line role: the comment on the move's own line
            lr = line_role[com_id]
            k = np.searchsorted(com_line, r_line)
            kc = np.minimum(k, com_line.size - 1)
            own = (com_line[kc] == r_line) & (k < com_line.size)
            per_line = np.where(own, lr[kc], -1)
            # modal role: the last TYPE comment at or before the move's line
            tr = type_role[com_id]
            tsel = tr >= 0
            if tsel.any():
                tl, tv = com_line[tsel], tr[tsel]
                j = np.searchsorted(tl, r_line, side="right") - 1
                modal = np.where(j >= 0, tv[np.maximum(j, 0)], -1)
            else:
                modal = np.full(n, -1)
            pick = np.where(modal >= 0, modal, per_line)
            role = np.where(pick >= 0, pick, role).astype(np.int16)
        role = np.where(extrude & (layer < 0), ROLE_INDEX["purge"], role)
        nonext = np.where(moved_xy & (r_e < 0), ROLE_INDEX["wipe"], ROLE_INDEX["travel"])
        return np.where(extrude, role, nonext).astype(np.int16)

    @staticmethod
    def _expand_arcs(arcs, cw, val, present, xyz, e, feed, line, zword):
        """Replace each arc row by chords within ARC_TOL_MM; E is spread along the arc."""
        p0, p1 = xyz[arcs - 1], xyz[arcs]
        use_r = present[:, CR] & ~(present[:, CI] | present[:, CJ])
        ij = np.nan_to_num(val[:, [CI, CJ]])
        c = p0[:, :2] + ij
        # R form: centre on the chord's bisector; R < 0 takes the long way round
        r = np.nan_to_num(val[:, CR])
        chord = p1[:, :2] - p0[:, :2]
        q = np.hypot(chord[:, 0], chord[:, 1])
        h = np.sqrt(np.maximum(r * r - (q / 2) ** 2, 0.0))
        side = np.where(cw, -1.0, 1.0) * np.sign(r)
        left = np.stack((-chord[:, 1], chord[:, 0]), axis=1) / np.maximum(q, 1e-12)[:, None]
        c_r = (p0[:, :2] + p1[:, :2]) / 2 + (side * h)[:, None] * left
        c = np.where(use_r[:, None], c_r, c)
        v0, v1 = p0[:, :2] - c, p1[:, :2] - c
        r0, r1 = np.hypot(v0[:, 0], v0[:, 1]), np.hypot(v1[:, 0], v1[:, 1])
        t0, t1 = np.arctan2(v0[:, 1], v0[:, 0]), np.arctan2(v1[:, 1], v1[:, 0])
        two_pi = 2 * np.pi
        sweep = np.where(cw, -np.mod(t0 - t1, two_pi), np.mod(t1 - t0, two_pi))
        full = (np.abs(sweep) < 1e-9) & ~use_r & (r0 > 0)     # I/J with end == start: full circle
        sweep = np.where(full, np.where(cw, -two_pi, two_pi), sweep)
        rmax = np.maximum(r0, r1)
        step = 2 * np.arccos(np.clip(1 - ARC_TOL_MM / np.maximum(rmax, 1e-12), -1, 1))
        nseg = np.clip(np.ceil(np.abs(sweep) / np.maximum(step, 1e-6)), 1, 100_000).astype(np.int64)
        nseg = np.where(rmax > 0, nseg, 1)
        counts = np.ones(xyz.shape[0], np.int64)
        counts[arcs] = nseg
        src = np.repeat(np.arange(xyz.shape[0]), counts)
        out_xyz = xyz[src].copy()
        out_e = (e / counts)[src]
        aid = np.repeat(np.arange(arcs.size), nseg)
        first_out = np.cumsum(counts) - counts
        k = np.arange(aid.size) - np.repeat(np.cumsum(nseg) - nseg, nseg) + 1
        t = k / nseg[aid]
        ang = t0[aid] + sweep[aid] * t
        rad = r0[aid] + (r1[aid] - r0[aid]) * t
        pts = np.empty((aid.size, 3))
        pts[:, 0] = c[aid, 0] + rad * np.cos(ang)
        pts[:, 1] = c[aid, 1] + rad * np.sin(ang)
        pts[:, 2] = p0[aid, 2] + (p1[aid, 2] - p0[aid, 2]) * t
        last = k == nseg[aid]
        pts[last] = p1[aid[last]]
        rows = np.repeat(first_out[arcs], nseg) + k - 1
        out_xyz[rows] = pts
        return out_xyz, out_e, feed[src], line[src], zword[src], src


# ---- layers without comments -------------------------------------------------------------------

_FLAT_MM = 0.05      # a layer whose extrusions span less than this in Z is planar
_LAYER_EPS = 0.02    # Z steps below this are not a new layer
_DROP_MM = 0.5       # a run landing this far below a planar layer starts a non-planar layer
_PRIME_MOVES = 5     # a first "layer" with fewer extrusion moves is a prime line


def _infer_layers(z: np.ndarray, extrude: np.ndarray, moved_xy: np.ndarray,
                  e: np.ndarray) -> np.ndarray:
    """Layer per row for files without layer comments, from the Z pattern of the travels.

    A run is a stretch of extruding rows; its gap is the travel before it; a run lands where its
    first extrusion ends. The file's Z-hop is the most common Z-only climb that the next Z change
    undoes; every other Z-only climb is a "climb" (a layer change, or the non-planar fork moving
    up to the layer's top Z before a travel). Rules, in order:
    - a gap that climbs above everything in the current layer (extrusions and climbs) by more
      than _LAYER_EPS starts a layer;
    - while the current layer is planar (flat, and no climb above its extrusions), a run that
      lands higher starts a layer;
    - while it is planar, a run that lands more than _DROP_MM lower starts a non-planar layer
      (the fork's first non-planar layer begins low on the surface, its layer change hidden in
      a Z-hop); the first climb after that, up to about one layer step above the last layer,
      is taken as this layer's top.
    The gap before a run belongs to the run's layer. A first layer of fewer than _PRIME_MOVES
    extrusions (a prime line) becomes layer -1 with everything before it.
    """
    n = z.size
    run = runs_from_extrude(extrude)
    nruns = int(run.max()) + 1
    ext_rows = np.flatnonzero(extrude)
    first = ext_rows[np.concatenate(([True], run[ext_rows][1:] != run[ext_rows][:-1]))]
    last = ext_rows[np.concatenate((run[ext_rows][1:] != run[ext_rows][:-1], [True]))]
    zmin = np.minimum.reduceat(z[ext_rows], np.searchsorted(ext_rows, first))
    zmax = np.maximum.reduceat(z[ext_rows], np.searchsorted(ext_rows, first))
    landing = z[first]          # where the first extrusion of the run ends
    dz = np.diff(z, prepend=z[:1])
    zonly_up = ~extrude & ~moved_xy & (dz > _MOVE_EPS_MM) & (e == 0)
    # the file's Z-hop: the most common climb that the next Z change undoes (a layer change
    # climbs and stays), if it is common
    hop = np.nan
    zchange = np.flatnonzero(np.abs(dz) > _MOVE_EPS_MM)
    up_at = np.flatnonzero(zonly_up[zchange][:-1])
    returned = np.abs(dz[zchange[up_at + 1]] + dz[zchange[up_at]]) < 1e-3
    ups = np.round(dz[zchange[up_at[returned]]], 3)
    if ups.size:
        vals, cnt = np.unique(ups, return_counts=True)
        if cnt.max() >= max(3, 0.25 * ups.size):
            hop = vals[np.argmax(cnt)]
    climb_row = zonly_up & ~(np.abs(dz - hop) < 1e-3)
    climb_z = np.where(climb_row, z, -np.inf)
    gap_start = np.concatenate(([0], last[:-1] + 1))
    # max over each gap [gap_start, first): reduceat over interleaved bounds, even entries
    bounds = np.stack((gap_start, first), axis=1).ravel()
    climb = np.maximum.reduceat(climb_z, bounds)[0::2]
    climb = np.where(gap_start < first, climb, -np.inf)
    climb[0] = -np.inf          # the start code's lift ("G1 Z5") says nothing about layer 0

    layer_of_run = np.empty(nruns, np.int32)
    landing_l, climb_l = landing.tolist(), climb.tolist()
    zmin_l, zmax_l = zmin.tolist(), zmax.tolist()
    cur = -1
    lo = hi = top = 0.0           # extrusion Z range and highest climb of the current layer
    dropped = False               # the current layer began with a drop (non-planar)
    levels: list[float] = []      # top Z of each finished layer
    for r in range(nruns):
        s, c = landing_l[r], climb_l[r]
        start = cur < 0
        drop = False
        if not start:
            ref = max(hi, top)
            if dropped and top == -math.inf and len(levels) > 1:
                # no climb seen yet: let the first one (to this layer's top) through
                steps = np.diff(levels[-20:])
                steps = steps[steps > _LAYER_EPS]
                if steps.size:
                    ref = max(ref, levels[-1] + 1.5 * float(np.median(steps)))
            # planar so far: flat, and not below a climb to the layer's top (non-planar fork)
            flat = not dropped and hi - lo <= _FLAT_MM and top <= hi + _LAYER_EPS
            if c > ref + _LAYER_EPS or (flat and s > hi + _LAYER_EPS):
                start = True
            elif flat and s < lo - _DROP_MM:
                start = drop = True
        if start:
            if cur >= 0:
                levels.append(max(hi, top))
            cur += 1
            lo, hi, top, dropped = zmin_l[r], zmax_l[r], c, drop
        else:
            lo, hi, top = min(lo, zmin_l[r]), max(hi, zmax_l[r]), max(top, c)
        layer_of_run[r] = cur

    # the prime line: a tiny first layer
    if nruns and layer_of_run.max() > 0:
        in0 = extrude & (run >= 0) & (layer_of_run[np.maximum(run, 0)] == 0)
        if in0.sum() < _PRIME_MOVES:
            layer_of_run = layer_of_run - 1
    # rows: the gap before a run belongs to it; rows after the last run to the last layer
    nxt = np.searchsorted(last, np.arange(n))
    layer = layer_of_run[np.minimum(nxt, nruns - 1)]
    if layer_of_run[0] < 0:
        layer = np.where(np.arange(n) <= last[layer_of_run < 0].max(), -1, layer)
    return layer.astype(np.int32)


# ---- Z drops -----------------------------------------------------------------------------------

_DROP_LAYER_MM = 1.0   # "far below": more than this under the layer's median Z
_BED_MM = 0.15         # ... and at the bed: below this and below half the lowest layer's Z
_DROP_MAX_ROWS = 4     # ... and isolated: at most this many consecutive rows down there


def _z_drops(z: np.ndarray, layer: np.ndarray, extrude: np.ndarray):
    """Rows between the first and last extrusion that sit at the bed while their layer is up.

    A row is dropped when its Z is below min(_BED_MM, half the lowest layer's median Z), more
    than _DROP_LAYER_MM below its layer's median extrusion Z, and isolated (in a stretch of at
    most _DROP_MAX_ROWS such rows, the moves before and after it up in the layer). Returns
    (dropped rows, reference Z per row = median extrusion Z of the row's layer)."""
    zref = np.full(z.size, np.nan)
    sel = extrude & (layer >= 0)
    if not sel.any():
        return np.zeros(0, np.int64), zref
    lz, ll = z[sel], layer[sel]
    order = np.lexsort((lz, ll))
    lz, ll = lz[order], ll[order]
    starts = np.flatnonzero(np.concatenate(([True], ll[1:] != ll[:-1])))
    counts = np.diff(np.concatenate((starts, [ll.size])))
    med = lz[starts + (counts - 1) // 2]
    table = np.full(int(layer.max()) + 1, np.nan)
    table[ll[starts]] = med
    zref = np.where(layer >= 0, table[np.maximum(layer, 0)], np.nan)
    floor = min(_BED_MM, 0.5 * float(np.nanmin(med)))
    ext = np.flatnonzero(extrude)
    inside = (np.arange(z.size) >= ext[0]) & (np.arange(z.size) <= ext[-1])
    with np.errstate(invalid="ignore"):
        drop = inside & (layer >= 0) & (z < floor) & (zref - z > _DROP_LAYER_MM)
    rows = np.flatnonzero(drop)
    if rows.size:
        # the bug loses the Z of a loop's start point: a move or two, back up right after; a
        # longer stretch at the bed is printed there on purpose (a part that one layer spans)
        start = np.concatenate(([True], np.diff(rows) > 1))
        gid = np.cumsum(start) - 1
        first, last = rows[start], rows[np.concatenate((start[1:], [True]))]
        up = floor + _DROP_LAYER_MM       # the moves around a lost Z are up at the layer
        around = (z[np.maximum(first - 1, 0)] > up) & (z[np.minimum(last + 1, z.size - 1)] > up)
        rows = rows[((np.bincount(gid) <= _DROP_MAX_ROWS) & around)[gid]]
    return rows, zref


# ---- public API --------------------------------------------------------------------------------

def z_drops(tp: Toolpath) -> np.ndarray:
    """Rows of `tp` whose Z falls to the bed far below their layer (the fork's lost-Z bug, a
    3-axis one: none in files that carry tool directions)."""
    if tp.tool_dir is not None:
        return np.zeros(0, np.int64)
    return _z_drops(tp.xyz_mm[:, 2], tp.layer, tp.extrude)[0]


# the first bytes of files that users pass by mistake: (magic, what it is)
_NOT_GCODE = (
    (b"\x1f\x8b", "a gzip-compressed file: decompress it first (gunzip)"),
    (b"PK\x03\x04", "a ZIP archive (a 3MF project or zipped G-code?): export or unpack the "
                     "plain-text G-code"),
    (b"GCDE", "a binary G-code file (.bgcode): export plain-text G-code instead"),
)
_BOMS = ((b"\xff\xfe\x00\x00", "utf-32"), (b"\x00\x00\xfe\xff", "utf-32"),
         (b"\xff\xfe", "utf-16"), (b"\xfe\xff", "utf-16"))


def _sniff(head: bytes, total_bytes: int | None, source: str) -> str | None:
    """Codec of a file with a UTF-16/32 byte-order mark, None for plain bytes; an InputError for
    files that are something else than G-code (so the message says what they are)."""
    for bom, codec in _BOMS:
        if head.startswith(bom):
            return codec
    for magic, what in _NOT_GCODE:
        if head.startswith(magic):
            raise InputError(f"not a G-code file: {what}", source, None)
    # binary STL: 80-byte header (may start with "solid"), triangle count, 50 bytes a triangle
    if len(head) >= 84 and total_bytes is not None:
        count = int.from_bytes(head[80:84], "little")
        if total_bytes == 84 + 50 * count:
            raise InputError("not a G-code file: a binary STL mesh; slice it first", source, None)
    start = head[:4096].lstrip().lower()
    if start.startswith(b"solid") and b"facet normal" in start:
        raise InputError("not a G-code file: an ASCII STL mesh; slice it first", source, None)
    # UTF-16 without a byte-order mark: every other byte of ASCII text is NUL
    probe = np.frombuffer(head[:2048], np.uint8)
    half = probe.size // 2
    texty = _IS_TEXT_ASCII[probe]
    for zeros, chars in ((probe[1:2 * half:2], texty[0:2 * half:2]),
                         (probe[0:2 * half:2], texty[1:2 * half:2])):
        if half >= 8 and (zeros == 0).mean() > 0.9 and chars.mean() > 0.9:
            raise InputError("not a text G-code file: looks like UTF-16 without a byte-order "
                             "mark; save it as UTF-8 or ASCII", source, None)
    return None


def _blocks(chunks, source: str = "<string>", total_bytes: int | None = None):
    """Re-cut a byte stream into blocks of whole lines, each ending with b'\\n', with the bytes of
    the file consumed so far. A lone CR (classic Mac) or CRLF ends a line as LF does (as for the
    firmware); a UTF-8 byte-order mark is dropped, UTF-16/32 text with one is decoded."""
    pending: list[bytes] = []   # pieces of a line not ended yet (joined once: linear in its length)
    done = lines = 0
    decoder = None
    first = True
    cr_end = False              # the previous chunk ended with CR: a LF starting this one is its pair
    for raw in chunks:
        done += len(raw)
        chunk = raw
        if first:
            first = False
            codec = _sniff(raw, total_bytes, source)
            if codec is not None:
                decoder = codecs.getincrementaldecoder(codec)(errors="replace")
            elif chunk.startswith(b"\xef\xbb\xbf"):
                chunk = chunk[3:]
        if decoder is not None:
            chunk = decoder.decode(chunk).encode("utf-8")
        if cr_end and chunk.startswith(b"\n"):
            chunk = chunk[1:]
        if chunk:
            cr_end = chunk.endswith(b"\r")
        if b"\r" in chunk:
            chunk = chunk.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        cut = chunk.rfind(b"\n") + 1
        if not cut:
            # no line end yet: binary data must not be gathered whole before it is refused
            if b"\0" in chunk:
                raise InputError("not a text G-code file (binary data, e.g. NUL bytes)", source,
                                 lines + 1)
            pending.append(chunk)
            continue
        pending.append(chunk[:cut])
        block = b"".join(pending)
        lines += block.count(b"\n")
        yield block, done
        pending = [chunk[cut:]] if cut < len(chunk) else []
    if decoder is not None:
        pending.append(decoder.decode(b"", final=True).encode("utf-8"))
    tail = b"".join(pending)
    if tail:
        yield tail + b"\n", done


def _parse_stream(chunks, source: str, progress: Progress, total_bytes: int | None,
                  fix_z_drops: bool, machine: Machine | None = None) -> Toolpath:
    reader = _Reader(source, machine)
    for block, done in _blocks(chunks, source, total_bytes):
        reader.feed(block)
        if progress is not None:
            est = reader.lines * total_bytes / max(done, 1) if total_bytes else reader.lines
            progress(reader.lines, int(max(est, reader.lines)))
    if reader.blank:
        raise InputError("empty file", source, None)
    tp = reader.finish(fix_z_drops=fix_z_drops)
    if progress is not None:
        progress(reader.lines, reader.lines)
    return tp


def read_gcode(path: str | os.PathLike, *, progress: Progress = None,
               fix_z_drops: bool = False, machine: Machine | None = None) -> Toolpath:
    """Read a slicer G-code file into a Toolpath (streamed in blocks of whole lines); a 5-axis
    file's rotary words need the `machine` that turns them into the part frame."""
    p = Path(path)
    src = str(path)
    if not p.exists():
        raise InputError("no such file", src, None)
    if p.is_dir():
        raise InputError("is a directory, not a G-code file", src, None)
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            return _parse_stream(iter(lambda: fh.read(BLOCK_BYTES), b""), src, progress, size,
                                 fix_z_drops, machine)
    except PermissionError as exc:
        raise InputError(f"cannot read: {exc.strerror}", src, None) from None


def parse_gcode_text(text: str | bytes, source: str = "<string>", *, progress: Progress = None,
                     fix_z_drops: bool = False, machine: Machine | None = None) -> Toolpath:
    """Parse G-code held in memory (tests, notebooks); same rules as read_gcode."""
    data = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    chunks = (data[i:i + BLOCK_BYTES] for i in range(0, len(data), BLOCK_BYTES))
    return _parse_stream(chunks, source, progress, len(data), fix_z_drops, machine)
