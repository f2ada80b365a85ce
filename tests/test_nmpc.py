"""The NMPC alone, on the paper's model (controllers.model as the plant): no twin, no MuJoCo."""

from __future__ import annotations

import os

import numpy as np
import pytest

from controllers.allocation import FinMap
from controllers.guidance import SplinePath, horizon_reference, progress_target
from controllers.model import ModelParams, discrete_step
from controllers.nmpc import Nmpc, NmpcConfig

FINS = FinMap(gain_n_per_hz=0.56975, lever_arm_m=0.12107, max_hz=20.0)
PARAMS = ModelParams()


@pytest.fixture(scope="module", autouse=True)
def codegen_cache(tmp_path_factory: pytest.TempPathFactory):
    """The session's compiled NMPC libraries (shared with tests/test_nmpc_solvers.py)."""
    old = os.environ.get("UBVMS_CACHE_DIR")
    os.environ["UBVMS_CACHE_DIR"] = str(tmp_path_factory.getbasetemp() / "nmpc-cache")
    yield
    if old is None:
        os.environ.pop("UBVMS_CACHE_DIR", None)
    else:
        os.environ["UBVMS_CACHE_DIR"] = old


def closed_loop_on_model(
    obstacle: tuple[float, float] | None,
    seconds: float = 45.0,
    lead_m: float = 2.0,
    solver: str = "ipopt",
    **nmpc: object,
) -> dict:
    cfg = NmpcConfig(max_obstacles=1, solver=solver, **nmpc)  # type: ignore[arg-type]
    mpc = Nmpc(cfg, PARAMS, FINS)
    mpc.reset()
    path = SplinePath([(0.0, 0.0), (10.0, 0.0)], extension_m=5.0)
    x = np.zeros(6)
    tau = np.zeros(2)
    s = s_ref = 0.0
    ys, xs, dists, ok, times = [], [], [], [], []
    for _ in range(round(seconds / cfg.ts_s)):
        s, _ = path.closest(x[0], x[1], s_hint=s)
        s_ref = progress_target(s, s_ref, 0.2 * cfg.ts_s, lead_m)
        ref = path.reference(s_ref, cfg.horizon + 1, 0.2 * cfg.ts_s, psi_near=x[2])
        xref = horizon_reference(ref, 0.2, cfg.ts_s, PARAMS)
        if obstacle is None:
            now, pred, r_th = np.zeros((0, 2)), np.zeros((0, cfg.horizon, 2)), np.zeros(0)
        else:
            now = np.array([obstacle])
            pred = np.repeat(now[:, None, :], cfg.horizon, axis=1)
            r_th = np.array([1.0])
        res = mpc.solve(x, np.zeros(3), tau, xref, now, pred, r_th, use_prior=True)
        ok.append(res.success)
        times.append(res.solve_time_s)
        # What the fins can really do: through the allocation and back.
        tau = np.array(FINS.to_wrench(*FINS.to_frequencies(*res.u)))
        x = discrete_step(x, tau, (0.0, 0.0, 0.0), PARAMS, cfg.ts_s, substeps=4)
        xs.append(x[0])
        ys.append(x[1])
        if obstacle is not None:
            dists.append(np.hypot(x[0] - obstacle[0], x[1] - obstacle[1]))
    return {"x": np.array(xs), "y": np.array(ys), "d": np.array(dists), "ok": ok, "times": times}


def test_passes_a_static_obstacle_beside_the_path_and_returns() -> None:
    obstacle = (4.0, -0.5)  # centre 0.5 m beside the path: inside 0.3 + 0.5 m
    run = closed_loop_on_model(obstacle)
    assert all(run["ok"])
    assert run["d"].min() >= 0.3 + 0.5, f"safety violation: {run['d'].min():.3f} m"
    assert run["x"][-1] > 7.0, "the vehicle must pass the obstacle"
    passed = run["x"] > 6.5
    assert np.abs(run["y"][passed][-10:]).max() < 0.1, "back on the path after the evasion"
    # It swerved to the side away from the obstacle.
    assert run["y"].max() > 0.2


def test_closest_point_guidance_waits_in_front_of_the_obstacle() -> None:
    """The paper's closest-point target (lead 0) never passes: waiting is cheaper than a detour
    (docs/method.md §7.2). This is why the loop lets the reference progress."""
    run = closed_loop_on_model((4.0, -0.5), seconds=30.0, lead_m=0.0)
    assert run["x"][-1] < 3.5


def test_follows_a_straight_path_without_obstacles() -> None:
    run = closed_loop_on_model(None, seconds=30.0)
    assert all(run["ok"])
    assert np.abs(run["y"]).max() < 0.05
    assert abs(run["x"][-1] - 0.2 * 30.0) < 1.0


