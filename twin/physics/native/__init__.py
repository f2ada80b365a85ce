"""The twin's native MuJoCo engine plugins: one shared library, ``libubvms_plugins``.

The library is compiled from every ``*.cc`` in this directory by the package's own install
(``pip install -e .`` or ``pip install .``: scikit-build-core runs CMake, ``CMakeLists.txt``
here) against the headers and libmujoco of the mujoco wheel of the build environment. It
registers, among others, the passive-force plugin ``ubvms.fluid`` (``fluid.cc``): exactly
:meth:`twin.physics.fluid.FluidModel.world_force`, added to ``qfrc_passive`` of the vehicle's root
joints inside ``mj_step``.

:func:`load` loads it once per process (after checking that it was built against the running
MuJoCo); :func:`fluid_config` and :func:`add_fluid_plugin` put a :class:`~twin.physics.fluid.FluidModel`
into an :class:`mujoco.MjSpec`; :func:`set_body_force` and :func:`set_current_offset` write the
instance's state.

``ubvms.fluid`` attributes (all strings; numbers space-separated, see ``fluid.cc``):

===============  ==========================================================================
body             root body it acts on; optional if the instance is attached to that body
d11 d22 d33      linear damping (N s/m, N s/m, N m s/rad)
a11r a22r        added-mass remainders applied as forces (kg)
a_iso            isotropic added mass, the slides' armature (kg): the Froude-Krylov term
munk             Munk moment coefficient m22 - m11 (kg)
current_v0       "vx vy" (m/s); current_amp "ax ay" (m/s); current_period (s)
disturbance      0 or 1; dist_amp, dist_w, dist_phase: 3 numbers each (N, N, N m; rad/s; rad)
dist_ramp        3 amplitudes of the random sinusoids; dist_rw, dist_rphase: 3 x 24, axis-major
===============  ==========================================================================

State (``nstate`` = ``FLUID_NSTATE`` = 4, zeroed by ``mj_resetData``): ``FLUID_STATE_FU`` the
body-frame surge force f_u (N), ``FLUID_STATE_FR`` the yaw moment f_r (N m) of
:meth:`twin.physics.sim.Twin.set_body_force`; ``FLUID_STATE_CURRENT_VX``, ``FLUID_STATE_CURRENT_VY`` the
current offset (vx, vy) (m/s, world frame) of :meth:`twin.physics.sim.Twin.set_current_offset`, added to
the current's velocity (not to its time derivative: a step), as
:meth:`twin.physics.fluid.Current.set_offset`.

The body it acts on must be a child of the world, unrotated, with exactly three joints: a slide
along x, a slide along y, then a hinge about z (``models/ubvms/ubvms.xml``'s ``hull``).
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import os
import re
import sys
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from twin.physics.fluid import FluidModel

__all__ = [
    "FLUID_INSTANCE",
    "FLUID_NSTATE",
    "FLUID_PLUGIN",
    "FLUID_STATE_CURRENT_VX",
    "FLUID_STATE_CURRENT_VY",
    "FLUID_STATE_FR",
    "FLUID_STATE_FU",
    "LIBRARY_ENV",
    "PluginLibraryError",
    "add_fluid_plugin",
    "find_library",
    "fluid_config",
    "fluid_instance",
    "fluid_state_adr",
    "load",
    "plugin_slot",
    "set_body_force",
    "set_current_offset",
]

FLUID_PLUGIN = "ubvms.fluid"
FLUID_INSTANCE = "fluid"  # the instance name add_fluid_plugin and models/ubvms/scene.xml use
FLUID_STATE_FU = 0  # offsets in the instance's plugin_state
FLUID_STATE_FR = 1
FLUID_STATE_CURRENT_VX = 2
FLUID_STATE_CURRENT_VY = 3
FLUID_NSTATE = 4  # fluid.cc kNState
# The attributes fluid.cc declares, in its order.
FLUID_ATTRIBUTES = (
    "body",
    "d11",
    "d22",
    "d33",
    "a11r",
    "a22r",
    "a_iso",
    "munk",
    "current_v0",
    "current_amp",
    "current_period",
    "disturbance",
    "dist_amp",
    "dist_w",
    "dist_phase",
    "dist_ramp",
    "dist_rw",
    "dist_rphase",
)

# Set to a library path to load that one instead of the installed one (a development build).
LIBRARY_ENV = "UBVMS_PLUGIN_LIBRARY"
_DIST = "ubvms-twin"
_LIB_NAME = "libubvms_plugins.dylib" if sys.platform == "darwin" else "libubvms_plugins.so"
_REINSTALL = "reinstall with pip install -e ."

_lock = threading.Lock()
_loaded: Path | None = None
_lib: ctypes.CDLL | None = None


class PluginLibraryError(RuntimeError):
    """The native plugin library is missing, does not load, or was built against another MuJoCo.
    The message is one line."""


def _version_text(v: int) -> str:
    """mjVERSION_HEADER / mj_version() as "X.Y.Z" (4001000 is 4.1.0; before 4.0, 330 was 3.3.0)."""
    if v >= 1_000_000:
        return f"{v // 1_000_000}.{v // 1000 % 1000}.{v % 1000}"
    return f"{v // 100}.{v // 10 % 10}.{v % 10}"


def _candidates() -> list[Path]:
    """Where the library may be, in order: $UBVMS_PLUGIN_LIBRARY; beside this file (a normal
    install, whose wheel puts it in twin/physics/native/); the files the installed distribution recorded
    (an editable install: scikit-build-core installs compiled files into site-packages while
    this package's Python files stay in the source tree)."""
    env = os.environ.get(LIBRARY_ENV)
    if env:
        return [Path(env)]
    found = [Path(__file__).resolve().parent / _LIB_NAME]
    try:
        dists = list(importlib.metadata.distributions(name=_DIST))
    except Exception:  # a broken metadata directory elsewhere on sys.path must not hide ours
        dists = []
    for dist in dists:
        for f in dist.files or ():
            if f.name == _LIB_NAME and f.parent.as_posix() == "twin/physics/native":
                found.append(Path(str(dist.locate_file(f))).resolve())
    return list(dict.fromkeys(found))


def find_library() -> Path:
    """Path of the built libubvms_plugins.

    Raises:
        PluginLibraryError: it is not there (the package was not installed with its native build).
    """
    candidates = _candidates()
    for path in candidates:
        if path.is_file():
            return path
    raise PluginLibraryError(
        f"{_LIB_NAME} not found (looked in {', '.join(str(p) for p in candidates)}): the package's "
        f"native build is missing: {_REINSTALL}"
    )


def _header_version(lib: ctypes.CDLL) -> int:
    """The mjVERSION_HEADER the library was compiled against."""
    fn = lib.ubvms_mujoco_version_header
    fn.restype = ctypes.c_int
    fn.argtypes = []
    return int(fn())


def _running_version() -> int:
    return int(mujoco.mj_version())


def _check_version(built: int, running: int) -> None:
    if built != running:
        raise PluginLibraryError(
            f"{_LIB_NAME} was built against MuJoCo {_version_text(built)}, running "
            f"{_version_text(running)}: {_REINSTALL}"
        )


def load() -> Path:
    """Load the plugin library into MuJoCo (``mj_loadPluginLibrary``) once per process, after
    checking that it was built against the running MuJoCo. Idempotent; thread-safe.

    Returns:
        The library's path.

    Raises:
        PluginLibraryError: the library is missing, does not load, or was built against another
            MuJoCo version (the message says which and how to rebuild).
    """
    global _loaded, _lib
    with _lock:
        if _loaded is not None:
            return _loaded
        path = find_library()
        running = _running_version()
        try:
            # Loading runs the library's registration; it registers nothing unless the running
            # libmujoco is the one it was compiled against (ubvms_plugins.h), so this is safe.
            lib = ctypes.CDLL(str(path))
        except OSError as exc:
            # A MuJoCo upgrade: the library needs libmujoco.so.<the version it was built against>.
            m = re.search(r"libmujoco\.so\.(\d+)\.(\d+)\.(\d+)", str(exc))
            if m:
                built = int(m.group(1)) * 1_000_000 + int(m.group(2)) * 1000 + int(m.group(3))
                _check_version(built, running)
            raise PluginLibraryError(f"cannot load {path}: {exc}: {_REINSTALL}") from exc
        _check_version(_header_version(lib), running)
        mujoco.mj_loadPluginLibrary(str(path))
        _lib, _loaded = lib, path
        return path


def plugin_slot(name: str) -> int:
    """The registry slot of a plugin (what ``model.plugin[instance]`` holds), -1 if no plugin of
    that name is registered. Loads the library if needed."""
    load()
    assert _lib is not None
    fn = _lib.ubvms_plugin_slot
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_char_p]
    return int(fn(name.encode()))


