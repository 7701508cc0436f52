"""Studies: every combination of `nps plan` options on a set of G-code files, each plan a task on
Dask distributed, one tidy table of results.

A study file (TOML) names G-code files (globs relative to the study file) and options under
`nps plan`'s long names with `_` for `-`:

    gcode = ["parts/*.gcode", "wing.gcode"]
    [grid]                 # every combination
    max_tilt = [20, 30, 40]
    [fixed]                # the same for every plan
    no_rapid = true

Every finished plan is kept as DIR/rows/ID.json (written atomically); the tables
DIR/results.parquet and DIR/results.csv are rebuilt from those rows, in the study's own order, as
plans finish. A killed sweep resumes from the rows it finds; the table depends only on the rows,
so it is the same however many workers made it and however often the sweep was interrupted
(apart from the `seconds` column).
"""
from __future__ import annotations

import glob
import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from .atomic import atomic_write
from .errors import InputError
from .progress import Progress

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_INFEASIBLE = 0, 1, 2, 3
# options the sweep decides itself: where outputs go, and what would make tables differ per run
_NOT_STUDY_OPTIONS = {"gcode", "output", "timings", "scheduler", "workers", "func", "help", "quiet", "debug"}
WRITE_EVERY_S = 1.0           # tables are rewritten at most this often while plans finish


# ---- the study file ----------------------------------------------------------------------------

@dataclass(frozen=True)
class PlanSpec:
    """One plan of a study."""
    plan_id: str               # stable across runs: hash of the G-code name and the options
    gcode: str                 # as listed (relative to the study file)
    gcode_path: str            # where to read it
    options: tuple             # ((name, value), ...) in the study's order: [grid] then [fixed]


@dataclass(frozen=True)
class Study:
    path: str | None
    gcode: tuple[str, ...]     # relative names, in the order the patterns found them
    grid: dict
    fixed: dict
    base_dir: str

    @property
    def option_names(self) -> list[str]:
        return list(self.grid) + [k for k in self.fixed if k not in self.grid]

    def plans(self) -> list[PlanSpec]:
        names = list(self.grid)
        out = []
        for g in self.gcode:
            for combo in itertools.product(*(self.grid[k] for k in names)):
                opts = tuple(zip(names, combo)) + tuple(self.fixed.items())
                # the id names what is planned, not how the file lists it
                key = json.dumps([g, sorted([k, v] for k, v in opts)])
                pid = hashlib.sha256(key.encode()).hexdigest()[:16]
                out.append(PlanSpec(pid, g, str(Path(self.base_dir) / g), opts))
        return out


def _plan_flags() -> dict:
    """nps plan's options: study name -> (flag, argparse action)."""
    from .cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    plan = sub.choices["plan"]
    flags = {}
    for act in plan._actions:
        longs = [o for o in act.option_strings if o.startswith("--")]
        if not longs:
            continue
        name = longs[0][2:].replace("-", "_")
        if name not in _NOT_STUDY_OPTIONS:
            flags[name] = (longs[0], act)
    return flags


def _argv(options: Iterable[tuple[str, object]], flags: dict) -> list[str]:
    argv = []
    for name, value in options:
        flag, act = flags[name]
        if act.nargs == 0:           # store_true: true adds the flag, false leaves the default
            if value:
                argv.append(flag)
        else:
            argv.append(f"{flag}={_text(value)}")    # with '=' a value may start with a minus
    return argv


def _text(value) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def _parse_plan(argv: list[str]):
    from .cli import build_parser
    return build_parser().parse_args(["plan", "GCODE", *argv])


def plan_options_of(options: Iterable[tuple[str, object]]):
    """Study options -> PlanOptions, through nps plan's own parser and mapping."""
    from .cli import plan_options
    return plan_options(_parse_plan(_argv(options, _plan_flags())))