def test_fin_limits_bound_the_inputs() -> None:
    cfg = NmpcConfig(max_obstacles=1)
    mpc = Nmpc(cfg, PARAMS, FINS)
    mpc.reset()
    xref = np.zeros((cfg.horizon, 6))
    xref[:, 0] = 100.0  # far ahead: wants full thrust
    xref[:, 1] = 50.0
    res = mpc.solve(
        np.zeros(6), np.zeros(3), np.zeros(2), xref, np.zeros((0, 2)), np.zeros((0, 25, 2)), np.zeros(0), True
    )
    f_u, f_r = res.u
    t_max = FINS.max_thrust_n
    for thrust in (f_u / 2 - f_r / (2 * FINS.lever_arm_m), f_u / 2 + f_r / (2 * FINS.lever_arm_m)):
        assert abs(thrust) <= t_max * (1 + 1e-6)
    left, right = FINS.to_frequencies(f_u, f_r)
    assert max(abs(left), abs(right)) > 19.0  # it uses what it has


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["sqp", "sqp_codegen"])
def test_the_fast_solvers_fly_ipopts_closed_loop(solver: str) -> None:
    """The static-obstacle evasion with each fast solver: every solve converges, the same path
    as with IPOPT to 1e-5 m, the same clearance; the compiled one at least 2x faster (about
    15x on an idle machine; this holds on a loaded one too)."""
    if solver == "sqp_codegen":
        from controllers.nmpc_codegen import find_compiler

        if find_compiler() is None:
            pytest.skip("no C compiler")
    ref = closed_loop_on_model((4.0, -0.5), seconds=30.0)
    run = closed_loop_on_model((4.0, -0.5), seconds=30.0, solver=solver)
    assert all(run["ok"])
    assert np.abs(run["x"] - ref["x"]).max() < 1e-5 and np.abs(run["y"] - ref["y"]).max() < 1e-5
    assert run["d"].min() == pytest.approx(ref["d"].min(), abs=1e-5)
    if solver == "sqp_codegen":
        assert np.median(run["times"]) < np.median(ref["times"]) / 2


# A pool whose east wall stands across the straight path at x = 5 m (the others far off).
EAST_WALL = (-20.0, 5.0, -20.0, 20.0)


@pytest.mark.slow
def test_the_wall_cost_stops_the_vehicle_before_a_wall_across_its_path() -> None:
    """The reference runs on through the wall. The paper's NMPC (q_wall = 0) knows no walls
    and drives through x = 5 m; with q_wall = 300 per wall and stage, half of it 0.8 m from
    the wall (sharpness 20 1/m), the vehicle stops short of it: its centre more than the
    hull's corner (0.59 m) away, and inside 1.1 m (where the cost is 0.25 % of its weight): it
    stops where the wall's cost balances the reference's pull, not before."""
    blind = closed_loop_on_model(None, seconds=40.0, walls=EAST_WALL)
    assert blind["x"].max() > 5.5
    seen = closed_loop_on_model(None, seconds=40.0, walls=EAST_WALL, q_wall=300.0)
    assert all(seen["ok"])
    assert 5.0 - seen["x"].max() > 0.59
    assert 5.0 - seen["x"].max() < 1.1
    assert np.abs(seen["y"]).max() < 0.05  # straight on, no swerve


def test_a_zero_wall_weight_is_the_papers_nmpc_to_the_last_bit() -> None:
    """q_wall = 0 adds exact zeros to the cost and its derivatives: the same inputs as with
    the walls far away, bit for bit, though the wall is in the vehicle's way."""
    far = closed_loop_on_model((4.0, -0.5), seconds=20.0)
    near = closed_loop_on_model((4.0, -0.5), seconds=20.0, walls=EAST_WALL, q_wall=0.0)
    assert np.array_equal(far["x"], near["x"]) and np.array_equal(far["y"], near["y"])


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["sqp", "sqp_codegen"])
def test_the_fast_solvers_agree_with_ipopt_on_the_wall_cost(solver: str) -> None:
    if solver == "sqp_codegen":
        from controllers.nmpc_codegen import find_compiler

        if find_compiler() is None:
            pytest.skip("no C compiler")
    ref = closed_loop_on_model(None, seconds=30.0, walls=EAST_WALL, q_wall=300.0)
    run = closed_loop_on_model(None, seconds=30.0, walls=EAST_WALL, q_wall=300.0, solver=solver)
    assert all(run["ok"])
    assert np.abs(run["x"] - ref["x"]).max() < 1e-5 and np.abs(run["y"] - ref["y"]).max() < 1e-5
