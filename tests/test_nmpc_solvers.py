"""The NMPC's solvers (controllers/nmpc.py, controllers/nmpc_codegen.py): IPOPT unchanged, the
fast ones ("sqp", "sqp_codegen") giving IPOPT's input, the compiled library's cache.

Real CasADi solves and a real C compiler. The compiled libraries of this session live in one
temporary cache directory (``UBVMS_CACHE_DIR``, shared with tests/test_nmpc.py), so each
structure compiles once per session (a few seconds each)."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controllers import nmpc_codegen
from controllers.allocation import FinMap
from controllers.model import ModelParams, rk4_step, state_derivative_casadi
from controllers.nmpc import SMALL_STEP_KKT, SOLVERS, Nmpc, NmpcConfig

FINS = FinMap(gain_n_per_hz=0.56975, lever_arm_m=0.12107, max_hz=20.0)
PARAMS = ModelParams()
FAST = ("sqp", "sqp_codegen")
TOL_U = 1e-6  # N, N m: the fast solvers' input against IPOPT's, relative beyond 1 N (IPOPT's
# interior point stops 2e-6 N short of a saturated fin at 22.79 N, tol = 1e-6)
CONVERGED = ("Solve_Succeeded", SMALL_STEP_KKT)


def close(u: np.ndarray, ref: np.ndarray) -> float:
    """The largest difference in units of TOL_U (relative above 1 N or N m)."""
    return float((np.abs(u - ref) / np.maximum(1.0, np.abs(ref))).max() / TOL_U)


needs_cc = pytest.mark.skipif(nmpc_codegen.find_compiler() is None, reason="no C compiler")
QUICK_CFLAGS = ("-O0", "-fPIC", "-shared")  # the cache's own tests: a build in ~1 s, not ~10


@pytest.fixture
def quick_builds(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nmpc_codegen, "CFLAGS", QUICK_CFLAGS)


@pytest.fixture(scope="module", autouse=True)
def codegen_cache(tmp_path_factory: pytest.TempPathFactory):
    """One cache directory for the session's compiled libraries (tests/test_nmpc.py uses it
    too), set for this module's tests and restored after."""
    path = tmp_path_factory.getbasetemp() / "nmpc-cache"
    old = os.environ.get("UBVMS_CACHE_DIR")
    os.environ["UBVMS_CACHE_DIR"] = str(path)
    yield path
    if old is None:
        os.environ.pop("UBVMS_CACHE_DIR", None)
    else:
        os.environ["UBVMS_CACHE_DIR"] = old


# ------------------------------------------------------------------------ the problems
def problems(seed: int, count: int, n: int = 25, slots: int = 2) -> list[tuple]:
    """Representative solve() arguments from a seed: no obstacle, one ahead beside the path,
    one crossing it, two at once, the prior off, a reference out of reach (fins saturated);
    random states, disturbances and last inputs."""
    rng = np.random.default_rng(seed)
    kinds = ("free", "ahead", "crossing", "two", "no_prior", "saturated")
    out = []
    t = 0.2 * np.arange(1, n + 1)
    for i in range(count):
        kind = kinds[i % len(kinds)]
        heading = rng.uniform(-math.pi, math.pi)
        dirn, side = (
            np.array([math.cos(heading), math.sin(heading)]),
            np.array([-math.sin(heading), math.cos(heading)]),
        )
        p0 = rng.normal(0.0, 1.0, 2)
        x0 = np.array(
            [
                *p0,
                heading + rng.normal(0, 0.15),
                rng.uniform(0.0, 0.3),
                rng.normal(0, 0.03),
                rng.normal(0, 0.05),
            ]
        )
        offset = rng.normal(0, 0.1)
        speed = 3.0 if kind == "saturated" else 0.2
        xref = np.zeros((n, 6))
        xref[:, 0:2] = p0 + offset * side + np.outer(speed * t, dirn)
        xref[:, 2] = heading
        xref[:, 3] = min(speed, 0.3)
        d_hat = rng.normal(0, 0.3, 3)
        u_prev = np.array([rng.uniform(-5, 15), rng.uniform(-0.5, 0.5)])
        now = np.zeros((0, 2))
        pred = np.zeros((0, n, 2))
        if kind in ("ahead", "no_prior", "two"):
            o = p0 + rng.uniform(1.0, 2.0) * dirn + rng.choice([-1, 1]) * rng.uniform(0.2, 0.5) * side
            now = o[None, :]
            pred = np.repeat(now[:, None, :], n, axis=1)
        if kind in ("crossing", "two"):
            o = p0 + rng.uniform(1.2, 2.0) * dirn + rng.choice([-1, 1]) * rng.uniform(1.0, 1.5) * side
            v = -0.15 * np.sign((o - p0) @ side) * side
            now = np.vstack([now, o])
            pred = np.concatenate([pred, (o + np.outer(t, v))[None]], axis=0)
        r_th = rng.uniform(0.8, 1.2, len(now))
        out.append((x0, d_hat, u_prev, xref, now[:slots], pred[:slots], r_th[:slots], kind != "no_prior"))
    return out


