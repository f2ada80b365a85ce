"""The "sqp_codegen" NMPC solver: sqpmethod + qrqp generated as C, compiled once, cached on disk.

What is compiled (one shared library per problem structure): a CasADi Function of one flat
input vector

    [p (the NMPC's parameters, controllers.nmpc_problem.ParamLayout) | w0 | lam_x0 | lam_g0]

to one flat output vector [w | lam_x | lam_g | f | x_pred (Np + 1 rows of 6)]: the whole
sqpmethod + qrqp solve of ``build_sqp_problem`` (the options of ``"sqp"``) and the
prediction of its solution, w in N and N m (the scaling to the problem's units is inside);
next to it the prediction alone and the cost's gradient ([p | w] -> .), for a failed
solve's shifted moves and the KKT check of a small-step stop. It is called through ctypes
(PyDLL: the GIL is held) on preallocated buffers: the NMPC packs its parameters straight
into the input buffer, the warm start goes in and comes out as one block, one copy of the
output is all the unpacking. sqpmethod's generated code keeps its iteration count and exit
reason local; the build adds two globals they are copied to at each exit of the loop
(``_instrument``), so a compiled solve reports them as an in-process one does.

Compile time: Np 25, Nc 1, 2 obstacle slots 6-15 s (gcc 12 -O3, 2 cores shared with other
jobs; -O1 builds in 4 s and runs 5 % slower); Nc = 5 45 s; Nc = 25 about 4 min (CasADi's own
derivatives over the MX chain, a dense Hessian of 50).

Cache key: a hash of the problem's structure only, since every number that is not a size is
a parameter (weights, fin lever arm and limits, Ts, the model): controllers.nmpc_problem's
PROBLEM_VERSION and a hash of its builders' source (problem_source_hash), Np, Nc, the
obstacle slots, the solver and its options (max_iter, tolerances, line search ...), the
CasADi version, this module's CODEGEN_VERSION and the platform, then the compiler (its
``--version``) and flags. Changing a weight or a model parameter
reuses the library. The file is ``<structure>-<compiler>.so``: with no compiler at hand, a
library built for the same structure by any compiler is used.

Cache directory: ``$UBVMS_CACHE_DIR``, else ``$XDG_CACHE_HOME/ubvms-twin``, else
``~/.cache/ubvms-twin`` (its ``nmpc/`` subdirectory); where that cannot be written (a
read-only home, a sandbox), a per-user temporary directory ``<tmp>/ubvms-twin-<uid>/nmpc``
(mode 0700, refused if another user owns it). Never inside the package, which may be
installed read-only. A library already present in the first directory is used even if that
directory is read-only.

Concurrency: a build takes an exclusive ``fcntl`` lock on ``<key>.lock`` next to the
library, checks again whether another process built it meanwhile, generates and compiles in
a private temporary directory inside the cache and moves the library into place with
``os.replace`` (atomic): two processes building one key both end with the same valid
library, no one ever loads a half-written file.

Compiler: ``$CC`` (may carry flags, e.g. ``CC="gcc -m64"``), else the first of ``cc``,
``gcc``, ``clang`` on the PATH. Flags: CFLAGS below (-O3; no -ffast-math: IEEE results, the
in-process solver's to rounding; no -march=native: a cache on a shared home may serve
another CPU; -fno-math-errno measured no faster). Without a compiler and without a cached
library, Nmpc(...) raises CodegenError naming controller.solver and what is allowed.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import platform
import re
import shlex
import shutil
import stat
import subprocess
import tempfile
import time
import weakref
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from controllers import nmpc_problem as nmpc
from controllers.nmpc_problem import SMALL_STEP_KKT, kkt_multipliers

try:
    import fcntl
except ImportError:  # not POSIX: builds are still atomic (os.replace), only not serialised
    fcntl = None  # type: ignore[assignment]

# Bump when the generated function's interface or the instrumentation changes.
CODEGEN_VERSION = 1
CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-plt")
COMPILERS = ("cc", "gcc", "clang")
COMPILE_TIMEOUT_S = 600.0

# Libraries compiled by this process, and the seconds each took (the tests and the benchmark
# read them: a change of weights must not add one).
BUILDS: list[tuple[Path, float]] = []


class CodegenError(RuntimeError):
    """The compiled solver cannot be built or loaded."""


# ----------------------------------------------------------------------------- the cache
def cache_root() -> Path:
    """The configured cache directory (not checked for writability)."""
    env = os.environ.get("UBVMS_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "ubvms-twin"
    return Path.home() / ".cache" / "ubvms-twin"


def _fallback_root() -> Path:
    uid = os.getuid() if hasattr(os, "getuid") else os.getpid()
    return Path(tempfile.gettempdir()) / f"ubvms-twin-{uid}"


def cache_dirs() -> list[Path]:
    """Where compiled libraries are looked for, in order; the first writable one gets builds."""
    return [cache_root() / "nmpc", _fallback_root() / "nmpc"]


def _writable_dir(d: Path, private: bool) -> bool:
    """Make d (and its parents) if needed; True if we may create files in it."""
    try:
        if private:
            d.parent.mkdir(mode=0o700, exist_ok=True)
            st = os.lstat(d.parent)
            if not stat.S_ISDIR(st.st_mode) or (hasattr(os, "getuid") and st.st_uid != os.getuid()):
                return False  # a symlink or another user's directory in a shared /tmp
            d.mkdir(mode=0o700, exist_ok=True)
        else:
            d.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=d, prefix=".probe-", delete=True)
        probe.close()
        return True
    except OSError:
        return False


# ----------------------------------------------------------------------------- the compiler
def find_compiler() -> list[str] | None:
    """The C compiler command: $CC, else cc / gcc / clang on the PATH; None if there is none."""
    env = os.environ.get("CC")
    if env:
        cmd = shlex.split(env)
        exe = shutil.which(cmd[0]) if cmd else None
        return [exe, *cmd[1:]] if exe else None
    for name in COMPILERS:
        exe = shutil.which(name)
        if exe:
            return [exe]
    return None


@lru_cache(maxsize=8)
def _compiler_id(cmd: tuple[str, ...]) -> str:
    try:
        out = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return f"{' '.join(cmd)} | {out.strip().splitlines()[0] if out.strip() else '?'}"


def _digest(obj: object, n: int = 16) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:n]


def structure_key(structure: dict) -> str:
    """The hash of the problem's structure (sizes, solver options, CasADi, platform)."""
    return _digest(
        {
            **structure,
            "codegen_version": CODEGEN_VERSION,
            "casadi": ca.__version__,
            "machine": platform.machine(),
            "system": platform.system(),
        }
    )


