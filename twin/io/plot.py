"""The paper's figures from one run's output directory (``twin plot DIR``).

    twin plot DIR

reads ``DIR/timeseries.csv`` (and ``DIR/summary.json`` when present, for the title) as
``twin run`` writes them and writes PNGs into ``DIR/figures/``:

=========================  =============  ==========================================================
file                       paper          what
=========================  =============  ==========================================================
``path.png``               Figs. 4 / 9    path, truth and measured track, obstacles' true and
                                          estimated tracks, the closest approach to each obstacle
``velocity.png``           Fig. 6a-c      u, v, r: truth against the ESO estimate
``disturbance.png``        Fig. 6d-f      tau_du, tau_dv, tau_dr: truth against the ESO estimate
``input.png``              Figs. 7, 10b   commanded f_u, f_r (Fig. 7) and the fin frequencies (10b)
``obstacle_velocity.png``  Fig. 8         each obstacle's vx, vy: truth against the Kalman estimate
``clearance.png``                         clearance to each obstacle and its robust radius r_th
``cross_track.png``                       signed cross-track error
=========================  =============  ==========================================================

The two obstacle figures are written only when the run has obstacles (``obs{i}_x`` columns).
Figures are built with :class:`matplotlib.figure.Figure` (no pyplot, no global state) and
rendered by Agg.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from twin.io.outputs import check_output_path, read_timeseries
from twin.scenario import ScenarioError

DPI = 120
#: The paper's collision radii (m): vehicle 0.3, obstacle expanded (safety) radius 0.5.
DEFAULT_VEHICLE_RADIUS_M = 0.3
DEFAULT_SAFETY_RADIUS_M = 0.5

#: Every figure ``plot_run`` can write, in the order it returns them.
FIGURE_NAMES = (
    "path.png",
    "velocity.png",
    "disturbance.png",
    "input.png",
    "obstacle_velocity.png",
    "clearance.png",
    "cross_track.png",
)
OBSTACLE_FIGURES = frozenset({"obstacle_velocity.png", "clearance.png"})

BASE_COLUMNS = (
    "t",
    "x", "y", "x_meas", "y_meas",
    "u", "v", "r", "u_hat", "v_hat", "r_hat",
    "tau_du", "tau_dv", "tau_dr", "tau_du_hat", "tau_dv_hat", "tau_dr_hat",
    "x_ref", "y_ref", "cross_track",
    "f_u", "f_r", "fin_left_hz", "fin_right_hz",
)  # fmt: skip
OBSTACLE_KEYS = ("x", "y", "vx", "vy", "x_est", "y_est", "vx_est", "vy_est", "r_th", "clearance")
_OBS_X = re.compile(r"obs(\d+)_x")

TRUTH_STYLE = {"color": "black", "lw": 1.4}
ESTIMATE_STYLE = {"color": "tab:orange", "lw": 1.2, "ls": "--"}


@dataclass(frozen=True)
class RunData:
    """One run's time series and what the figures need from its summary.

    ``cols`` maps each CSV column to its values (one per control cycle; NaN where the
    controller had no estimate yet). Radii are in m; the ``*_source`` fields say where each came
    from (summary.json, the paper's default, or inferred from the clearance column).
    """

    run_dir: Path
    cols: dict[str, np.ndarray]
    obstacles: tuple[int, ...]
    scenario: str
    seed: str
    vehicle_radius_m: float
    vehicle_radius_source: str
    safety_radii_m: tuple[float, ...]
    safety_radii_source: tuple[str, ...]

    @property
    def title(self) -> str:
        """``<scenario>, seed <n>``: the first line of every figure's title."""
        return f"{self.scenario}, seed {self.seed}"


def _read_summary(path: Path) -> dict:
    """summary.json as a dict, or {} when there is none. Raises ScenarioError if unreadable."""
    if not path.exists():
        return {}
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScenarioError(f"{path}: not a readable JSON file: {str(exc).splitlines()[0]}") from None
    if not isinstance(summary, dict):
        raise ScenarioError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    return summary


def _positive(value: object) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value)
    return None