def load_study(source: str | os.PathLike | dict, base_dir: str | os.PathLike | None = None) -> Study:
    """A study from a TOML file, or from a dict of the same shape (then globs are relative to
    base_dir, default the current folder). Every name and value is checked here: a bad one is an
    InputError naming the file and the line of its key."""
    from .cell import _Doc          # TOML with line numbers for the error messages
    if isinstance(source, dict):
        path, doc, data = None, None, source
        base = Path(base_dir or ".")
    else:
        path = str(source)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"cannot read study: {getattr(e, 'strerror', None) or e}",
                             path) from None
        doc = _Doc(path, text)
        data = doc.data
        base = Path(base_dir) if base_dir else Path(path).parent

    def err(msg, table=None, key=None):
        return InputError(msg, path, doc.line(table, key) if doc is not None else None)

    for k in data:
        if k not in ("gcode", "grid", "fixed"):
            raise err(f"unknown key '{k}' (a study has gcode, [grid] and [fixed])", None, k)
    pats = data.get("gcode")
    if isinstance(pats, str):
        pats = [pats]
    if not pats or not isinstance(pats, list) or not all(isinstance(p, str) for p in pats):
        raise err("'gcode' must be a list of file names or globs", None, "gcode")
    files: list[str] = []
    for pat in pats:
        found = sorted(glob.glob(pat, root_dir=base)) if not os.path.isabs(pat) \
            else sorted(glob.glob(pat))
        found = [f for f in found if (base / f).is_file()]
        if not found:
            raise err(f"'{pat}' matches no G-code file (relative to {base})", None, "gcode")
        files += [Path(f).as_posix() for f in found]
    files = list(dict.fromkeys(files))

    flags = _plan_flags()
    tables = {}
    for table in ("grid", "fixed"):
        t = data.get(table, {})
        if not isinstance(t, dict):
            raise err(f"[{table}] must be a table", None, table)
        for k, v in t.items():
            if k not in flags:
                raise err(f"unknown option '{k}' in [{table}] (nps plan's long names with _ "
                          f"for -: {', '.join(sorted(flags))})", table, k)
            values = v if table == "grid" else [v]
            if table == "grid" and (not isinstance(v, list) or not v):
                raise err(f"[grid] {k} must be a non-empty list of values", table, k)
            for value in values:
                _check_value(k, value, flags, lambda m: err(m, table, k))
        tables[table] = dict(t)
    both = set(tables["grid"]) & set(tables["fixed"])
    if both:
        k = sorted(both)[0]
        raise err(f"option '{k}' is both in [grid] and [fixed]", "fixed", k)
    return Study(path=path, gcode=tuple(files), grid=tables["grid"], fixed=tables["fixed"],
                 base_dir=str(base))


def _check_value(name: str, value, flags: dict, err: Callable[[str], InputError]) -> None:
    flag, act = flags[name]
    if isinstance(value, (dict, list)):
        raise err(f"{name}: one value expected, not {value!r}")
    if act.nargs == 0 and not isinstance(value, bool):
        raise err(f"{name} is a switch: true or false, not {value!r}")
    if act.nargs != 0 and isinstance(value, bool):
        raise err(f"{name} needs a value, not {value!r}")
    try:
        opts = plan_options_of([(name, value)])
        opts.validate()
        if name in ("cell", "robot", "tool"):   # names are checked now, not plan by plan
            from .cell import load_cell
            load_cell(opts.cell, robot=opts.robot, tool=opts.tool)
    except InputError as e:
        raise err(f"{name} = {value!r}: {e.message}") from None


# ---- one plan ----------------------------------------------------------------------------------

def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dicts -> {'a.b': scalar}; lists are left out (a table cell holds one value)."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
    return out


