"""The degraded mode's runs side by side: one seed of a case, stopped and still avoiding.

    python bench/degraded_figure.py STUDY_DIR [--seed 1000] [--cases camera_blackout_10s solver_iter_3]
                                    [--out docs/figures/degraded_mode.png]

Reads the time series of scenarios/studies/degraded_mode.toml's runs (``twin study ... --out
STUDY_DIR``) and draws, for each case, the clearance to the nearest obstacle and the true surge
speed over time, with ``controller.degraded_mode`` = stop and = avoid on the same seed; a
camera blackout's window is shaded. A clearance below 0 is a collision.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def series(run: Path) -> dict[str, np.ndarray]:
    """A run's timeseries.csv, column by column."""
    with (run / "timeseries.csv").open() as f:
        rows = list(csv.reader(f))
    head, body = rows[0], np.array(rows[1:], dtype=float)
    return {c: body[:, i] for i, c in enumerate(head)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study_dir", type=Path)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--cases", nargs="+", default=["camera_blackout_10s", "solver_iter_3"])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "degraded_mode.png")
    args = parser.parse_args()
    fig, axes = plt.subplots(2, len(args.cases), figsize=(6 * len(args.cases), 6), sharex=True, squeeze=False)
    for j, case in enumerate(args.cases):
        for mode, colour in (("stop", "tab:red"), ("avoid", "tab:blue")):
            run = (
                args.study_dir / "runs" / f"paper_curve_2obs.case={case}.degraded_mode={mode}.seed{args.seed}"
            )
            ts, summary = series(run), json.loads((run / "summary.json").read_text())
            clear = np.fmin.reduce(np.stack([v for k, v in ts.items() if k.endswith("_clearance")]), axis=0)
            outcome = "success" if summary["success"] else "failure"
            label = f"{mode}: {outcome}, {summary['collisions']} collisions"
            axes[0, j].plot(ts["t"], clear, color=colour, label=label)
            axes[1, j].plot(ts["t"], ts["u"], color=colour, label=mode)
            window = summary["faults"]["injected"].get("camera", {}).get("blackout", {}).get("window_s")
        for ax in axes[:, j]:
            if window:
                ax.axvspan(*window, color="0.9", zorder=0)
            ax.grid(alpha=0.3)
        axes[0, j].axhline(0.0, color="k", lw=0.8)
        axes[0, j].set_title(f"{case}, seed {args.seed}")
        axes[0, j].set_ylabel("clearance to the nearest obstacle (m)")
        axes[1, j].set_ylabel("true surge speed u (m/s)")
        axes[1, j].set_xlabel("t (s)")
        axes[0, j].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
