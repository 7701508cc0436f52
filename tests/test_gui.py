"""`nps gui`: the model without a display, then the real Tk window under Xvfb.

The window tests start their own Xvfb; they skip when it is not installed, unless NPS_REQUIRE_XVFB
is set (CI runs .ci/install-xvfb first), in which case they fail. Set NPS_SCREENSHOT_DIR to keep
the window's screenshot.
"""
from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest

from planner import cli
from planner.errors import InputError
from planner.gui import (CELL_DEFAULT, STAGES, Form, GuiModel, build_job, default_outdir,
                         example_gcode, open_folder, outdir_for_new_gcode, overall_fraction)
from planner.orient import OrientOptions
from planner.pipeline import PlanOptions

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "dome_square.gcode"
PLAN_TIMEOUT_S = 600.0       # generous: a loaded 2-core machine; the example plans in ~2 s


def example_form(outdir: Path, **kw) -> Form:
    return replace(Form(gcode=str(EXAMPLE), outdir=str(outdir)), **kw)


def run_model(form: Form, **kw) -> GuiModel:
    """Plan through the model's worker thread, recording every progress fraction seen."""
    m = GuiModel(**kw)
    m.start(form)
    seen = []
    deadline = time.monotonic() + PLAN_TIMEOUT_S
    while m.running and time.monotonic() < deadline:
        m._thread.join(0.02)
        m.poll()
        seen.append(m.fraction)
    assert not m.running, "the plan did not finish in time"
    m.seen_fractions = seen
    return m


# ---- the form -> PlanOptions -------------------------------------------------------------------

def test_default_form_is_the_cli_default(tmp_path):
    """A window left at its defaults plans exactly what `nps plan PART.gcode` plans."""
    job = build_job(Form(gcode=str(EXAMPLE)))
    assert job.options == PlanOptions()
    assert job.gcode == EXAMPLE
    assert job.outdir == EXAMPLE.with_name("dome_square_nps")
    args = cli.build_parser().parse_args(["plan", str(EXAMPLE)])
    assert float(Form().max_tilt_deg) == args.max_tilt
    assert float(Form().joint_margin_deg) == args.joint_margin
    assert float(Form().wrist_margin_deg) == args.wrist_margin
    assert float(Form().smooth_mm) == args.smooth
    assert float(Form().curve_mm) == args.smooth_turn
    assert float(Form().acc_scale) == args.acc_scale
    assert (Form().method, Form().place, Form().extruder) == (args.orient, args.place,
                                                               args.extruder)


def test_form_values_map_to_plan_options(tmp_path):
    form = example_form(tmp_path / "out", cell="irb4600_straight", robot="irb6700_200_260",
                        tool="nozzle_straight", max_tilt_deg=" 30 ", joint_margin_deg="3",
                        wrist_margin_deg="12.5", smooth_mm="0", curve_mm="3", method="clip",
                        place="10, -5", speed_mm_s="25", extruder="do", acc_scale="2")
    job = build_job(form)
    o = job.options
    assert o.orient == OrientOptions(max_tilt_deg=30.0, joint_margin_deg=3.0,
                                     wrist_margin_deg=12.5, smooth_mm=0.0, curve_mm=3.0,
                                     method="clip", place="10,-5")
    assert (o.cell, o.robot, o.tool) == ("irb4600_straight", "irb6700_200_260", "nozzle_straight")
    assert o.speed_mm_s == 25.0 and o.extruder == "do" and o.acc_scale == 2.0
    assert job.outdir == tmp_path / "out"
    # "(from the cell)" and empty mean: what the cell file says
    o2 = build_job(example_form(tmp_path, robot=CELL_DEFAULT, tool="", cell="")).options
    assert (o2.cell, o2.robot, o2.tool) == (None, None, None)


