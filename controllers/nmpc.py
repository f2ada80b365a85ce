"""The paper's NMPC (PAPER.md section 3) in CasADi.

    min  sum_k ||x_k - xref_k||^2_Qx + ||u_j - u_{j-1}||^2_Qu + J_c(x_k)
    s.t. x_{k+1} = F(x_k, u_k, d_hat),  fin limits,  x_0 = estimate

    J_c = sum_i  q_c  / (1 + exp(k (|p_k - o_i|      - r_th,i)))     (obstacle's current estimate)
               + q_cp / (1 + exp(k (|p_k - o_i,k^pre| - r_th,i)))     (its a-priori prediction at stage k)

Move blocking: ``moves`` (Nc) free inputs, each held over an equal block of the
``horizon`` (Np) stages; Nc = 1 is the paper's setting. F is one RK4 step of the
3-DOF model over Ts with the disturbance estimate held over the horizon. Input
bounds come from the fin limits: each fin's thrust |f_u/2 -+ f_r/(2a)| <= k f_max.
The solver is IPOPT (the paper's, ``solver="ipopt"``), warm-started from the
previous solution. A failed solve returns the previous solution shifted, flagged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from controllers.allocation import FinMap
from controllers.model import ModelParams, rk4_step, state_derivative_casadi


@dataclass(frozen=True)
class NmpcConfig:
    """Weights and sizes; defaults are the paper's except q_c, q_cp (PAPER.md section 7)."""

    ts_s: float = 0.2  # control period Ts (s)
    horizon: int = 25  # Np stages (5 s)
    moves: int = 1  # Nc free input moves (move blocking)
    qx: tuple[float, ...] = (55.0, 55.0, 5.0, 1.0, 800.0, 5.0)  # weights on [x, y, psi, u, v, r] errors
    qu: tuple[float, float] = (10.0, 25.0)  # weights on increments of f_u (N) and f_r (N m)
    q_c: float = 300.0  # collision weight at the obstacle's current estimate, per stage
    q_cp: float = 300.0  # collision weight at its a-priori predicted position, per stage
    k: float = 10.0  # logistic sharpness (1/m)
    solver: str = "ipopt"
    max_iter: int = 100
    max_obstacles: int = 3  # obstacle slots compiled into the problem


@dataclass
class NmpcResult:
    """One solve. ``u`` is the input to apply now: [f_u N, f_r N m]."""

    u: np.ndarray
    moves: np.ndarray  # (Nc, 2)
    x_pred: np.ndarray  # (Np + 1, 6) predicted states, x_pred[0] = x0
    success: bool
    status: str
    solve_time_s: float
    iterations: int
    cost: float


