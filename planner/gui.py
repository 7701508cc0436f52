"""`nps gui`: a window over the whole job (the seed's G-code -> CSV converter, grown up).

Two halves, so that the logic is testable without a display:

- the model (`Form`, `GuiModel`, `build_job`, `summarize`): what the user typed -> a validated
  `PlanOptions`, a worker thread that plans and writes the outputs, progress and the summary.
  It never imports tkinter.
- the view (`App`, `main`): the Tk window. Tk is not thread-safe, so the worker only puts events
  on a queue; the window drains it with `after` and is the only one touching widgets.
"""
from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import traceback
import webbrowser
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

from .errors import InputError
from .orient import METHODS, OrientOptions
from .pipeline import EXTRUDERS, PlanOptions, PlanResult

CELL_DEFAULT = "(from the cell)"     # robot / tool choice: keep what the cell file says
PLACES = ("center", "gcode")         # the placement box also takes X,Y in mm
EXAMPLE_NAME = "dome_square.gcode"

# Stages in the order the job runs them, with rough shares of the time (for one overall bar).
STAGES = ("read", "normals", "orient", "timing", "write")
_STAGE_WEIGHT = {"read": 1.0, "normals": 2.0, "orient": 3.0, "timing": 3.0, "write": 1.0}
STAGE_TITLES = {"read": "reading the G-code", "normals": "estimating normals",
                "orient": "orienting the tool", "timing": "timing the path",
                "write": "writing the files"}


# ---- the form ----------------------------------------------------------------------------------

def _g(v: float) -> str:
    return f"{v:g}"


_DEFAULT_ORIENT = OrientOptions()


@dataclass
class Form:
    """The window's fields as the user typed them (strings, as Tk entries hold them)."""
    gcode: str = ""
    outdir: str = ""                  # empty: PART_nps/ beside the G-code
    cell: str = ""                    # empty: the default cell
    robot: str = CELL_DEFAULT
    tool: str = CELL_DEFAULT
    max_tilt_deg: str = _g(_DEFAULT_ORIENT.max_tilt_deg)
    joint_margin_deg: str = _g(_DEFAULT_ORIENT.joint_margin_deg)
    wrist_margin_deg: str = _g(_DEFAULT_ORIENT.wrist_margin_deg)
    smooth_mm: str = _g(_DEFAULT_ORIENT.smooth_mm)
    curve_mm: str = _g(_DEFAULT_ORIENT.curve_mm)
    method: str = _DEFAULT_ORIENT.method
    place: str = _DEFAULT_ORIENT.place
    speed_mm_s: str = ""              # empty: the G-code's F
    acc_scale: str = _g(PlanOptions().acc_scale)
    extruder: str = PlanOptions().extruder


FORM_FIELDS = tuple(f.name for f in fields(Form))


@dataclass(frozen=True)
class Job:
    gcode: Path
    outdir: Path
    options: PlanOptions


def default_outdir(gcode: str | Path) -> Path:
    """PART_nps/ beside PART.gcode (as `nps plan`)."""
    g = Path(gcode)
    return g.with_name(g.stem + "_nps")


def outdir_for_new_gcode(old_gcode: str, new_gcode: str, outdir: str) -> str:
    """The output folder to show after the G-code changed: follow the new file unless the user
    typed a folder of their own."""
    if not outdir.strip() or (old_gcode.strip() and Path(outdir) == default_outdir(old_gcode)):
        return str(default_outdir(new_gcode)) if new_gcode.strip() else ""
    return outdir


def _number(text: str, label: str, unit: str, *, empty_ok: bool = False) -> float | None:
    s = text.strip()
    if not s:
        if empty_ok:
            return None
        raise InputError(f"{label}: enter a number ({unit})")
    try:
        v = float(s)
    except ValueError:
        raise InputError(f"{label}: '{s}' is not a number ({unit})") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise InputError(f"{label}: '{s}' is not a finite number")
    return v