def _radii(
    summary: dict, cols: dict[str, np.ndarray], obstacles: tuple[int, ...]
) -> tuple[float, str, tuple[float, ...], tuple[str, ...]]:
    """Vehicle radius and per-obstacle safety radii (m), each with where it came from.

    From summary.json when it has them (``vehicle_radius_m``; ``safety_radii_m`` [one per
    obstacle] or ``obstacles`` [{``safety_radius_m``}]). Otherwise the vehicle's is the paper's
    0.3 m and each obstacle's is what its ``obs{i}_clearance`` column implies (centre distance
    minus clearance minus the vehicle's), or the paper's 0.5 m where the column cannot tell.
    """
    r_v = _positive(summary.get("vehicle_radius_m"))
    v_src = "summary.json"
    if r_v is None:
        r_v, v_src = DEFAULT_VEHICLE_RADIUS_M, "paper's default"
    listed = summary.get("safety_radii_m")
    if not isinstance(listed, list) and isinstance(summary.get("obstacles"), list):
        listed = [o.get("safety_radius_m") if isinstance(o, dict) else None for o in summary["obstacles"]]
    given = (
        [_positive(v) for v in listed] if isinstance(listed, list) and len(listed) == len(obstacles) else []
    )
    radii, sources = [], []
    for n, i in enumerate(obstacles):
        if given and given[n] is not None:
            radii.append(given[n])
            sources.append("summary.json")
            continue
        dist = np.hypot(cols["x"] - cols[f"obs{i}_x"], cols["y"] - cols[f"obs{i}_y"])
        both = dist - cols[f"obs{i}_clearance"] - r_v
        both = both[np.isfinite(both)]
        r = float(np.median(both)) if both.size else math.nan
        if math.isfinite(r) and r > 0:
            radii.append(round(r, 3))
            sources.append("from clearance")
        else:
            radii.append(DEFAULT_SAFETY_RADIUS_M)
            sources.append("paper's default")
    return r_v, v_src, tuple(radii), tuple(sources)


def load_run(run_dir: str | Path) -> RunData:
    """Read and check one run's output directory. Raises ScenarioError (one line) on bad input."""
    if str(run_dir).strip() == "":
        raise ScenarioError(f"DIR {str(run_dir)!r}: must name a run's output directory (it is empty)")
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ScenarioError(f"{run_dir}: no such directory")
    if not run_dir.is_dir():
        raise ScenarioError(f"{run_dir}: not a directory (expected a `twin run` output directory)")
    csv_path = run_dir / "timeseries.csv"
    if not csv_path.is_file():
        raise ScenarioError(f"{run_dir}: no timeseries.csv (run `twin run` first)")
    cols = read_timeseries(csv_path)
    missing = [name for name in BASE_COLUMNS if name not in cols]
    obstacles = tuple(sorted(int(m.group(1)) for name in cols if (m := _OBS_X.fullmatch(name))))
    missing += [f"obs{i}_{k}" for i in obstacles for k in OBSTACLE_KEYS if f"obs{i}_{k}" not in cols]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ScenarioError(f"{csv_path}: missing column {missing[0]!r}{more}")
    if not np.all(np.isfinite(cols["t"])):
        bad = int(np.flatnonzero(~np.isfinite(cols["t"]))[0]) + 2
        raise ScenarioError(f"{csv_path} line {bad}: column 't' is not finite")
    summary = _read_summary(run_dir / "summary.json")
    scenario = str(summary.get("scenario") or run_dir.resolve().name)
    seed = summary.get("seed")
    r_v, v_src, radii, sources = _radii(summary, cols, obstacles)
    return RunData(
        run_dir=run_dir,
        cols=cols,
        obstacles=obstacles,
        scenario=scenario,
        seed="n/a" if seed is None else str(seed),
        vehicle_radius_m=r_v,
        vehicle_radius_source=v_src,
        safety_radii_m=radii,
        safety_radii_source=sources,
    )


