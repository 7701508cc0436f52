"""nps sweep: a study of tiny example parts on a LocalCluster and on a scheduler with two worker
processes started here; a killed sweep resumes to the same table; a bad plan is a row."""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("pyarrow")
pytest.importorskip("distributed")

from planner.cli import main                     # noqa: E402
from planner.errors import InputError            # noqa: E402
from planner.synth import write_example          # noqa: E402
from planner import sweep                        # noqa: E402

STUDY = """gcode = ["parts/*.gcode"]
[grid]
smooth = [0, 4]
max_tilt = [15, 40]
[fixed]
no_rapid = true
smooth_turn = 0
"""
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("study")
    (d / "parts").mkdir()
    write_example(str(d / "parts" / "cap.gcode"), surface="sphere", outline="square", size_mm=10.0)
    # a file the reader refuses (a G1 with a malformed number) must become a row, not a crash
    (d / "parts" / "broken.gcode").write_text("G21\nG90\nM82\nG1 X1 Y1 Z0.3 F1200\n"
                                              "G1 X2 Y1 E0.1\nG1 X3 Y1 Eabc\n")
    (d / "study.toml").write_text(STUDY)
    return d


def _csv_without_seconds(outdir: Path) -> str:
    df = pd.read_csv(outdir / "results.csv", keep_default_na=False)
    buf = io.StringIO()
    df.drop(columns=["seconds"]).to_csv(buf, index=False)
    return buf.getvalue()


def _parquet_without_seconds(outdir: Path):
    return pd.read_parquet(outdir / "results.parquet").drop(columns=["seconds"])


@pytest.fixture(scope="module")
def local_run(study_dir):
    out = study_dir / "local"
    assert main(["-q", "sweep", str(study_dir / "study.toml"), "-o", str(out),
                 "--workers", "2"]) == 0
    return out


def test_local_cluster_table(local_run):
    df = pd.read_parquet(local_run / "results.parquet")
    # 2 files x 2 smoothing lengths x 2 tilt limits, in the study's order
    assert len(df) == 8
    assert list(df.columns[:8]) == ["plan", "gcode", "smooth", "max_tilt", "no_rapid",
                                    "smooth_turn", "exit", "error"]
    assert list(df["gcode"]) == ["parts/broken.gcode"] * 4 + ["parts/cap.gcode"] * 4
    assert list(df["smooth"]) == [0.0, 0.0, 4.0, 4.0] * 2
    assert list(df["max_tilt"]) == [15.0, 40.0] * 4
    assert df["plan"].is_unique
    broken = df[df["gcode"] == "parts/broken.gcode"]
    assert (broken["exit"] == 2).all()
    assert broken["error"].str.contains("broken.gcode:6").all()
    ok = df[df["gcode"] != "parts/broken.gcode"]
    assert (ok["exit"] == 0).all() and ok["feasible"].all() and (ok["error"] == "").all()
    # what the plans measured: the tilt limit holds, the plan's own options are in the report
    assert (ok["metrics.orient.tilt_max_deg"] <= ok["max_tilt"] + 1e-6).all()
    assert (ok["options.orient.smooth_mm"] == ok["smooth"]).all()
    assert (ok["metrics.cycle_time_s"] > 10).all()
    # no smoothing follows the (clipped) normal exactly (smooth_turn = 0 holds the turn-rate
    # term off); 4 mm of smoothing deviates from it
    by = ok.set_index(["smooth", "max_tilt"])["metrics.orient.deviation_max_deg"]
    assert by[(0.0, 40.0)] < 1e-3 and by[(4.0, 40.0)] > 0.1
    # the CSV holds the same table
    csv = pd.read_csv(local_run / "results.csv")
    assert csv.shape == df.shape and list(csv.columns) == list(df.columns)


def test_killed_sweep_resumes_to_the_same_table(study_dir, local_run):
    out = study_dir / "killed"
    cmd = [str(BIN / "nps"), "-q", "sweep", str(study_dir / "study.toml"), "-o", str(out),
           "--workers", "1"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "rows").glob("*.json"))) < 3 and time.monotonic() < deadline \
                and proc.poll() is None:
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)   # the sweep and its cluster, like a kill -9
        proc.wait()
    kept = {p.name: p.read_text() for p in (out / "rows").glob("*.json")}
    assert 3 <= len(kept), "the sweep wrote no rows before it was killed"
    if len(kept) == 8:
        # finished before the kill: take some rows away, as if it had been killed earlier
        for name in sorted(kept)[:4]:
            (out / "rows" / name).unlink()
            del kept[name]
    # a row of an internal error (say, a worker lost under the plan) is planned again
    lost = sorted(kept)[0]
    row = json.loads(kept.pop(lost))
    row.update({"exit": 1, "error": "internal error: KilledWorker: lost"})
    (out / "rows" / lost).write_text(json.dumps(row))
    before = time.time()
    assert main(["-q", "sweep", str(study_dir / "study.toml"), "-o", str(out),
                 "--workers", "1"]) == 0
    rows = {p.name: p.read_text() for p in (out / "rows").glob("*.json")}
    assert len(rows) == 8
    assert all(rows[n] == kept[n] for n in kept)          # finished rows are kept, not replanned
    assert all((out / "rows" / n).stat().st_mtime < before for n in kept)
    # one worker, killed and resumed, gives the table of two workers uninterrupted
    assert _csv_without_seconds(out) == _csv_without_seconds(local_run)
    pd.testing.assert_frame_equal(_parquet_without_seconds(out),
                                  _parquet_without_seconds(local_run))


