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
    label = "baseline"                          # required, unique: 1-64 of letters, digits, . _ -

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

The file is validated by the scenario engine (twin.scenario.engine): its tables are typed
dataclasses (:class:`StudyTable`, :class:`ReportTable`, :class:`ReferenceRow`), names follow the
scenarios' one naming rule, and every base scenario with every cell is loaded before anything
runs. This module is the study as data (:class:`Study`, its cells, runs and jobs);
twin.study.runner runs it, twin.study.report writes its results and report.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.scenario import ScenarioError, load_scenario, one_line, read_input_file, toml_loads
from twin.scenario.engine import REQUIRED, SAFE_NAME, build, fail, setting, unknown
from twin.scenario.schema import SEED_MAX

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
    "timing.physics_s",
    "timing.solver_s",
    "timing.camera_s",
    "timing.sonar_s",
    "timing.other_s",
)
STUDY_FORMAT = 1
MAX_SEEDS = 100_000  # seeds in one study
MAX_CELLS = 10_000  # scenarios x cases x grid cells: every one is loaded and checked before any run
MAX_RUNS = 1_000_000
CASE_KEY = "case"  # the column (results.csv, cells.csv) and the cell entry naming a [[case]]
TABLES = ("study", "fixed", "grid", "case", "report", "reference")  # a study file's top level


@dataclass(frozen=True)
class StudyTable:
    """``[study]``: what the study is and which runs it makes."""

    name: str = setting(
        REQUIRED, "the study's name, used in outputs (runs/studies/<name>)", pattern=SAFE_NAME
    )
    scenarios: tuple[str, ...] = setting(
        REQUIRED, "the base scenario files, relative to the study file, each at most once", min_len=1
    )
    seeds: int | tuple[int, ...] = setting(
        REQUIRED, f"a seed count from first_seed (1-{MAX_SEEDS}), or a list of distinct seeds"
    )
    description: str = setting("", "free text, at most 4096 characters", max_len=4096)
    first_seed: int = setting(
        DEFAULT_FIRST_SEED,
        "the first seed of a seed count (the tests use seeds below 1000)",
        ge=0,
        le=SEED_MAX,
    )


@dataclass(frozen=True)
class ReportTable:
    """``[report]``: how the report shows the cells."""

    x: str | None = setting(None, "the figures' x axis: a numeric grid key; unset = one bar per cell")
    reference_label: str = setting("reference", "what the [[reference]] rows are, for their heading")


@dataclass(frozen=True)
class ReferenceRow:
    """``[[reference]]``: published figures shown beside one of our cells (besides ``where``, a
    table of grid keys and values, and ``case``, that picks the cell)."""

    scenario: str = setting(REQUIRED, "the base scenario's name")
    success_rate: float | None = setting(None, "their success rate", ge=0.0, le=1.0)
    clearance_m: float | None = setting(None, "their mean clearance (m)", ge=-100.0, le=100.0)
    travelled_m: float | None = setting(None, "their mean distance travelled (m)", ge=0.0, le=10_000.0)


REFERENCE_FIELDS = ("success_rate", "clearance_m", "travelled_m")  # what the reference table shows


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


def flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Nested tables as dotted names: TOML's dotted keys nest (``sensors.camera.mode``), and so
    does a summary (``cross_track_m.mean``)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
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


def _seed_list(src: str, study: StudyTable, first_set: bool, seeds_override: int | None) -> tuple[int, ...]:
    seeds, first = study.seeds, study.first_seed
    if isinstance(seeds, tuple):
        if first_set:
            raise fail(src, "study.first_seed", first, "only with a seed count (seeds = N), not a list")
        if not seeds or len(seeds) > MAX_SEEDS:
            raise fail(src, "study.seeds", list(seeds), f"needs 1 to {MAX_SEEDS} seeds")
        if any(not 0 <= s <= SEED_MAX for s in seeds):
            raise fail(src, "study.seeds", list(seeds), "seeds must be integers in [0, 2^32)")
        if len(set(seeds)) != len(seeds):
            raise fail(src, "study.seeds", list(seeds), "seeds must be distinct")
        if seeds_override is not None:
            if seeds_override > len(seeds):
                raise ScenarioError(
                    f"--seeds {seeds_override}: the study lists {len(seeds)} seeds; at most that many"
                )
            seeds = seeds[:seeds_override]
        return seeds
    if not 1 <= seeds <= MAX_SEEDS:
        raise fail(src, "study.seeds", seeds, f"must be a seed count in [1, {MAX_SEEDS}] or a list of seeds")
    n = seeds if seeds_override is None else seeds_override
    if first + n > SEED_MAX + 1:
        raise fail(src, "study.seeds", n, f"from first_seed {first}, seeds must stay below 2^32")
    return tuple(range(first, first + n))