def _choice(text: str, allowed: tuple[str, ...], label: str) -> str:
    s = text.strip()
    if s not in allowed:
        raise InputError(f"{label}: '{s}' is not one of {', '.join(allowed)}")
    return s


def _place(text: str) -> str:
    s = text.strip().replace(" ", "")
    if s in PLACES:
        return s
    parts = s.split(",")
    try:
        ok = len(parts) == 2 and all(abs(float(p)) < float("inf") for p in parts)
    except ValueError:
        ok = False
    if not ok:
        raise InputError(f"Placement: '{text.strip()}' is not center, gcode or X,Y in mm")
    return s


def build_job(form: Form) -> Job:
    """The form -> a validated job; InputError with a one-line message naming the field."""
    if not form.gcode.strip():
        raise InputError("choose a G-code file first")
    gcode = Path(form.gcode.strip()).expanduser()
    if not gcode.is_file():
        raise InputError("no such G-code file" if not gcode.exists() else "not a file",
                         str(gcode))
    outdir = Path(form.outdir.strip()).expanduser() if form.outdir.strip() \
        else default_outdir(gcode)
    if outdir.exists() and not outdir.is_dir():
        raise InputError("the output folder is a file", str(outdir))

    tilt = _number(form.max_tilt_deg, "Max tilt", "deg")
    if not 0.0 < tilt < 90.0:
        raise InputError(f"Max tilt must be more than 0 and less than 90 deg, not {tilt:g}")
    margins = {}
    for key, label, unit in (("joint_margin_deg", "Joint margin", "deg"),
                             ("wrist_margin_deg", "Wrist margin", "deg"),
                             ("smooth_mm", "Smoothing", "mm"),
                             ("curve_mm", "Turn smoothing", "mm")):
        v = _number(getattr(form, key), label, unit)
        if v < 0:
            raise InputError(f"{label} must not be negative, not {v:g}")
        margins[key] = v
    speed = _number(form.speed_mm_s, "Speed override", "mm/s", empty_ok=True)
    if speed is not None and not speed > 0:
        raise InputError(f"Speed override must be positive, not {speed:g} (leave it empty "
                         "for the G-code's feeds)")

    acc_scale = _number(form.acc_scale, "Joint acceleration scale", "x")
    if not acc_scale > 0:
        raise InputError(f"Joint acceleration scale must be positive, not {acc_scale:g}")

    def cell_pick(text: str) -> str | None:
        s = text.strip()
        return None if not s or s == CELL_DEFAULT else s

    orient = OrientOptions(max_tilt_deg=tilt, joint_margin_deg=margins["joint_margin_deg"],
                           wrist_margin_deg=margins["wrist_margin_deg"],
                           smooth_mm=margins["smooth_mm"], curve_mm=margins["curve_mm"],
                           method=_choice(form.method, METHODS, "Orientation method"),
                           place=_place(form.place))
    opts = PlanOptions(orient=orient, cell=cell_pick(form.cell), robot=cell_pick(form.robot),
                       tool=cell_pick(form.tool), speed_mm_s=speed, acc_scale=acc_scale,
                       extruder=_choice(form.extruder, EXTRUDERS, "Extruder mode"))
    opts.validate()
    # a wrong cell / robot / tool name shows now, not after the worker started
    from .cell import load_cell
    load_cell(opts.cell, robot=opts.robot, tool=opts.tool)
    return Job(gcode=gcode, outdir=outdir, options=opts)


# ---- the summary -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Summary:
    feasible: bool
    headline: str                 # "Feasible: ..." or "Infeasible: ..."
    lines: tuple[str, ...]        # the details, one fact a line
    report_html: Path | None
    outdir: Path

    @property
    def text(self) -> str:
        return "\n".join((self.headline,) + self.lines)


