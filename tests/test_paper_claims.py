"""The paper's claims on the twin, as measured trends over seeds (docs/method.md §10.2, Table 2).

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

from twin.run.loop import ClosedLoop
from twin.scenario import load_scenario

pytestmark = pytest.mark.slow  # full closed loops (docs/testing.md)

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
    jobs += [("paper_curve_1obs", seed, ov) for seed in SEEDS for ov in (IDEAL, NO_ESO)]
    jobs += [(name, seed, REALISTIC) for name in ("paper_curve_1obs", *CROWDED) for seed in (0, 1)]
    return _run_all(jobs)


def test_eso_removes_the_path_error(runs: dict) -> None:
    """Fig. 5: without the ESO a persistent path error remains, on every seed docs/results.md quotes
    (seeds 0-4: measured 0.036-0.063 m with, 0.216-0.305 m without)."""
    ratios = {}
    for seed in SEEDS:
        with_eso = runs["paper_curve_1obs", seed, IDEAL].summary["cross_track_m"]["mean"]
        without = runs["paper_curve_1obs", seed, NO_ESO].summary["cross_track_m"]["mean"]
        ratios[seed] = without / with_eso
    assert all(r >= 3.0 for r in ratios.values()), f"without / with ESO per seed: {ratios}"


@pytest.mark.parametrize("name", CROWDED)
def test_prior_gives_more_clearance_and_more_successes(runs: dict, name: str) -> None:
    """Table 2's trend over five seeds: with the a-priori obstacle prediction the vehicle succeeds
    on at least 4 of 5 seeds and on at least 3 more than without it (measured 5/5 against 0/5),
    and keeps farther from the obstacles on average."""
    prior = [runs[name, s, IDEAL].summary for s in SEEDS]
    held = [runs[name, s, NO_PRIOR].summary for s in SEEDS]
    n_prior, n_held = sum(s["success"] for s in prior), sum(s["success"] for s in held)
    assert n_prior >= 4 and n_prior - n_held >= 3, f"successes: {n_prior}/5 with prior, {n_held}/5 without"
    clear_prior = np.mean([s["clearance_m"] for s in prior])
    clear_held = np.mean([s["clearance_m"] for s in held])
    assert clear_prior > clear_held, f"clearance {clear_prior:.3f} m with prior, {clear_held:.3f} m without"


# An obstacle is "near" while the clearance to it is below this (m): the NMPC's base safety radius
# r_th is 1 m from the centre, so its evasion happens inside this band.
NEAR_M = 1.5


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
@pytest.mark.parametrize("name", ["paper_curve_1obs", *CROWDED])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_paper_scenario_succeeds_and_returns_to_the_path(
    runs: dict, name: str, seed: int, sensors: str
) -> None:
    """The target: success for seeds 0 and 1 (no safety violation; and no physical contact, no
    NMPC failure), and back on the path after each evasion: within 20 s after the largest path
    error while near each obstacle, the error falls back below 10 cm (a third of the hull's
    radius; away from obstacles it averages 5 cm under the paper's disturbance)."""
    run = runs[name, seed, IDEAL if sensors == "ideal" else REALISTIC]
    s = run.summary
    assert s["success"] and s["contacts"] == 0 and s["nmpc_failures"] == 0
    err = np.abs(run.cross_track)
    # An obstacle that never comes within NEAR_M needs no evasion (3obs seed 0 on the realistic
    # sensors passes its third one at 2.5 m); every run must still meet at least one.
    near_any = [
        np.isfinite(run.clearance[:, i]) & (run.clearance[:, i] < NEAR_M)
        for i in range(run.clearance.shape[1])
    ]
    assert any(n.any() for n in near_any), "no obstacle ever near: the scenario is no conflict"
    for i, near in enumerate(near_any):
        if not near.any():
            continue
        k = int(np.argmax(np.where(near, err, -np.inf)))  # the largest excursion near it
        after = (run.t > run.t[k]) & (run.t <= run.t[k] + 20.0)
        assert after.any() and err[after].min() < 0.1, (
            f"obstacle {i}: {err[k]:.3f} m off the path at t = {run.t[k]:.1f} s, "
            f"{err[after].min() if after.any() else float('nan'):.3f} m at best within 20 s"
        )
    assert err[-1] < 0.1  # and it arrives on the path
