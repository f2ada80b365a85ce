"""Studies: base scenarios x cases x a grid of overrides x seeds, run in parallel, resumable.

    twin study STUDY.toml [--out DIR] [--workers N] [--seeds N] [--ray [ADDRESS]] [--record]

A study file (TOML)::

    [study]
    name = "table2"
    description = "..."
    scenarios = ["../paper_curve_1obs.toml"]    # relative to the study file
    seeds = 50                                  # a count from first_seed, or a list [1000, 1003]
    first_seed = 1000                           # the default; the tests use seeds below 1000

    [fixed]                                     # overrides applied to every run
    sensors.camera.mode = "ideal"

    [[case]]                                    # optional: variants each run alone, x the grid
    label = "baseline"                          # required, unique: letters, digits, . _ - (<= 40)

    [[case]]                                    # any scenario keys, as in [fixed] (none: a baseline)
    label = "camera_drop_0.2"
    faults.camera.drop_probability = 0.2

    [grid]                                      # their product; any scenario key
    controller.use_prior = [true, false]

    [report]
    x = "sensors.sonar.scan_period_s"           # optional: the figures' x axis (a numeric grid key)
    reference_label = "He et al. 2023, Table 2" # optional: what the [[reference]] rows are

    [[reference]]                               # optional: published figures shown beside ours
    scenario = "paper_curve_1obs"
    where = { controller.use_prior = true }
    success_rate = 1.0
    clearance_m = 0.31
    travelled_m = 11.40

The cells are the cases x the grid's product (cases outer; without ``[[case]]``, the grid's
product alone). A run's overrides are [fixed], then its case's keys, then its grid cell; a key
is in at most one of the three. A case is named by its label: the ``case`` column of
results.csv and cells.csv and the run id ``<scenario>.case=<label>[.<grid slug>].seed<N>``;
``[[reference]] where`` may name ``case = "<label>"``.

One job is one (scenario, cell, seed). The same function (:func:`run_job`) runs each
job in a local process pool or on a Ray cluster; it returns the run's outputs and the
driver writes them, so a cluster needs no shared file system. Each finished run is written
atomically to ``DIR/runs/<run id>/`` (``summary.json`` last: its presence marks the run as
done; ``error.json`` for a run that raised). A study started again with the same command
and DIR runs only what is missing. ``DIR/study.json`` pins the study's definition: the same
DIR with another study is refused. ``DIR/results.csv`` (one row per run) and
``DIR/report.md`` with ``DIR/figures/`` are rebuilt from the run directories at the end.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.outputs import check_output_path, summary_text, terminal_bar, timeseries_text, write_atomic
from twin.scenario import (
    ScenarioError,
    _fail,
    load_scenario,
    one_line,
    read_input_file,
    scenario_from_text,
    toml_loads,
)

DEFAULT_FIRST_SEED = 1000
# Summary fields that measure the machine, not the method: they differ between two runs of
# the same job and are left out when results are compared.
TIMING_COLUMNS = (
    "wall_s",
    "realtime_factor",
    "nmpc_ms.median",
    "nmpc_ms.p95",
    "nmpc_ms.max",
    "nmpc_overruns",
)
STUDY_FORMAT = 1
_REF_FIELDS = ("success_rate", "clearance_m", "travelled_m")  # what the reference table shows
_REF_RANGES = {"success_rate": (0.0, 1.0), "clearance_m": (-100.0, 100.0), "travelled_m": (0.0, 10_000.0)}
MAX_SEEDS = 100_000  # seeds in one study
MAX_CELLS = 10_000  # scenarios x cases x grid cells: every one is loaded and checked before any run
MAX_RUNS = 1_000_000
STUDY_OUTPUTS = ("study.json", "results.csv", "cells.csv", "report.md")
RECORDING_TASKS_PER_WORKER = 20  # recorded runs a local worker process does before it is renewed
CASE_KEY = "case"  # the column (results.csv, cells.csv) and the cell entry naming a [[case]]
CASE_LABEL = re.compile(r"[A-Za-z0-9._-]{1,40}")


# ------------------------------------------------------------------------------------ the file
@dataclass(frozen=True)
class Job:
    """One run of a study: a base scenario, a cell (a case and a grid cell) and a seed."""

    run_id: str
    scenario_file: str  # absolute path, for messages
    scenario_text: str  # the file's TOML, read when the jobs are made: workers need no copy
    scenario: str  # the scenario's name (after the fixed overrides)
    cell: tuple[tuple[str, Any], ...]  # ("case", label) if cases, then (grid key, value) in order
    overrides: tuple[tuple[str, Any], ...]  # fixed + case + grid cell, as load_scenario takes them
    seed: int
    record: bool = False


@dataclass(frozen=True)
class Reference:
    """A published figure row (``[[reference]]``), matched to our cells by scenario and keys."""

    scenario: str
    where: tuple[tuple[str, Any], ...]
    values: dict[str, float]


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    name: str
    description: str
    source: str
    scenario_files: tuple[Path, ...]
    scenario_names: tuple[str, ...]
    fixed: tuple[tuple[str, Any], ...]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    seeds: tuple[int, ...]
    x_key: str | None = None
    reference_label: str = "reference"
    references: tuple[Reference, ...] = ()
    hashes: tuple[str, ...] = field(default=(), compare=False)
    scenario_refs: tuple[str, ...] = ()  # the scenarios as the study file names them
    # [[case]]: (label, ((key, value), ...)) in file order; () for a study without cases
    cases: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    @property
    def grid_keys(self) -> list[str]:
        return [k for k, _ in self.grid]

    @property
    def cell_keys(self) -> list[str]:
        """What tells the cells apart: ``case`` (with cases), then the grid keys."""
        return ([CASE_KEY] if self.cases else []) + self.grid_keys

    def overrides(self, cell: Sequence[tuple[str, Any]]) -> tuple[tuple[str, Any], ...]:
        """A cell's overrides as load_scenario takes them: [fixed], then the cell's case's keys,
        then its grid values."""
        case: tuple[tuple[str, Any], ...] = ()
        grid = tuple(cell)
        if self.cases:
            (_, label), *rest = cell
            case, grid = dict(self.cases)[label], tuple(rest)
        return tuple((k, _as_override(v)) for k, v in (*self.fixed, *case, *grid))

    def cells(self) -> list[tuple[tuple[str, Any], ...]]:
        """The cases x the grid's product, in file order, cases outer (one empty cell for no
        cases and no grid). A cell of a study with cases starts with ``("case", label)``."""
        keys = self.grid_keys
        grid = [
            tuple(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in self.grid))
        ]
        if not self.cases:
            return grid
        return [((CASE_KEY, label), *g) for label, _ in self.cases for g in grid]

    def runs(self) -> list[tuple[str, str, tuple[tuple[str, Any], ...], int]]:
        """Every run as (run id, scenario name, cell, seed): scenarios x cells x seeds."""
        out = []
        short = _short_keys(self.grid_keys)
        for name in self.scenario_names:
            for cell in self.cells():
                # A case's label is a slug already (and kept verbatim, so two labels never meet).
                slug = ".".join(
                    f"{CASE_KEY}={v}" if k == CASE_KEY else f"{short[k]}={_slug(v)}" for k, v in cell
                )
                out += [(_run_id(name, slug, seed), name, cell, seed) for seed in self.seeds]
        return out

    def jobs(self, record: bool = False) -> list[Job]:
        """Every run as a job. The scenario files are read now (a job carries its scenario's
        text, so a Ray node needs no copy of the files)."""
        texts = {}
        for path, name in zip(self.scenario_files, self.scenario_names, strict=True):
            try:
                texts[name] = (str(path), path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError) as exc:
                raise ScenarioError(f"{self.source}: study.scenarios: {path}: cannot read: {exc}") from None
        return [
            Job(
                run_id,
                *texts[name],
                name,
                cell,
                self.overrides(cell),
                seed,
                record,
            )
            for run_id, name, cell, seed in self.runs()
        ]

    def identity(self) -> dict:
        """What pins a study's output directory: everything but the seed count. A study without
        cases has no "cases" entry (its pin is what it was before cases existed)."""
        out = {
            "format": STUDY_FORMAT,
            "name": self.name,
            # As the study file names them (relative to it) and their contents: a project moved
            # or checked out elsewhere resumes its studies.
            "scenarios": [
                {"file": f, "sha256": h} for f, h in zip(self.scenario_refs, self.hashes, strict=True)
            ],
            "fixed": [[k, v] for k, v in self.fixed],
            "grid": [[k, list(v)] for k, v in self.grid],
        }
        if self.cases:
            out["cases"] = [[label, [[k, v] for k, v in keys]] for label, keys in self.cases]
        return out


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Nested tables as dotted names: TOML's dotted keys nest (``sensors.camera.mode``), and so
    does a summary (``cross_track_m.mean``)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _as_override(value: Any) -> Any:
    """load_scenario reads string overrides as TOML: quote strings so they stay strings."""
    return json.dumps(value) if isinstance(value, str) else value


def _slug(value: Any) -> str:
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        text = str(int(value))
    else:
        text = json.dumps(value) if not isinstance(value, str) else value
    if len(text) > 40:  # a long value (an arm schedule, say): a short digest keeps ids readable
        return "h" + hashlib.sha256(text.encode()).hexdigest()[:10]
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "_"


def _short_keys(keys: Sequence[str]) -> dict[str, str]:
    """The last part of each grid key where that is unambiguous (``scan_period_s``)."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def _run_id(name: str, slug: str, seed: int) -> str:
    base = re.sub(r"[^A-Za-z0-9._+-]+", "_", name)
    rid = f"{base}.{slug}.seed{seed}" if slug else f"{base}.seed{seed}"
    if len(rid.encode()) > 200:  # file names stop at 255 bytes; keep it unique with a hash
        digest = hashlib.sha256(rid.encode()).hexdigest()[:12]
        rid = f"{base[:80]}.{digest}.seed{seed}"
    return rid


