"""NMPC solve times: "ipopt" (the reference) against the fast solvers on the same problems.

    python bench/bench_nmpc.py [SCENARIO.toml] [--seed N] [--nc 1 5 25] [--solvers ...]

A closed loop of the scenario (ideal sensors, IPOPT) is run once per Nc and every solve()
call's arguments recorded; then every solver replays that sequence in this process, each
warm-started from its own previous solution as in a closed loop, the solvers interleaved
problem by problem so that they share the machine's state (other jobs, clocks). Per solve
(``NmpcResult.solve_time_s``: the whole ``Nmpc.solve``, parameter packing included): median,
p95, p99 and max, IPOPT's time over each one's, and the largest |u - u_ipopt|.
"sqp_codegen" is compiled into a fresh temporary cache first, so its compile time is
measured too (``--cache DIR`` reuses one; Nc = 25 compiles for minutes).

Targets (Nc = 1): median <= 0.25 ms, p99 <= 1 ms, >= 8x faster than IPOPT in the same run,
|u - u_ipopt| <= 1e-6 (relative above 1 N).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

IDEAL = {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"'}


def record(scenario: str | Path, seed: int = 0, nc: int = 1) -> tuple[list[tuple], object]:
    """The solve() arguments of one closed loop (ideal sensors, IPOPT), and its AutopilotConfig."""
    from twin.run.loop import ClosedLoop
    from twin.scenario import load_scenario

    sc = load_scenario(scenario, {**IDEAL, "controller.nc": str(nc), "controller.solver": '"ipopt"'})
    loop = ClosedLoop(sc, seed=seed)
    mpc = loop.controller.nmpc
    calls: list[tuple] = []
    solve = mpc.solve

    def recording(*args):
        calls.append(tuple(a if isinstance(a, bool) else np.array(a, dtype=float, copy=True) for a in args))
        return solve(*args)

    mpc.solve = recording
    loop.run()
    return calls, loop.controller.config


def replay(calls: list[tuple], config, solvers: list[str]) -> dict[str, dict]:
    """Every solver on the recorded sequence, interleaved problem by problem."""
    from controllers import nmpc_codegen
    from controllers.nmpc import Nmpc

    mpcs, build_s, compile_s = {}, {}, {}
    for s in solvers:
        n_builds = len(nmpc_codegen.BUILDS)
        t0 = time.perf_counter()
        mpcs[s] = Nmpc(replace(config.nmpc, solver=s), config.model, config.fins)
        build_s[s] = time.perf_counter() - t0
        compile_s[s] = sum(t for _, t in nmpc_codegen.BUILDS[n_builds:])
        mpcs[s].reset()
    out = {s: {"t": [], "u": [], "it": [], "ok": []} for s in solvers}
    for args in calls:
        for s in solvers:
            r = mpcs[s].solve(*args)
            o = out[s]
            o["t"].append(r.solve_time_s)
            o["u"].append(r.u)
            o["it"].append(r.iterations)
            o["ok"].append(r.success)
    ref = np.array(out[solvers[0]]["u"])
    stats = {}
    for s in solvers:
        t = np.array(out[s]["t"]) * 1e3
        u = np.array(out[s]["u"])
        stats[s] = {
            "n": len(t),
            "median_ms": float(np.median(t)),
            "p95_ms": float(np.percentile(t, 95)),
            "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()),
            "iters_mean": float(np.mean(out[s]["it"])),
            "iters_max": int(np.max(out[s]["it"])),
            "failures": int(len(t) - np.sum(out[s]["ok"])),
            "max_du": float(np.abs(u - ref).max()),
            "max_du_rel": float((np.abs(u - ref) / np.maximum(1.0, np.abs(ref))).max()),
            "build_s": build_s[s],
            "compile_s": compile_s[s],
        }
    return stats


def table(stats: dict[str, dict], title: str) -> str:
    ref = next(iter(stats.values()))
    lines = [
        title,
        f"{'solver':12s} {'median':>8s} {'p95':>8s} {'p99':>8s} {'max':>8s}   {'x med':>6s} {'x p99':>6s}"
        f" {'iters':>5s} {'fails':>5s} {'|du| max':>9s} {'build s':>8s} {'compile s':>9s}",
    ]
    for s, st in stats.items():
        lines.append(
            f"{s:12s} {st['median_ms']:8.3f} {st['p95_ms']:8.3f} {st['p99_ms']:8.3f} {st['max_ms']:8.3f}"
            f"   {ref['median_ms'] / st['median_ms']:6.1f} {ref['p99_ms'] / st['p99_ms']:6.1f}"
            f" {st['iters_mean']:5.2f} {st['failures']:5d} {st['max_du']:9.1e} {st['build_s']:8.2f}"
            f" {st['compile_s']:9.2f}"
        )
    lines.append("(ms per solve, the whole Nmpc.solve; x: IPOPT's time over this one's; |du|: vs IPOPT's u)")
    return "\n".join(lines)


def run(
    scenario: str | Path = ROOT / "scenarios" / "paper_curve_2obs.toml",
    seed: int = 0,
    ncs: tuple[int, ...] = (1,),
    solvers: tuple[str, ...] | None = None,
    cache: str | None = None,
) -> dict[int, dict[str, dict]]:
    """Record and replay for each Nc; print a table each; return the statistics (solvers by
    default: ipopt, sqp, sqp_codegen)."""
    tmp = None
    if cache is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-nmpc-cache-")
        cache = tmp.name
    if cache is not None:
        os.environ["UBVMS_CACHE_DIR"] = cache
    results = {}
    try:
        for nc in ncs:
            chosen = list(solvers or ("ipopt", "sqp", "sqp_codegen"))
            t0 = time.perf_counter()
            calls, config = record(scenario, seed, nc)
            rec_s = time.perf_counter() - t0
            stats = replay(calls, config, chosen)
            results[nc] = stats
            name = Path(scenario).stem
            print(
                table(
                    stats,
                    f"\n{name} seed {seed}, Np {config.nmpc.horizon}, Nc {nc}, {config.nmpc.max_obstacles} "
                    f"obstacle slots: {len(calls)} solves (recorded in {rec_s:.1f} s)",
                )
            )
            if nc == 1 and "sqp_codegen" in stats:
                st, ip = stats["sqp_codegen"], stats[chosen[0]]
                ratio = ip["median_ms"] / st["median_ms"]
                print(
                    f"targets sqp_codegen: median {st['median_ms']:.3f} ms (<= 0.25) "
                    f"p99 {st['p99_ms']:.3f} ms (<= 1) {ratio:.1f}x IPOPT (>= 8) "
                    f"|du| {st['max_du_rel']:.1e} (<= 1e-6 rel.)"
                )
    finally:
        if tmp is not None:
            tmp.cleanup()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper_curve_2obs.toml"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--nc", type=int, nargs="+", default=[1], help="Nc values (default 1)")
    parser.add_argument("--solvers", nargs="+", default=None, help="default: ipopt sqp sqp_codegen")
    parser.add_argument("--cache", default=None, help="compiled-library cache (default: a fresh temporary)")
    args = parser.parse_args()
    if args.solvers and args.solvers[0] != "ipopt":
        parser.error("the first solver is the reference: ipopt")
    run(args.scenario, args.seed, tuple(args.nc), tuple(args.solvers) if args.solvers else None, args.cache)


if __name__ == "__main__":
    main()
