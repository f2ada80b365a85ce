"""Many runs in one process, as a study's worker makes them: job after job through
twin.study.run_job (and the driver's twin.study.store), on the realistic sensors (the rendered
overhead camera: two EGL contexts a run; the scanning sonar: ray casting). Memory, open files,
threads and GL contexts must not grow with the runs; bench/bench_memory.py measures 200 runs."""

from __future__ import annotations

import gc
import os
from pathlib import Path

import pytest
from conftest import ROOT

from twin.study import Job, load_study, run_job, store

pytestmark = pytest.mark.slow  # full closed loops (docs/testing.md)

SCENARIO = (ROOT / "scenarios" / "paper_curve_2obs.toml").as_posix()
# 1 s simulated: 11 camera frames (one full frame, then the tracking window), 36 sonar pings, ~5
# NMPC solves; the run's set-up (world, camera, NMPC) is most of its ~2 s.
SECONDS = 1.0
# The first runs raise the RSS by ~40 MB (libraries' caches, the EGL display, the allocator's
# arenas); after WARMUP it moves only in steps of the allocator (below).
WARMUP = 5
MEASURED = 20
# RSS growth allowed over the MEASURED runs (MB). Measured on this 2-core machine, 1 s runs:
# without a leak the RSS moved by 10.2 MB from run 5 to run 25 and then not at all up to run 40:
# one step of 9.4 MiB, where glibc's malloc, its mmap threshold raised, took the camera's
# 9.8 MB noise buffer (1280 x 960 float64) from its heap instead of a fresh mapping. The bound
# leaves room for two such steps and catches (each measured the same way):
# * one OverheadCamera left open, even once: ~190-200 MB (its two GL contexts with llvmpipe's
#   buffers; the 128 x 128 tracking window's context alone: 66 MB);
# * a closed camera kept referenced every run: ~35 MB a run (its scratch MjData and frame,
#   grey and noise buffers);
# * a run's world (twin.physics.sim.Twin with its MjModel and MjData) left to the cycle collector: 4-8 MB
#   a run, +89 and +154 MB over the 20 runs in two runs of this test (bench/bench_memory.py: +357
#   MB from run 20 to run 200, 5-15 worlds waiting at a time, no full collection in 200 runs);
# i.e. any leak above 1.25 MB a run.
RSS_BOUND_MB = 25.0


def _study(tmp_path: Path, runs: int) -> list[Job]:
    """``runs`` jobs of the shortened scenario, made as ``twin study`` makes them."""
    path = tmp_path / "long_runs.toml"
    path.write_text(
        f'[study]\nname = "long_runs"\nscenarios = ["{SCENARIO}"]\nseeds = {runs}\nfirst_seed = 0\n\n'
        f'[fixed]\nscenario.duration_s = {SECONDS}\nsensors.camera.mode = "rendered"\n'
        'sensors.sonar.mode = "scanning"\n',
        encoding="utf-8",
    )
    return load_study(path).jobs()


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS in /proc/self/status")


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


def _alive() -> dict[str, int]:
    """A run's objects still in memory, counted among gc's tracked objects without collecting:
    GL contexts not freed, the camera's render views (each with a GL and a render context),
    cameras, worlds and closed loops. The views the process keeps for its next camera (and
    their GL contexts) are not a run's: they are counted apart, and never more than the
    pool's bound."""
    from sensors import camera
    from sensors.camera import OverheadCamera, _View
    from twin.physics.sim import Twin
    from twin.run.loop import ClosedLoop

    kept = camera._VIEWS
    assert len(kept) <= kept.keep
    counts = {"open GL contexts": 0, "camera views": 0, "cameras": 0, "worlds": 0, "loops": 0}
    for o in gc.get_objects():
        t = type(o)
        if t.__name__ == "GLContext" and t.__module__.startswith("mujoco"):
            counts["open GL contexts"] += getattr(o, "_context", None) is not None and not kept.holds(o)
        elif t is _View:
            counts["camera views"] += not kept.holds(o)
        elif t is OverheadCamera:
            counts["cameras"] += 1
        elif t is Twin:
            counts["worlds"] += 1
        elif t is ClosedLoop:
            counts["loops"] += 1
    return counts


def _run(job: Job, out: Path) -> None:
    res = run_job(job)
    assert "error" not in res, res["error"]
    store(out, res)