def _seed_list(src: str, study: dict, seeds_override: int | None) -> tuple[int, ...]:
    seeds = study.get("seeds")
    first = study.get("first_seed", DEFAULT_FIRST_SEED)
    if isinstance(first, bool) or not isinstance(first, int) or not 0 <= first < 2**32:
        raise _fail(src, "study.first_seed", first, "must be an integer in [0, 2^32)")
    if isinstance(seeds, list):
        if "first_seed" in study:
            raise _fail(src, "study.first_seed", first, "only with a seed count (seeds = N), not a list")
        if not seeds or len(seeds) > MAX_SEEDS:
            raise _fail(src, "study.seeds", seeds, f"needs 1 to {MAX_SEEDS} seeds")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < 2**32:
                raise _fail(src, "study.seeds", seeds, "seeds must be integers in [0, 2^32)")
        if len(set(seeds)) != len(seeds):
            raise _fail(src, "study.seeds", seeds, "seeds must be distinct")
        out = tuple(seeds)
        if seeds_override is not None:
            if seeds_override > len(out):
                raise ScenarioError(
                    f"--seeds {seeds_override}: the study lists {len(out)} seeds; at most that many"
                )
            out = out[:seeds_override]
        return out
    if isinstance(seeds, bool) or not isinstance(seeds, int):
        raise _fail(src, "study.seeds", seeds, "must be a seed count (an integer >= 1) or a list of seeds")
    if not 1 <= seeds <= MAX_SEEDS:
        raise _fail(src, "study.seeds", seeds, f"must be a seed count in [1, {MAX_SEEDS}] or a list of seeds")
    n = seeds if seeds_override is None else seeds_override
    if first + n > 2**32:
        raise _fail(src, "study.seeds", n, f"from first_seed {first}, seeds must stay below 2^32")
    return tuple(range(first, first + n))