class Nmpc:
    """The NMPC problem, built once and solved every control cycle."""

    def __init__(self, cfg: NmpcConfig, model: ModelParams, fins: FinMap) -> None:
        if cfg.solver != "ipopt":
            raise ValueError(f"controller.solver = {cfg.solver!r}: allowed: 'ipopt'")
        if not 1 <= cfg.moves <= cfg.horizon:
            raise ValueError(f"controller.nc = {cfg.moves}: must be between 1 and the horizon {cfg.horizon}")
        self.cfg, self.model, self.fins = cfg, model, fins
        n, m, nc = cfg.horizon, cfg.max_obstacles, cfg.moves
        self._block = [min(k * nc // n, nc - 1) for k in range(n)]

        U = ca.SX.sym("U", 2, nc)
        x0 = ca.SX.sym("x0", 6)
        d = ca.SX.sym("d", 3)
        u_prev = ca.SX.sym("u_prev", 2)
        xref = ca.SX.sym("xref", 6, n)
        o_now = ca.SX.sym("o_now", 2, m)
        o_pre = ca.SX.sym("o_pre", 2, m * n)
        r_th = ca.SX.sym("r_th", m)
        w_c = ca.SX.sym("w_c", m)  # q_c per obstacle slot (0 = slot unused)
        w_cp = ca.SX.sym("w_cp", m)  # q_cp per slot (0 = no prior)
        params = [x0, d, u_prev, ca.vec(xref), ca.vec(o_now), ca.vec(o_pre), r_th, w_c, w_cp]
        self._sizes = [int(p.numel()) for p in params]
        P = ca.vertcat(*params)

        Qx = ca.diag(ca.DM(cfg.qx))
        Qu = ca.diag(ca.DM(cfg.qu))
        h = cfg.ts_s
        cost = 0
        xs = [x0]
        x = x0
        for k in range(n):
            u = U[:, self._block[k]]
            x = rk4_step(lambda s, u=u: state_derivative_casadi(s, u, d, model), x, h)
            xs.append(x)
            e = x - xref[:, k]
            cost += ca.bilin(Qx, e, e)
            for i in range(m):
                dn = ca.sqrt((x[0] - o_now[0, i]) ** 2 + (x[1] - o_now[1, i]) ** 2 + 1e-9)
                j = i * n + k
                dp = ca.sqrt((x[0] - o_pre[0, j]) ** 2 + (x[1] - o_pre[1, j]) ** 2 + 1e-9)
                # 1 / (1 + exp(z)) written as (1 - tanh(z / 2)) / 2: the same logistic, without
                # inf / inf in its gradient far from an obstacle.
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
        self._lbg = np.full(2 * nc, -t_max)
        self._ubg = np.full(2 * nc, t_max)
        self._lbx = np.tile([-2 * t_max, -2 * a * t_max], nc)
        self._ubx = np.tile([2 * t_max, 2 * a * t_max], nc)
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": cfg.max_iter,
            "ipopt.tol": 1e-6,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
        }
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": ca.vec(U), "p": P, "f": cost, "g": g}, opts)
        self._predict = ca.Function("predict", [ca.vec(U), P], [ca.horzcat(*xs)])
        self._w = np.zeros(2 * nc)
        self._lam_x = np.zeros(2 * nc)
        self._lam_g = np.zeros(2 * nc)

    def reset(self, u0: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget the warm start."""
        self._w = np.tile(np.asarray(u0, dtype=float), self.cfg.moves)
        self._lam_x[:] = 0.0
        self._lam_g[:] = 0.0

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
        cfg = self.cfg
        n, mmax = cfg.horizon, cfg.max_obstacles
        m = len(obstacles_now)
        if m > mmax:
            raise ValueError(
                f"{m} obstacles tracked but the NMPC has {mmax} slots (controller.max_obstacles)"
            )
        o_now = np.full((2, mmax), 1e3)  # unused slots far away, weight 0
        o_pre = np.full((2, mmax * n), 1e3)
        rth = np.ones(mmax)
        w_c = np.zeros(mmax)
        w_cp = np.zeros(mmax)
        for i in range(m):
            o_now[:, i] = obstacles_now[i]
            o_pre[:, i * n : (i + 1) * n] = np.asarray(obstacles_pred[i]).T
            rth[i] = r_th[i]
            w_c[i] = cfg.q_c
            w_cp[i] = cfg.q_cp if use_prior else 0.0
        p = np.concatenate(
            [
                np.asarray(x0, float),
                np.asarray(d_hat, float),
                np.asarray(u_prev, float),
                np.asarray(xref, float).T.ravel(order="F"),
                o_now.ravel(order="F"),
                o_pre.ravel(order="F"),
                rth,
                w_c,
                w_cp,
            ]
        )
        t0 = time.perf_counter()
        status, ok, iters, cost = "exception", False, 0, float("nan")
        try:
            sol = self._solver(
                x0=self._w,
                p=p,
                lbx=self._lbx,
                ubx=self._ubx,
                lbg=self._lbg,
                ubg=self._ubg,
                lam_x0=self._lam_x,
                lam_g0=self._lam_g,
            )
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            ok = bool(stats.get("success", False))
            iters = int(stats.get("iter_count", 0))
            w = np.asarray(sol["x"]).ravel()
            ok = ok and bool(np.all(np.isfinite(w)))
            cost = float(sol["f"])
        except RuntimeError as exc:  # CasADi raises on evaluation errors (nan in the problem)
            status = f"exception: {exc}".splitlines()[0]
        elapsed = time.perf_counter() - t0
        if ok:
            self._w = w
            self._lam_x = np.asarray(sol["lam_x"]).ravel()
            self._lam_g = np.asarray(sol["lam_g"]).ravel()
        else:
            # The previous solution, shifted by one move (held at the end): safe and smooth.
            prev = self._w.reshape(cfg.moves, 2)
            self._w = np.vstack([prev[1:], prev[-1:]]).ravel() if cfg.moves > 1 else prev.ravel()
            self._lam_x[:] = 0.0
            self._lam_g[:] = 0.0
        moves = self._w.reshape(cfg.moves, 2)
        x_pred = np.asarray(self._predict(self._w, p)).T
        return NmpcResult(
            u=moves[0].copy(),
            moves=moves.copy(),
            x_pred=x_pred,
            success=ok,
            status=status,
            solve_time_s=elapsed,
            iterations=iters,
            cost=cost,
        )