@pytest.mark.parametrize("changes, expected", [
    (dict(gcode=""), "choose a G-code file"),
    (dict(gcode="/nonexistent/part.gcode"), "/nonexistent/part.gcode: no such G-code file"),
    (dict(max_tilt_deg="abc"), "Max tilt: 'abc' is not a number (deg)"),
    (dict(max_tilt_deg=""), "Max tilt: enter a number (deg)"),
    (dict(max_tilt_deg="95"), "Max tilt must be more than 0 and less than 90 deg, not 95"),
    (dict(max_tilt_deg="nan"), "Max tilt: 'nan' is not a finite number"),
    (dict(joint_margin_deg="-1"), "Joint margin must not be negative, not -1"),
    (dict(wrist_margin_deg="x"), "Wrist margin: 'x' is not a number (deg)"),
    (dict(smooth_mm="-0.5"), "Smoothing must not be negative, not -0.5"),
    (dict(curve_mm="-1"), "Turn smoothing must not be negative, not -1"),
    (dict(acc_scale="0"), "Joint acceleration scale must be positive, not 0"),
    (dict(speed_mm_s="0"), "Speed override must be positive, not 0"),
    (dict(place="left"), "Placement: 'left' is not center, gcode or X,Y in mm"),
    (dict(place="1,2,3"), "Placement: '1,2,3' is not center, gcode or X,Y in mm"),
    (dict(method="best"), "Orientation method: 'best' is not one of optimize, clip, seed"),
    (dict(extruder="pwm"), "Extruder mode: 'pwm' is not one of ao, triggspeed, do, none"),
    (dict(robot="irb9999"), "irb9999"),
    (dict(cell="no_such_cell"), "no_such_cell"),
])
def test_bad_form_gives_one_line_message(tmp_path, changes, expected):
    form = example_form(tmp_path / "out", **changes)
    with pytest.raises(InputError) as e:
        build_job(form)
    assert expected in str(e.value)
    # the model shows it as the status message and starts nothing
    m = GuiModel()
    with pytest.raises(InputError):
        m.start(form)
    assert m.error and expected in m.message and "\n" not in m.message
    assert not m.running and m._thread is None and m.summary is None


def test_output_folder_that_is_a_file(tmp_path):
    f = tmp_path / "taken"
    f.write_text("x")
    with pytest.raises(InputError, match="the output folder is a file"):
        build_job(example_form(f))


def test_output_folder_follows_the_gcode_unless_typed():
    assert default_outdir("/a/part.gcode") == Path("/a/part_nps")
    assert outdir_for_new_gcode("", "/a/part.gcode", "") == "/a/part_nps"
    # still the old file's default: follow the new file
    assert outdir_for_new_gcode("/a/part.gcode", "/b/cup.gcode", "/a/part_nps") == "/b/cup_nps"
    # typed by the user: kept
    assert outdir_for_new_gcode("/a/part.gcode", "/b/cup.gcode", "/x/mine") == "/x/mine"


def test_overall_progress_is_monotone_over_the_stages():
    vals = [overall_fraction(s, d, 10) for s in STAGES for d in range(11)]
    assert vals[0] == 0.0 and vals[-1] == pytest.approx(1.0)
    assert all(b >= a for a, b in zip(vals, vals[1:]))
    assert overall_fraction("read", 5, 0) > 0.0   # total 0: the stage is done


def test_example_is_the_bundled_file():
    assert example_gcode() == EXAMPLE.resolve()


# ---- a real plan through the model ------------------------------------------------------------

@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    out = tmp_path_factory.mktemp("gui_model") / "dome_square_nps"
    urls, folders = [], []
    m = run_model(example_form(out), open_url=urls.append, open_folder=folders.append)
    return m, out, urls, folders