def make(solver: str, **cfg) -> Nmpc:
    mpc = Nmpc(NmpcConfig(solver=solver, **({"max_obstacles": 2} | cfg)), PARAMS, FINS)
    mpc.reset()
    return mpc


# ------------------------------------------------------------------------ IPOPT unchanged
def _original_ipopt(cfg: NmpcConfig, model: ModelParams, fins: FinMap):
    """The NMPC exactly as it was before the weights and the model became parameters (git
    5d20e96, controllers/nmpc.py): the reference for "ipopt" unchanged."""
    n, m, nc = cfg.horizon, cfg.max_obstacles, cfg.moves
    block = [min(k * nc // n, nc - 1) for k in range(n)]
    U = ca.SX.sym("U", 2, nc)
    x0, d, u_prev = ca.SX.sym("x0", 6), ca.SX.sym("d", 3), ca.SX.sym("u_prev", 2)
    xref, o_now, o_pre = ca.SX.sym("xref", 6, n), ca.SX.sym("o_now", 2, m), ca.SX.sym("o_pre", 2, m * n)
    r_th, w_c, w_cp = ca.SX.sym("r_th", m), ca.SX.sym("w_c", m), ca.SX.sym("w_cp", m)
    P = ca.vertcat(x0, d, u_prev, ca.vec(xref), ca.vec(o_now), ca.vec(o_pre), r_th, w_c, w_cp)
    Qx, Qu, h = ca.diag(ca.DM(cfg.qx)), ca.diag(ca.DM(cfg.qu)), cfg.ts_s
    cost, x, xs = 0, x0, [x0]
    for k in range(n):
        u = U[:, block[k]]
        x = rk4_step(lambda s, u=u: state_derivative_casadi(s, u, d, model), x, h)
        xs.append(x)
        e = x - xref[:, k]
        cost += ca.bilin(Qx, e, e)
        for i in range(m):
            dn = ca.sqrt((x[0] - o_now[0, i]) ** 2 + (x[1] - o_now[1, i]) ** 2 + 1e-9)
            j = i * n + k
            dp = ca.sqrt((x[0] - o_pre[0, j]) ** 2 + (x[1] - o_pre[1, j]) ** 2 + 1e-9)
            cost += w_c[i] * 0.5 * (1 - ca.tanh(0.5 * cfg.k * (dn - r_th[i])))
            cost += w_cp[i] * 0.5 * (1 - ca.tanh(0.5 * cfg.k * (dp - r_th[i])))
    prev = u_prev
    for j in range(nc):
        du = U[:, j] - prev
        cost += ca.bilin(Qu, du, du)
        prev = U[:, j]
    a, t_max = fins.lever_arm_m, fins.max_thrust_n
    g = ca.vertcat(
        *[ca.vertcat(U[0, j] / 2 - U[1, j] / (2 * a), U[0, j] / 2 + U[1, j] / (2 * a)) for j in range(nc)]
    )
    opts = {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "ipopt.max_iter": cfg.max_iter,
        "ipopt.tol": 1e-6,
        "ipopt.warm_start_init_point": "yes",
        "ipopt.mu_init": 1e-3,
    }
    solver = ca.nlpsol("ref", "ipopt", {"x": ca.vec(U), "p": P, "f": cost, "g": g}, opts)
    bounds = {
        "lbx": np.tile([-2 * t_max, -2 * a * t_max], nc),
        "ubx": np.tile([2 * t_max, 2 * a * t_max], nc),
        "lbg": np.full(2 * nc, -t_max),
        "ubg": np.full(2 * nc, t_max),
    }
    state = {"w": np.zeros(2 * nc), "lam_x": np.zeros(2 * nc), "lam_g": np.zeros(2 * nc)}

    def solve(x0, d_hat, u_prev, xref, now, pred, r_th, use_prior):
        o_now, o_pre = np.full((2, m), 1e3), np.full((2, m * n), 1e3)
        rth, wc, wcp = np.ones(m), np.zeros(m), np.zeros(m)
        for i in range(len(now)):
            o_now[:, i] = now[i]
            o_pre[:, i * n : (i + 1) * n] = np.asarray(pred[i]).T
            rth[i], wc[i], wcp[i] = r_th[i], cfg.q_c, cfg.q_cp if use_prior else 0.0
        xr = np.asarray(xref).T.ravel(order="F")
        p = np.concatenate(
            [x0, d_hat, u_prev, xr, o_now.ravel(order="F"), o_pre.ravel(order="F"), rth, wc, wcp]
        )
        sol = solver(x0=state["w"], p=p, lam_x0=state["lam_x"], lam_g0=state["lam_g"], **bounds)
        state.update(w=np.asarray(sol["x"]).ravel(), lam_x=np.asarray(sol["lam_x"]).ravel())
        state["lam_g"] = np.asarray(sol["lam_g"]).ravel()
        return state["w"].copy(), float(sol["f"]), solver.stats()["iter_count"]

    return solve


@pytest.mark.parametrize("nc", [1, 5])
def test_ipopt_gives_the_original_formulations_solution(nc: int) -> None:
    """ "ipopt" on the parametric problem (weights, model, fins and Ts as parameters) solves
    the problem as it was before, warm-started in sequence, to rounding."""
    cfg = NmpcConfig(moves=nc, max_obstacles=2, qx=(40.0, 60.0, 4.0, 2.0, 700.0, 6.0), k=8.0, q_cp=200.0)
    model = ModelParams(m11=50.0, d22=62.0)
    ref = _original_ipopt(cfg, model, FINS)
    mpc = Nmpc(cfg, model, FINS)
    mpc.reset()
    for args in problems(1, 12):
        w_ref, f_ref, it_ref = ref(*args)
        res = mpc.solve(*args)
        assert res.success
        assert np.abs(res.moves.ravel() - w_ref).max() < 1e-9
        assert res.cost == pytest.approx(f_ref, rel=1e-12, abs=1e-9)
        assert res.iterations == it_ref


# ------------------------------------------------------------------------ the fast solvers
@pytest.mark.slow
@pytest.mark.parametrize("solver", FAST)
def test_fast_solvers_give_ipopts_input(solver: str) -> None:
    """On representative problems, each solved from the same start: the same input as IPOPT
    to 1e-6, the same predicted trajectory, converged, its iterations counted."""
    if solver == "sqp_codegen" and nmpc_codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    ipopt, fast = make("ipopt"), make(solver)
    worst = 0.0
    for args in problems(7, 30):
        ipopt.reset()
        fast.reset()
        ref, res = ipopt.solve(*args), fast.solve(*args)
        assert ref.success and res.success, res.status
        assert res.status in CONVERGED and res.iterations >= 1
        worst = max(worst, close(res.u, ref.u))
        assert np.abs(res.x_pred - ref.x_pred).max() < 1e-5
        assert res.cost == pytest.approx(ref.cost, rel=1e-8)
        assert res.solve_time_s > 0
    assert worst < 1.0, worst


@pytest.mark.parametrize("solver", FAST)
def test_fast_solvers_follow_ipopt_warm_started(solver: str) -> None:
    """The same sequence warm-started as in a closed loop (each solver from its own last
    solution, primal and dual), fins saturated in some: IPOPT's inputs all along."""
    if solver == "sqp_codegen" and nmpc_codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    ipopt, fast = make("ipopt"), make(solver)
    base = problems(3, 1)[0]
    x0, d_hat, u_prev, xref, now, pred, r_th, prior = base
    saturated = 0
    for k in range(40):  # the obstacle drifts across, the reference runs away for a while
        shift = 0.03 * k
        ahead = np.zeros(6)
        if 10 <= k < 18:  # 5 m further along the path: more than the fins can do
            ahead[0:2] = 5.0 * np.array([math.cos(xref[0, 2]), math.sin(xref[0, 2])])
        args = (
            x0 + np.array([0.01 * k, 0, 0, 0, 0, 0]),
            d_hat,
            u_prev,
            xref + ahead,
            now + shift,
            pred + shift,
            r_th,
            prior,
        )
        ref, res = ipopt.solve(*args), fast.solve(*args)
        assert res.success
        assert close(res.u, ref.u) < 1.0
        left, right = FINS.to_frequencies(*ref.u)
        saturated += max(abs(left), abs(right)) > FINS.max_hz - 1e-3
    assert saturated >= 3  # the fin limits were active


@pytest.mark.slow
@pytest.mark.parametrize("solver", SOLVERS)
def test_nc5_works_for_each_solver(solver: str) -> None:
    if solver == "sqp_codegen" and nmpc_codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    sizes = {"horizon": 6, "moves": 5, "max_obstacles": 1}  # small: the compiled one builds faster
    ipopt, mpc = make("ipopt", **sizes), make(solver, **sizes)
    for args in problems(11, 4, n=6, slots=1):
        ref, res = ipopt.solve(*args), mpc.solve(*args)
        assert res.success and res.moves.shape == (5, 2)
        assert close(res.moves, ref.moves) < 1.0


@pytest.mark.slow
def test_nc25_works_in_process() -> None:
    """Np free moves: the dense 50 x 50 Hessian's convexification needs many QR sweeps (it
    failed at sqpmethod's default of 50 at once, every solve)."""
    ipopt, mpc = make("ipopt", moves=25), make("sqp", moves=25)
    for args in problems(13, 3):
        ipopt.reset()
        mpc.reset()
        ref, res = ipopt.solve(*args), mpc.solve(*args)
        assert res.success, res.status
        assert close(res.moves, ref.moves) < 1.0
        assert np.abs(res.x_pred - ref.x_pred).max() < 1e-5


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_failed_solve_returns_the_last_solution_flagged(solver: str) -> None:
    """A NaN in the state: not a success, the last input again, the status says why."""
    if solver == "sqp_codegen" and nmpc_codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    mpc = make(solver)
    args = problems(5, 1)[0]
    good = mpc.solve(*args)
    bad = mpc.solve(np.full(6, np.nan), *args[1:])
    assert good.success and not bad.success
    assert np.array_equal(bad.u, good.u) and bad.status
    again = mpc.solve(*args)
    assert again.success and close(again.u, good.u) < 1.0


# ------------------------------------------------------------------------ the cache
@needs_cc
def test_weights_model_and_fins_are_parameters_not_structure(codegen_cache: Path) -> None:
    """Changing every weight, the model, Ts and the fins reuses the compiled library (no build,
    the file untouched), and the compiled solver then solves the changed problem."""
    first = make("sqp_codegen")
    lib = first.library
    assert lib is not None and lib.is_file() and codegen_cache in lib.parents
    builds, mtime = len(nmpc_codegen.BUILDS), lib.stat().st_mtime_ns
    files = sorted(p.name for p in lib.parent.iterdir())
    changed = dict(
        qx=(30.0, 70.0, 3.0, 2.0, 500.0, 9.0), qu=(5.0, 40.0), q_c=500.0, q_cp=100.0, k=6.0, ts_s=0.25
    )
    model = ModelParams(m11=60.0, m22=58.0, m33=1.4, d11=45.0, d22=66.0, d33=2.5)
    fins = FinMap(gain_n_per_hz=0.5, lever_arm_m=0.15, max_hz=18.0)
    cfg = replace(NmpcConfig(max_obstacles=2), **changed)
    fast = Nmpc(replace(cfg, solver="sqp_codegen"), model, fins)
    ipopt = Nmpc(cfg, model, fins)
    assert fast.library == lib
    assert len(nmpc_codegen.BUILDS) == builds and lib.stat().st_mtime_ns == mtime
    assert sorted(p.name for p in lib.parent.iterdir()) == files
    for args in problems(9, 6):
        fast.reset()
        ipopt.reset()
        ref, res = ipopt.solve(*args), fast.solve(*args)
        assert res.success and close(res.u, ref.u) < 1.0
        unchanged = first.solve(*args)
        first.reset()
        assert np.abs(unchanged.u - res.u).max() > 1e-3  # the parameters took effect


def test_the_structure_key_holds_sizes_and_options_only() -> None:
    base = {"np": 25, "nc": 1, "max_obstacles": 2, "solver": "sqpmethod+qrqp"}
    key = nmpc_codegen.structure_key(base)
    assert key == nmpc_codegen.structure_key(dict(base))
    for change in ({"np": 20}, {"nc": 2}, {"max_obstacles": 3}, {"solver": "other"}):
        assert nmpc_codegen.structure_key(base | change) != key


@needs_cc
def test_an_unwritable_cache_falls_back_to_a_private_temporary_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, quick_builds: None
) -> None:
    """UBVMS_CACHE_DIR under a regular file (it cannot be created, even by root): the library
    goes to <tmp>/ubvms-twin-<uid>/nmpc, made 0700, and works."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("UBVMS_CACHE_DIR", str(blocker / "cache"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    mpc = make("sqp_codegen", horizon=5, max_obstacles=0)
    fallback = tmp_path / "tmp" / f"ubvms-twin-{os.getuid()}" / "nmpc"
    assert mpc.library is not None and mpc.library.parent == fallback
    assert (fallback.parent.stat().st_mode & 0o777) == 0o700
    assert mpc.solve(*problems(2, 1, n=5, slots=0)[0]).success


@needs_cc
@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes anywhere")
def test_a_read_only_cache_with_the_library_is_used_as_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, quick_builds: None
) -> None:
    monkeypatch.setenv("UBVMS_CACHE_DIR", str(tmp_path / "cache"))
    lib = make("sqp_codegen", horizon=5, max_obstacles=0).library
    os.chmod(lib.parent, 0o555)
    try:
        builds = len(nmpc_codegen.BUILDS)
        assert make("sqp_codegen", horizon=5, max_obstacles=0).library == lib
        assert len(nmpc_codegen.BUILDS) == builds
    finally:
        os.chmod(lib.parent, 0o755)


@pytest.mark.slow
@needs_cc
def test_a_library_that_does_not_load_is_built_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, quick_builds: None
) -> None:
    """A cached file that is no library (built by another process, then overwritten; never
    loaded here, since a loaded one stays mapped): Nmpc builds it again in its place."""
    monkeypatch.setenv("UBVMS_CACHE_DIR", str(tmp_path / "cache"))
    code = (
        "from controllers.allocation import FinMap; from controllers.model import ModelParams; "
        f"from controllers import nmpc_codegen; nmpc_codegen.CFLAGS = {QUICK_CFLAGS!r}; "
        "from controllers.nmpc import Nmpc, NmpcConfig; "
        "m = Nmpc(NmpcConfig(horizon=4, max_obstacles=0, solver='sqp_codegen'), ModelParams(), "
        "FinMap(0.56975, 0.12107, 20.0)); print(m.library)"
    )
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, check=True)
    lib = Path(out.stdout.strip())
    lib.write_bytes(b"not a shared library")
    builds = len(nmpc_codegen.BUILDS)
    mpc = make("sqp_codegen", horizon=4, max_obstacles=0)
    assert mpc.library == lib and len(nmpc_codegen.BUILDS) == builds + 1
    assert mpc.solve(*problems(6, 1, n=4, slots=0)[0]).success


def test_no_compiler_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("UBVMS_CACHE_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(nmpc_codegen.CodegenError) as err:
        make("sqp_codegen", horizon=5, max_obstacles=0)
    msg = str(err.value)
    assert "controller.solver = 'sqp_codegen'" in msg and "C compiler" in msg
    assert "'ipopt'" in msg and "'sqp'" in msg  # what is allowed instead


@needs_cc
def test_a_cached_library_needs_no_compiler(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, quick_builds: None
) -> None:
    monkeypatch.setenv("UBVMS_CACHE_DIR", str(tmp_path / "cache"))
    lib = make("sqp_codegen", horizon=5, max_obstacles=0).library
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    mpc = make("sqp_codegen", horizon=5, max_obstacles=0)
    assert mpc.library == lib and mpc.solve(*problems(4, 1, n=5, slots=0)[0]).success


def _build_and_solve(cache: str, barrier, results) -> None:
    """In a fresh process: build (or find) the library for one structure, solve once."""
    os.environ["UBVMS_CACHE_DIR"] = cache
    from controllers import nmpc_codegen as cg
    from controllers.nmpc import Nmpc, NmpcConfig

    cg.CFLAGS = QUICK_CFLAGS

    barrier.wait(timeout=120)  # both start building at the same moment
    mpc = Nmpc(NmpcConfig(horizon=6, max_obstacles=1, solver="sqp_codegen"), PARAMS, FINS)
    mpc.reset()
    res = mpc.solve(*problems(8, 1, n=6, slots=1)[0])
    results.put((res.success, res.u.tolist(), len(cg.BUILDS), str(mpc.library)))


@pytest.mark.slow
@needs_cc
def test_two_processes_building_one_key_both_succeed(tmp_path: Path) -> None:
    """Two fresh processes (spawn) ask for the same, not yet compiled structure at once: the
    lock lets one build while the other waits, both load the one valid library, and nothing
    half-written is left in the cache."""
    cache = tmp_path / "cache"
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_build_and_solve, args=(str(cache), barrier, results)) for _ in range(2)]
    for p in procs:
        p.start()
    out = [results.get(timeout=600) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    (ok1, u1, b1, lib1), (ok2, u2, b2, lib2) = out
    assert ok1 and ok2 and lib1 == lib2 and u1 == u2
    assert b1 + b2 == 1  # one compiled, the other waited and loaded it
    names = sorted(p.name for p in (cache / "nmpc").iterdir())
    libs = [n for n in names if n.endswith(".so")]
    assert len(libs) == 1 and Path(lib1).name == libs[0]
    assert not [n for n in names if n.startswith(".build-")]  # no build left behind
    shutil.rmtree(cache)