def compiler_key(cmd: list[str]) -> str:
    return _digest({"compiler": _compiler_id(tuple(cmd)), "cflags": CFLAGS}, 8)


# ----------------------------------------------------------------------------- instrumenting
# sqpmethod's loop exits (casadi/solvers/sqpmethod.cpp, codegen_body): converged, iteration
# limit, step too small. Each must appear exactly once in the generated code.
_EXITS = (
    (re.compile(r"if \(iter_count >= \S+ && pr_inf < \S+ && du_inf < \S+\) break;"), 1),
    (re.compile(r"if \(iter_count >= \d+\) break;"), 2),
    (re.compile(r"if \(iter_count >= 1 && iter_count >= \S+ && dx_norminf <= \S+\) break;"), 3),
)
STATUS = {
    0: "evaluation failed",
    1: "Solve_Succeeded",
    2: "Maximum_Iterations_Exceeded",
    3: "Search_Direction_Becomes_Too_Small",
}


def _instrument(code: str, name: str) -> str:
    """Copy sqpmethod's iteration count and exit reason to globals ``<name>_iter`` and
    ``<name>_status`` (0: left the loop otherwise, e.g. a NaN in an evaluation)."""
    for rx, code_no in _EXITS:
        hits = rx.findall(code)
        if len(hits) != 1:
            raise CodegenError(
                f"CasADi {ca.__version__}'s generated sqpmethod code is not the one this module "
                f"instruments ({len(hits)} matches of {rx.pattern!r}): use controller.solver = 'sqp'"
            )
        stmt = hits[0][: -len("break;")]
        code = code.replace(
            hits[0], f"{stmt}{{ {name}_status = {code_no}; {name}_iter = (int) iter_count; break; }}"
        )
    decl = f"int {name}_status = 0;\nint {name}_iter = 0;\n"
    head, sep, tail = code.partition("#include <math.h>\n")
    if not sep:
        raise CodegenError("unexpected generated code: no #include <math.h>")
    return head + sep + decl + tail