def test_model_plans_the_example_and_summarises_it(planned):
    m, out, _, _ = planned
    assert not m.error, m.message
    s = m.summary
    assert s.feasible and s.headline.startswith("Feasible: dome_square.gcode on irb4600_60_205")
    assert m.message == s.headline and m.fraction == 1.0
    # the numbers in the window are the report's numbers
    rep = json.loads((out / "dome_square_report.json").read_text())
    o, t = rep["metrics"]["orient"], rep["metrics"]["timing"]
    text = s.text
    assert f"tilt max {o['tilt_max_deg']:.2f} deg (limit 40)" in text
    assert o["tilt_max_deg"] <= 40.0 + 1e-6
    jm = min(o["joint_margin_min_deg"])
    assert f"min joint margin {jm:.1f} deg" in text and jm >= 5.0
    assert f"min |J5| {o['q5_min_abs_deg']:.1f} deg (required 10)" in text
    assert f"cycle time {t['cycle_s']:.1f} s" in text and t["cycle_s"] > 0
    assert (f"speed within 2 % of the feed on {100 * t['speed_within_2pct_fraction']:.1f} %"
            in text)
    assert f"{o['points']:,} points, 18 layers" in text
    # every file listed exists, and the set is what `nps plan` writes
    names = {ln.strip() for ln in s.lines if ln.startswith("  ")}
    assert {"dome_square.csv", "dome_square_traj.csv", "dome_square_report.json",
            "dome_square_report.html"} <= names
    assert any(n.endswith(".mod") for n in names)
    assert all((out / n).is_file() for n in names)
    assert f"wrote {len(names)} files to {out}:" in text
    assert s.report_html == out / "dome_square_report.html"


def test_model_progress_moves_forward(planned):
    m, _, _, _ = planned
    seen = m.seen_fractions
    assert all(b >= a for a, b in zip(seen, seen[1:]))
    assert seen[-1] == 1.0


def test_open_report_and_folder_use_the_injected_openers(planned):
    m, out, urls, folders = planned
    m.open_report()
    m.open_output_folder()
    assert urls == [(out / "dome_square_report.html").resolve().as_uri()]
    assert folders == [out]


def test_open_before_any_run_says_so():
    urls = []
    m = GuiModel(open_url=urls.append, open_folder=urls.append)
    m.open_report()
    assert m.error and "no report yet" in m.message
    m.open_output_folder()
    assert m.error and "no output yet" in m.message
    assert urls == []


def test_open_folder_without_xdg_open(monkeypatch, tmp_path):
    import planner.gui as gui
    monkeypatch.setattr(gui.sys, "platform", "linux")
    monkeypatch.setattr(gui.shutil, "which", lambda name: None)
    with pytest.raises(InputError, match="xdg-open is not installed"):
        open_folder(tmp_path)
    # through the model: a message, not an exception
    m = GuiModel(open_url=lambda u: None)
    m.summary = type("S", (), {"outdir": tmp_path, "report_html": None})()
    m.open_output_folder()
    assert m.error and str(tmp_path) in m.message


def test_infeasible_plan_lists_the_unreachable_points(tmp_path):
    out = tmp_path / "far"
    m = run_model(example_form(out, place="5000,0"))
    s = m.summary
    assert not s.feasible and not m.error
    assert s.headline.startswith("Infeasible: ") and "no RAPID written" in s.headline
    rep = json.loads((out / "dome_square_report.json").read_text())
    n = rep["metrics"]["orient"]["unreachable_count"]
    assert n > 10 and f"{n:,} of" in s.headline
    listed = [ln for ln in s.lines if ln.startswith("  unreachable: point ")]
    assert len(listed) == 10 and "out of reach" in listed[0]
    assert f"... and {n - 10:,} more" in s.text
    assert "no timing" in s.text
    assert not list(out.glob("*.mod"))
    assert (out / "dome_square_report.html").is_file()


def test_bad_gcode_shows_the_readers_message(tmp_path):
    g = tmp_path / "bad.gcode"
    g.write_text("hello\nG1 X1\n")
    m = run_model(Form(gcode=str(g)))
    assert m.error and m.summary is None
    assert m.message == f"{g}: no extrusion moves in file (no move with a positive E step)"
    assert not (tmp_path / "bad_nps").exists()


