"""A study's results and report: ``DIR/results.csv`` (one row per run, collected from the run
directories), and from its rows per cell (case and grid values) statistics with 95 % Wilson
intervals, a comparison with published figures and matplotlib figures (``DIR/report.md``,
``DIR/cells.csv``, ``DIR/figures/*.png``)."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from twin.io.outputs import read_timeseries, write_atomic
from twin.scenario import ScenarioError
from twin.study.spec import Study, cell_text, flatten

Z95 = 1.959963984540054  # the two-sided 95 % normal quantile


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (``(nan, nan)`` for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # Clamped so that lo <= p <= hi holds in floating point too (at k = 0 and k = n the bounds
    # equal p only up to rounding).
    return min(max(0.0, centre - half), p), max(min(1.0, centre + half), p)


def _num(v: Any) -> float:
    """A results value as a float (missing, empty or null -> nan)."""
    if v is None or v == "":
        return math.nan
    if isinstance(v, str):
        if v in ("true", "false"):
            return float(v == "true")
        return float(v)
    return float(v)


def _truth(v: Any) -> bool:
    return v is True or v == "true" or v == "True"


def cell_stats(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The report's figures of one cell from its rows (rows of results.csv, as read or as built)."""
    ok = [r for r in rows if r.get("status") in FINISHED]
    n = len(ok)
    succ = sum(_truth(r.get("success")) for r in ok)
    lo, hi = wilson(succ, n)
    clear = np.array([_num(r.get("clearance_m")) for r in ok], dtype=float)
    clear = clear[np.isfinite(clear)]

    def mean(key: str) -> float:
        vals = np.array([_num(r.get(key)) for r in ok], dtype=float)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if vals.size else math.nan

    nmpc = np.array([_num(r.get("nmpc_ms.median")) for r in ok], dtype=float)
    nmpc = nmpc[np.isfinite(nmpc)]
    return {
        "runs": n,
        "failed": len(rows) - n,
        "successes": succ,
        "success_rate": succ / n if n else math.nan,
        "success_lo": lo,
        "success_hi": hi,
        "clearance_mean": float(clear.mean()) if clear.size else math.nan,
        "clearance_std": float(clear.std(ddof=1)) if clear.size > 1 else math.nan,
        "clearance_min": float(clear.min()) if clear.size else math.nan,
        "clearance_p5": float(np.percentile(clear, 5)) if clear.size else math.nan,
        "travelled_mean": mean("travelled_m"),
        "cross_track_mean": mean("cross_track_m.mean"),
        "collisions_mean": mean("collisions"),
        "collision_runs": int(sum(_num(r.get("collisions")) > 0 for r in ok)),
        "reached_goal": int(sum(_truth(r.get("reached_goal")) for r in ok)),
        "nmpc_median_ms": float(np.median(nmpc)) if nmpc.size else math.nan,
        "nmpc_failures": int(np.nansum([_num(r.get("nmpc_failures")) for r in ok])) if ok else 0,
    }


# Rows whose run finished (a diverged run is a finished, failed outcome; "failed" raised).
FINISHED = ("ok", "diverged")
STAT_COLUMNS = (
    "runs", "failed", "successes", "success_rate", "success_lo", "success_hi", "clearance_mean",
    "clearance_std", "clearance_min", "clearance_p5", "travelled_mean", "cross_track_mean",
    "collisions_mean", "collision_runs", "reached_goal", "nmpc_median_ms", "nmpc_failures",
)  # fmt: skip


def group_cells(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, tuple, list[dict]]]:
    """Rows grouped into (scenario, cell, rows), in the study's order (empty cells are left out).
    A cell is told apart by its case's label (a study with cases) and its grid values."""
    keys = study.cell_keys
    out = []
    for name in study.scenario_names:
        for cell in study.cells():
            want = [cell_text(v) for _, v in cell]
            members = [r for r in rows if r["scenario"] == name and [cell_text(r[k]) for k in keys] == want]
            if members:
                out.append((name, cell, members))
    return out


def _shown(v: Any) -> str:
    """A grid value as the report's tables show it: long values (an arm schedule) abridged to
    their size and a digest (the full value is in results.csv)."""
    text = cell_text(v)
    if len(text) <= 40:
        return text
    size = f"{len(v)} entries " if isinstance(v, (list, tuple)) else ""
    return f"{size}#{hashlib.sha256(text.encode()).hexdigest()[:6]}"


def _f(v: float, digits: int = 3) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"


def _pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{100 * v:.0f} %"