# ------------------------------------------------------------------------------ ubvms.fluid
def _num(x: float) -> str:
    """A float as text that parses back to the same double (repr: shortest round trip)."""
    return repr(float(x))


def _nums(xs: object) -> str:
    return " ".join(_num(x) for x in np.ravel(np.asarray(xs, dtype=float)))


def fluid_config(fluid: FluidModel) -> dict[str, str]:
    """The ``ubvms.fluid`` attributes that make the plugin compute exactly
    ``fluid.world_force`` (its vehicle coefficients, its Current and its Disturbance with the
    random draws it made from its seed). No ``body``: :func:`add_fluid_plugin` attaches the
    instance to the body instead."""
    cur, dist = fluid.current, fluid.disturbance
    return {
        "d11": _num(fluid.d11),
        "d22": _num(fluid.d22),
        "d33": _num(fluid.d33),
        "a11r": _num(fluid.a11r),
        "a22r": _num(fluid.a22r),
        "a_iso": _num(fluid.a_iso),
        "munk": _num(fluid.munk),
        "current_v0": _nums(cur._v0),
        "current_amp": _nums(cur._amp),
        "current_period": _num(cur.period_s),
        "disturbance": "1" if dist.enabled else "0",
        "dist_amp": _nums(dist._amp),
        "dist_w": _nums(dist._w),
        "dist_phase": _nums(dist._phase),
        # Every column of _ramp is the same per-axis amplitude.
        "dist_ramp": _nums(dist._ramp[:, 0]),
        "dist_rw": _nums(dist._rw),
        "dist_rphase": _nums(dist._rphase),
    }


