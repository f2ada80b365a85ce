"""The NMPC's problem (docs/method.md §8), shared by its solvers: the settings (:class:`NmpcConfig`),
the flat parameter vector's layout (:class:`ParamLayout`), the CasADi problem builders (IPOPT's
:func:`build_problem` and the scaled SQP's :func:`build_sqp_problem`), the solver options and
the KKT check of an SQP's small-step stop. controllers/nmpc.py solves it in-process;
controllers/nmpc_codegen.py compiles the SQP solve of it as C.

    min  sum_k ||x_k - xref_k||^2_Qx + ||u_j - u_{j-1}||^2_Qu + J_c(x_k)
    s.t. x_{k+1} = F(x_k, u_k, d_hat),  fin limits,  x_0 = estimate

    J_c = sum_i  q_c  / (1 + exp(k (|p_k - o_i|      - r_th,i)))     (obstacle's current estimate)
               + q_cp / (1 + exp(k (|p_k - o_i,k^pre| - r_th,i)))     (its a-priori prediction at stage k)
        + sum_w  q_w  / (1 + exp(k_w (d_w(p_k)       - r_w)))       (the pool's four walls; not the paper's)

d_w is the distance from the stage's position to wall w (the pool's inner faces, known, like the
sonar's wall mask), r_w the distance at which the wall cost is half its weight, k_w its own
sharpness (a wall is certain: sharper than an obstacle's estimate). The paper's NMPC
knows no walls: q_w = 0 (the default) leaves its cost as it was, term by term (adds exact zeros).

Move blocking: ``moves`` (Nc) free inputs, each held over an equal block of the
``horizon`` (Np) stages; Nc = 1 is the paper's setting. F is one RK4 step of the
3-DOF model over Ts with the disturbance estimate held over the horizon (single
shooting: the inputs are the only decision variables). Input bounds come from the
fin limits: each fin's thrust |f_u/2 -+ f_r/(2a)| <= k f_max.

The problem's structure depends on (Np, Nc, obstacle slots) only: the weights (Qx, Qu,
k; q_c and q_cp per slot), the fin lever arm a and thrust limit T, Ts and the model (m11
m22 m33 d11 d22 d33) are parameters of the CasADi problem next to the state, reference and
obstacles. ``ParamLayout`` says where each value goes in the flat parameter vector.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from controllers.allocation import FinMap
from controllers.model import ModelParams, rk4_step, state_derivative_casadi

SOLVERS = ("ipopt", "sqp", "sqp_codegen")

# Part of the compiled library's key, next to a hash of the builders' source
# (problem_source_hash): bump it for a change the source hash cannot see.
PROBLEM_VERSION = 1

# sqpmethod's stopping test (both SQP backends): inf-norms of the primal infeasibility and of
# the Lagrangian's gradient with respect to the scaled moves (cost units per full range of a
# move). 1e-5 leaves u within ~1e-8 of the converged point: closer than IPOPT's tol = 1e-6
# gets (the SQP and IPOPT inputs agree to ~1e-7 N on the recorded closed loops; 1e-6 costs
# 7 % more iterations for no gain, 1e-3 leaves 2e-6 N).
SQP_TOL_PR = 1e-8
SQP_TOL_DU = 1e-5
# sqpmethod stops when its step gets this small before the tolerances are met. That happens
# at a vertex of the fin limits (both fins saturated): the QP's step is 0, the line search
# cannot see a decrease in rounding noise and damps the multipliers' update, so the gradient
# test fails at the solution. Such a stop is accepted when the point passes a KKT check of
# its own (``kkt_multipliers``): feasible, stationary with the active constraints'
# least-squares multipliers, of the right signs.
SQP_MIN_STEP = 1e-10
SQP_LS_TRIALS = 10
SQP_LS_BETA = 0.7
SMALL_STEP = "Search_Direction_Becomes_Too_Small"
SMALL_STEP_KKT = "Solved_Small_Step_KKT"  # the status of such an accepted stop
# qrqp starts every QP with an empty active set: every multiplier in the warm start counts as
# inactive (min_lam). sqpmethod hands the QP its current multipliers as the initial guess;
# after a damped step (line search) a constraint flagged active there is no longer at its
# bound, and qrqp then cycled between adding and dropping it until max_iter (a wasted SQP
# iteration, 30 of them in one recorded solve). The QP has 2 Nc variables: a cold start costs
# a few QP iterations at most. The NLP itself is still warm-started, primal and dual.
QP_MIN_LAM = 1e300
QP_MAX_ITER = 1000  # qrqp's default: a cold start at Nc = 25 (50 variables) may need hundreds


@dataclass(frozen=True)
class NmpcConfig:
    """Weights and sizes; defaults are the paper's except q_c, q_cp (docs/method.md §12.24)."""

    ts_s: float = 0.2  # control period Ts (s)
    horizon: int = 25  # Np stages (5 s)
    moves: int = 1  # Nc free input moves (move blocking)
    qx: tuple[float, ...] = (55.0, 55.0, 5.0, 1.0, 800.0, 5.0)  # weights on [x, y, psi, u, v, r] errors
    qu: tuple[float, float] = (10.0, 25.0)  # weights on increments of f_u (N) and f_r (N m)
    q_c: float = 300.0  # collision weight at the obstacle's current estimate, per stage
    q_cp: float = 300.0  # collision weight at its a-priori predicted position, per stage
    k: float = 10.0  # logistic sharpness (1/m)
    solver: str = "ipopt"  # one of SOLVERS
    max_iter: int = 100
    max_obstacles: int = 3  # obstacle slots compiled into the problem
    q_wall: float = 0.0  # wall weight per wall and stage (0: the paper's NMPC, no walls)
    wall_distance_m: float = 0.8  # vehicle centre to wall where the wall cost is q_wall / 2 (m)
    wall_k: float = 20.0  # the wall cost's logistic sharpness (1/m)
    # the pool's inner faces [x_min, x_max, y_min, y_max] (m, world); far away when unknown
    walls: tuple[float, float, float, float] = (-1e4, 1e4, -1e4, 1e4)