def test_against_a_scheduler_with_two_worker_processes(study_dir, local_run, tmp_path,
                                                       monkeypatch):
    if not (BIN / "dask").is_file():
        pytest.skip("the dask command is not installed beside this interpreter")
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--host", "127.0.0.1", "--no-dashboard", "--local-directory", str(tmp_path)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
            assert len(client.scheduler_info()["workers"]) == 2
        out = tmp_path / "remote"
        assert main(["-q", "sweep", str(study_dir / "study.toml"), "-o", str(out),
                     "--scheduler", address, "--keep-outputs"]) == 0
        assert _csv_without_seconds(out) == _csv_without_seconds(local_run)
        # --keep-outputs: every plan that ran has its report beside the table
        reports = sorted((out / "plans").glob("*/*_report.json"))
        assert len(reports) == 4
        # --place auto scores its candidates on the cluster and finds what one process finds
        # (a smaller search than the default: the test checks the same ranking, not the search)
        from planner import placement
        from planner.cell import load_cell
        from planner.gcode import read_gcode
        from planner.normals import estimate_normals
        from planner.pipeline import PlanOptions
        monkeypatch.setattr(placement, "COARSE_GRID", 3)
        monkeypatch.setattr(placement, "REFINE_ROUNDS", 1)
        tp = read_gcode(str(study_dir / "parts" / "cap.gcode"))
        nr = estimate_normals(tp)
        opts = PlanOptions(robot="irb1200")
        cell = load_cell(robot="irb1200")
        serial = placement.search_placement(tp, nr, cell, opts)
        with Client(address, timeout="30s") as client:
            remote = placement.search_placement(tp, nr, cell, opts, client=client)
        assert remote.record() == serial.record()
        assert serial.best.unreachable == 0 and serial.candidates >= 30
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.parametrize("text, where, what", [
    ('gcode = ["parts/*.gcode"]\n[grid]\nmax_tilts = [10]\n', ":3:", "unknown option 'max_tilts'"),
    ('gcode = ["parts/*.gcode"]\n[grid]\nmax_tilt = [10, 95]\n', ":3:", "max_tilt = 95"),
    ('gcode = ["parts/*.gcode"]\n[fixed]\nno_rapid = 1\n', ":3:", "no_rapid is a switch"),
    ('gcode = ["nothing/*.gcode"]\n', ":1:", "matches no G-code file"),
    ('gcode = ["parts/*.gcode"]\n[grid]\nsmooth = 2\n', ":3:", "non-empty list"),
    ('gcode = ["parts/*.gcode"]\n[fixed]\ncell = "no_such_cell"\n', ":3:", "unknown cell"),
])
def test_bad_study_is_exit_2_naming_file_and_key(study_dir, tmp_path, capsys, text, where, what):
    f = study_dir / f"bad_{abs(hash(text))}.toml"
    f.write_text(text)
    assert main(["sweep", str(f), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"{f}{where}" in err and what in err
    assert not (tmp_path / "out").exists()


def test_study_options_map_like_nps_plan():
    # the study goes through nps plan's own parser: switches, negative values, defaults
    o = sweep.plan_options_of([("place", "-100,50"), ("rotate", -30.0), ("no_rapid", True),
                               ("smooth", 0), ("cell", "irb4600_straight")])
    assert (o.orient.place, o.rotate_deg, o.rapid, o.orient.smooth_mm, o.cell) == \
        ("-100,50", -30.0, False, 0.0, "irb4600_straight")
    assert o.orient.max_tilt_deg == 40.0 and o.speed_scale == 1.0
    assert sweep.plan_options_of([("no_rapid", False)]).rapid is True


def test_plan_ids_name_the_plan_not_the_file_layout(tmp_path):
    (tmp_path / "a.gcode").write_text("G1 X1 Y1\n")
    one = sweep.load_study({"gcode": ["a.gcode"], "grid": {"smooth": [0, 1], "max_tilt": [20]},
                            "fixed": {"no_rapid": True}}, base_dir=tmp_path)
    two = sweep.load_study({"gcode": ["a.gcode"], "fixed": {"max_tilt": 20, "no_rapid": True},
                            "grid": {"smooth": [0, 1]}}, base_dir=tmp_path)
    assert [p.plan_id for p in one.plans()] == [p.plan_id for p in two.plans()]
    assert len({p.plan_id for p in one.plans()}) == 2
    with pytest.raises(InputError, match="both in"):
        sweep.load_study({"gcode": ["a.gcode"], "grid": {"smooth": [0]},
                          "fixed": {"smooth": 1}}, base_dir=tmp_path)