def _check_keys(src: str, table: dict, section: str, allowed: Iterable[str]) -> None:
    allowed = list(allowed)
    for k, v in table.items():
        if k not in allowed:
            raise _fail(
                src, f"{section}.{k}" if section else k, v, "unknown key; allowed: " + ", ".join(allowed)
            )


def load_study(path: str | Path, seeds: int | None = None) -> Study:
    """Load and validate a study file; every run's scenario is validated too.

    Args:
        path: the study TOML file.
        seeds: overrides the seed count (``--seeds N``: the first N seeds).

    Raises:
        ScenarioError: one line naming the file, the key, the value and what is allowed.
    """
    src = one_line(str(path))
    if seeds is not None and not 1 <= seeds <= MAX_SEEDS:
        raise ScenarioError(f"--seeds {seeds}: must be an integer in [1, {MAX_SEEDS}]")
    text = read_input_file(path, "study")
    raw = toml_loads(text, src)
    _check_keys(src, raw, "", ("study", "fixed", "grid", "case", "report", "reference"))
    study = raw.get("study")
    if not isinstance(study, dict):
        raise _fail(src, "study", study, "a [study] table with name, scenarios and seeds is required")
    _check_keys(src, study, "study", ("name", "description", "scenarios", "seeds", "first_seed"))
    name = study.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}", name):
        raise _fail(
            src, "study.name", name, "must be a name of letters, digits, '.', '_' or '-' (at most 100)"
        )
    description = study.get("description", "")
    if not isinstance(description, str) or len(description) > 4096:
        raise _fail(src, "study.description", description, "must be a string of at most 4096 characters")
    files = study.get("scenarios")
    if not isinstance(files, list) or not files or not all(isinstance(f, str) and f for f in files):
        raise _fail(src, "study.scenarios", files, "must be a non-empty array of scenario file paths")
    if len(set(files)) != len(files):
        raise _fail(src, "study.scenarios", files, "each scenario at most once")
    seed_list = _seed_list(src, study, seeds)

    fixed_raw = raw.get("fixed", {})
    if not isinstance(fixed_raw, dict):
        raise _fail(src, "fixed", fixed_raw, "must be a table of scenario keys")
    fixed = _flatten(fixed_raw)
    grid_raw = raw.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise _fail(src, "grid", grid_raw, "must be a table of scenario keys, each with an array of values")
    grid = _flatten(grid_raw)
    for k, values in grid.items():
        if not isinstance(values, list) or not values:
            raise _fail(src, f"grid.{k}", values, "must be a non-empty array of values")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise _fail(src, f"grid.{k}", values, "values must be distinct")
        if k in fixed:
            raise _fail(src, f"grid.{k}", values, "is also in [fixed]; a key is either fixed or a grid axis")
    cases = _cases(src, raw.get("case", []), fixed, grid)
    cells = math.prod(len(v) for v in grid.values()) * len(files) * max(1, len(cases))
    if cells > MAX_CELLS:
        raise _fail(
            src,
            "grid",
            f"[{cells} cells]",
            f"at most {MAX_CELLS:,} cells (scenarios x cases x grid values); split the study",
        )
    if cells * len(seed_list) > MAX_RUNS:
        raise _fail(
            src,
            "study.seeds",
            len(seed_list),
            f"{cells} cells x {len(seed_list)} seeds is more than {MAX_RUNS:,} runs; split the study",
        )

    report = raw.get("report", {})
    if not isinstance(report, dict):
        raise _fail(src, "report", report, "must be a table")
    _check_keys(src, report, "report", ("x", "reference_label"))
    x_key = report.get("x")
    if x_key is not None:
        if not isinstance(x_key, str) or x_key not in grid:
            raise _fail(
                src, "report.x", x_key, "must be one of the grid keys: " + (", ".join(grid) or "none")
            )
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in grid[x_key]):
            raise _fail(src, "report.x", x_key, "the figures' x axis needs numeric grid values")
    label = report.get("reference_label", "reference")
    if not isinstance(label, str):
        raise _fail(src, "report.reference_label", label, "must be a string")

    # Every base scenario with every cell must load: bad keys or values fail here, before any run.
    base = Path(path).resolve().parent
    paths, names, hashes = [], [], []
    for f in files:
        p = (base / f).resolve()
        if not p.is_file():
            raise _fail(src, "study.scenarios", f, f"no such scenario file ({p})")
        try:
            read_input_file(p, "scenario")  # size, type and encoding, before hashing
        except ScenarioError as exc:
            raise ScenarioError(f"{src}: study.scenarios: {exc}") from None
        hashes.append(hashlib.sha256(p.read_bytes()).hexdigest())
        sc_name = None
        for label, case_keys in cases.items() if cases else [(None, {})]:
            for combo in itertools.product(*grid.values()) if grid else [()]:
                pairs = (*fixed.items(), *case_keys.items(), *zip(grid, combo, strict=True))
                ov = {k: _as_override(v) for k, v in pairs}
                try:
                    sc = load_scenario(p, ov)
                except ScenarioError as exc:
                    what = ", ".join(
                        ([f"{CASE_KEY}={label}"] if label is not None else [])
                        + [f"{k}={json.dumps(v)}" for k, v in zip(grid, combo, strict=True)]
                    )
                    raise ScenarioError(f"{src}: {f}{' with ' + what if what else ''}: {exc}") from None
                sc_name = sc.scenario.name
        if sc_name in names:
            raise _fail(
                src, "study.scenarios", f, f"two scenarios are named {sc_name!r}; names must be unique"
            )
        paths.append(p)
        names.append(sc_name)

    refs_raw = raw.get("reference", [])
    if not isinstance(refs_raw, list) or not all(isinstance(r, dict) for r in refs_raw):
        raise _fail(src, "reference", refs_raw, "must be an array of tables [[reference]]")
    refs = []
    for i, r in enumerate(refs_raw):
        key = f"reference.{i}"
        _check_keys(src, r, key, ("scenario", "where", *_REF_FIELDS))
        if r.get("scenario") not in names:
            raise _fail(src, f"{key}.scenario", r.get("scenario"), "must name one of: " + ", ".join(names))
        where = _flatten(r.get("where", {})) if isinstance(r.get("where", {}), dict) else None
        if where is None:
            raise _fail(src, f"{key}.where", r.get("where"), "must be a table of grid keys and values")
        for k, v in where.items():
            if k == CASE_KEY and cases:
                if not isinstance(v, str) or v not in cases:
                    raise _fail(src, f"{key}.where.{k}", v, "must be a case label: " + ", ".join(cases))
            elif k not in grid or v not in grid[k]:
                raise _fail(
                    src,
                    f"{key}.where.{k}",
                    v,
                    "must be a grid key and one of its values"
                    + (" (or case = a case label)" if cases else ""),
                )
        values = {}
        for k in _REF_FIELDS:
            if k in r:
                v = r[k]
                lo, hi = _REF_RANGES[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                    raise _fail(src, f"{key}.{k}", v, f"must be a number in [{lo:g}, {hi:g}]")
                values[k] = float(v)
        refs.append(Reference(r["scenario"], tuple(where.items()), values))

    return Study(
        name=name,
        description=description,
        source=src,
        scenario_files=tuple(paths),
        scenario_names=tuple(names),
        fixed=tuple(fixed.items()),
        grid=tuple((k, tuple(v)) for k, v in grid.items()),
        seeds=seed_list,
        x_key=x_key,
        reference_label=label,
        references=tuple(refs),
        hashes=tuple(hashes),
        scenario_refs=tuple(files),
        cases=tuple((label, tuple(keys.items())) for label, keys in cases.items()),
    )


def _cases(
    src: str, cases_raw: Any, fixed: dict[str, Any], grid: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """``[[case]]``: label -> its scenario keys (flattened), in file order. Each case needs a
    unique label; a key is in [fixed], in a case or in the grid, never two of them. The keys
    themselves are checked when every cell's scenario is loaded."""
    if not isinstance(cases_raw, list) or not all(isinstance(c, dict) for c in cases_raw):
        raise _fail(src, CASE_KEY, cases_raw, "must be an array of tables [[case]], each with a label")
    cases: dict[str, dict[str, Any]] = {}
    for i, c in enumerate(cases_raw):
        key = f"{CASE_KEY}.{i}"
        label = c.get("label")
        if not isinstance(label, str) or not CASE_LABEL.fullmatch(label):
            raise _fail(
                src,
                f"{key}.label",
                label,
                "every case needs a label of letters, digits, '.', '_' or '-' (at most 40)",
            )
        if label in cases:
            first = list(cases).index(label)
            raise _fail(src, f"{key}.label", label, f"labels must be unique; case.{first} has it too")
        keys = _flatten({k: v for k, v in c.items() if k != "label"})
        for k, v in keys.items():
            if k in fixed:
                raise _fail(src, f"{key}.{k}", v, "is also in [fixed]; a key is either fixed or set by cases")
            if k in grid:
                raise _fail(
                    src, f"{key}.{k}", v, "is also a grid key; a key is either set by cases or a grid axis"
                )
        cases[label] = keys
    return cases


# ------------------------------------------------------------------------------------ one run
def run_job(job: Job) -> dict:
    """Run one job and return its outputs (nothing is written here: the driver writes them, so
    the same function serves a local pool and a Ray cluster without a shared file system).

    Returns ``{"run_id", "summary", "timeseries", "recording"}`` (summary dict, CSV text, ``.rrd``
    bytes or None) for a completed run, or ``{"run_id", "error"}`` (one line) for a run that raised.
    """
    try:
        from twin.loop import ClosedLoop

        sc = scenario_from_text(job.scenario_text, job.scenario_file, dict(job.overrides))
        recorder, rrd_path = None, None
        if job.record:
            import tempfile

            from twin.recording import Recorder

            fd, name = tempfile.mkstemp(prefix="twin-study-", suffix=".rrd")
            os.close(fd)
            rrd_path = Path(name)
            recorder = Recorder(
                sc,
                path=rrd_path,
                seed=job.seed,
                scenario_text=job.scenario_text,
                overrides=dict(job.overrides),
            )
        try:
            result = ClosedLoop(sc, seed=job.seed).run(None, recorder)
            if recorder is not None:
                recorder.close(result.summary)
                recorder = None
            rrd = rrd_path.read_bytes() if rrd_path is not None else None
        finally:
            if recorder is not None:
                recorder.close()
            if rrd_path is not None:
                rrd_path.unlink(missing_ok=True)
        return {
            "run_id": job.run_id,
            "summary": result.summary,
            "timeseries": timeseries_text(result.columns, result.rows),
            "recording": rrd,
        }
    except Exception as exc:  # a run that raises is a failed row, never the end of the study
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        return {"run_id": job.run_id, "error": (msg + where)[:500]}


def store(out: Path, res: dict) -> None:
    """Write one job's outputs into ``out/runs/<run id>/``: staged in a hidden sibling and moved
    in, ``summary.json`` (or ``error.json``) last: its presence is what marks the run as done."""
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    d = runs / res["run_id"]
    stage = Path(tempfile.mkdtemp(prefix=f".{res['run_id'][:40]}.", dir=runs))
    try:
        files: list[tuple[str, str | bytes]] = []
        if "error" in res:
            files.append(("error.json", json.dumps({"run_id": res["run_id"], "error": res["error"]}) + "\n"))
        else:
            files.append(("timeseries.csv", res["timeseries"]))
            if res.get("recording") is not None:
                files.append(("recording.rrd", res["recording"]))
            files.append(("summary.json", summary_text(res["summary"])))
        for name, data in files:
            write_atomic(stage / name, data)
        if not os.path.lexists(d):
            os.chmod(stage, 0o755)
            os.rename(stage, d)  # the run directory appears whole
            return
        for name, _ in files:  # an earlier attempt's directory (a failed run retried)
            os.replace(stage / name, d / name)
        if "error" not in res:
            (d / "error.json").unlink(missing_ok=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _done(out: Path, job: Job) -> bool:
    d = out / "runs" / job.run_id
    return (d / "summary.json").is_file() or (d / "error.json").is_file()


def _clean_temporaries(out: Path) -> None:
    """A study killed mid-write leaves dot-named temporary files; they are never outputs."""
    runs = out / "runs"
    if runs.is_dir():
        for tmp in runs.glob(".*"):  # a run staged and never moved in
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp, ignore_errors=True)
        for tmp in runs.glob("*/.*"):
            tmp.unlink(missing_ok=True)
    for tmp in out.glob(".*"):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------ executors
def _watch_parent() -> None:
    """Worker initializer: ignore Ctrl-C (the driver handles it) and exit as soon as the driver
    is gone (killed with SIGKILL, say), so no orphan goes on computing a run nobody will store."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _local(jobs: list[Job], workers: int, on_result: Callable[[dict], None]) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fork after rendering hangs the child's renderer (FACTS.md).
    ctx = multiprocessing.get_context("spawn")
    # rerun-sdk keeps each recording's blueprint stream for the life of the process (about 1.5 MB
    # a recorded run, bench/bench_memory.py --record): workers that record are renewed.
    renew = RECORDING_TASKS_PER_WORKER if any(j.record for j in jobs) else None
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_watch_parent, max_tasks_per_child=renew
    )
    try:
        pending = {pool.submit(run_job, j) for j in jobs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                on_result(fut.result())
    finally:
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()  # on Ctrl-C or an error: do not wait for the runs in flight
        pool.shutdown(wait=True, cancel_futures=True)


RAY_GCS_PROBE = "/ray.rpc.NodeInfoGcsService/GetClusterId"  # a unary call every GCS serves
RAY_CHECK_S = 5.0


def check_ray_address(address: str, timeout_s: float = RAY_CHECK_S) -> None:
    """``--ray ADDRESS``, checked before anything is written: ``auto``, ``HOST:PORT`` (a
    cluster's GCS, which must answer a real GCS call within ``timeout_s``: Ray itself would wait
    for minutes on anything else) or ``ray://HOST:PORT`` (Ray Client; something must listen).

    Raises:
        ScenarioError: one line naming ``--ray`` and the address.
    """
    import socket

    from twin.grpc_probe import GrpcStatus, NoAnswer, WrongAnswer, grpc_call

    if address == "auto":
        return
    where = f"--ray {one_line(address)}"
    m = re.fullmatch(r"(ray://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):([0-9]{1,5})", address)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise ScenarioError(
            f"{where}: must be nothing (a local Ray), auto, HOST:PORT (a cluster's GCS, e.g. "
            "10.0.0.5:6379) or ray://HOST:PORT (Ray Client)"
        )
    host, port = m.group(2).strip("[]"), int(m.group(3))
    if m.group(1):
        try:
            socket.create_connection((host, port), timeout=timeout_s).close()
        except OSError as exc:
            raise ScenarioError(
                f"{where}: no Ray Client server listens there ({exc.strerror or exc})"
            ) from None
        return
    try:
        grpc_call(host, port, RAY_GCS_PROBE, timeout_s, empty_message=True)
    except GrpcStatus as exc:
        if exc.code == "12":  # UNIMPLEMENTED: a gRPC server, but no GCS (any other code is one)
            raise ScenarioError(
                f"{where}: a gRPC server answers there, but not a Ray cluster's GCS"
            ) from None
    except (NoAnswer, WrongAnswer) as exc:
        raise ScenarioError(
            f"{where}: something listens there but does not answer as a Ray cluster's GCS within "
            f"{timeout_s:g} s: {one_line(str(exc))}"
        ) from None
    except OSError as exc:
        raise ScenarioError(f"{where}: no Ray cluster listens there ({exc.strerror or exc})") from None


class RayMissing(ScenarioError):
    """``--ray`` without Ray installed."""


def _import_ray() -> Any:
    """Ray, or RayMissing with the line saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayMissing(
            "--ray: Ray is not installed; install it with: pip install -e '.[cluster]'"
        ) from None
    return ray


def _ray(jobs: list[Job], address: str | None, workers: int, on_result: Callable[[dict], None]) -> int:
    """Run on Ray; returns the number of jobs lost to dead workers (rerun by the next start)."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        try:
            if address:  # 'auto' or an address: an existing cluster
                ray.init(address=address, **kwargs)
            else:  # start or join a local Ray
                # Ray runs its workers at nice 15 by default: beside any other load on this
                # machine they then get almost no CPU (measured: a run 17x slower). A Ray started
                # here for a study runs its workers at the driver's priority.
                os.environ.setdefault("RAY_worker_niceness", "0")
                try:
                    ray.init(num_cpus=workers, **kwargs)
                except ValueError:  # a local cluster is running already: join it as it is
                    ray.init(**kwargs)
        except ConnectionError as exc:
            raise ScenarioError(f"--ray {address}: cannot connect to a Ray cluster: {exc}") from None
    lost = 0
    try:
        # Workers that record are renewed, as in the local pool (0: never).
        renew = RECORDING_TASKS_PER_WORKER if any(j.record for j in jobs) else 0
        remote = ray.remote(num_cpus=1, max_retries=2, max_calls=renew)(run_job)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    res = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died: not the run's fault
                    lost += 1
                    print(f"twin: warning: a Ray worker was lost ({type(exc).__name__})", file=sys.stderr)
                    continue
                on_result(res)
    finally:
        if started_here:
            ray.shutdown()
    return lost


# ------------------------------------------------------------------------------------ the study
@dataclass
class StudyOutcome:
    """What ``run_study`` did: jobs in the study, already done, run now, failed, lost."""

    total: int
    skipped: int
    ran: int
    failed: int
    lost: int
    out: Path


def prepare_out(study: Study, out: Path) -> None:
    """Create ``out`` (or check an existing one belongs to this study) and pin ``study.json``."""
    pin = out / "study.json"
    check_output_path(out, STUDY_OUTPUTS)
    if os.path.lexists(out / "runs") and not os.path.isdir(out / "runs"):
        raise ScenarioError(
            f"--out {one_line(str(out))}: runs is not a directory; it is in the way of the runs"
        )
    if pin.is_file():
        try:
            old = json.loads(pin.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ScenarioError(f"--out {out}: study.json is unreadable ({exc}); use another --out") from None
        if old.get("identity") != study.identity():
            raise ScenarioError(
                f"--out {out}: holds study {old.get('identity', {}).get('name')!r} made from a different "
                f"study file or scenario ({old.get('source')}); use another --out or remove it"
            )
    elif out.is_dir() and any(out.iterdir()):
        raise ScenarioError(f"--out {out}: is not empty and holds no study; use an empty or new directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(pin, json.dumps({"source": study.source, "identity": study.identity()}, indent=1) + "\n")
    except OSError as exc:
        raise ScenarioError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def run_study(
    study: Study,
    out: Path,
    workers: int | None = None,
    ray_address: str | bool | None = False,
    record: bool = False,
    progress: bool = False,
) -> StudyOutcome:
    """Run every missing job of ``study`` into ``out`` and write results.csv and report.md.

    Args:
        workers: parallel runs (default: the number of cores).
        ray_address: False for the local pool; None for a local Ray; ``"auto"`` or an address.
        record: keep one ``recording.rrd`` per run.
        progress: show tqdm's bar (runs done / total, failures, ETA).
    """
    workers = workers or os.cpu_count() or 1
    jobs = study.jobs(record)
    use_ray = ray_address is not False
    if use_ray:
        _import_ray()  # checked before anything is written
        if ray_address:
            check_ray_address(ray_address)
    prepare_out(study, out)
    _clean_temporaries(out)
    # Seed-major order: a study stopped part-way has the same seeds done in every cell, so its
    # partial report compares like with like. The order changes nothing in any run.
    rank = {seed: i for i, seed in enumerate(study.seeds)}
    todo = sorted((j for j in jobs if not _done(out, j)), key=lambda j: rank[j.seed])
    failed = sum((out / "runs" / j.run_id / "error.json").is_file() for j in jobs)
    bar = None
    if progress:
        bar = terminal_bar(len(jobs), "run", study.name, initial=len(jobs) - len(todo))
        bar.set_postfix(failed=failed)
    counts = {"ran": 0, "failed": failed}

    def on_result(res: dict) -> None:
        store(out, res)
        counts["ran"] += 1
        if "error" in res:
            counts["failed"] += 1
            print(f"twin: run {res['run_id']} failed: {res['error']}", file=sys.stderr)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=counts["failed"])

    lost = 0
    try:
        if todo:
            if use_ray:
                lost = _ray(todo, ray_address or None, workers, on_result)
            else:
                _local(todo, min(workers, len(todo)), on_result)
    finally:
        if bar is not None:
            bar.close()
        write_results(study, out)
    return StudyOutcome(len(jobs), len(jobs) - len(todo), counts["ran"], counts["failed"], lost, out)


# ------------------------------------------------------------------------------------ results
def cell_text(v: Any) -> str:
    """A value as results.csv writes it (also the key that groups rows into cells)."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def collect_rows(study: Study, out: Path) -> list[dict[str, Any]]:
    """One row per finished job of the study (in the study's order), flattened summaries."""
    rows = []
    for run_id, name, cell, seed in study.runs():
        d = out / "runs" / run_id
        row: dict[str, Any] = {"run_id": run_id, "scenario": name, "seed": seed}
        row.update(dict(cell))  # the case's label (with cases), then the grid's values
        if (d / "summary.json").is_file():
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
            # A run whose physics diverged is a finished run (never a success), marked as such.
            row["status"] = "diverged" if summary.get("status") == "diverged" else "ok"
            row["error"] = None
            for k, v in _flatten(summary).items():
                if k in ("scenario", "seed", "status"):
                    continue
                # A summary field named like a grid key (sensors.sonar.scan_period_s: the period the
                # sonar really has, the step being whole) keeps the grid's column; it gets its own.
                row[f"summary.{k}" if k in row else k] = v
        elif (d / "error.json").is_file():
            err = json.loads((d / "error.json").read_text(encoding="utf-8"))
            row["status"], row["error"] = "failed", err.get("error", "")
        else:
            continue
        rows.append(row)
    return rows


def results_columns(study: Study, rows: list[dict[str, Any]]) -> list[str]:
    cols = ["run_id", "scenario", "seed", *study.cell_keys, "status", "error"]
    seen = set(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    return cols


def write_results(study: Study, out: Path) -> list[dict[str, Any]]:
    """Rebuild ``results.csv`` and ``report.md`` (+ figures) from the run directories."""
    rows = collect_rows(study, out)
    cols = results_columns(study, rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([cell_text(r.get(c)) for c in cols])
    write_atomic(out / "results.csv", buf.getvalue())
    from twin.study_report import write_report

    write_report(study, out, rows)
    return rows


def read_results(path: str | Path) -> list[dict[str, str]]:
    """``results.csv`` as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