class ParamLayout:
    """Where each value sits in the problem's flat parameter vector (column-major blocks).

    Per solve: ``x0`` (6), ``d`` (3), ``u_prev`` (2), ``xref`` (Np x 6, row k = stage k + 1),
    ``o_now`` (m x 2), ``o_pre`` (m x Np x 2), ``r_th`` (m), ``w_c`` (m, q_c per slot, 0 =
    unused), ``w_cp`` (m, q_cp per slot, 0 = no prior). Per problem: ``qx`` (6), ``qu`` (2),
    ``k``, ``lever_arm`` (a), ``ts``, ``model`` (m11 m22 m33 d11 d22 d33), ``walls`` ([x_min,
    x_max, y_min, y_max]), ``w_wall`` (q_wall), ``r_wall`` (wall_distance_m), ``k_wall``
    (wall_k). Each block, as a row-major (C-order) array of the shape given, is a contiguous
    slice of the vector.
    """

    def __init__(self, horizon: int, max_obstacles: int) -> None:
        n, m = horizon, max_obstacles
        shapes: list[tuple[str, tuple[int, ...]]] = [
            ("x0", (6,)),
            ("d", (3,)),
            ("u_prev", (2,)),
            ("xref", (n, 6)),
            ("o_now", (m, 2)),
            ("o_pre", (m, n, 2)),
            ("r_th", (m,)),
            ("w_c", (m,)),
            ("w_cp", (m,)),
            ("qx", (6,)),
            ("qu", (2,)),
            ("k", (1,)),
            ("lever_arm", (1,)),
            ("t_max", (1,)),
            ("ts", (1,)),
            ("model", (6,)),
            ("walls", (4,)),
            ("w_wall", (1,)),
            ("r_wall", (1,)),
            ("k_wall", (1,)),
        ]
        self.shapes = dict(shapes)
        self.slices: dict[str, slice] = {}
        i = 0
        for name, shape in shapes:
            size = int(np.prod(shape))
            self.slices[name] = slice(i, i + size)
            i += size
        self.size = i

    def views(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """Writable views of each block of the flat vector ``p``, in the blocks' shapes."""
        return {k: p[s].reshape(self.shapes[k]) for k, s in self.slices.items()}


@dataclass(frozen=True)
class Problem:
    """The NLP: decision variables ``w`` (2 Nc), parameters ``p`` (``layout``), cost ``f``,
    linear constraints ``g`` (2 Nc fin thrusts) and the predicted states ``x_pred``
    (6 x Np + 1), as SX or MX expressions; ``jac_fg`` and ``hess_lag``: sqpmethod's derivative
    functions where the problem brings its own (else None: CasADi's)."""

    w: ca.SX | ca.MX
    p: ca.SX | ca.MX
    f: ca.SX | ca.MX
    g: ca.SX | ca.MX
    x_pred: ca.SX | ca.MX
    layout: ParamLayout
    jac_fg: ca.Function | None = None
    hess_lag: ca.Function | None = None


def block_index(horizon: int, moves: int) -> list[int]:
    """The free move applied at each stage (move blocking: equal blocks)."""
    return [min(k * moves // horizon, moves - 1) for k in range(horizon)]


def _stage(
    x, u, d, model, h, xref_k, o_now, o_pre_k, r_th, w_c, w_cp, qx, kk, walls, w_wall, r_wall, k_wall
) -> tuple:
    """One stage: the next state (RK4 over h) and its cost terms, in the order they are summed.
    ``o_now`` and ``o_pre_k`` are (2, m): the obstacles now and their predictions at this stage;
    ``walls`` [x_min, x_max, y_min, y_max], weighted by ``w_wall`` (0: no wall terms' effect)."""
    x = rk4_step(lambda s: state_derivative_casadi(s, u, d, model), x, h)
    e = x - xref_k
    terms = [ca.bilin(ca.diag(qx), e, e)]
    for i in range(o_now.shape[1]):
        dn = ca.sqrt((x[0] - o_now[0, i]) ** 2 + (x[1] - o_now[1, i]) ** 2 + 1e-9)
        dp = ca.sqrt((x[0] - o_pre_k[0, i]) ** 2 + (x[1] - o_pre_k[1, i]) ** 2 + 1e-9)
        # 1 / (1 + exp(z)) written as (1 - tanh(z / 2)) / 2: the same logistic, without
        # inf / inf in its gradient far from an obstacle.
        terms.append(w_c[i] * 0.5 * (1 - ca.tanh(0.5 * kk * (dn - r_th[i]))))
        terms.append(w_cp[i] * 0.5 * (1 - ca.tanh(0.5 * kk * (dp - r_th[i]))))
    for dw in (x[0] - walls[0], walls[1] - x[0], x[1] - walls[2], walls[3] - x[1]):
        terms.append(w_wall * 0.5 * (1 - ca.tanh(0.5 * k_wall * (dw - r_wall))))
    return x, terms


# The stage function's shared input c, in order (ParamLayout block names and sizes, m slots).
def _shared_blocks(m: int) -> dict[str, int]:
    return {
        "d": 3,
        "model": 6,
        "ts": 1,
        "o_now": 2 * m,
        "r_th": m,
        "w_c": m,
        "w_cp": m,
        "qx": 6,
        "k": 1,
        "walls": 4,
        "w_wall": 1,
        "r_wall": 1,
        "k_wall": 1,
    }


def stage_function(m: int) -> ca.Function:
    """``_stage`` as an SX Function (x[6], u[2], c, s) -> (x_next[6], cost): c the values
    shared by all stages (``_shared_blocks``), s the stage's own (its reference [6], then the
    obstacles' predictions at it [2 m])."""
    x, u = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    sizes = _shared_blocks(m)
    c = ca.SX.sym("c", sum(sizes.values()))
    s = ca.SX.sym("s", 6 + 2 * m)
    v, i = {}, 0
    for name, size in sizes.items():
        v[name] = c[i : i + size]
        i += size
    model = ModelParams(*(v["model"][j] for j in range(6)))
    xn, terms = _stage(
        x,
        u,
        v["d"],
        model,
        v["ts"][0],
        s[:6],
        ca.reshape(v["o_now"], 2, m),
        ca.reshape(s[6:], 2, m),
        v["r_th"],
        v["w_c"],
        v["w_cp"],
        v["qx"],
        v["k"][0],
        v["walls"],
        v["w_wall"][0],
        v["r_wall"][0],
        v["k_wall"][0],
    )
    cost = terms[0]
    for t in terms[1:]:
        cost += t
    return ca.Function("nmpc_stage", [x, u, c, s], [xn, cost])


def stage_sensitivities(stage: ca.Function) -> tuple[ca.Function, ca.Function]:
    """Forward first- and second-order sensitivities of one stage for two decision variables
    (Nc = 1): with the state's derivatives S = dx/dv (6 x 2) and T = d2x/dv2 (6 x 3: the
    (0,0), (0,1), (1,1) entries) and u = u(v) linear (du/dv = diag(su)), G1 gives
    [x_next; cost] and its derivatives (7 x 2), G2 also the second derivatives (7 x 3).
    Exact (the chain rule, forward over forward), and small: one stage's code instead of the
    horizon unrolled, so the chain over the horizon compiles in seconds and stays in cache."""
    nc_, ns_ = stage.size1_in(2), stage.size1_in(3)
    x, S, T = ca.SX.sym("x", 6), ca.SX.sym("S", 6, 2), ca.SX.sym("T", 6, 3)
    u, su = ca.SX.sym("u", 2), ca.SX.sym("su", 2)
    c, s = ca.SX.sym("c", nc_), ca.SX.sym("s", ns_)
    z = ca.vertcat(x, u)
    xn, cost = stage(x, u, c, s)
    F = ca.vertcat(xn, cost)
    A = ca.vertcat(S, ca.diag(su))  # dz/dv
    D = ca.jtimes(F, z, ca.horzcat(A, ca.vertcat(T, ca.SX.zeros(2, 3))))  # F_z [A, T]
    H = ca.jtimes(ca.vec(D[:, 0:2]), z, A)  # d/dv (F_z A) with A held: [A0' F_zz A; A1' F_zz A]
    T2 = ca.horzcat(H[0:7, 0] + D[:, 2], H[0:7, 1] + D[:, 3], H[7:14, 1] + D[:, 4])
    G2 = ca.Function("nmpc_stage_d2", [x, S, T, u, su, c, s], ca.cse([F, D[:, 0:2], T2]))
    G1 = ca.Function("nmpc_stage_d1", [x, S, u, su, c, s], ca.cse([F, ca.jtimes(F, z, A)]))
    return G1, G2


def build_problem(horizon: int, moves: int, max_obstacles: int) -> Problem:
    """IPOPT's NLP for these sizes (the formulation it has always solved, term by term, as SX
    expressions); every number that is not a size is a parameter."""
    n, m, nc = horizon, max_obstacles, moves
    lay = ParamLayout(n, m)
    P = ca.SX.sym("p", lay.size)

    def blk(name: str):
        return P[lay.slices[name]]

    U = ca.SX.sym("U", 2, nc)
    block = block_index(n, nc)
    d, mp = blk("d"), blk("model")
    model = ModelParams(*(mp[i] for i in range(6)))  # symbolic m11 m22 m33 d11 d22 d33
    xref = ca.reshape(blk("xref"), 6, n)  # column k: stage k + 1
    o_now = ca.reshape(blk("o_now"), 2, m)  # column i: obstacle i
    o_pre = ca.reshape(blk("o_pre"), 2, m * n)  # column i n + k: obstacle i at stage k + 1
    cost = 0
    x = blk("x0")
    xs = [x]
    for k in range(n):
        o_pre_k = ca.horzcat(*(o_pre[:, i * n + k] for i in range(m))) if m else ca.SX(2, 0)
        x, terms = _stage(
            x,
            U[:, block[k]],
            d,
            model,
            blk("ts")[0],
            xref[:, k],
            o_now,
            o_pre_k,
            blk("r_th"),
            blk("w_c"),
            blk("w_cp"),
            blk("qx"),
            blk("k")[0],
            blk("walls"),
            blk("w_wall")[0],
            blk("r_wall")[0],
            blk("k_wall")[0],
        )
        xs.append(x)
        for t in terms:
            cost += t
    qu, a = blk("qu"), blk("lever_arm")[0]
    prev = blk("u_prev")
    for j in range(nc):
        du = U[:, j] - prev
        cost += ca.bilin(ca.diag(qu), du, du)
        prev = U[:, j]
    g = ca.vertcat(
        *[ca.vertcat(U[0, j] / 2 - U[1, j] / (2 * a), U[0, j] / 2 + U[1, j] / (2 * a)) for j in range(nc)]
    )
    return Problem(ca.vec(U), P, cost, g, ca.horzcat(*xs), lay)


def build_sqp_problem(horizon: int, moves: int, max_obstacles: int, own_derivatives: bool = True) -> Problem:
    """The SQP solvers' NLP: IPOPT's problem, scaled, as an MX chain of one SX stage Function.

    Scaled: the decision variables are the moves as fractions of their range, u = diag(2 T,
    2 a T) v, and the constraints the fin thrusts over T, bounded by +-1 (the input bounds
    follow from them and are left out). The QP is then well conditioned and has no degenerate
    vertex (a box corner is where both fins saturate) where qrqp's active set cycles. The
    chain compiles in seconds (the horizon unrolled as SX: minutes) with far less code per
    evaluation. For Nc = 1 the problem brings its own jac_fg and hess_lag (forward
    sensitivities stage by stage, ``stage_sensitivities``): the exact derivatives at the cost
    of an SX graph unrolled over the horizon; CasADi's own over the MX chain are 2-4x slower.
    """
    n, m, nc = horizon, max_obstacles, moves
    lay = ParamLayout(n, m)
    P = ca.MX.sym("p", lay.size)

    def blk(name: str):
        return P[lay.slices[name]]

    V = ca.MX.sym("V", 2, nc)
    scale = ca.vertcat(2 * blk("t_max"), 2 * blk("lever_arm") * blk("t_max"))  # du/dv
    U = ca.repmat(scale, 1, nc) * V
    block = block_index(n, nc)
    stage = stage_function(m)
    c = ca.vertcat(*(blk(k) for k in _shared_blocks(m)))
    o_pre0, xref0 = lay.slices["o_pre"].start, lay.slices["xref"].start
    s_k = []
    for k in range(n):  # the stage's own parameters: reference, then predicted obstacles
        idx = list(range(xref0 + 6 * k, xref0 + 6 * k + 6))
        for i in range(m):
            idx += [o_pre0 + 2 * (i * n + k), o_pre0 + 2 * (i * n + k) + 1]
        s_k.append(P[idx])
    x = blk("x0")
    xs, cost = [x], 0
    for k in range(n):
        x, lk = stage(x, U[:, block[k]], c, s_k[k])
        xs.append(x)
        cost += lk
    qu = blk("qu")
    prev = blk("u_prev")
    inc = 0  # the input increments' cost: quadratic in v
    for j in range(nc):
        du = U[:, j] - prev
        inc += ca.bilin(ca.diag(qu), du, du)
        prev = U[:, j]
    cost += inc
    w = ca.vec(V)
    g = ca.vertcat(*[ca.vertcat(V[0, j] - V[1, j], V[0, j] + V[1, j]) for j in range(nc)])
    jac_fg = hess_lag = None
    if nc == 1 and own_derivatives:
        G1, G2 = stage_sensitivities(stage)
        x1 = x2 = blk("x0")
        S1, S2, T2 = ca.MX(6, 2), ca.MX(6, 2), ca.MX(6, 3)
        f1, g1, h2 = 0, 0, 0
        for k in range(n):
            F1, D1 = G1(x1, S1, U, scale, c, s_k[k])
            x1, S1 = F1[:6], D1[:6, :]
            f1, g1 = f1 + F1[6], g1 + D1[6, :].T
            F2, D2, H2 = G2(x2, S2, T2, U, scale, c, s_k[k])
            x2, S2, T2 = F2[:6], D2[:6, :], H2[:6, :]
            h2 = h2 + H2[6, :].T
        hess = ca.vertcat(ca.horzcat(h2[0], h2[1]), ca.horzcat(h2[1], h2[2])) + ca.hessian(inc, w)[0]
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
        hess_lag = ca.Function(
            "nmpc_hess_lag", [w, P, lam_f, lam_g], [lam_f * hess], ["x", "p", "lam_f", "lam_g"], ["hess"]
        )
        jac_fg = ca.Function(
            "nmpc_jac_fg",
            [w, P],
            [f1 + inc, g1 + ca.gradient(inc, w), g, ca.jacobian(g, w)],
            ["x", "p"],
            ["f", "grad_f", "g", "jac_g"],
        )
    return Problem(w, P, cost, g, ca.horzcat(*xs), lay, jac_fg, hess_lag)


def kkt_multipliers(grad: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """The scaled problem's (``build_sqp_problem``) constraint multipliers at v if v is a KKT
    point with gradient ``grad`` there, else None: feasible (|g| <= 1), stationary
    (grad + J_A' lam_A = 0 to 10 SQP_TOL_DU for the active constraints A, least squares) and
    lam_A of the right sign (CasADi's: > 0 at an upper bound). The moves are free (lam_x = 0)."""
    V = v.reshape(-1, 2)
    g = np.column_stack([V[:, 0] - V[:, 1], V[:, 0] + V[:, 1]]).ravel()
    if np.abs(g).max() > 1.0 + 1e-7:
        return None
    J = np.kron(np.eye(len(V)), np.array([[1.0, -1.0], [1.0, 1.0]]))
    active = np.abs(g) >= 1.0 - 1e-6
    lam = np.zeros(len(g))
    if active.any():
        lam[active] = np.linalg.lstsq(J[active].T, -grad, rcond=None)[0]
    if np.abs(grad + J.T @ lam).max() > 10 * SQP_TOL_DU:
        return None
    if np.any(lam[active] * np.sign(g[active]) < -10 * SQP_TOL_DU):
        return None
    return lam


@cache  # the source of loaded code does not change in a process; reading it costs 50 ms a run
def problem_source_hash() -> str:
    """A hash of the source of everything that shapes the SQP problem (this module's builders
    and options, the model), for the compiled library's key; "" where the source is not
    available (then PROBLEM_VERSION alone keys it)."""
    import hashlib
    import inspect

    from controllers import model

    parts = (
        ParamLayout,
        block_index,
        _stage,
        _shared_blocks,
        stage_function,
        stage_sensitivities,
        build_sqp_problem,
        sqp_options,
        model._rhs,
        model.rk4_step,
        model.state_derivative_casadi,
    )
    try:
        text = "\n".join(inspect.getsource(p) for p in parts)
    except (OSError, TypeError):
        return ""
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sqp_options(cfg: NmpcConfig, prob: Problem | None = None) -> dict:
    """sqpmethod + qrqp options shared by "sqp" and "sqp_codegen" (silent, exact Hessian), with
    the problem's own derivative functions if it has them."""
    own = {}
    if prob is not None and prob.jac_fg is not None:
        own = {"jac_fg": prob.jac_fg, "hess_lag": prob.hess_lag}
    return own | {
        "qpsol": "qrqp",
        "qpsol_options": {
            "print_iter": False,
            "print_header": False,
            "print_info": False,
            "error_on_fail": False,
            "min_lam": QP_MIN_LAM,
            "max_iter": QP_MAX_ITER,
        },
        "hessian_approximation": "exact",
        # Where the Lagrangian's Hessian is indefinite (near an obstacle) its negative
        # eigenvalues are flipped: a descent direction, and at a minimum (positive definite)
        # the exact Newton step. eigen-clip and regularize stalled or went elsewhere than
        # IPOPT on the recorded closed loops.
        "convexify_strategy": "eigen-reflect",
        # the symmetric QR of a dense Hessian of 2 Nc needs many more than the default 50 sweeps
        "max_iter_eig": 200 * 2 * cfg.moves,
        "max_iter": cfg.max_iter,
        "tol_pr": SQP_TOL_PR,
        "tol_du": SQP_TOL_DU,
        "min_step_size": SQP_MIN_STEP,
        # A real backtracking line search: sqpmethod accepts the last trial step even when it
        # failed (default 3 trials of factor 0.8, so t >= 0.51): far from a solution the SQP then
        # bounced between two points until max_iter (1 in 120 cold random problems); 10 trials
        # of 0.7 (t down to 0.03) fixed every one and saves iterations. 0.5 went astray once
        # on the recorded closed loops.
        "max_iter_ls": SQP_LS_TRIALS,
        "beta": SQP_LS_BETA,
        "print_time": False,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "calc_lam_p": False,
        "error_on_fail": False,
    }


def ipopt_options(cfg: NmpcConfig) -> dict:
    return {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "ipopt.max_iter": cfg.max_iter,
        "ipopt.tol": 1e-6,
        "ipopt.warm_start_init_point": "yes",
        "ipopt.mu_init": 1e-3,
    }


# A backend's solve(p, z0) -> (z, cost, x_pred, ok, status, iterations). z = [w | lam_x | lam_g]
# (2 Nc each): the solution in N and N m and the multipliers in the backend's own units, the
# warm start of the next solve; x_pred (Np + 1, 6).
Solution = tuple[np.ndarray, float, np.ndarray, bool, str, int]


def move_range(fins: FinMap, moves: int) -> np.ndarray:
    """The largest |f_u| (N) and |f_r| (N m) of every move, [2 T, 2 a T] repeated: IPOPT's input
    bounds, and du/dv of the SQP problems' scaled moves (``build_sqp_problem``)."""
    return np.tile([2 * fins.max_thrust_n, 2 * fins.lever_arm_m * fins.max_thrust_n], moves)
