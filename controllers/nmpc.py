"""The paper's NMPC (docs/method.md §8) in CasADi: the problem of controllers/nmpc_problem.py,
built once and solved every control cycle (:class:`Nmpc`).

``Nmpc.pack`` writes one cycle's values into a preallocated parameter vector (for
"sqp_codegen": the compiled function's own input buffer).

Solvers (``NmpcConfig.solver``, the scenario's ``controller.solver``), all warm-started from
the previous solution, primal and dual, all giving the same input (the tests hold them to
1e-6 of IPOPT's, relative above 1 N; on the recorded closed loops they agree to ~1e-7):

- ``"ipopt"``: the paper's interior-point solver on ``build_problem`` (SX, single
  shooting, input bounds and fin-thrust constraints), the reference: the same solution as
  before the parameters were introduced, to rounding (tests/test_nmpc_solvers.py).
- ``"sqp"``: CasADi's sqpmethod with the active-set QP solver qrqp, exact Hessian of the
  Lagrangian, in-process (no compiler), on ``build_sqp_problem``: the same problem scaled
  (moves as fractions of their range, fin thrusts over T; see there why). About 2-2.5x
  faster than IPOPT.
- ``"sqp_codegen"``: the same problem and sqpmethod options generated as C code, compiled
  once per structure and cached on disk (controllers/nmpc_codegen.py: where, how it is
  keyed, locking), called through ctypes on one flat input and one flat output buffer. For
  Nc = 1 the problem brings its own exact derivatives (``stage_sensitivities``): a stage
  function chain that compiles in seconds. About 15-20x faster than IPOPT at Nc = 1 (0.43
  against 8.3 ms median on a loaded 2-core machine, bench/bench_nmpc.py), 8x at Nc = 5, no
  faster at Nc = 25 (a dense 50 x 50 QP cold-started every iteration). Needs a C compiler
  the first time a structure is used.

sqpmethod's own safeguards are tuned (sqp_options, the SQP_* and QP_* constants: each with
the failure it fixed): the Hessian's negative eigenvalues reflected, the QP cold-started, a
real backtracking line search, and a stop on a tiny step accepted only after a KKT check.

A failed solve returns the previous solution shifted, flagged (``success`` False). The
solve time is the whole ``Nmpc.solve`` call: packing the parameters, the solver, unpacking.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from controllers.allocation import FinMap
from controllers.model import ModelParams
from controllers.nmpc_codegen import CompiledSqp
from controllers.nmpc_problem import (
    SMALL_STEP,
    SMALL_STEP_KKT,
    SOLVERS,
    NmpcConfig,
    Solution,
    build_problem,
    build_sqp_problem,
    ipopt_options,
    kkt_multipliers,
    move_range,
    sqp_options,
)

__all__ = ["SMALL_STEP_KKT", "SOLVERS", "Nmpc", "NmpcConfig", "NmpcResult"]


@dataclass
class NmpcResult:
    """One solve. ``u`` is the input to apply now: [f_u N, f_r N m]."""

    u: np.ndarray
    moves: np.ndarray  # (Nc, 2)
    x_pred: np.ndarray  # (Np + 1, 6) predicted states, x_pred[0] = x0
    success: bool
    status: str
    solve_time_s: float  # measured: the whole solve() call on this machine (s)
    iterations: int
    cost: float
    # The time the solve took on the vehicle's computer when that is not the measured one (s):
    # a solver that runs elsewhere, or an injected slow solve (twin.run.faults); None: measured.
    computer_time_s: float | None = None


class _IpoptBackend:
    """The paper's IPOPT on the unscaled problem, bounds on the inputs and the fin thrusts."""

    def __init__(self, cfg: NmpcConfig, fins: FinMap) -> None:
        prob = build_problem(cfg.horizon, cfg.moves, cfg.max_obstacles)
        self.layout = prob.layout
        nlp = {"x": prob.w, "p": prob.p, "f": prob.f, "g": prob.g}
        self._solver = ca.nlpsol("nmpc", "ipopt", nlp, ipopt_options(cfg))
        self._predict = ca.Function("predict", [prob.w, prob.p], [prob.x_pred])
        t_max, nc = fins.max_thrust_n, cfg.moves
        self._ubx = move_range(fins, nc)
        self._lbx = -self._ubx
        self._lbg = np.full(2 * nc, -t_max)
        self._ubg = np.full(2 * nc, t_max)
        self._n = 2 * nc

    def predict(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.asarray(self._predict(w, p)).T

    def solve(self, p: np.ndarray, z0: np.ndarray) -> Solution:
        n = self._n
        sol = self._solver(
            x0=z0[:n],
            p=p,
            lbx=self._lbx,
            ubx=self._ubx,
            lbg=self._lbg,
            ubg=self._ubg,
            lam_x0=z0[n : 2 * n],
            lam_g0=z0[2 * n :],
        )
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        return (
            np.concatenate([w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()]),
            float(sol["f"]),
            self.predict(w, p) if ok else np.empty(0),
            ok,
            str(stats.get("return_status", "unknown")),
            int(stats.get("iter_count", 0)),
        )


class _SqpBackend:
    """sqpmethod + qrqp in-process on ``build_sqp_problem`` (scaled: the multipliers stay in
    its units, the moves are converted here)."""

    def __init__(self, cfg: NmpcConfig, fins: FinMap) -> None:
        prob = build_sqp_problem(cfg.horizon, cfg.moves, cfg.max_obstacles, own_derivatives=False)
        self.layout = prob.layout
        nlp = {"x": prob.w, "p": prob.p, "f": prob.f, "g": prob.g}
        # Expanded to SX with CasADi's derivatives: in CasADi's virtual machine that is 2x faster
        # than the MX chain with the compiled solver's own derivative functions.
        self._solver = ca.nlpsol("nmpc_sqp", "sqpmethod", nlp, sqp_options(cfg) | {"expand": True})
        self._predict = ca.Function("predict", [prob.w, prob.p], [prob.x_pred]).expand()
        self._grad = ca.Function("grad", [prob.w, prob.p], [ca.gradient(prob.f, prob.w)]).expand()
        nc = cfg.moves
        self.scale = move_range(fins, nc)
        self._bounds = [np.full(2 * nc, -np.inf), np.full(2 * nc, np.inf), -np.ones(2 * nc), np.ones(2 * nc)]
        self._n = 2 * nc

    def predict(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.asarray(self._predict(w / self.scale, p)).T

    def solve(self, p: np.ndarray, z0: np.ndarray) -> Solution:
        n = self._n
        lbx, ubx, lbg, ubg = self._bounds
        # positional: (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0) -> (x, f, g, lam_x, lam_g, lam_p)
        out = self._solver.call([z0[:n] / self.scale, p, lbx, ubx, lbg, ubg, z0[n : 2 * n], z0[2 * n :]])
        stats = self._solver.stats()
        v = np.asarray(out[0]).ravel()
        lam_x, lam_g = np.asarray(out[3]).ravel(), np.asarray(out[4]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(v)))
        status = str(stats.get("return_status", "unknown"))
        if status == SMALL_STEP and np.all(np.isfinite(v)):
            lam = kkt_multipliers(np.asarray(self._grad(v, p)).ravel(), v)
            if lam is not None:
                ok, status, lam_x, lam_g = True, SMALL_STEP_KKT, np.zeros(n), lam
        return (
            np.concatenate([v * self.scale, lam_x, lam_g]),
            float(out[1]),
            np.asarray(self._predict(v, p)).T if ok else np.empty(0),
            ok,
            status,
            int(stats.get("iter_count", 0)),
        )


class Nmpc:
    """The NMPC problem, built once and solved every control cycle."""

    def __init__(self, cfg: NmpcConfig, model: ModelParams, fins: FinMap) -> None:
        if cfg.solver not in SOLVERS:
            allowed = ", ".join(repr(s) for s in SOLVERS)
            raise ValueError(f"controller.solver = {cfg.solver!r}: allowed: {allowed}")
        if not 1 <= cfg.moves <= cfg.horizon:
            raise ValueError(f"controller.nc = {cfg.moves}: must be between 1 and the horizon {cfg.horizon}")
        self.cfg, self.model, self.fins = cfg, model, fins
        nc = cfg.moves
        if cfg.solver == "sqp_codegen":
            self._backend: _IpoptBackend | _SqpBackend | CompiledSqp = CompiledSqp(cfg, fins)
            self._p = self._backend.param_buffer()  # packed in place: the library's input
        else:
            self._backend = _IpoptBackend(cfg, fins) if cfg.solver == "ipopt" else _SqpBackend(cfg, fins)
            self._p = np.zeros(self._backend.layout.size)
        self.layout = self._backend.layout
        self.library = getattr(self._backend, "library_path", None)  # sqp_codegen's compiled library
        # The parameter vector, preallocated: the problem's constants are set once here, the
        # per-solve blocks are written in place by pack().
        v = self.layout.views(self._p)
        v["qx"][:] = cfg.qx
        v["qu"][:] = cfg.qu
        v["k"][:] = cfg.k
        v["lever_arm"][:] = fins.lever_arm_m
        v["t_max"][:] = fins.max_thrust_n
        v["ts"][:] = cfg.ts_s
        v["model"][:] = (model.m11, model.m22, model.m33, model.d11, model.d22, model.d33)
        v["walls"][:] = cfg.walls
        v["w_wall"][:] = cfg.q_wall
        v["r_wall"][:] = cfg.wall_distance_m
        v["k_wall"][:] = cfg.wall_k
        # Per solve, x0 ... r_th are one contiguous block, written by one np.concatenate; the
        # unused obstacle slots get fillers (far away, r_th 1, weight 0).
        sl = self.layout.slices
        self._dynamic = self._p[: sl["r_th"].stop]
        self._w_c, self._w_cp = v["w_c"], v["w_cp"]
        self._slots: tuple[int, bool] | None = None  # (obstacles, use_prior) the weights are for
        self._fill: tuple[np.ndarray, np.ndarray, np.ndarray] = ()  # type: ignore[assignment]
        self._z = np.zeros(6 * nc)  # the warm start [moves | lam_x | lam_g]

    @property
    def warm_start(self) -> np.ndarray:
        """The warm start the next solve begins from: [moves | lam_x | lam_g]."""
        return self._z

    @warm_start.setter
    def warm_start(self, z: np.ndarray) -> None:
        self._z = np.array(z, dtype=float)

    def reset(self, u0: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget the warm start."""
        nc = self.cfg.moves
        self._z = np.concatenate([np.tile(np.asarray(u0, dtype=float), nc), np.zeros(4 * nc)])

    def pack(
        self,
        x0: np.ndarray,
        d_hat: np.ndarray,
        u_prev: np.ndarray,
        xref: np.ndarray,
        obstacles_now: np.ndarray,
        obstacles_pred: np.ndarray,
        r_th: np.ndarray,
        use_prior: bool,
    ) -> np.ndarray:
        """Write one cycle's values into the parameter vector (in place) and return it."""
        m = len(obstacles_now)
        if self._slots != (m, use_prior):  # the slots' weights and the unused slots' fillers
            cfg = self.cfg
            free = cfg.max_obstacles - m
            if free < 0:
                raise ValueError(
                    f"{m} obstacles tracked but the NMPC has {cfg.max_obstacles} slots "
                    "(controller.max_obstacles)"
                )
            self._fill = (np.full(2 * free, 1e3), np.full(2 * free * cfg.horizon, 1e3), np.ones(free))
            self._w_c[:] = [cfg.q_c] * m + [0.0] * free
            self._w_cp[:] = [cfg.q_cp if use_prior else 0.0] * m + [0.0] * free
            self._slots = (m, use_prior)
        fill_now, fill_pre, fill_r = self._fill
        np.concatenate(
            (
                x0,
                d_hat,
                u_prev,
                np.ravel(xref),
                np.ravel(obstacles_now),
                fill_now,
                np.ravel(obstacles_pred),
                fill_pre,
                r_th,
                fill_r,
            ),
            out=self._dynamic,
        )
        return self._p

    def solve(
        self,
        x0: np.ndarray,
        d_hat: np.ndarray,
        u_prev: np.ndarray,
        xref: np.ndarray,
        obstacles_now: np.ndarray,
        obstacles_pred: np.ndarray,
        r_th: np.ndarray,
        use_prior: bool,
    ) -> NmpcResult:
        """Solve one cycle.

        Args:
            x0: estimated state [x, y, psi, u, v, r].
            d_hat: disturbance estimate as forces [N, N, N m], held over the horizon.
            u_prev: the input applied in the last cycle [f_u, f_r].
            xref: (Np, 6) reference for stages 1..Np.
            obstacles_now: (m, 2) current obstacle estimates (m <= max_obstacles).
            obstacles_pred: (m, Np, 2) a-priori predicted positions.
            r_th: (m,) robust safety radii (m).
            use_prior: weigh the predicted positions (q_cp) or not.
        """
        t0 = time.perf_counter()
        p = self.pack(x0, d_hat, u_prev, xref, obstacles_now, obstacles_pred, r_th, use_prior)
        try:
            z, cost, x_pred, ok, status, iters = self._backend.solve(p, self._z)
        except RuntimeError as exc:  # CasADi raises on evaluation errors (nan in the problem)
            status, ok, iters, cost = f"exception: {exc}".splitlines()[0], False, 0, float("nan")
        nc = self.cfg.moves
        if ok:
            self._z = z
        else:
            # The previous solution, shifted by one move (held at the end): safe and smooth.
            prev = self._z[: 2 * nc].reshape(nc, 2)
            shifted = np.vstack([prev[1:], prev[-1:]]).ravel() if nc > 1 else prev.ravel()
            self._z = np.concatenate([shifted, np.zeros(4 * nc)])
            x_pred = self._backend.predict(self._z[: 2 * nc], p)
        moves = self._z[: 2 * nc].reshape(nc, 2)
        return NmpcResult(
            u=moves[0].copy(),
            moves=moves.copy(),
            x_pred=x_pred,
            success=bool(ok),
            status=status,
            solve_time_s=time.perf_counter() - t0,
            iterations=int(iters),
            cost=cost,
        )