def _build(fns: list[ca.Function], name: str, lib: Path, cmd: list[str]) -> None:
    """Generate, instrument and compile fns into lib, atomically (under the caller's lock)."""
    t0 = time.perf_counter()
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for fn in fns:
        cg.add(fn)
    code = _instrument(cg.dump(), name)
    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=f".build-{name}-") as tmp:
        src, out = Path(tmp) / f"{name}.c", Path(tmp) / f"{name}.so"
        src.write_text(code, encoding="utf-8")
        proc = subprocess.run(
            [*cmd, *CFLAGS, "-o", str(out), str(src), "-lm"],
            capture_output=True,
            text=True,
            timeout=COMPILE_TIMEOUT_S,
        )
        if proc.returncode != 0 or not out.exists():
            raise CodegenError(
                f"controller.solver = 'sqp_codegen': compiling {name} with {' '.join(cmd)} failed:\n"
                f"{proc.stderr[-2000:]}"
            )
        os.chmod(out, 0o755)
        os.replace(src, lib.with_suffix(".c"))  # kept next to the library, for reading
        os.replace(out, lib)
    BUILDS.append((lib, time.perf_counter() - t0))


def library_for(fn_factory, structure: dict) -> tuple[Path, str]:
    """The compiled library for this structure: found in the cache or built (``fn_factory()``
    gives the CasADi Functions to generate, the first named ``name``). Returns (path, name)."""
    skey = structure_key(structure)
    name = f"ubvms_nmpc_{skey}"
    cmd = find_compiler()
    dirs = cache_dirs()
    if cmd is None:
        for d in dirs:
            found = sorted(d.glob(f"{skey}-*.so"), key=lambda f: f.stat().st_mtime) if d.is_dir() else []
            if found:
                return found[-1], name
        raise CodegenError(
            "controller.solver = 'sqp_codegen' needs a C compiler to build its solver library "
            f"(structure key {skey}, none cached in {', '.join(str(d) for d in dirs)}): none found "
            "(set CC or install gcc / clang); allowed: 'ipopt', 'sqp' (no compiler needed), 'sqp_codegen'"
        )
    fname = f"{skey}-{compiler_key(cmd)}.so"
    for d in dirs:
        if (d / fname).is_file():
            return d / fname, name
    for i, d in enumerate(dirs):
        if not _writable_dir(d, private=i > 0):
            continue
        lib = d / fname
        with open(d / f"{skey}.lock", "a") as lock:
            if fcntl is not None:
                fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if not lib.is_file():  # another process may have built it while we waited
                _build(fn_factory(name), name, lib, cmd)
        return lib, name
    raise CodegenError(
        f"controller.solver = 'sqp_codegen': no writable cache directory for its library "
        f"(tried {', '.join(str(d) for d in dirs)}; set UBVMS_CACHE_DIR)"
    )