def test_a_run_frees_its_world_and_gl_contexts_without_the_cycle_collector(tmp_path: Path) -> None:
    # A worker's collector seldom makes a full pass (its long-lived objects are the libraries'),
    # so whatever a reference cycle holds stays, run after run: here the collector is off.
    (job,) = _study(tmp_path, 1)
    gc.collect()
    before = _alive()
    gc.disable()
    try:
        res = run_job(job)
        after = _alive()
    finally:
        gc.enable()
    assert "error" not in res, res["error"]
    left = {k: after[k] - before[k] for k in after if after[k] > before[k]}
    assert not left, f"still alive after the run (the collector off: kept, or in a reference cycle): {left}"


def test_memory_files_threads_and_gl_contexts_stay_flat_over_consecutive_runs(tmp_path: Path) -> None:
    jobs = _study(tmp_path, WARMUP + MEASURED)
    out = tmp_path / "out"
    alive0 = _alive()
    for job in jobs[:WARMUP]:
        _run(job, out)
    rss0, fds0, threads0 = _rss_mb(), _fds(), _threads()
    rss = []
    for job in jobs[WARMUP:]:
        _run(job, out)
        rss.append(_rss_mb())
    growth = rss[-1] - rss0
    trace = " ".join(f"{r:.0f}" for r in rss)
    assert growth < RSS_BOUND_MB, (
        f"RSS grew {growth:.1f} MB over {MEASURED} runs (bound {RSS_BOUND_MB:g} MB): from {rss0:.0f} MB "
        f"after {WARMUP} runs to {trace} MB after each"
    )
    # Other tests' leftovers may be freed meanwhile: counts may drop, never grow.
    fds, threads = _fds(), _threads()
    assert fds <= fds0, f"open file descriptors: {fds0} after {WARMUP} runs, {fds} after {MEASURED} more"
    assert threads <= threads0, f"threads: {threads0} after {WARMUP} runs, {threads} after {MEASURED} more"
    alive = _alive()
    grown = {k: alive[k] - alive0[k] for k in alive if alive[k] > alive0[k]}
    assert not grown, f"left alive by {WARMUP + MEASURED} runs: {grown}"
    assert len(list((out / "runs").iterdir())) == WARMUP + MEASURED


def _dm_contexts() -> int:
    """dm_control's EGL contexts not destroyed (physics.render()'s; twin.env.TwinPhysics)."""
    from dm_control._render import base

    # type(), not isinstance(): gc's list holds dead weak proxies, which isinstance trips on.
    return sum(
        issubclass(type(o), base.ContextBase) and getattr(o, "_context", None) is not None
        for o in gc.get_objects()
    )


def test_learning_environment_episodes_leave_nothing_behind() -> None:
    """Episode after episode in one GymEnv (twin/env.py), each a new world and rendered camera,
    with dm_control's own render context for ``render()``: with the collector off, nothing a
    past episode made stays alive (the task keeps only the current episode's). The RSS, measured
    over 40 such episodes with the collector on, rises to 545-548 MB by the 17th to 30th
    (allocator and caches) and then stays within 545-549 MB to the 40th (docs/results.md "Long runs")."""
    import numpy as np

    import twin.env as te

    env = te.GymEnv(
        SCENARIO,
        render_mode="rgb_array",
        overrides={"scenario.duration_s": SECONDS, "sensors.sonar.mode": "scanning"},
    )

    def episode(seed: int) -> None:
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(np.array([10.0, 10.0]))
            done = term or trunc
        assert env.render().shape[2] == 3

    gc.collect()
    gc.disable()
    try:
        for seed in range(2):
            episode(seed)
        alive0, ctx0 = _alive(), _dm_contexts()
        for seed in range(2, 6):
            episode(seed)
        alive, ctx = _alive(), _dm_contexts()
    finally:
        gc.enable()
        env.close()
    grown = {k: alive[k] - alive0[k] for k in alive if alive[k] > alive0[k]}
    assert not grown, f"left alive by 4 episodes (the collector off): {grown}"
    assert ctx <= ctx0 == 1, f"dm_control render contexts: {ctx0} after 2 episodes, {ctx} after 4 more"
    gc.collect()
    assert _dm_contexts() == 0, "GymEnv.close() left a render context"