def add_fluid_plugin(
    spec: mujoco.MjSpec, body_name: str, config: Mapping[str, str], name: str = FLUID_INSTANCE
) -> None:
    """Declare ``ubvms.fluid`` in ``spec`` and attach an instance named ``name`` with ``config``
    (:func:`fluid_config`) to the body ``body_name`` (the vehicle's root body, e.g.
    ``"ubvms/hull"``). Loads the library if needed. The attributes are checked when the spec is
    compiled (an error names the bad one).

    Raises:
        ValueError: no such body, or an attribute name ``ubvms.fluid`` does not have.
        PluginLibraryError: see :func:`load`.
    """
    load()
    body = spec.body(body_name)
    if body is None:
        raise ValueError(f"add_fluid_plugin: the spec has no body {body_name!r}")
    unknown = sorted(set(config) - set(FLUID_ATTRIBUTES))
    if unknown:
        raise ValueError(
            f"add_fluid_plugin: unknown attribute(s) {', '.join(unknown)}; "
            f"{FLUID_PLUGIN} has: {' '.join(FLUID_ATTRIBUTES)}"
        )
    spec.activate_plugin(FLUID_PLUGIN)
    plugin = spec.add_plugin(name=name, plugin_name=FLUID_PLUGIN, active=True)
    plugin.config = {str(k): str(v) for k, v in config.items()}
    body.plugin = plugin  # copies the instance's name: the body refers to it


def fluid_instance(model: mujoco.MjModel, name: str = FLUID_INSTANCE) -> int:
    """The id of the ``ubvms.fluid`` instance ``name`` in a compiled model.

    Raises:
        ValueError: the model has no plugin instance of that name, or it is not ``ubvms.fluid``.
    """
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PLUGIN, name)
    if i < 0:
        raise ValueError(f"the model has no plugin instance {name!r} (expected a {FLUID_PLUGIN} instance)")
    if int(model.plugin[i]) != plugin_slot(FLUID_PLUGIN):
        raise ValueError(f"plugin instance {name!r} is not a {FLUID_PLUGIN} instance")
    return int(i)


def fluid_state_adr(model: mujoco.MjModel, instance: int | str = FLUID_INSTANCE) -> int:
    """Address of the instance's state in ``data.plugin_state``: f_u at
    ``adr + FLUID_STATE_FU``, f_r at ``adr + FLUID_STATE_FR``, the current offset at
    ``adr + FLUID_STATE_CURRENT_VX`` and ``adr + FLUID_STATE_CURRENT_VY``. ``instance``: id or
    name."""
    i = fluid_instance(model, instance) if isinstance(instance, str) else int(instance)
    return int(model.plugin_stateadr[i])


def set_body_force(
    model: mujoco.MjModel, data: mujoco.MjData, instance: int | str, f_u: float, f_r: float
) -> None:
    """Set the body-frame surge force f_u (N) and yaw moment f_r (N m) the instance applies
    (held until changed; ``mj_resetData`` zeroes them)."""
    adr = fluid_state_adr(model, instance)
    data.plugin_state[adr + FLUID_STATE_FU] = f_u
    data.plugin_state[adr + FLUID_STATE_FR] = f_r


def set_current_offset(
    model: mujoco.MjModel, data: mujoco.MjData, instance: int | str, vx: float, vy: float
) -> None:
    """Set the current offset (vx, vy) (m/s, world frame) the instance adds to the current's
    velocity (not to its time derivative: a step); held until changed, ``mj_resetData`` zeroes
    it. While both are 0 the force is exactly the one without an offset."""
    adr = fluid_state_adr(model, instance)
    data.plugin_state[adr + FLUID_STATE_CURRENT_VX] = vx
    data.plugin_state[adr + FLUID_STATE_CURRENT_VY] = vy