# ----------------------------------------------------------------------------- the solver
class _Library:
    """A generated CasADi function of one input and one output vector in a shared library,
    called through ctypes on fixed buffers."""

    def __init__(self, path: Path, name: str, inp: np.ndarray, out: np.ndarray) -> None:
        # PyDLL: the GIL is held during the call, so the status globals are read by the caller
        # of the call that set them, and calls from several threads cannot interleave.
        lib = ctypes.PyDLL(str(path))
        self.path = path

        def sym(suffix: str, restype=ctypes.c_int):
            fn = getattr(lib, name + suffix)
            fn.restype = restype
            return fn

        prefix = f"ubvms_nmpc_{path.stem.split('-')[0]}"  # the generated file's name
        int_size, real_size = (getattr(lib, f"{prefix}_casadi_{t}_size") for t in ("int", "real"))
        int_size.restype = real_size.restype = ctypes.c_int
        if int_size() != 8 or real_size() != 8:
            raise CodegenError(f"{path}: casadi_int or casadi_real is not 8 bytes")
        n_in, n_out = sym("_n_in", ctypes.c_longlong)(), sym("_n_out", ctypes.c_longlong)()
        if (n_in, n_out) != (1, 1):
            raise CodegenError(f"{path}: {name} has {n_in} inputs, {n_out} outputs, expected 1, 1")
        sz = [ctypes.c_longlong() for _ in range(4)]
        if sym("_work")(*(ctypes.byref(s) for s in sz)):
            raise CodegenError(f"{path}: {name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (max(1, int(s.value)) for s in sz)
        sym("_incref", None)()
        self._mem = int(sym("_checkout")())
        self._inp, self._out = inp, out  # kept alive: the pointers below point into them
        self._arg = (ctypes.c_void_p * sz_arg)()
        self._res = (ctypes.c_void_p * sz_res)()
        self._arg[0] = inp.ctypes.data
        self._res[0] = out.ctypes.data
        self._iw = np.zeros(sz_iw, dtype=np.int64)
        self._wk = np.zeros(sz_w)
        fn = sym("")
        fn.argtypes = (ctypes.c_void_p,) * 4 + (ctypes.c_int,)
        self._fn = fn
        self._call_args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._wk.ctypes.data,
            self._mem,
        )
        self._lib = lib
        weakref.finalize(self, _release, sym("_release", None), sym("_decref", None), self._mem)

    def __call__(self) -> int:
        return int(self._fn(*self._call_args))


def _release(release, decref, mem: int) -> None:
    release(mem)
    decref()