def closest_approach(run: RunData, i: int) -> tuple[int, float]:
    """Row index and clearance (m) of the closest approach to obstacle ``i``.

    The minimum of ``obs{i}_clearance``; where that column has no value, of the centre
    distance minus both radii.
    """
    c = run.cols
    clearance = c[f"obs{i}_clearance"]
    if not np.any(np.isfinite(clearance)):
        dist = np.hypot(c["x"] - c[f"obs{i}_x"], c["y"] - c[f"obs{i}_y"])
        clearance = dist - run.vehicle_radius_m - run.safety_radii_m[run.obstacles.index(i)]
    if not np.any(np.isfinite(clearance)):
        return -1, math.nan
    k = int(np.nanargmin(clearance))
    return k, float(clearance[k])


def _figure(
    run: RunData, what: str, rows: int, height_in: float = 6.5, width_in: float = 8.0
) -> tuple[Figure, list]:
    """A figure with ``rows`` stacked axes sharing t, titled with the run and ``what`` (size in inches)."""
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0].tolist()
    fig.suptitle(f"{run.title}: {what}")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    return fig, axes


def _truth_vs_estimate(run: RunData, what: str, panels: tuple[tuple[str, str, str], ...]) -> Figure:
    fig, axes = _figure(run, what, len(panels))
    t = run.cols["t"]
    for ax, (truth, est, label) in zip(axes, panels, strict=True):
        ax.plot(t, run.cols[truth], label="truth", **TRUTH_STYLE)
        ax.plot(t, run.cols[est], label="ESO estimate", **ESTIMATE_STYLE)
        ax.set_ylabel(label)
        ax.legend(loc="best", fontsize="small")
    return fig


def _obstacle_color(n: int) -> str:
    return f"C{(n + 2) % 10}"  # C0/C1 are the vehicle's


