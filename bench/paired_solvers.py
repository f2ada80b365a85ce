"""Two solvers' closed loops (or two values of any key), paired by seed: is there a difference?

    python bench/paired_solvers.py RESULTS.csv [--a ipopt] [--b sqp_codegen]
    python bench/paired_solvers.py A_RESULTS.csv --against B_RESULTS.csv [--a ipopt] [--b sqp_codegen]
    python bench/paired_solvers.py RESULTS.csv --key controller.degraded_mode --a stop --b avoid

Reads a study's results.csv with a ``controller.solver`` column (e.g.
scenarios/studies/solver_default.toml's; ``--key`` names another grid key) and pairs the runs of
solvers A and B by scenario, case and seed. With ``--against``, the two files are one study
measured twice, with solver A and with solver B: its runs are paired by run id (scenario, cell
and seed) and grouped by scenario and cell. Per group and over all of them it prints:

* success: the runs each solver succeeds in, and the discordant pairs (A only, B only) with
  McNemar's exact two-sided p-value (a binomial test on the discordant pairs);
* minimum clearance (m) and mean cross-track error (m): the mean paired difference B - A with
  its 95 % interval (Student's t on the paired differences), over the pairs where both runs
  have the figure.

"No difference" here means every interval contains 0 (or lies within 1e-6 m of it: rounding) and
no McNemar p-value is below 0.05.
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from scipy import stats

# Paired differences within a micrometre are the two solvers' optima agreeing to rounding (the
# generated SQP gives IPOPT's optimum to about 1e-7): an interval inside it is no difference.
ROUNDING_M = 1e-6
FIGURES = (("clearance_m", "clearance (m)"), ("cross_track_m.mean", "cross-track mean (m)"))


def _read(path: Path) -> list[dict]:
    from twin.study import read_results

    return read_results(path)


def _num(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _flag(v: object) -> bool:
    return str(v).strip().lower() in ("true", "1", "1.0")


def interval(diffs: list[float]) -> tuple[float, float, float]:
    """Mean of the paired differences and its 95 % interval (Student's t)."""
    n = len(diffs)
    mean = sum(diffs) / n
    if n < 2:
        return mean, math.nan, math.nan
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    half = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def mcnemar(a_only: int, b_only: int) -> float:
    """McNemar's exact two-sided p-value for the discordant pair counts."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    return float(stats.binomtest(min(a_only, b_only), n, 0.5).pvalue)


def compare(rows: list[dict], a: str, b: str, key: str = "controller.solver") -> dict[str, dict]:
    """Per scenario (and case, in a study with cases; and "all"): the pairs' success counts and
    paired differences, A and B being two values of the column ``key``."""
    runs: dict[tuple[str, int], dict[str, dict]] = defaultdict(dict)
    for r in rows:
        group = r["scenario"] + (f" {r['case']}" if r.get("case") else "")
        runs[(group, int(float(r["seed"])))][r[key]] = r
    groups: dict[str, list[tuple[dict, dict]]] = defaultdict(list)
    for (group, _), by in sorted(runs.items()):
        if a in by and b in by:
            groups[group].append((by[a], by[b]))
            groups["all"].append((by[a], by[b]))
    out = {}
    for name, pairs in groups.items():
        sa = sum(_flag(x["success"]) for x, _ in pairs)
        sb = sum(_flag(y["success"]) for _, y in pairs)
        a_only = sum(_flag(x["success"]) and not _flag(y["success"]) for x, y in pairs)
        b_only = sum(_flag(y["success"]) and not _flag(x["success"]) for x, y in pairs)
        res = {"pairs": len(pairs), "success": (sa, sb), "discordant": (a_only, b_only)}
        res["mcnemar_p"] = mcnemar(a_only, b_only)
        for key, _ in FIGURES:
            d = [_num(y[key]) - _num(x[key]) for x, y in pairs]
            d = [v for v in d if math.isfinite(v)]
            res[key] = interval(d) if d else (math.nan, math.nan, math.nan)
        out[name] = res
    return out


def pair_files(rows_a: list[dict], rows_b: list[dict], a: str, b: str) -> list[dict]:
    """Two measurements of one study as one set of rows with a ``controller.solver`` column: the
    runs in both, the scenario column naming the cell (the run id without its seed)."""
    ids = {r["run_id"] for r in rows_a} & {r["run_id"] for r in rows_b}
    out = []
    for rows, solver in ((rows_a, a), (rows_b, b)):
        for r in rows:
            if r["run_id"] in ids:
                cell = r["run_id"].rsplit(".seed", 1)[0]
                out.append({**r, "scenario": cell, "case": "", "controller.solver": solver})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("--against", type=Path, help="the same study's results.csv with solver B")
    parser.add_argument("--a", default="ipopt", help="the reference solver")
    parser.add_argument("--b", default="sqp_codegen", help="the solver compared with it")
    parser.add_argument("--key", default="controller.solver", help="the column whose values A and B are")
    args = parser.parse_args()
    rows = _read(args.results)
    if args.against is not None:
        rows = pair_files(rows, _read(args.against), args.a, args.b)
    table = compare(rows, args.a, args.b, "controller.solver" if args.against is not None else args.key)
    print(f"| scenario | pairs | success {args.a} / {args.b} | discordant | McNemar p | ", end="")
    print(" | ".join(f"{label}: {args.b} - {args.a}, 95 % interval" for _, label in FIGURES) + " |")
    print("|---|---|---|---|---|" + "---|" * len(FIGURES))
    verdict = True
    for name, r in sorted(table.items(), key=lambda kv: (kv[0] == "all", kv[0])):
        cells = []
        for key, _ in FIGURES:
            m, lo, hi = r[key]
            cells.append(f"{m:+.4f} [{lo:+.4f}, {hi:+.4f}]")
            verdict &= not (lo > ROUNDING_M or hi < -ROUNDING_M)
        verdict &= r["mcnemar_p"] >= 0.05
        sa, sb = r["success"]
        da, db = r["discordant"]
        print(
            f"| {name} | {r['pairs']} | {sa} / {sb} | {da} / {db} | {r['mcnemar_p']:.3f} | "
            + " | ".join(cells)
            + " |"
        )
    print(f"\nno difference at 95 %: {'yes' if verdict else 'no'}")


if __name__ == "__main__":
    main()