class CompiledSqp:
    """The "sqp_codegen" backend of controllers.nmpc.Nmpc: the in-process "sqp" backend's
    scaled problem and options, as one compiled function (see the module docstring)."""

    def __init__(self, cfg, fins) -> None:
        n, nc, m = cfg.horizon, cfg.moves, cfg.max_obstacles
        self.horizon = n
        self.layout = nmpc.ParamLayout(n, m)
        nw = ng = 2 * nc
        npar = self.layout.size
        self._np, self._nw = npar, nw
        self._f = 2 * nw + ng  # where the cost is in the output
        self.scale = nmpc.move_range(fins, nc)
        # input [p | w0 | lam_x0 | lam_g0]; output [w | lam_x | lam_g | f | x_pred]: w in N and
        # N m (scaled inside), so the warm start goes in and comes out as one block
        self._inp = np.zeros(npar + nw + nw + ng)
        self._out = np.zeros(2 * nw + ng + 1 + 6 * (n + 1))
        # the prediction alone (a failed solve's shifted moves) and the gradient: [p | w] -> .
        self._pinp = np.zeros(npar + nw)
        self._pout = np.zeros(6 * (n + 1))
        self._gout = np.zeros(nw)
        structure = {
            "problem_version": nmpc.PROBLEM_VERSION,
            "problem_source": nmpc.problem_source_hash(),
            "np": n,
            "nc": nc,
            "max_obstacles": m,
            "formulation": "build_sqp_problem",
            "solver": "sqpmethod+qrqp",
            "options": nmpc.sqp_options(cfg),
        }

        def factory(name: str) -> list[ca.Function]:
            prob = nmpc.build_sqp_problem(n, nc, m)
            nlp = {"x": prob.w, "p": prob.p, "f": prob.f, "g": prob.g}
            solver = ca.nlpsol("nmpc_sqp", "sqpmethod", nlp, nmpc.sqp_options(cfg, prob))
            predict = ca.Function("predict", [prob.w, prob.p], [prob.x_pred])
            if prob.jac_fg is not None:
                gradient = ca.Function("grad", [prob.w, prob.p], [prob.jac_fg(prob.w, prob.p)[1]])
            else:
                gradient = ca.Function("grad", [prob.w, prob.p], [ca.gradient(prob.f, prob.w)])
            lay = self.layout.slices

            def scale_of(p):  # du/dv for every move: [2 T, 2 a T] repeated
                t_max, a = p[lay["t_max"]], p[lay["lever_arm"]]
                return ca.repmat(ca.vertcat(2 * t_max, 2 * a * t_max), nc, 1)

            z = ca.MX.sym("z", self._inp.size)
            p, scale = z[:npar], scale_of(z[:npar])
            v0, lam0 = z[npar : npar + nw] / scale, z[npar + nw :]
            r = solver(p=p, x0=v0, lam_x0=lam0[:nw], lam_g0=lam0[nw:], lbx=-ca.inf, ubx=ca.inf, lbg=-1, ubg=1)
            out = ca.vertcat(r["x"] * scale, r["lam_x"], r["lam_g"], r["f"], ca.vec(predict(r["x"], p)))
            zp = ca.MX.sym("zp", self._pinp.size)
            pp = zp[:npar]
            vp = zp[npar:] / scale_of(pp)
            return [
                ca.Function(name, [z], [out]),
                ca.Function(f"{name}_predict", [zp], [ca.vec(predict(vp, pp))]),
                ca.Function(f"{name}_grad", [zp], [gradient(vp, pp)]),
            ]

        path, name = library_for(factory, structure)
        try:
            self._load(path, name)
        except (OSError, AttributeError, ValueError, CodegenError) as exc:
            # A library that does not load (truncated or edited by hand; never one of ours
            # half-written): built again in its place, once.
            try:
                path.unlink()
            except OSError:
                msg = f"controller.solver = 'sqp_codegen': {path} does not load ({exc})"
                raise CodegenError(msg) from exc
            path, name = library_for(factory, structure)
            self._load(path, name)
        self.library_path = path

    def _load(self, path: Path, name: str) -> None:
        self._lib = _Library(path, name, self._inp, self._out)
        self._plib = _Library(path, f"{name}_predict", self._pinp, self._pout)
        self._glib = _Library(path, f"{name}_grad", self._pinp, self._gout)
        self._status = ctypes.c_int.in_dll(self._lib._lib, f"{name}_status")
        self._iters = ctypes.c_int.in_dll(self._lib._lib, f"{name}_iter")

    def param_buffer(self) -> np.ndarray:
        """The input buffer's parameter block: the NMPC packs into it directly."""
        return self._inp[: self._np]

    def _with_moves(self, w: np.ndarray, p: np.ndarray) -> None:
        self._pinp[: self._np] = p
        self._pinp[self._np :] = w

    def predict(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        self._with_moves(w, p)
        if self._plib():
            return np.full((self.horizon + 1, 6), np.nan)
        return self._pout.reshape(self.horizon + 1, 6).copy()

    def solve(self, p: np.ndarray, z0: np.ndarray):
        if p.base is not self._inp:  # Nmpc packs in place; anyone else is copied in
            self._inp[: self._np] = p
        self._inp[self._np :] = z0
        self._status.value = 0
        self._iters.value = 0
        flag = self._lib()
        code, iters = self._status.value, self._iters.value
        if flag != 0:
            return z0, float("nan"), np.empty(0), False, f"exception: evaluation failed ({flag})", iters
        out = self._out.copy()  # one copy; what is returned are views of it
        fi = self._f
        f = float(out[fi])
        # Converged, and finite: sqpmethod's norms skip a NaN (fmax), so a NaN in the problem
        # "converges" at once; the cost at the solution is NaN then.
        ok = code == 1 and math.isfinite(f)
        status = STATUS.get(code, f"status {code}") if ok or code != 1 else "not finite"
        z = out[:fi]
        if code == 3 and math.isfinite(f):  # a small step: accepted if it passes a KKT check
            nw = self._nw
            self._with_moves(z[:nw], self._inp[: self._np])
            lam = None if self._glib() else kkt_multipliers(self._gout, z[:nw] / self.scale)
            if lam is not None:
                ok, status = True, SMALL_STEP_KKT
                z[nw : 2 * nw] = 0.0
                z[2 * nw :] = lam
        return z, f, out[fi + 1 :].reshape(self.horizon + 1, 6), ok, status, iters
