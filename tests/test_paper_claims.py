"""The paper's claims on the twin, as measured trends over seeds (PAPER.md section 7, Table 2).

Each run is a full closed loop on the twin (MuJoCo physics, the ESOs, the KFs, the IPOPT NMPC);
the runs are spread over the machine's cores. The claims are the paper's simulation results,
so they run on the ideal sensors (the paper's simulation knows the pose and the obstacles up
to noise); the scenarios' own realistic sensors (rendered camera, scanning sonar) are checked
for success on every paper scenario as well.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import ROOT

from twin.loop import ClosedLoop
from twin.scenario import load_scenario

SEEDS = (0, 1, 2, 3, 4)
CROWDED = ("paper_curve_2obs", "paper_curve_3obs")


@dataclass(frozen=True)
class Run:
    summary: dict
    t: np.ndarray  # s, control rate
    cross_track: np.ndarray  # m, signed
    clearance: np.ndarray  # (rows, obstacles) m


def _run(job: tuple[str, int, tuple[tuple[str, str], ...]]) -> Run:
    name, seed, overrides = job
    sc = load_scenario(ROOT / "scenarios" / f"{name}.toml", dict(overrides))
    res = ClosedLoop(sc, seed=seed).run()
    col = res.columns.index
    clear = np.column_stack([res.rows[:, col(f"obs{i}_clearance")] for i in range(len(sc.obstacles))])
    return Run(res.summary, res.rows[:, col("t")], res.rows[:, col("cross_track")], clear)


def _run_all(jobs: list[tuple[str, int, tuple[tuple[str, str], ...]]]) -> dict:
    # Spawned, not forked, workers: a fork inherits the parent's EGL/llvmpipe state (the camera
    # tests render in this process) without its threads, and the child's renderer then hangs.
    ctx = multiprocessing.get_context("spawn")
    workers = max(1, min(len(jobs), os.cpu_count() or 1))
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        return dict(zip(jobs, pool.map(_run, jobs), strict=True))


IDEAL = (("sensors.camera.mode", '"ideal"'), ("sensors.sonar.mode", '"ideal"'))
NO_PRIOR = (*IDEAL, ("controller.use_prior", "false"))
NO_ESO = (*IDEAL, ("controller.use_eso", "false"))
REALISTIC = ()  # the scenario files' own sensors


@pytest.fixture(scope="module")
def runs() -> dict:
    jobs = [(name, seed, ov) for name in CROWDED for seed in SEEDS for ov in (IDEAL, NO_PRIOR)]
    jobs += [("paper_curve_1obs", seed, IDEAL) for seed in (0, 1)]
    jobs += [("paper_curve_1obs", 0, NO_ESO)]
    jobs += [(name, seed, REALISTIC) for name in ("paper_curve_1obs", *CROWDED) for seed in (0, 1)]
    return _run_all(jobs)


def test_eso_removes_the_path_error(runs: dict) -> None:
    """Fig. 5: without the ESO a persistent path error remains (measured 0.295 vs 0.064 m)."""
    with_eso = runs["paper_curve_1obs", 0, IDEAL].summary["cross_track_m"]["mean"]
    without = runs["paper_curve_1obs", 0, NO_ESO].summary["cross_track_m"]["mean"]
    assert without >= 3.0 * with_eso, f"without ESO {without:.3f} m, with {with_eso:.3f} m"


@pytest.mark.parametrize("name", CROWDED)
def test_prior_gives_more_clearance_and_no_lower_success(runs: dict, name: str) -> None:
    """Table 2's trend over five seeds: the a-priori obstacle prediction keeps the vehicle farther
    from the obstacles and succeeds at least as often."""
    prior = [runs[name, s, IDEAL].summary for s in SEEDS]
    held = [runs[name, s, NO_PRIOR].summary for s in SEEDS]
    clear_prior = np.mean([s["clearance_m"] for s in prior])
    clear_held = np.mean([s["clearance_m"] for s in held])
    assert clear_prior > clear_held, f"clearance {clear_prior:.3f} m with prior, {clear_held:.3f} m without"
    assert sum(s["success"] for s in prior) >= sum(s["success"] for s in held)


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
@pytest.mark.parametrize("name", ["paper_curve_1obs", *CROWDED])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_paper_scenario_succeeds_and_returns_to_the_path(
    runs: dict, name: str, seed: int, sensors: str
) -> None:
    """The target: success for seeds 0 and 1, and back on the path after each evasion: within
    20 s of each obstacle's closest approach the path error falls below 10 cm (a third of the
    hull's radius; away from obstacles it averages 5 cm under the paper's disturbance)."""
    run = runs[name, seed, IDEAL if sensors == "ideal" else REALISTIC]
    s = run.summary
    assert s["success"] and s["collisions"] == 0 and s["contacts"] == 0 and s["nmpc_failures"] == 0
    for i in range(run.clearance.shape[1]):
        seen = np.isfinite(run.clearance[:, i])
        k = int(np.nanargmin(np.where(seen, run.clearance[:, i], np.inf)))
        after = (run.t >= run.t[k]) & (run.t <= run.t[k] + 20.0)
        assert np.abs(run.cross_track[after]).min() < 0.1, f"obstacle {i}: not back on the path"
    assert abs(run.cross_track[-1]) < 0.1  # and it arrives on the path