def _path_figure(run: RunData) -> Figure:
    c = run.cols
    fig = Figure(figsize=(9.0, 9.0), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    ax.plot(c["x_ref"], c["y_ref"], color="0.55", lw=3.0, alpha=0.6, label="path (closest point)")
    ax.plot(c["x_meas"], c["y_meas"], ".", color="tab:blue", ms=2.0, alpha=0.5, label="vehicle measured")
    ax.plot(c["x"], c["y"], color="black", lw=1.4, label="vehicle truth")
    finite = np.flatnonzero(np.isfinite(c["x"]) & np.isfinite(c["y"]))
    if finite.size:
        ax.plot(c["x"][finite[0]], c["y"][finite[0]], "o", color="black", ms=6, label="start")
        ax.plot(c["x"][finite[-1]], c["y"][finite[-1]], "s", color="black", ms=6, label="end")
    r_v = run.vehicle_radius_m
    vehicle_label = f"vehicle at closest approach, r {r_v:.2f} m ({run.vehicle_radius_source})"
    for n, i in enumerate(run.obstacles):
        col = _obstacle_color(n)
        ax.plot(c[f"obs{i}_x"], c[f"obs{i}_y"], color=col, lw=1.6, label=f"obstacle {i} truth")
        ax.plot(
            c[f"obs{i}_x_est"], c[f"obs{i}_y_est"], color=col, lw=1.2, ls="--", label=f"obstacle {i} Kalman"
        )
        k, clear = closest_approach(run, i)
        if k < 0:
            continue
        vx, vy, ox, oy = c["x"][k], c["y"][k], c[f"obs{i}_x"][k], c[f"obs{i}_y"][k]
        ax.add_patch(
            Circle(
                (vx, vy),
                r_v,
                fill=False,
                color="black",
                lw=1.2,
                gid=f"closest{i}_vehicle",
                label=vehicle_label,
            )
        )
        vehicle_label = "_nolegend_"  # one legend entry for all the vehicle's circles
        r_s = run.safety_radii_m[n]
        safety = f"obstacle {i} at closest approach, safety r {r_s:.2f} m ({run.safety_radii_source[n]})"
        ax.add_patch(
            Circle(
                (ox, oy),
                r_s,
                facecolor=col,
                alpha=0.25,
                edgecolor=col,
                lw=1.2,
                gid=f"closest{i}_obstacle",
                label=safety,
            )
        )
        ax.plot([vx, ox], [vy, oy], ":", color=col, lw=1.0)
        ax.annotate(
            f"{i}: t {c['t'][k]:.1f} s\nclearance {clear:.2f} m",
            ((vx + ox) / 2, (vy + oy) / 2),
            xytext=(8, 0),
            textcoords="offset points",
            fontsize="x-small",
            color=col,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": col, "alpha": 0.8},
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{run.title}: path" + (" and obstacles" if run.obstacles else ""))
    fig.legend(loc="outside lower center", ncols=2, fontsize="small")
    return fig


def _input_figure(run: RunData) -> Figure:
    c = run.cols
    fig, axes = _figure(run, "commanded input and fin frequencies", 3)
    t = c["t"]
    axes[0].plot(t, c["f_u"], color="tab:blue", label="f_u")
    axes[0].set_ylabel("surge force f_u (N)")
    axes[1].plot(t, c["f_r"], color="tab:red", label="f_r")
    axes[1].set_ylabel("yaw moment f_r (N m)")
    axes[2].plot(t, c["fin_left_hz"], color="tab:green", label="left fin")
    axes[2].plot(t, c["fin_right_hz"], color="tab:purple", ls="--", label="right fin")
    axes[2].set_ylabel("fin frequency (Hz)")
    for ax in axes:
        ax.legend(loc="best", fontsize="small")
    return fig


def _obstacle_velocity_figure(run: RunData) -> Figure:
    c = run.cols
    fig, axes = _figure(run, "obstacle velocity, truth vs Kalman estimate", 2, width_in=9.5)
    t = c["t"]
    for n, i in enumerate(run.obstacles):
        col = _obstacle_color(n)
        for ax, k in zip(axes, ("vx", "vy"), strict=True):
            ax.plot(t, c[f"obs{i}_{k}"], color=col, lw=1.4, label=f"obstacle {i} truth")
            ax.plot(t, c[f"obs{i}_{k}_est"], color=col, lw=1.2, ls="--", label=f"obstacle {i} Kalman")
    axes[0].set_ylabel("vx (m/s)")
    axes[1].set_ylabel("vy (m/s)")
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    return fig


def _clearance_figure(run: RunData) -> Figure:
    c = run.cols
    fig, axes = _figure(run, "clearance and robust safety radius", 2, width_in=9.5)
    t = c["t"]
    axes[0].axhline(0.0, color="black", lw=1.0, ls="--", label="zero (safety circles touch)")
    for n, i in enumerate(run.obstacles):
        col = _obstacle_color(n)
        axes[0].plot(t, c[f"obs{i}_clearance"], color=col, lw=1.4, label=f"obstacle {i}")
        k, clear = closest_approach(run, i)
        if k >= 0:
            axes[0].plot(t[k], clear, "v", color=col, ms=7, label=f"min {clear:.3f} m at t {t[k]:.1f} s")
        axes[1].plot(t, c[f"obs{i}_r_th"], color=col, lw=1.4, label=f"obstacle {i}")
    axes[0].set_ylabel("clearance (m)")
    axes[1].set_ylabel("r_th (m)")
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    return fig


def _cross_track_figure(run: RunData) -> Figure:
    c = run.cols
    fig, axes = _figure(run, "cross-track error", 1, height_in=4.6)
    ax = axes[0]
    e = c["cross_track"]
    ax.axhline(0.0, color="0.4", lw=0.8)
    good = e[np.isfinite(e)]
    stats = (
        f" (mean |e| {np.mean(np.abs(good)):.3f} m, max |e| {np.max(np.abs(good)):.3f} m)"
        if good.size
        else ""
    )
    ax.plot(c["t"], e, color="black", lw=1.3, label="cross-track, + = left of path" + stats)
    for n, i in enumerate(run.obstacles):
        k, _ = closest_approach(run, i)
        if k >= 0:
            ax.axvline(
                c["t"][k], color=_obstacle_color(n), ls=":", lw=1.2, label=f"closest approach to obstacle {i}"
            )
    ax.set_ylabel("cross-track error (m)")
    fig.legend(loc="outside lower center", ncols=2, fontsize="small")
    return fig


def build_figures(run: RunData) -> list[tuple[str, Figure]]:
    """Every figure for this run, as (file name, figure), in ``FIGURE_NAMES`` order."""
    out: list[tuple[str, Figure]] = [("path.png", _path_figure(run))]
    out.append(
        (
            "velocity.png",
            _truth_vs_estimate(
                run,
                "velocity, truth vs ESO estimate",
                (
                    ("u", "u_hat", "surge u (m/s)"),
                    ("v", "v_hat", "sway v (m/s)"),
                    ("r", "r_hat", "yaw rate r (rad/s)"),
                ),
            ),
        )
    )
    out.append(
        (
            "disturbance.png",
            _truth_vs_estimate(
                run,
                "disturbance, truth vs ESO estimate",
                (
                    ("tau_du", "tau_du_hat", "tau_du (N)"),
                    ("tau_dv", "tau_dv_hat", "tau_dv (N)"),
                    ("tau_dr", "tau_dr_hat", "tau_dr (N m)"),
                ),
            ),
        )
    )
    out.append(("input.png", _input_figure(run)))
    if run.obstacles:
        out.append(("obstacle_velocity.png", _obstacle_velocity_figure(run)))
        out.append(("clearance.png", _clearance_figure(run)))
    out.append(("cross_track.png", _cross_track_figure(run)))
    return out


def plot_run(run_dir: str | Path) -> list[Path]:
    """Read run_dir/timeseries.csv (and run_dir/summary.json if present, for title/seed/scenario)
    and write the paper's figures as PNGs into run_dir/figures/; return the written paths in a
    fixed order.

    The order is ``FIGURE_NAMES``; without obstacles ``obstacle_velocity.png`` and
    ``clearance.png`` are not written (and an earlier run's copies are removed). Bad input
    raises :class:`ScenarioError` with one line and writes nothing; each PNG is written under
    a temporary name and renamed, so no half-written figure is ever left.
    """
    run = load_run(run_dir)
    out_dir = run.run_dir / "figures"
    check_output_path(out_dir, FIGURE_NAMES, "DIR/figures")  # a file or directory in the way
    figures = build_figures(run)
    written: list[Path] = []
    try:
        out_dir.mkdir(exist_ok=True)
        for name, fig in figures:
            fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.", suffix=".png")
            try:
                with os.fdopen(fd, "wb") as f:
                    fig.savefig(f, format="png", dpi=DPI)
                os.chmod(tmp, 0o644)  # mkstemp makes it private; figures are for sharing
                os.replace(tmp, out_dir / name)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            written.append(out_dir / name)
        for name in OBSTACLE_FIGURES - {name for name, _ in figures}:
            (out_dir / name).unlink(missing_ok=True)  # a stale copy from a run with obstacles
    except OSError as exc:
        raise ScenarioError(f"{out_dir}: cannot write figures: {exc.strerror or exc}") from None
    return written


def cmd_plot(args: argparse.Namespace) -> int:
    """``twin plot DIR``: write DIR's figures, print one line per figure; returns 0."""
    for path in plot_run(args.dir):
        print(f"wrote {path}")
    return 0
