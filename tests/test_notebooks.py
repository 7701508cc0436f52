"""The orientation-smoothing study (notebooks/orientation_smoothing.ipynb) runs top to bottom in a
fresh kernel of this interpreter, and what it computes holds up: tilt limits kept, margins kept,
smoothing lowers the axis rate at a deviation cost, baselines present, real part only with data."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "orientation_smoothing.ipynb"
DATA = ROOT.parent / "shared" / "data"
WING = DATA / "gcode" / "fork-nonplanar" / "wing.gcode"
KERNEL = "nps-test-python"


def _kernel_manager(spec_dir: Path):
    """A kernel manager for a kernelspec that runs ipykernel in this very interpreter, so the
    test never depends on which kernelspecs happen to be installed on the machine."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    d = spec_dir / KERNEL
    d.mkdir(parents=True, exist_ok=True)
    (d / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "nps test kernel", "language": "python"}))
    ksm = KernelSpecManager(kernel_dirs=[str(spec_dir)], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL, kernel_spec_manager=ksm)


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    from nbclient import NotebookClient
    nb = nbformat.read(NOTEBOOK, as_version=4)
    km = _kernel_manager(tmp_path_factory.mktemp("kernels"))
    NotebookClient(nb, km=km, timeout=600, allow_errors=False,
                   resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    return nb


def _outputs(nb):
    for cell in nb.cells:
        if cell.cell_type == "code":
            yield from cell.get("outputs", [])


@pytest.fixture(scope="module")
def summary(executed):
    texts = [o.get("text", "") for o in _outputs(executed) if o.get("output_type") == "stream"]
    lines = [ln for t in texts for ln in t.splitlines() if ln.startswith("NOTEBOOK_SUMMARY ")]
    assert len(lines) == 1, "the notebook must print exactly one NOTEBOOK_SUMMARY line"
    return json.loads(lines[0][len("NOTEBOOK_SUMMARY "):])


def _rows(summary, part=None, method=None, tilt=None):
    return [r for r in summary["rows"]
            if (part is None or r["part"] == part) and (method is None or r["method"] == method)
            and (tilt is None or r["max_tilt_deg"] == tilt)]


def _by_L(summary, part, tilt):
    return {r["smooth_mm"]: r for r in _rows(summary, part, "optimize", tilt)}


def test_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= 6


def test_runs_with_figures_tables_and_conclusions(executed, summary):
    outs = list(_outputs(executed))
    assert not [o for o in outs if o.get("output_type") == "error"]
    pngs = [o for o in outs if "image/png" in o.get("data", {})]
    assert len(pngs) >= 4
    md = "\n".join(o["data"]["text/markdown"] for o in outs if "text/markdown" in o.get("data", {}))
    for part in summary["parts"]:
        assert f"### {part}" in md
    assert "| tilt limit | method | L mm |" in md
    assert len(summary["notes"]) >= 5 and all(isinstance(n, str) and n for n in summary["notes"])
    assert "tilt limit holds" in summary["notes"][0]


def test_real_part_only_with_data(summary):
    assert summary["parts"][0].startswith("sphere cap")
    assert ("fork wing" in summary["parts"]) == WING.is_file()


def test_every_configuration_is_present(summary):
    for part in summary["parts"]:
        for tilt in summary["tilts_deg"]:
            assert sorted(_by_L(summary, part, tilt)) == sorted(summary["smooth_mm"])
            assert len(_rows(summary, part, "clip", tilt)) == 1
            assert len(_rows(summary, part, "seed", tilt)) == 1


def test_tilt_limit_and_margins_hold(summary):
    for r in _rows(summary):
        for k in ("dev_mean", "dev_p95", "dev_max", "tilt_max"):
            assert 0.0 <= r[k] <= 90.0, (r["part"], r["method"], k, r[k])
        assert 0.0 <= r["rate_p99"] <= r["rate_max"] and math.isfinite(r["rate_max"])
        if r["method"] in ("optimize", "clip"):
            assert r["tilt_max"] <= r["max_tilt_deg"] + 1e-6
        if r["unreachable"] == 0:
            assert r["joint_margin_min"] >= 5.0 - 1e-6 and r["q5_min"] >= 10.0 - 1e-6
            assert 10.0 < r["cycle_s"] < 1e5 and 0.0 < r["extrusion_s"] <= r["cycle_s"]
        else:
            assert r["cycle_s"] is None             # infeasible plans are not timed
    # the planner reaches every point on these parts at every limit
    assert all(r["unreachable"] == 0 for r in _rows(summary, method="optimize"))


def test_smoothing_trades_deviation_for_axis_rate(summary):
    L = sorted(summary["smooth_mm"])
    for part in summary["parts"]:
        for tilt in summary["tilts_deg"]:
            by = _by_L(summary, part, tilt)
            assert by[0.0]["dev_max"] < 1e-3          # no smoothing: d* (clipped) followed exactly
            assert by[L[-1]]["rate_p99"] < by[0.0]["rate_p99"]
            assert by[L[-1]]["rate_max"] < by[0.0]["rate_max"]
            assert by[L[-1]]["dev_mean"] > by[L[1]]["dev_mean"] > 0.0
            # the unsmoothed planner and the clip baseline aim at the same axes
            clip = _rows(summary, part, "clip", tilt)[0]
            assert clip["dev_max"] < 1e-3 and clip["clipped"] == by[0.0]["clipped"]


def test_true_normal_deviation_on_the_analytic_part(summary):
    part = summary["parts"][0]
    for tilt in summary["tilts_deg"]:
        by = _by_L(summary, part, tilt)
        assert all(r["true_mean"] is not None for r in by.values())
        assert by[0.0]["true_mean"] < 1.0             # the estimated normals are good to < 1 deg
        assert by[max(by)]["true_mean"] > by[0.0]["true_mean"]
    # the seed's rotation ignores the azimuth of the normal: it deviates by degrees
    seed = _rows(summary, part, "seed", summary["tilts_deg"][-1])[0]
    assert seed["true_mean"] > 1.0 and seed["dev_mean"] > 1.0


def test_robodk_like_baseline(summary):
    src = ROOT / "experiments" / "orient_baselines.py"
    if not (src.is_file() and "def robodk_like" in src.read_text()):
        pytest.skip("experiments/orient_baselines.py has no robodk_like")
    assert [r["part"] for r in summary["robodk"]] == summary["parts"]
    for r in summary["robodk"]:
        assert 0.0 <= r["reachable_pct"] <= 100.0 and r["rate_max"] >= 0.0


def test_sweep_study_of_smoothing(summary):
    # the notebook's planner.sweep.run study: 2 parts x 3 smoothing lengths x 2 tilt limits
    rows = summary["sweep"]
    assert len(rows) == 12 and all(r["exit"] == 0 for r in rows)
    for part in {r["gcode"] for r in rows}:
        for tilt in {r["max_tilt"] for r in rows}:
            by = {r["smooth"]: r for r in rows if r["gcode"] == part and r["max_tilt"] == tilt}
            assert sorted(by) == [0.0, 1.5, 4.0]
            assert by[0.0]["dev_mean"] < 1e-3 < by[1.5]["dev_mean"] < by[4.0]["dev_mean"]
            assert all(0.0 < r["within_tol"] <= 1.0 for r in by.values())
