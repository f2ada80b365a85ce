"""Re-run a sample of the shipped studies' runs, and compare two samples run by run.

    python bench/sample_runs.py run OUT [--per-study N] [--workers W]   # N jobs of every shipped study
    python bench/sample_runs.py compare A B                             # two samples, bit for bit
    python bench/sample_runs.py shipped A                               # a sample against results.csv

``run`` picks N jobs of each study in ``scenarios/studies/`` (its first job, then evenly spread
over its run list: the same jobs every time), runs them as the study would (twin.study.run_job,
with a recording) and writes each run's ``summary.json``, ``timeseries.csv`` and
``recording.rrd`` to ``OUT/<study>/<run id>/``.

``compare`` holds two such samples (before and after a change, say) to the last bit: every
summary field but the machine's timings (twin.study.TIMING_COLUMNS), every time-series value
but the NMPC's measured solve time (``nmpc_ms``), and every entity of the recording on the
simulated-time timeline (read with Rerun's own reader; the wall-clock ``log_time``, the row ids,
the measured solve times' plot and the summary document aside). It prints one line per run
and a total, and exits 1 if any run differs. ``--new-fields``: a summary field only B has (B's
version added it) is not a difference.

``shipped`` compares a sample's summaries with the shipped ``results.csv`` rows of the same run
ids (the studies' own measured figures, made on other library versions, so held to a relative
tolerance: every number within ``--rtol``, every flag and name equal; runs not in a shipped
results.csv are skipped).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
STUDIES = ROOT / "scenarios" / "studies"
# Recording entities that hold this machine's timings (like twin.study.TIMING_COLUMNS).
MACHINE_ENTITIES = ("/docs/summary", "/plots/nmpc/solve")


def _pick(per_study: int) -> list[tuple[str, Any]]:
    from twin.study import load_study

    jobs = []
    for path in sorted(STUDIES.glob("*.toml")):
        study = load_study(path)
        all_jobs = study.jobs(record=True)
        index = sorted({i * len(all_jobs) // per_study for i in range(per_study)})
        jobs += [(study.name, all_jobs[i]) for i in index if i < len(all_jobs)]
    return jobs


def _run_one(item: tuple[str, Any], out: Path) -> str:
    from twin.study import run_job

    name, job = item
    res = run_job(job)
    d = out / name / job.run_id
    d.mkdir(parents=True, exist_ok=True)
    if "error" in res:
        (d / "error.json").write_text(json.dumps(res) + "\n")
        return f"{name} {job.run_id}: error {res['error']}"
    (d / "summary.json").write_text(json.dumps(res["summary"], indent=1, sort_keys=True) + "\n")
    (d / "timeseries.csv").write_text(res["timeseries"])
    (d / "recording.rrd").write_bytes(res["recording"])
    return f"{name} {job.run_id}: ok"


def cmd_run(args: argparse.Namespace) -> int:
    jobs = _pick(args.per_study)
    print(f"{len(jobs)} runs", flush=True)
    ctx = multiprocessing.get_context("spawn")  # a fork after rendering hangs the renderer
    with ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
        for line in pool.map(_run_one, jobs, [args.out] * len(jobs)):
            print(line, flush=True)
    return 0


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _summary_diff(a: Path, b: Path, new_fields: bool = False) -> list[str]:
    """The summary fields that differ; with ``new_fields`` a field only B has is not a difference
    (B made by a version whose summary gained fields)."""
    from twin.study import TIMING_COLUMNS

    fa = _flat(json.loads(a.read_text()))
    fb = _flat(json.loads(b.read_text()))
    keys = sorted(set(fa) | (set() if new_fields else set(fb)))
    return [f"summary {k}: {fa.get(k)!r} != {fb.get(k)!r}" for k in keys
            if k not in TIMING_COLUMNS and fa.get(k) != fb.get(k)]  # fmt: skip


def _timeseries_diff(a: Path, b: Path) -> list[str]:
    la, lb = a.read_text().splitlines(), b.read_text().splitlines()
    if la[0] != lb[0]:
        return ["timeseries header differs"]
    skip = la[0].split(",").index("nmpc_ms")
    bad = []
    for i, (ra, rb) in enumerate(zip(la[1:], lb[1:], strict=False)):
        va, vb = ra.split(","), rb.split(",")
        if [v for j, v in enumerate(va) if j != skip] != [v for j, v in enumerate(vb) if j != skip]:
            bad.append(f"timeseries row {i + 1} differs")
            break
    if len(la) != len(lb):
        bad.append(f"timeseries rows {len(la) - 1} != {len(lb) - 1}")
    return bad


def _recording(path: Path) -> dict[str, list]:
    """Every entity's rows on the simulated-time timeline: (entity, time, components) sorted."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    rows: dict[str, list] = {}
    for chunk in reader.stream(store=reader.recordings()[0]).to_chunks():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time", "log_tick")]
        table = batch.select(names).to_pydict()
        for i in range(batch.num_rows):
            rows.setdefault(str(chunk.entity_path), []).append(
                json.dumps({n: table[n][i] for n in names}, sort_keys=True, default=str)
            )
    return {k: sorted(v) for k, v in rows.items()}