def _table(src: str, raw: dict, key: str, what: str) -> dict:
    """A top-level table of the study file (empty if absent)."""
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise fail(src, key, value, what)
    return value


def _grid(src: str, raw: dict, fixed: dict[str, Any]) -> dict[str, list]:
    grid = flatten(_table(src, raw, "grid", "must be a table of scenario keys, each with an array of values"))
    for k, values in grid.items():
        if not isinstance(values, list) or not values:
            raise fail(src, f"grid.{k}", values, "must be a non-empty array of values")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise fail(src, f"grid.{k}", values, "values must be distinct")
        if k in fixed:
            raise fail(src, f"grid.{k}", values, "is also in [fixed]; a key is either fixed or a grid axis")
    return grid


def _report(src: str, raw: dict, grid: dict[str, list]) -> ReportTable:
    report = build(ReportTable, _table(src, raw, "report", "must be a table"), src, "report")
    if report.x is not None:
        if report.x not in grid:
            raise fail(
                src, "report.x", report.x, "must be one of the grid keys: " + (", ".join(grid) or "none")
            )
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in grid[report.x]):
            raise fail(src, "report.x", report.x, "the figures' x axis needs numeric grid values")
    return report


def _check_cells(
    src: str,
    path: Path,
    files: tuple[str, ...],
    fixed: dict[str, Any],
    cases: dict[str, dict[str, Any]],
    grid: dict[str, list],
) -> tuple[list[Path], list[str], list[str]]:
    """Every base scenario with every cell, loaded (bad keys or values fail here, before any run)
    and checked against the compiled model's rigid-body inertias (as building its world would).
    Returns the scenario files' paths, names and content hashes."""
    from twin.physics.world import vehicle_rigid_inertia  # compiles the model once per process
    from twin.scenario import check_rigid_inertia

    rigid = vehicle_rigid_inertia()
    base = path.resolve().parent
    paths, names, hashes = [], [], []
    for f in files:
        p = (base / f).resolve()
        if not p.is_file():
            raise fail(src, "study.scenarios", f, f"no such scenario file ({p})")
        try:
            read_input_file(p, "scenario")  # size, type and encoding, before hashing
        except ScenarioError as exc:
            raise ScenarioError(f"{src}: study.scenarios: {exc}") from None
        hashes.append(hashlib.sha256(p.read_bytes()).hexdigest())
        sc_name = None
        for label, case_keys in cases.items() if cases else [(None, {})]:
            for combo in itertools.product(*grid.values()) if grid else [()]:
                pairs = (*fixed.items(), *case_keys.items(), *zip(grid, combo, strict=True))
                try:
                    sc = load_scenario(p, {k: _as_override(v) for k, v in pairs})
                    check_rigid_inertia(sc, *rigid)
                except ScenarioError as exc:
                    what = ", ".join(
                        ([f"{CASE_KEY}={label}"] if label is not None else [])
                        + [f"{k}={json.dumps(v)}" for k, v in zip(grid, combo, strict=True)]
                    )
                    raise ScenarioError(f"{src}: {f}{' with ' + what if what else ''}: {exc}") from None
                sc_name = sc.scenario.name
        if sc_name in names:
            raise fail(
                src, "study.scenarios", f, f"two scenarios are named {sc_name!r}; names must be unique"
            )
        paths.append(p)
        names.append(sc_name)
    return paths, names, hashes