def test_cli_gui_without_display_is_a_one_line_error(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert cli.main(["gui"]) == cli.EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith("nps: error: cannot open a window") and "\n" not in err


# ---- the real window under Xvfb ---------------------------------------------------------------

def _need(what: str) -> None:
    msg = f"{what} (run .ci/install-xvfb)"
    if os.environ.get("NPS_REQUIRE_XVFB"):
        pytest.fail(msg + " but NPS_REQUIRE_XVFB is set")
    pytest.skip(msg)


@pytest.fixture(scope="module")
def xdisplay():
    """A private Xvfb; yields its display name (":N") with DISPLAY set to it."""
    exe = shutil.which("Xvfb")
    if exe is None:
        _need("Xvfb is not installed")
    try:
        import tkinter  # noqa: F401
    except ImportError:
        _need("tkinter is not available")
    # -displayfd: the server picks a free display number and writes it once it accepts
    # clients, so helpers running Xvfb at the same time cannot collide
    rfd, wfd = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(wfd), "-screen", "0", "1280x1024x24",
                             "-nolisten", "tcp"], pass_fds=(wfd,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    os.close(wfd)
    got = b""
    deadline = time.monotonic() + 60.0
    while not got.endswith(b"\n") and time.monotonic() < deadline and proc.poll() is None:
        r, _, _ = select.select([rfd], [], [], 0.5)
        if r:
            chunk = os.read(rfd, 64)
            if not chunk:
                break
            got += chunk
    os.close(rfd)
    if not got.strip().isdigit():
        proc.kill()
        err = proc.communicate(timeout=10)[1].decode(errors="replace")
        pytest.fail(f"Xvfb did not start: {err[-1000:]}")
    num = int(got)
    sock = Path(f"/tmp/.X11-unix/X{num}")
    while not sock.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sock.exists(), f"no X socket {sock}"
    display = f":{num}"
    mp = pytest.MonkeyPatch()
    mp.setenv("DISPLAY", display)
    try:
        yield display
    finally:
        mp.undo()
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=20)


@pytest.fixture
def window(xdisplay):
    import tkinter as tk
    from planner.gui import App
    urls, folders = [], []
    root = tk.Tk(screenName=xdisplay, className="nps")
    root.geometry("1000x780+0+0")
    app = App(root, GuiModel(open_url=urls.append, open_folder=folders.append))
    pump(root, 0.3)
    app.opened_urls, app.opened_folders = urls, folders
    try:
        yield app
    finally:
        root.destroy()