def _recording_diff(a: Path, b: Path, skip: tuple[str, ...] = ()) -> list[str]:
    ra, rb = _recording(a), _recording(b)
    out = []
    for entity in sorted(set(ra) | set(rb)):
        if entity in skip:
            continue
        if entity in MACHINE_ENTITIES or entity.startswith("/__properties"):
            continue  # the machine's timings: the summary's wall-clock figures, the solve times
        if entity not in ra or entity not in rb:
            out.append(f"recording {entity}: only in {'B' if entity in rb else 'A'}")
        elif ra[entity] != rb[entity]:
            out.append(f"recording {entity}: rows differ")
    return out


def cmd_compare(args: argparse.Namespace) -> int:
    runs = sorted(p.parent.relative_to(args.a) for p in args.a.glob("*/*/summary.json"))
    same = differ = 0
    for rel in runs:
        a, b = args.a / rel, args.b / rel
        if not (b / "summary.json").is_file():
            print(f"{rel}: missing in {args.b}")
            differ += 1
            continue
        diffs = _summary_diff(a / "summary.json", b / "summary.json", args.new_fields)
        diffs += _timeseries_diff(a / "timeseries.csv", b / "timeseries.csv")
        if not args.no_recording:
            diffs += _recording_diff(a / "recording.rrd", b / "recording.rrd", tuple(args.skip_entity))
        print(f"{rel}: {'identical' if not diffs else '; '.join(diffs[:4])}")
        same += not diffs
        differ += bool(diffs)
    print(f"{same} identical, {differ} differ, of {len(runs)}")
    return 1 if differ else 0


def _difference(value: Any, text: str) -> float:
    """How far a summary value is from results.csv's text: 0 equal, the relative difference of
    two numbers, inf for anything else that differs."""
    from twin.study import cell_text

    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return 0.0 if cell_text(value) == text else math.inf
    if text in ("", "nan"):
        return 0.0 if value is None or math.isnan(value) else math.inf
    other = float(text)
    if value == other:
        return 0.0
    return abs(value - other) / max(abs(value), abs(other))


def cmd_shipped(args: argparse.Namespace) -> int:
    import csv

    from twin.study import TIMING_COLUMNS

    checked = differ = 0
    worst = 0.0
    for summary in sorted(args.a.glob("*/*/summary.json")):
        study, run_id = summary.parent.parent.name, summary.parent.name
        results = STUDIES / "results" / study / "results.csv"
        if not results.is_file():
            continue
        with open(results, newline="", encoding="utf-8") as f:
            row = next((r for r in csv.DictReader(f) if r["run_id"] == run_id), None)
        if row is None:
            continue
        flat = _flat(json.loads(summary.read_text()))
        diff = {k: _difference(v, row[k]) for k, v in flat.items() if k in row and k not in TIMING_COLUMNS}
        diff.pop("status", None)  # results.csv's status is the study's (ok / diverged / failed)
        far = {k: d for k, d in diff.items() if d > args.rtol}
        worst = max(worst, *(d for d in diff.values() if math.isfinite(d)), 0.0)
        checked += 1
        differ += bool(far)
        largest = max(diff.values(), default=0.0)
        verdict = "differs: " + ", ".join(sorted(far)[:6]) if far else f"within {largest:.1e}"
        print(f"{study}/{run_id}: {verdict}")
    print(
        f"{checked - differ} within {args.rtol:g} relative of the shipped results.csv, {differ} not, "
        f"of {checked}; largest relative difference {worst:.2e}"
    )
    return 1 if differ else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run a sample of the shipped studies' jobs")
    run.add_argument("out", type=Path)
    run.add_argument("--per-study", type=int, default=2)
    run.add_argument("--workers", type=int, default=2)
    run.set_defaults(func=cmd_run)
    cmp = sub.add_parser("compare", help="two samples, run by run")
    cmp.add_argument("a", type=Path)
    cmp.add_argument("b", type=Path)
    cmp.add_argument("--no-recording", action="store_true")
    cmp.add_argument(
        "--new-fields", action="store_true", help="a summary field that only B has is not a difference"
    )
    cmp.add_argument(
        "--skip-entity",
        action="append",
        default=[],
        metavar="ENTITY",
        help="a recording entity to leave out, e.g. /docs/scenario (the file's text: its comments)",
    )
    cmp.set_defaults(func=cmd_compare)
    shp = sub.add_parser("shipped", help="a sample against the shipped results.csv")
    shp.add_argument("a", type=Path)
    shp.add_argument("--rtol", type=float, default=1e-9, help="relative tolerance of every number")
    shp.set_defaults(func=cmd_shipped)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