def _references(
    src: str, raw: dict, names: list[str], cases: dict[str, dict[str, Any]], grid: dict[str, list]
) -> list[Reference]:
    refs_raw = raw.get("reference", [])
    if not isinstance(refs_raw, list) or not all(isinstance(r, dict) for r in refs_raw):
        raise fail(src, "reference", refs_raw, "must be an array of tables [[reference]]")
    refs = []
    for i, r in enumerate(refs_raw):
        key = f"reference.{i}"
        row = build(ReferenceRow, {k: v for k, v in r.items() if k != "where"}, src, key)
        if row.scenario not in names:
            raise fail(src, f"{key}.scenario", row.scenario, "must name one of: " + ", ".join(names))
        where = flatten(r.get("where", {})) if isinstance(r.get("where", {}), dict) else None
        if where is None:
            raise fail(src, f"{key}.where", r.get("where"), "must be a table of grid keys and values")
        for k, v in where.items():
            if k == CASE_KEY and cases:
                if not isinstance(v, str) or v not in cases:
                    raise fail(src, f"{key}.where.{k}", v, "must be a case label: " + ", ".join(cases))
            elif k not in grid or v not in grid[k]:
                raise fail(
                    src,
                    f"{key}.where.{k}",
                    v,
                    "must be a grid key and one of its values"
                    + (" (or case = a case label)" if cases else ""),
                )
        values = {k: getattr(row, k) for k in REFERENCE_FIELDS if getattr(row, k) is not None}
        refs.append(Reference(row.scenario, tuple(where.items()), values))
    return refs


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
    raw = toml_loads(read_input_file(path, "study"), src)
    for k, v in raw.items():
        if k not in TABLES:
            raise unknown(src, k, v, list(TABLES))
    study_raw = raw.get("study")
    if not isinstance(study_raw, dict):
        raise fail(src, "study", study_raw, "a [study] table with name, scenarios and seeds is required")
    study = build(StudyTable, study_raw, src, "study")
    if not all(study.scenarios):
        raise fail(
            src, "study.scenarios", list(study.scenarios), "must be a non-empty array of scenario file paths"
        )
    if len(set(study.scenarios)) != len(study.scenarios):
        raise fail(src, "study.scenarios", list(study.scenarios), "each scenario at most once")
    seed_list = _seed_list(src, study, "first_seed" in study_raw, seeds)

    fixed = flatten(_table(src, raw, "fixed", "must be a table of scenario keys"))
    grid = _grid(src, raw, fixed)
    cases = _cases(src, raw.get("case", []), fixed, grid)
    cells = math.prod(len(v) for v in grid.values()) * len(study.scenarios) * max(1, len(cases))
    if cells > MAX_CELLS:
        raise fail(
            src,
            "grid",
            f"[{cells} cells]",
            f"at most {MAX_CELLS:,} cells (scenarios x cases x grid values); split the study",
        )
    if cells * len(seed_list) > MAX_RUNS:
        raise fail(
            src,
            "study.seeds",
            len(seed_list),
            f"{cells} cells x {len(seed_list)} seeds is more than {MAX_RUNS:,} runs; split the study",
        )
    report = _report(src, raw, grid)
    paths, names, hashes = _check_cells(src, Path(path), study.scenarios, fixed, cases, grid)
    refs = _references(src, raw, names, cases, grid)
    return Study(
        name=study.name,
        description=study.description,
        source=src,
        scenario_files=tuple(paths),
        scenario_names=tuple(names),
        fixed=tuple(fixed.items()),
        grid=tuple((k, tuple(v)) for k, v in grid.items()),
        seeds=seed_list,
        x_key=report.x,
        reference_label=report.reference_label,
        references=tuple(refs),
        hashes=tuple(hashes),
        scenario_refs=study.scenarios,
        cases=tuple((label, tuple(keys.items())) for label, keys in cases.items()),
    )


def _cases(
    src: str, cases_raw: Any, fixed: dict[str, Any], grid: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """``[[case]]``: label -> its scenario keys (flattened), in file order. Each case needs a
    unique label (the naming rule of scenario names); a key is in [fixed], in a case or in the
    grid, never two of them. The keys themselves are checked when every cell's scenario is
    loaded."""
    if not isinstance(cases_raw, list) or not all(isinstance(c, dict) for c in cases_raw):
        raise fail(src, CASE_KEY, cases_raw, "must be an array of tables [[case]], each with a label")
    cases: dict[str, dict[str, Any]] = {}
    for i, c in enumerate(cases_raw):
        key = f"{CASE_KEY}.{i}"
        label = c.get("label")
        if not isinstance(label, str) or not re.fullmatch(SAFE_NAME, label):
            raise fail(
                src,
                f"{key}.label",
                label,
                "every case needs a label of 1-64 of A-Z a-z 0-9 . _ - starting with a letter or digit",
            )
        if label in cases:
            first = list(cases).index(label)
            raise fail(src, f"{key}.label", label, f"labels must be unique; case.{first} has it too")
        keys = flatten({k: v for k, v in c.items() if k != "label"})
        for k, v in keys.items():
            if k in fixed:
                raise fail(src, f"{key}.{k}", v, "is also in [fixed]; a key is either fixed or set by cases")
            if k in grid:
                raise fail(
                    src, f"{key}.{k}", v, "is also a grid key; a key is either set by cases or a grid axis"
                )
        cases[label] = keys
    return cases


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