def _cell_label(cell: tuple, short: bool = True) -> str:
    return ", ".join(f"{k.rsplit('.', 1)[-1] if short else k}={_shown(v)}" for k, v in cell) or "-"


def write_report(study: Study, out: Path, rows: list[dict[str, Any]]) -> None:
    """Write ``report.md``, ``cells.csv`` and the figures from the results rows."""
    groups = group_cells(study, rows)
    stats = [(name, cell, cell_stats(members)) for name, cell, members in groups]
    keys = study.cell_keys  # "case" first with cases: its label stands for the case's keys

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["scenario", *keys, *STAT_COLUMNS])
    for name, cell, st in stats:
        w.writerow(
            [
                name,
                *(cell_text(v) for _, v in cell),
                *(str(st[c]) if isinstance(st[c], int) else repr(float(st[c])) for c in STAT_COLUMNS),
            ]
        )
    write_atomic(out / "cells.csv", buf.getvalue())

    figures = _figures(study, out, stats)
    total = len(study.runs())
    done = sum(s["runs"] + s["failed"] for _, _, s in stats)
    lines = [
        f"# Study `{study.name}`",
        "",
        study.description.strip() or "",
        "",
        f"Study file: `{study.source}`. Scenarios: {', '.join(study.scenario_names)}. "
        f"Seeds: {len(study.seeds)} ({_seed_text(study.seeds)}). Runs: {done} of {total} done.",
        "",
    ]
    if study.fixed:
        lines += ["Fixed: " + ", ".join(f"`{k} = {cell_text(v)}`" for k, v in study.fixed) + ".", ""]
    if study.cases:
        lines += [
            "Cases: "
            + "; ".join(
                f"`{label}`: " + (", ".join(f"`{k} = {_shown(v)}`" for k, v in keys) or "no change")
                for label, keys in study.cases
            )
            + ".",
            "",
        ]
    lines += [
        "Success: the goal reached with no safety violation; the interval is the 95 % Wilson score "
        "interval. Clearance: the run's minimum of centre distance minus both radii (m); mean, "
        "standard deviation, minimum and 5th percentile over the cell's runs. Travelled, "
        "cross-track (the run's mean) and collisions (safety-violation episodes): means per run. "
        "NMPC: the median of the runs' median solve times (this machine's wall clock).",
        "",
        "| scenario | " + " | ".join(k.rsplit(".", 1)[-1] for k in keys) + (" | " if keys else "")
        + "runs | success | 95 % CI | clearance mean | sd | min | p5 | travelled (m) | cross-track (m) "
        "| collisions | NMPC (ms) | failed |",
        "|---|" + "---|" * len(keys) + "---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, cell, st in stats:
        lines.append(
            f"| {name} | "
            + " | ".join(_shown(v) for _, v in cell)
            + (" | " if keys else "")
            + f"{st['runs']} | {st['successes']}/{st['runs']} ({_pct(st['success_rate'])}) | "
            f"{_pct(st['success_lo'])}-{_pct(st['success_hi'])} | {_f(st['clearance_mean'])} | "
            f"{_f(st['clearance_std'])} | {_f(st['clearance_min'])} | {_f(st['clearance_p5'])} | "
            f"{_f(st['travelled_mean'], 2)} | {_f(st['cross_track_mean'])} | "
            f"{_f(st['collisions_mean'], 2)} | "
            f"{_f(st['nmpc_median_ms'], 1)} | {st['failed']} |"
        )
    if study.references:
        lines += ["", f"## Against {study.reference_label}", ""]
        lines += [
            "| scenario | cell | success: theirs | ours (95 % CI) | clearance mean: theirs | ours | "
            "travelled: theirs | ours |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for ref in study.references:
            match = [
                (n, c, s)
                for n, c, s in stats
                if n == ref.scenario and all(cell_text(dict(c)[k]) == cell_text(v) for k, v in ref.where)
            ]
            st = match[0][2] if len(match) == 1 else None
            rv = ref.values
            ours_s = (
                f"{_pct(st['success_rate'])} ({_pct(st['success_lo'])}-{_pct(st['success_hi'])})"
                if st
                else "n/a"
            )
            lines.append(
                f"| {ref.scenario} | {_cell_label(ref.where)} | {_pct(rv.get('success_rate', math.nan))} | "
                f"{ours_s} | {_f(rv.get('clearance_m', math.nan))} | "
                f"{_f(st['clearance_mean']) if st else 'n/a'} | {_f(rv.get('travelled_m', math.nan), 2)} | "
                f"{_f(st['travelled_mean'], 2) if st else 'n/a'} |"
            )
    lines += _tracking_lines(out, groups)
    failed = [r for r in rows if r.get("status") == "failed"]
    if failed:
        lines += ["", "## Runs that raised", ""]
        lines += [f"- `{r['run_id']}`: {r.get('error', '')}" for r in failed[:50]]
        if len(failed) > 50:
            lines.append(f"- ... and {len(failed) - 50} more (results.csv)")
    if figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{p.stem}](figures/{p.name})" for p in figures]
    write_atomic(out / "report.md", "\n".join(lines) + "\n")


def run_tracking(run_dir: Path) -> list[dict[str, float]]:
    """How each obstacle was tracked in one run, from its ``timeseries.csv`` (one dict per
    obstacle): ``seen_m``, the vehicle-obstacle centre distance when its track first appears;
    ``seen_after_start_s``, the time from the obstacle starting to move to that (negative: seen
    while still standing); ``r_th_at_closest_m`` and ``r_th_max_m``, the robust radius at the
    closest approach and its maximum; ``blind_near_s``, the time within 2 m of the vehicle
    without a track. Empty for a run without obstacles or without a time series."""
    path = run_dir / "timeseries.csv"
    if not path.is_file():
        return []
    try:
        cols = read_timeseries(path)
    except ScenarioError:  # header only (a run that ended at once) or unreadable: no tracking
        return []
    t, x, y = cols["t"], cols["x"], cols["y"]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out = []
    i = 0
    while f"obs{i}_x" in cols:
        ox, oy = cols[f"obs{i}_x"], cols[f"obs{i}_y"]
        speed = np.hypot(cols[f"obs{i}_vx"], cols[f"obs{i}_vy"])
        tracked = np.isfinite(cols[f"obs{i}_x_est"])
        r_th = cols[f"obs{i}_r_th"]
        dist = np.hypot(x - ox, y - oy)
        closest = int(np.argmin(dist))
        seen = int(np.argmax(tracked)) if tracked.any() else None
        moving = int(np.argmax(speed > 0)) if (speed > 0).any() else None
        out.append(
            {
                "seen_m": float(dist[seen]) if seen is not None else math.nan,
                "seen_after_start_s": (
                    float(t[seen] - t[moving]) if seen is not None and moving is not None else math.nan
                ),
                "r_th_at_closest_m": float(r_th[closest]),
                "r_th_max_m": float(np.nanmax(r_th)) if np.isfinite(r_th).any() else math.nan,
                "blind_near_s": float(np.sum((dist < 2.0) & ~tracked) * dt),
            }
        )
        i += 1
    return out


def _median(values: list[float]) -> float:
    """The median of the finite values (nan when there are none, e.g. no track ever started)."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else math.nan


TRACKING_KEYS = ("seen_m", "seen_after_start_s", "r_th_at_closest_m", "r_th_max_m", "blind_near_s")


def _tracking_lines(out: Path, groups: list[tuple[str, tuple, list[dict]]]) -> list[str]:
    """The report's tracking table: per cell, medians over its runs' obstacles."""
    lines = []
    for name, cell, members in groups:
        finished = [r for r in members if r.get("status") in FINISHED]
        per = [o for r in finished for o in run_tracking(out / "runs" / r["run_id"])]
        if not per:
            continue
        med = {k: _median([o[k] for o in per]) for k in TRACKING_KEYS}
        lines.append(
            f"| {name} | {_cell_label(cell)} | {len(per)} | {_f(med['seen_m'], 2)} | "
            f"{_f(med['seen_after_start_s'], 1)} | {_f(med['r_th_at_closest_m'], 2)} | "
            f"{_f(med['r_th_max_m'], 2)} | {_f(med['blind_near_s'], 1)} |"
        )
    if not lines:
        return []
    return [
        "",
        "## Tracking (from the runs' time series)",
        "",
        "Medians over the cell's obstacles and runs: the vehicle-obstacle distance when the track "
        "first appears; the time from the obstacle starting to move to that (negative: seen while "
        "it stood still); r_th at the closest approach and its maximum; the time spent within 2 m "
        "of the vehicle with no track.",
        "",
        "| scenario | cell | obstacles | first seen at (m) | seen after start (s) | r_th at closest (m) "
        "| r_th max (m) | blind within 2 m (s) |",
        "|---|---|---|---|---|---|---|---|",
        *lines,
    ]


def _seed_text(seeds: tuple[int, ...]) -> str:
    if seeds == tuple(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    return ", ".join(map(str, seeds[:10])) + (" ..." if len(seeds) > 10 else "")


def _figures(study: Study, out: Path, stats: list[tuple[str, tuple, dict]]) -> list[Path]:
    """success.png and clearance.png: against the ``[report] x`` key, one curve per scenario,
    case and other grid values; without it, one bar per cell."""
    if not stats:
        return []
    from matplotlib.figure import Figure

    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    written = []
    x_key = study.x_key
    if x_key is not None:
        curves: dict[str, list[tuple[float, dict]]] = {}
        for name, cell, st in stats:
            rest = tuple((k, v) for k, v in cell if k != x_key)
            label = name + (f" ({_cell_label(rest)})" if rest else "")
            curves.setdefault(label, []).append((float(dict(cell)[x_key]), st))
        specs = [
            ("success", "success rate (95 % Wilson interval)"),
            ("clearance", "clearance (m): mean +- sd, minimum dotted"),
        ]
        for what, ylabel in specs:
            fig = Figure(figsize=(8.5, 5.0), dpi=120)
            ax = fig.add_subplot()
            for i, (label, pts) in enumerate(sorted(curves.items())):
                pts.sort(key=lambda p: p[0])
                xs = np.array([p[0] for p in pts])
                colour = f"C{i % 10}"
                style = "-" if "use_prior=true" in label or "use_prior" not in label else "--"
                if what == "success":
                    ys = np.array([p[1]["success_rate"] for p in pts])
                    lo = ys - np.array([p[1]["success_lo"] for p in pts])
                    hi = np.array([p[1]["success_hi"] for p in pts]) - ys
                    ax.errorbar(
                        xs, ys, yerr=[lo, hi], color=colour, ls=style, marker="o", capsize=3, label=label
                    )
                else:
                    ys = np.array([p[1]["clearance_mean"] for p in pts])
                    sd = np.nan_to_num(np.array([p[1]["clearance_std"] for p in pts]))
                    ax.errorbar(xs, ys, yerr=sd, color=colour, ls=style, marker="o", capsize=3, label=label)
                    ax.plot(xs, [p[1]["clearance_min"] for p in pts], color=colour, ls=":", lw=1)
            if what == "success":
                ax.set_ylim(-0.03, 1.03)
            else:
                ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlabel(x_key)
            ax.set_ylabel(ylabel)
            ax.set_title(
                f"{study.name}: {what} against {x_key.rsplit('.', 1)[-1]} ({len(study.seeds)} seeds a point)"
            )
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
            fig.tight_layout()
            path = fig_dir / f"{what}.png"
            _save(fig, path)
            written.append(path)
        return written
    labels = [f"{name} {_cell_label(cell)}" for name, cell, _ in stats]
    ypos = np.arange(len(stats))
    height = max(3.0, 0.35 * len(stats) + 1.5)
    fig = Figure(figsize=(9.0, height), dpi=120)
    ax = fig.add_subplot()
    rates = np.array([s["success_rate"] for _, _, s in stats])
    err = [
        rates - np.array([s["success_lo"] for _, _, s in stats]),
        np.array([s["success_hi"] for _, _, s in stats]) - rates,
    ]
    ax.barh(ypos, rates, xerr=err, capsize=3, color="C0", alpha=0.8)
    ax.set_yticks(ypos, labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.05)
    ax.set_xlabel("success rate (95 % Wilson interval)")
    ax.set_title(f"{study.name}: success per cell ({len(study.seeds)} seeds)")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    path = fig_dir / "success.png"
    _save(fig, path)
    written.append(path)
    fig = Figure(figsize=(9.0, height), dpi=120)
    ax = fig.add_subplot()
    means = np.array([s["clearance_mean"] for _, _, s in stats])
    sds = np.nan_to_num(np.array([s["clearance_std"] for _, _, s in stats]))
    ax.barh(ypos, means, xerr=sds, capsize=3, color="C1", alpha=0.8)
    ax.plot([s["clearance_min"] for _, _, s in stats], ypos, "k|", ms=10, label="minimum")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(ypos, labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("clearance (m): mean +- sd, | minimum")
    ax.set_title(f"{study.name}: clearance per cell")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = fig_dir / "clearance.png"
    _save(fig, path)
    written.append(path)
    return written


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(path, buf.getvalue())


# ------------------------------------------------------------------------------------ results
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
            for k, v in flatten(summary).items():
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
    write_report(study, out, rows)
    return rows


def read_results(path: str | Path) -> list[dict[str, str]]:
    """``results.csv`` as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