def summarize(res: PlanResult, paths: list[Path], outdir: Path, max_listed: int = 10) -> Summary:
    """What a user checks after a run, in words: feasibility (and where not), tilt, margins,
    cycle time, speed accuracy, the files."""
    o = res.orient
    cell = res.cell
    opts = res.options.orient
    where = f"{res.gcode.name} on {cell.robot.name} ({cell.name}, tool {cell.tool.name})"
    if res.feasible:
        headline = f"Feasible: {where}"
    else:
        headline = (f"Infeasible: {o.unreachable_count:,} of {o.points:,} points cannot be "
                    f"reached; no RAPID written ({where})")
    lines: list[str] = []
    if not res.feasible:
        for u in o.unreachable[:max_listed]:
            xyz = ", ".join(f"{v:.1f}" for v in u["xyz_mm"])
            lines.append(f"  unreachable: point {u['index']} layer {u['layer']} at ({xyz}) mm: "
                         f"{u['reason']}")
        if o.unreachable_count > max_listed:
            lines.append(f"  ... and {o.unreachable_count - max_listed:,} more (see the report)")
    lines.append(f"{o.points:,} points, {res.toolpath.n_layers} layers, {res.toolpath.n_runs:,} "
                 f"runs; part offset ({', '.join(f'{round(v, 1) + 0.0:.1f}' for v in o.offset_mm)}) mm")
    lines.append(f"tilt max {o.tilt_max_deg:.2f} deg (limit {opts.max_tilt_deg:g}), "
                 f"p95 {o.tilt_p95_deg:.2f} deg")
    if len(o.joint_margin_min_deg):
        j = min(range(len(o.joint_margin_min_deg)), key=lambda i: o.joint_margin_min_deg[i])
        lines.append(f"min joint margin {o.joint_margin_min_deg[j]:.1f} deg (J{j + 1}; "
                     f"required {opts.joint_margin_deg:g}), min |J5| {o.q5_min_abs_deg:.1f} deg "
                     f"(required {opts.wrist_margin_deg:g})")
    tr = res.timing
    if tr is not None:
        lines.append(f"cycle time {tr.cycle_s:.1f} s (extrusion {tr.extrusion_s:.1f} s, "
                     f"travel {tr.travel_s:.1f} s)")
        lines.append(f"speed within 2 % of the feed on {100 * tr.within_tol_fraction:.1f} % of "
                     f"the extrusion path, {len(tr.dips):,} speed dips")
    else:
        lines.append("no timing: the path is not reachable")
    for w in res.warnings[:5]:
        lines.append(f"warning: {w}")
    lines.append(f"wrote {len(paths)} files to {outdir}:")
    lines.extend(f"  {p.name}" for p in paths)
    html = next((p for p in paths if p.name.endswith("_report.html")), None)
    return Summary(feasible=res.feasible, headline=headline, lines=tuple(lines),
                   report_html=html, outdir=outdir)


# ---- running a job -----------------------------------------------------------------------------

def run_job(job: Job, progress_for: Callable[[str], Callable[[int, int], None]] | None = None
            ) -> Summary:
    """Plan and write the outputs (an infeasible plan still writes its report)."""
    from .pipeline import plan_gcode, write_outputs
    bar = progress_for or (lambda stage: None)
    res = plan_gcode(job.gcode, job.options, bar)
    done = bar("write")
    if done:
        done(0, 1)
    paths = write_outputs(res, job.outdir)
    if done:
        done(1, 1)
    return summarize(res, paths, job.outdir)


def overall_fraction(stage: str, done: int, total: int) -> float:
    """One bar for the whole job: the finished stages' shares plus this stage's part."""
    if stage not in _STAGE_WEIGHT:
        return 0.0
    i = STAGES.index(stage)
    before = sum(_STAGE_WEIGHT[s] for s in STAGES[:i])
    part = min(max(done / total, 0.0), 1.0) if total > 0 else 1.0
    return (before + _STAGE_WEIGHT[stage] * part) / sum(_STAGE_WEIGHT.values())


def example_gcode() -> Path:
    """The bundled example: examples/dome_square.gcode beside the package (source checkouts and
    editable installs); elsewhere the same file regenerated once into the temp folder."""
    here = Path(__file__).resolve().parents[1] / "examples" / EXAMPLE_NAME
    if here.is_file():
        return here
    target = Path(tempfile.gettempdir()) / "nps-example" / EXAMPLE_NAME
    if not target.is_file():
        from .synth import write_example
        target.parent.mkdir(parents=True, exist_ok=True)
        write_example(target, surface="sphere", outline="square", size_mm=30.0)
    return target


def open_folder(path: str | Path) -> None:
    """Show a folder in the desktop's file manager."""
    path = str(path)
    if sys.platform == "darwin":
        cmd = ["open", path]
    elif os.name == "nt":  # pragma: no cover
        os.startfile(path)  # type: ignore[attr-defined]
        return
    else:
        exe = shutil.which("xdg-open")
        if exe is None:
            raise InputError(f"no file manager found (xdg-open is not installed); the folder is "
                             f"{path}")
        cmd = [exe, path]
    subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)


def open_url(url: str) -> None:
    if not webbrowser.open(url):
        raise InputError(f"no web browser found; open {url} yourself")


@dataclass
class GuiModel:
    """The window's logic, without Tk: validate, run in a worker thread, follow its progress.

    The worker only puts events on `events`; `poll()` (called by the window's timer, or a test)
    applies them, so the state below is only ever changed on the caller's thread.
    """
    open_url: Callable[[str], object] = open_url
    open_folder: Callable[[Path], object] = open_folder
    running: bool = False
    fraction: float = 0.0             # 0..1 over the whole job
    stage: str = ""                   # stage now running
    message: str = ""                 # one-line status or error for the status bar
    error: bool = False               # message is an error
    summary: Summary | None = None
    events: queue.Queue = field(default_factory=queue.Queue, repr=False)
    _thread: threading.Thread | None = field(default=None, init=False, repr=False)

    def start(self, form: Form) -> Job:
        """Validate and start planning; InputError (not started) when the form is wrong."""
        if self.running:
            raise InputError("a plan is already running")
        try:
            job = build_job(form)
        except InputError as e:
            self._fail(str(e))
            raise
        self.running, self.fraction, self.stage = True, 0.0, ""
        self.summary, self.error = None, False
        self.message = f"planning {job.gcode.name} ..."
        self._thread = threading.Thread(target=self._work, args=(job,), name="nps-plan",
                                        daemon=True)
        self._thread.start()
        return job

    def _work(self, job: Job) -> None:
        put = self.events.put

        def progress_for(stage: str):
            return lambda done, total: put(("progress", stage, int(done), int(total)))

        try:
            put(("done", run_job(job, progress_for)))
        except InputError as e:
            put(("error", str(e)))
        except MemoryError:
            put(("error", "out of memory while planning"))
        except Exception as e:  # the window shows one line; the traceback goes to stderr
            traceback.print_exc()
            put(("error", f"unexpected error: {type(e).__name__}: {e}"))

    def poll(self) -> bool:
        """Apply the worker's events; True when the state changed."""
        changed = False
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return changed
            changed = True
            if ev[0] == "progress":
                _, stage, done, total = ev
                self.stage = stage
                self.fraction = max(self.fraction, overall_fraction(stage, done, total))
                self.message = f"{STAGE_TITLES.get(stage, stage)}: {done:,} / {total:,}"
            elif ev[0] == "done":
                self.running, self.summary, self.fraction = False, ev[1], 1.0
                self.error = False
                self.message = ev[1].headline
            elif ev[0] == "error":
                self.running = False
                self._fail(ev[1])

    def wait(self, timeout: float) -> bool:
        """Block until the worker ends (tests, scripts); True when it did."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                return False
        self.poll()
        return not self.running

    def _fail(self, msg: str) -> None:
        self.message, self.error = msg, True

    def open_report(self) -> None:
        if self.summary is None or self.summary.report_html is None:
            self._fail("no report yet: run a plan first")
            return
        try:
            self.open_url(self.summary.report_html.resolve().as_uri())
        except InputError as e:
            self._fail(str(e))

    def open_output_folder(self) -> None:
        if self.summary is None:
            self._fail("no output yet: run a plan first")
            return
        try:
            self.open_folder(self.summary.outdir)
        except InputError as e:
            self._fail(str(e))


# ---- the window --------------------------------------------------------------------------------

_POLL_MS = 50
_TITLE = "nps: non-planar print planner"


class App:
    """The Tk view: the form, Run, a progress bar, the summary and the open buttons."""

    def __init__(self, root, model: GuiModel | None = None, gcode: str | Path | None = None):
        import tkinter as tk
        from tkinter import ttk
        from .cell import DEFAULT_CELL, list_cells, list_robots, list_tools

        self.tk, self.ttk = tk, ttk
        self.root = root
        self.model = model or GuiModel()
        root.title(_TITLE)
        root.minsize(760, 640)
        form = Form(cell=DEFAULT_CELL)
        self.vars = {k: tk.StringVar(root, value=getattr(form, k)) for k in FORM_FIELDS}
        self._last_gcode = ""

        self._menu()
        main = ttk.Frame(root, padding=10)
        main.grid(sticky="nsew")
        root.columnconfigure(0, weight=1)
        root.rowconfigure(0, weight=1)
        main.columnconfigure(1, weight=1)

        ttk.Label(main, text="G-code").grid(row=0, column=0, sticky="w")
        self.gcode_entry = ttk.Entry(main, textvariable=self.vars["gcode"])
        self.gcode_entry.grid(row=0, column=1, sticky="ew", padx=4)
        self.gcode_entry.bind("<FocusOut>", lambda e: self._gcode_changed())
        self.gcode_entry.bind("<Return>", lambda e: self._gcode_changed())
        ttk.Button(main, text="Browse...", command=self.browse_gcode).grid(row=0, column=2)
        self.example_button = ttk.Button(main, text="Open example", command=self.open_example)
        self.example_button.grid(row=0, column=3, padx=(4, 0))
        ttk.Label(main, text="Output folder").grid(row=1, column=0, sticky="w", pady=(4, 0))
        ttk.Entry(main, textvariable=self.vars["outdir"]).grid(row=1, column=1, sticky="ew",
                                                               padx=4, pady=(4, 0))
        ttk.Button(main, text="Browse...", command=self.browse_outdir).grid(row=1, column=2,
                                                                           pady=(4, 0))

        opts = ttk.Frame(main)
        opts.grid(row=2, column=0, columnspan=4, sticky="ew", pady=8)
        for c in range(3):
            opts.columnconfigure(c, weight=1)
        cell = ttk.LabelFrame(opts, text="Cell", padding=6)
        cell.grid(row=0, column=0, sticky="nsew", padx=(0, 4))
        self._combo(cell, 0, "Cell", "cell", list_cells(), readonly=False)
        self._combo(cell, 1, "Robot", "robot", [CELL_DEFAULT] + list_robots())
        self._combo(cell, 2, "Tool", "tool", [CELL_DEFAULT] + list_tools(), readonly=False)
        ori = ttk.LabelFrame(opts, text="Orientation", padding=6)
        ori.grid(row=0, column=1, sticky="nsew", padx=4)
        self._entry(ori, 0, "Max tilt (deg)", "max_tilt_deg")
        self._entry(ori, 1, "Joint margin (deg)", "joint_margin_deg")
        self._entry(ori, 2, "Wrist margin |J5| (deg)", "wrist_margin_deg")
        self._entry(ori, 3, "Smoothing (mm)", "smooth_mm")
        self._entry(ori, 4, "Turn smoothing (mm)", "curve_mm")
        self._combo(ori, 5, "Method", "method", list(METHODS))
        self._combo(ori, 6, "Placement", "place", list(PLACES), readonly=False)
        tim = ttk.LabelFrame(opts, text="Timing and output", padding=6)
        tim.grid(row=0, column=2, sticky="nsew", padx=(4, 0))
        self._entry(tim, 0, "Speed override (mm/s)", "speed_mm_s")
        ttk.Label(tim, text="empty: the G-code's feeds", foreground="#666").grid(
            row=1, column=0, columnspan=2, sticky="w")
        self._combo(tim, 2, "Extruder", "extruder", list(EXTRUDERS))
        self._entry(tim, 3, "Joint acceleration scale", "acc_scale")

        run = ttk.Frame(main)
        run.grid(row=3, column=0, columnspan=4, sticky="ew")
        run.columnconfigure(1, weight=1)
        self.run_button = ttk.Button(run, text="Run", command=self.run)
        self.run_button.grid(row=0, column=0, padx=(0, 8))
        self.progress = ttk.Progressbar(run, mode="determinate", maximum=1000)
        self.progress.grid(row=0, column=1, sticky="ew")
        self.status = ttk.Label(main, text="choose a G-code file, or Open example", anchor="w")
        self.status.grid(row=4, column=0, columnspan=4, sticky="ew", pady=(4, 4))

        box = ttk.Frame(main)
        box.grid(row=5, column=0, columnspan=4, sticky="nsew")
        main.rowconfigure(5, weight=1)
        box.columnconfigure(0, weight=1)
        box.rowconfigure(0, weight=1)
        self.summary = tk.Text(box, height=16, wrap="word", relief="sunken", borderwidth=1,
                               font=("TkFixedFont",))
        self.summary.grid(row=0, column=0, sticky="nsew")
        bar = ttk.Scrollbar(box, orient="vertical", command=self.summary.yview)
        bar.grid(row=0, column=1, sticky="ns")
        self.summary.configure(yscrollcommand=bar.set, state="disabled")
        self.summary.tag_configure("ok", foreground="#17702a", font=("TkFixedFont", 11, "bold"))
        self.summary.tag_configure("bad", foreground="#b00020", font=("TkFixedFont", 11, "bold"))

        after = ttk.Frame(main)
        after.grid(row=6, column=0, columnspan=4, sticky="ew", pady=(6, 0))
        self.report_button = ttk.Button(after, text="Open report", command=self.open_report,
                                        state="disabled")
        self.report_button.grid(row=0, column=0)
        self.folder_button = ttk.Button(after, text="Open output folder",
                                        command=self.open_folder, state="disabled")
        self.folder_button.grid(row=0, column=1, padx=6)

        root.bind("<Control-o>", lambda e: self.browse_gcode())
        root.bind("<Control-r>", lambda e: self.run())
        root.bind("<Control-q>", lambda e: self.root.destroy())
        if gcode:
            self.set_gcode(str(gcode))

    # -- building blocks

    def _entry(self, parent, row: int, label: str, key: str) -> None:
        self.ttk.Label(parent, text=label).grid(row=row, column=0, sticky="w", pady=1)
        self.ttk.Entry(parent, textvariable=self.vars[key], width=10).grid(
            row=row, column=1, sticky="ew", padx=(6, 0), pady=1)
        parent.columnconfigure(1, weight=1)

    def _combo(self, parent, row: int, label: str, key: str, values, readonly: bool = True):
        self.ttk.Label(parent, text=label).grid(row=row, column=0, sticky="w", pady=1)
        cb = self.ttk.Combobox(parent, textvariable=self.vars[key], values=list(values),
                               state="readonly" if readonly else "normal", width=16)
        cb.grid(row=row, column=1, sticky="ew", padx=(6, 0), pady=1)
        parent.columnconfigure(1, weight=1)
        return cb

    def _menu(self) -> None:
        tk = self.tk
        bar = tk.Menu(self.root)
        f = tk.Menu(bar, tearoff=False)
        f.add_command(label="Open G-code...", accelerator="Ctrl+O", command=self.browse_gcode)
        f.add_command(label="Open example", command=self.open_example)
        f.add_separator()
        f.add_command(label="Run", accelerator="Ctrl+R", command=self.run)
        f.add_separator()
        f.add_command(label="Quit", accelerator="Ctrl+Q", command=self.root.destroy)
        bar.add_cascade(label="File", menu=f)
        self.root.configure(menu=bar)

    # -- actions

    def form(self) -> Form:
        return Form(**{k: v.get() for k, v in self.vars.items()})

    def set_gcode(self, path: str) -> None:
        self.vars["gcode"].set(path)
        self._gcode_changed()

    def _gcode_changed(self) -> None:
        new = self.vars["gcode"].get()
        if new != self._last_gcode:
            self.vars["outdir"].set(outdir_for_new_gcode(self._last_gcode, new,
                                                         self.vars["outdir"].get()))
            self._last_gcode = new
            self.root.title(f"nps: {Path(new).name}" if new.strip() else _TITLE)

    def browse_gcode(self) -> None:
        from tkinter import filedialog
        start = self.vars["gcode"].get()
        path = filedialog.askopenfilename(
            parent=self.root, title="Open G-code",
            initialdir=str(Path(start).parent) if start else None,
            filetypes=[("G-code", "*.gcode *.gco *.g *.nc"), ("All files", "*")])
        if path:
            self.set_gcode(path)

    def browse_outdir(self) -> None:
        from tkinter import filedialog
        path = filedialog.askdirectory(parent=self.root, title="Output folder",
                                       initialdir=self.vars["outdir"].get() or None)
        if path:
            self.vars["outdir"].set(path)

    def open_example(self) -> None:
        try:
            self.set_gcode(str(example_gcode()))
        except (OSError, InputError) as e:
            self.model._fail(f"cannot write the example: {e}")
        self._show()

    def run(self) -> None:
        self._gcode_changed()
        if self.model.running:
            return
        try:
            self.model.start(self.form())
        except InputError:
            self._show()
            return
        self._set_summary(None)
        self.run_button.configure(state="disabled")
        self._show()
        self.root.after(_POLL_MS, self._poll)

    def _poll(self) -> None:
        if self.model.poll():
            self._show()
        if self.model.running:
            self.root.after(_POLL_MS, self._poll)
        else:
            self.run_button.configure(state="normal")
            self._set_summary(self.model.summary)
            self._show()

    def open_report(self) -> None:
        self.model.open_report()
        self._show()

    def open_folder(self) -> None:
        self.model.open_output_folder()
        self._show()

    # -- showing the state

    def _show(self) -> None:
        m = self.model
        self.progress.configure(value=round(1000 * m.fraction))
        self.status.configure(text=m.message, foreground="#b00020" if m.error else "")
        have = "normal" if m.summary is not None and not m.running else "disabled"
        self.report_button.configure(state=have)
        self.folder_button.configure(state=have)

    def _set_summary(self, s: Summary | None) -> None:
        self.summary.configure(state="normal")
        self.summary.delete("1.0", "end")
        if s is not None:
            self.summary.insert("end", s.headline + "\n", "ok" if s.feasible else "bad")
            self.summary.insert("end", "\n".join(s.lines) + "\n")
        self.summary.configure(state="disabled")

    def summary_text(self) -> str:
        return self.summary.get("1.0", "end").rstrip("\n")

    def status_text(self) -> str:
        return str(self.status.cget("text"))


def main(gcode: str | Path | None = None, example: bool = False, screen: str | None = None) -> int:
    """Open the window (blocks until it is closed). InputError when no window can be opened."""
    try:
        import tkinter as tk
    except ImportError as e:
        raise InputError(f"cannot open a window: tkinter is not available ({e})") from None
    try:
        root = tk.Tk(screenName=screen, className="nps")
    except tk.TclError as e:
        raise InputError(f"cannot open a window: {e}") from None
    app = App(root, GuiModel(), gcode)
    if example and not gcode:
        app.open_example()
    root.mainloop()
    return 0