def plan_one(spec: PlanSpec, keep_dir: str | None = None) -> dict:
    """Plan one combination as `nps plan` would; always returns its row (errors included)."""
    from .cli import infeasible_message
    from .pipeline import build_plan_report, plan_gcode, write_outputs
    t0 = time.perf_counter()
    row = {"plan": spec.plan_id, "gcode": spec.gcode}
    row.update({k: v for k, v in spec.options})
    try:
        opts = plan_options_of(spec.options)
        res = plan_gcode(spec.gcode_path, opts)
        report, _ = build_plan_report(res, deterministic=True)
        report_path = None
        if keep_dir is not None:
            out = Path(keep_dir) / f"{Path(spec.gcode).stem}_{spec.plan_id}"
            write_outputs(res, out)
            report_path = out / f"{res.gcode.stem}_report.json"
        problem = infeasible_message(res, report_path)
        report["inputs"].pop("gcode", None)   # where the file sits: the gcode column says it
        row.update({"exit": EXIT_INFEASIBLE if problem else EXIT_OK, "error": problem or ""})
        row.update(flatten(report))
    except InputError as e:
        if e.path == spec.gcode_path:     # name the file as the study does, wherever it sits
            e = InputError(e.message, spec.gcode, e.line)
        row.update({"exit": EXIT_INPUT, "error": str(e)})
    except Exception as e:  # a bug in one plan must not lose the study: the row says what
        row.update({"exit": EXIT_INTERNAL, "error": f"internal error: {type(e).__name__}: {e}"})
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


# ---- the table ---------------------------------------------------------------------------------

_LEAD = ("gcode",)
_TAIL = ("exit", "error")


def table(study: Study, rows: dict):
    """The results DataFrame: one row per finished plan in the study's order; columns gcode, the
    options, exit, error, then the report's scalars sorted by name, seconds last."""
    import pandas as pd
    order = [p.plan_id for p in study.plans() if p.plan_id in rows]
    recs = [rows[i] for i in order]
    opt_cols = study.option_names
    lead = ["plan", *_LEAD, *opt_cols, *_TAIL]
    rest = sorted({k for r in recs for k in r} - set(lead) - {"seconds"})
    cols = lead + rest + ["seconds"]
    df = pd.DataFrame({c: pd.Series([r.get(c) for r in recs], dtype="object") for c in cols},
                      columns=cols)
    # a column's type follows from the values alone, never from which plans happen to be done
    for c in cols:
        vals = [v for v in df[c] if v is not None]
        if c == "exit":
            df[c] = df[c].astype("int64")
        elif vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            df[c] = df[c].map(lambda v: math.nan if v is None else float(v)).astype("float64")
        elif not all(isinstance(v, bool) for v in vals):
            df[c] = df[c].map(lambda v: None if v is None else str(v)).astype("object")
    return df