def pump(root, seconds: float, until=None) -> bool:
    """Run the event loop for up to `seconds` (or until `until()`); True when `until` held."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        root.update()
        if until is not None and until():
            return True
        time.sleep(0.01)
    return until is None


def click(app, widget) -> None:
    """Press a button as a user does: xdotool moves the pointer there and clicks (through the X
    server); without xdotool, invoke the button."""
    exe = shutil.which("xdotool")
    if exe is None:
        widget.invoke()
        return
    assert pump(app.root, 60, lambda: widget.winfo_viewable()), "the button is not on screen"
    x = widget.winfo_rootx() + widget.winfo_width() // 2
    y = widget.winfo_rooty() + widget.winfo_height() // 2
    subprocess.run([exe, "mousemove", "--sync", str(x), str(y), "click", "1"], check=True,
                   timeout=60, env={**os.environ, "DISPLAY": app.root.winfo_screen()})


def screenshot(app, path: Path):
    """The window with its menu bar (no window manager: the window sits at the screen's
    top-left corner, the menu bar above the client area)."""
    from PIL import ImageGrab
    root = app.root
    root.update_idletasks()
    img = ImageGrab.grab(bbox=(0, 0, root.winfo_rootx() + root.winfo_width(),
                               root.winfo_rooty() + root.winfo_height()),
                         xdisplay=root.winfo_screen())
    img.save(path)
    keep = os.environ.get("NPS_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)
    return img


def test_window_plans_the_example(window, tmp_path):
    app = window
    click(app, app.example_button)
    assert pump(app.root, 60, lambda: app.vars["gcode"].get() == str(EXAMPLE.resolve()))
    # the output folder follows the file; send it to tmp instead of the repository
    assert app.vars["outdir"].get() == str(EXAMPLE.resolve().with_name("dome_square_nps"))
    out = tmp_path / "dome_square_nps"
    app.vars["outdir"].set(str(out))
    assert str(app.report_button.cget("state")) == "disabled"

    click(app, app.run_button)
    assert pump(app.root, 60, lambda: app.model.running or app.model.summary is not None), \
        f"Run did not start: {app.status_text()}"
    bars = []
    deadline = time.monotonic() + PLAN_TIMEOUT_S
    while app.model.running and time.monotonic() < deadline:
        app.root.update()          # the window keeps handling events while the worker plans
        bars.append(float(app.progress.cget("value")))
        time.sleep(0.01)
    pump(app.root, 0.5)
    assert not app.model.running, "the plan did not finish in time"
    assert not app.model.error, app.status_text()

    text = app.summary_text()
    assert text.startswith("Feasible: dome_square.gcode"), text
    assert "tilt max" in text and "cycle time" in text and "speed within 2 %" in text
    for name in ("dome_square.csv", "dome_square_traj.csv", "dome_square_report.json",
                 "dome_square_report.html"):
        assert (out / name).is_file() and f"  {name}" in text
    assert list(out.glob("dome_square*.mod"))
    assert float(app.progress.cget("value")) == 1000.0
    assert all(b >= a for a, b in zip(bars, bars[1:]))
    assert any(0 < b < 1000 for b in bars), "the bar never showed the run in progress"
    assert app.status_text() == app.model.summary.headline
    assert str(app.run_button.cget("state")) == "normal"

    click(app, app.report_button)
    click(app, app.folder_button)
    assert pump(app.root, 60, lambda: app.opened_urls and app.opened_folders)
    assert app.opened_urls == [(out / "dome_square_report.html").resolve().as_uri()]
    assert app.opened_folders == [out]

    img = screenshot(app, tmp_path / "nps_gui.png").convert("RGB")
    assert img.size[0] >= app.root.winfo_width() and img.size[1] >= app.root.winfo_height()
    assert img.size[0] >= 760 and img.size[1] >= 640
    # the headline is drawn in the window's green, the error red is nowhere
    colours = {c for _, c in img.getcolors(maxcolors=1 << 20)}
    assert (0x17, 0x70, 0x2a) in colours
    assert (0xb0, 0x00, 0x20) not in colours


def test_window_shows_bad_input_as_a_message(window, tmp_path):
    app = window
    app.set_gcode(str(EXAMPLE))
    app.vars["outdir"].set(str(tmp_path / "never"))
    app.vars["max_tilt_deg"].set("abc")
    click(app, app.run_button)
    assert pump(app.root, 60, lambda: app.model.error)
    assert app.status_text() == "Max tilt: 'abc' is not a number (deg)"
    assert str(app.status.cget("foreground")) == "#b00020"
    assert not app.model.running and app.summary_text() == ""
    assert not (tmp_path / "never").exists()
    img = screenshot(app, tmp_path / "nps_gui_error.png").convert("RGB")
    assert (0xb0, 0x00, 0x20) in {c for _, c in img.getcolors(maxcolors=1 << 20)}


def test_nps_gui_example_opens_a_window(xdisplay, tmp_path):
    """`nps gui --example` end to end: the command opens a window with the example loaded."""
    import sys
    exe = shutil.which("xdotool")
    if exe is None:
        _need("xdotool is not installed")
    env = {**os.environ, "DISPLAY": xdisplay}
    proc = subprocess.Popen([sys.executable, "-m", "planner", "gui", "--example"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        found = None
        deadline = time.monotonic() + 120
        while found is None and time.monotonic() < deadline and proc.poll() is None:
            r = subprocess.run([exe, "search", "--name", "^nps: dome_square.gcode$"], env=env,
                               capture_output=True, text=True, timeout=60)
            found = r.stdout.split()[0] if r.stdout.split() else None
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate(timeout=30)
        assert found, "no window titled 'nps: dome_square.gcode' appeared"
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=60)
    assert b"Traceback" not in err, err.decode(errors="replace")