def write_tables(df, outdir: Path) -> None:
    """results.parquet and results.csv, each replaced atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    tbl = pa.Table.from_pandas(df, preserve_index=False)
    tbl = tbl.replace_schema_metadata(None)   # pandas' metadata would embed library versions
    with atomic_write(outdir / "results.parquet", "wb") as f:
        pq.write_table(tbl, f)
    with atomic_write(outdir / "results.csv") as f:
        df.to_csv(f, index=False, lineterminator="\n")


def _load_rows(rows_dir: Path, wanted: set[str]) -> dict:
    rows = {}
    if rows_dir.is_dir():
        for p in sorted(rows_dir.glob("*.json")):
            if p.stem in wanted:
                try:
                    row = json.loads(p.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    continue     # unreadable: plan it again
                if row.get("exit") != EXIT_INTERNAL:   # an internal error may not recur
                    rows[p.stem] = row
    return rows


def _save_row(rows_dir: Path, row: dict) -> dict:
    text = json.dumps(row, sort_keys=True, allow_nan=True)
    with atomic_write(rows_dir / f"{row['plan']}.json") as f:
        f.write(text + "\n")
    # the table is built from what a resumed sweep would read back, never from the live dict
    return json.loads(text)


# ---- Dask --------------------------------------------------------------------------------------

def connect(address: str):
    """A Dask client of an existing scheduler; an unreachable one is bad input."""
    from distributed import Client
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as e:
        raise InputError(f"cannot reach the Dask scheduler at {address}: {e}") from None


def local_client(workers: int | None = None):
    """A LocalCluster sized to the machine (one single-threaded worker process per core)."""
    from distributed import Client, LocalCluster
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=":0")
    return Client(cluster)


def run(study, client=None, outdir: str | os.PathLike | None = None, keep_outputs: bool = False,
        workers: int | None = None, progress: Progress = None, resume: bool = True):
    """Plan every combination of the study on Dask and return the results DataFrame.

    study: a Study, a study TOML path or a dict of the same shape. client: a
    distributed.Client; None starts a LocalCluster (`workers` processes, default one per core)
    for this call. outdir: where rows and tables go (None: only the DataFrame is returned);
    finished rows found there are kept and not planned again unless resume is False (rows of
    internal errors, exit 1, are planned again)."""
    import tempfile
    if not isinstance(study, Study):
        study = load_study(study)
    tmp = None
    if outdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="nps-sweep-")
        outdir = tmp.name
    outdir = Path(outdir)
    rows_dir = outdir / "rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    specs = study.plans()
    rows = _load_rows(rows_dir, {p.plan_id for p in specs}) if resume else {}
    todo = [p for p in specs if p.plan_id not in rows]
    keep_dir = str(outdir / "plans") if keep_outputs else None
    total = len(specs)
    if progress:
        progress(len(rows), total)
    own = client is None and todo
    try:
        if todo:
            from distributed import as_completed
            if own:
                client = local_client(workers)
            futs = {client.submit(plan_one, p, keep_dir, pure=False): p for p in todo}
            last = 0.0
            for fut in as_completed(list(futs)):
                try:
                    result = fut.result()
                except Exception as e:   # the worker died under the plan (memory, a crash)
                    p = futs[fut]
                    result = {"plan": p.plan_id, "gcode": p.gcode, **dict(p.options),
                              "exit": EXIT_INTERNAL,
                              "error": f"internal error: {type(e).__name__}: {e}"}
                row = _save_row(rows_dir, result)
                rows[row["plan"]] = row
                if progress:
                    progress(len(rows), total)
                if time.monotonic() - last >= WRITE_EVERY_S:
                    write_tables(table(study, rows), outdir)
                    last = time.monotonic()
                fut.release()
        df = table(study, rows)
        write_tables(df, outdir)
        return df
    finally:
        if own and client is not None:
            cluster = client.cluster
            client.close()
            cluster.close()
        if tmp is not None:
            tmp.cleanup()


# ---- the study's figure ------------------------------------------------------------------------

DEVIATION = "metrics.orient.deviation_mean_deg"
SPEED_HOLDING = "metrics.tcp_speed_error.within_tolerance_fraction"


def plot_smoothing(df, option: str = "smooth"):
    """Per part: mean deviation from the wanted axis (solid) and the share of the path within
    2 % of the feed (dashed) against the smoothing length; one pair of lines per combination of
    the other options. Feasible plans only. Returns a matplotlib Figure (matplotlib is needed)."""
    import matplotlib.pyplot as plt
    ok = df[(df["exit"] == 0) & df[DEVIATION].notna()]
    parts = list(dict.fromkeys(ok["gcode"]))
    fig, axes = plt.subplots(1, max(len(parts), 1), figsize=(5.2 * max(len(parts), 1), 3.6),
                             squeeze=False)
    others = [c for c in df.columns[: list(df.columns).index("exit")]
              if c not in ("plan", "gcode", option) and df[c].nunique(dropna=False) > 1]
    for ax, part in zip(axes[0], parts):
        sel = ok[ok["gcode"] == part]
        right = ax.twinx()
        groups = sel.groupby(others, sort=True) if others else [((), sel)]
        for i, (key, g) in enumerate(groups):
            g = g.sort_values(option)
            key = key if isinstance(key, tuple) else (key,)
            label = ", ".join(f"{c} {v:g}" if isinstance(v, float) else f"{c} {v}"
                              for c, v in zip(others, key)) or "deviation"
            color = plt.cm.viridis(0.85 * i / max(len(groups) - 1, 1))
            ax.plot(g[option], g[DEVIATION], "o-", color=color, label=label)
            right.plot(g[option], 100.0 * g[SPEED_HOLDING], "s--", color=color, ms=4)
        ax.set_title(Path(part).name)
        ax.set_xlabel(f"{option} (mm)")
        ax.set_ylabel("mean deviation from d* (deg), solid")
        right.set_ylabel("path within 2 % of the feed (%), dashed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig
