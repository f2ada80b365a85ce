"""Hostile input: no accepted input may crash, hang or litter; every rejected one says why in one
line (file, key, value, what is allowed), exits 2 and writes nothing.

Property tests (hypothesis) throw huge finite values, tiny positive values, huge integers,
non-finite numbers, wrong types and control characters at every scenario key and every flag;
accepted scenarios are then run (shortened) to show they complete in bounded work.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import typing
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, run_twin
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from twin.cli import main
from twin.io.outputs import OutputDir
from twin.scenario import (
    ARM_RANGES,
    MAX_DURATION_S,
    ArmTarget,
    ObstacleConfig,
    ScenarioError,
    load_scenario,
    scenario_from_text,
    settings_table,
    work_estimate,
)
from twin.scenario.engine import range_text
from twin.scenario.schema import SECTIONS

POOL_LINE = ROOT / "scenarios" / "pool_line.toml"
CONTROL = re.compile(r"[\x00-\x1f\x7f\x85\u2028\u2029]")


# --------------------------------------------------------------------------------- helpers
def _fields() -> list[tuple[str, dataclasses.Field, Any]]:
    """Every scenario key as an override names it, with its field and type."""
    out = []

    def walk(prefix: str, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(f"{prefix}.{f.name}", tp)
            else:
                out.append((f"{prefix}.{f.name}", f, tp))

    for name, cls in SECTIONS.items():
        walk(name, cls)
    for f in dataclasses.fields(ObstacleConfig):
        out.append((f"obstacles.0.{f.name}", f, typing.get_type_hints(ObstacleConfig)[f.name]))
    return out


FIELDS = _fields()
KEYS = [k for k, _, _ in FIELDS]


def _numbers(tp: Any) -> bool:
    """Whether a field's values are numbers (or arrays of numbers)."""
    origin = typing.get_origin(tp)
    if origin is not None and origin is not tuple:
        return any(_numbers(a) for a in typing.get_args(tp) if a is not type(None))
    if origin is tuple:
        return any(_numbers(a) for a in typing.get_args(tp) if a is not Ellipsis)
    return tp in (int, float)


def _call(argv: list[str]) -> tuple[int, str, str]:
    """``twin`` in-process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = int(exc.code or 0)
    return code, out.getvalue(), err.getvalue()


def _assert_one_line(text: str) -> str:
    lines = text.splitlines()
    assert len(lines) == 1 and text.endswith("\n"), repr(text)
    assert not CONTROL.search(lines[0]), repr(text)
    assert "Traceback" not in text
    return lines[0]


def _tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


# Hostile values: huge finite, tiny positive, huge integers, non-finite, wrong types, control
# characters, nested arrays.
HUGE = st.sampled_from([1e308, -1e308, 1.7976931348623157e308, 1e300, 1e20, -1e20])
TINY = st.sampled_from([5e-324, 1e-300, 1e-12, -5e-324])
HUGE_INT = st.sampled_from([10**20, -(10**20), 2**63, 2**64 + 1, 10**400])
NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])
TEXT = st.text(alphabet=st.characters(codec="utf-8"), max_size=12) | st.sampled_from(
    ["a\nb", "\x1b[31m", "x\r\ny", "../x", "", " ", "\u2028", "a" * 300]
)
SCALAR = HUGE | TINY | HUGE_INT | NONFINITE | st.floats() | st.integers() | st.booleans() | TEXT
HOSTILE = SCALAR | st.lists(SCALAR, max_size=4) | st.lists(st.lists(SCALAR, max_size=3), max_size=3)


def _toml(value: Any) -> str:
    """A value as TOML text (for overrides given as strings, as --set gives them)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(_toml(v) for v in value) + "]"


# ------------------------------------------------------------------------------ ranges, docs
def test_every_numeric_key_has_a_documented_bounded_range() -> None:
    """Deliver 1: every numeric setting has a lower and an upper bound (the arm's joint targets
    are bounded by ARM_RANGES in their own check), and docs/scenarios.md's table is the code's."""
    for key, f, tp in FIELDS:
        if not _numbers(tp):
            continue
        meta = f.metadata
        if key.startswith("manipulator.schedule"):
            assert meta["max_len"] is not None, key
            continue
        lo = meta["ge"] if meta["ge"] is not None else meta["gt"]
        assert lo is not None and meta["le"] is not None, f"{key} has no bounded range"
        assert range_text(meta), key
    for f in dataclasses.fields(ArmTarget):
        if f.name != "t_s":
            assert f.name in ARM_RANGES
    doc = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    assert settings_table() in doc, "docs/scenarios.md's table is stale: paste twin.scenario.settings_table()"


def test_work_of_any_accepted_run_is_bounded() -> None:
    """The worst accepted settings give finite, stated bounds before a run starts."""
    worst = scenario_from_text(
        '[scenario]\nname = "worst"\nduration_s = 3600\n[physics]\ntimestep_s = 0.0005\n'
        "[controller]\nts_s = 0.04\nnp = 200\nnc = 200\n"
        '[sensors.sonar]\nmode = "scanning"\nrange_m = 0.5\nping_overhead_s = 0.0006\n'
        "rays_h = 50\nrays_v = 50\nstep_deg = 0.1\n"
    )
    work = work_estimate(worst)
    assert work["physics_steps"] == 7_200_000
    assert work["nmpc_variables"] == 200 * 6 + 200 * 2
    assert work["sonar_pings"] <= 1000 * 3600
    most = scenario_from_text(
        '[scenario]\nname = "most"\nduration_s = 3600\n[controller]\nts_s = 0.01\n'
        + "".join(f"[[obstacles]]\nposition_m = [{i * 0.5 - 2}, 1.0]\n" for i in range(10))
    )
    assert work_estimate(most)["timeseries_values"] == 360_001 * 135  # docs/scenarios.md's bound
    with pytest.raises(
        ScenarioError, match=r"sensors.camera.rate_hz = 100.0: a rendered camera takes at most 60 Hz"
    ):
        scenario_from_text('[scenario]\nname = "r"\n[sensors.camera]\nmode = "rendered"\nrate_hz = 100\n')
    with pytest.raises(ScenarioError, match=r"at most 10 obstacles"):
        scenario_from_text(
            '[scenario]\nname = "more"\n'
            + "".join(f"[[obstacles]]\nposition_m = [{i * 0.5 - 2}, 1.0]\n" for i in range(11))
        )


# --------------------------------------------------------------------- every key, hostile
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=HOSTILE, as_text=st.booleans())
@example(key="scenario.duration_s", value=1e308, as_text=True)
@example(key="controller.ts_s", value=1e308, as_text=True)
@example(key="sensors.camera.rate_hz", value=5e-324, as_text=True)
@example(key="vehicle.m11", value=1e308, as_text=False)
@example(key="current.velocity_mps", value=[1e308, 0], as_text=True)
@example(key="controller.np", value=10**20, as_text=True)
@example(key="controller.nc", value=30, as_text=True)
@example(key="obstacles.0.noise_interval_s", value=1e-300, as_text=True)
@example(key="sensors.sonar.ping_overhead_s", value=0.0, as_text=False)
@example(key="path.waypoints", value=[[0, 0], [0, 0], [1, 1]], as_text=True)
@example(key="physics.timestep_s", value=0.008, as_text=True)
@example(key="scenario.name", value="../x", as_text=False)
@example(key="scenario.name", value="a\nb", as_text=False)
@example(key="obstacles.0.name", value="x/../../y", as_text=False)
@example(key="scenario.description", value=[math.nan, "\U00010000"], as_text=True)  # not TOML: a string
def test_any_value_of_any_key_is_loaded_or_refused_in_one_line(key: str, value: Any, as_text: bool) -> None:
    given_value = _toml(value) if as_text else value
    try:
        sc = load_scenario(POOL_LINE, {key: given_value})
    except ScenarioError as exc:
        msg = str(exc)
        _assert_one_line(msg + "\n")
        assert msg.startswith(str(POOL_LINE)), msg
        assert key.split(".")[0] in msg, msg
        return
    # Accepted: every number within its documented range, and bounded work.
    f = next(f for k, f, _ in FIELDS if k == key)
    meta = f.metadata
    nums = [x for x in _flat(value) if isinstance(x, (int, float)) and not isinstance(x, bool)]
    if as_text and isinstance(_loaded(sc, key), str):
        # A text that is not TOML (here: surrogate escapes, which TOML refuses) is the string
        # itself, as --set takes it: a string key holds the text, not the numbers drawn for it.
        nums = []
    for x in nums:
        if math.isinf(x) and meta.get("allow_inf"):
            continue
        assert math.isfinite(x), (key, value)
    work = work_estimate(sc)
    assert work["physics_steps"] <= MAX_DURATION_S / 0.0005
    assert work["timeseries_values"] <= 360_001 * 135
    assert work["nmpc_variables"] <= 200 * 8


def _loaded(sc: Any, key: str) -> Any:
    """The value the scenario holds for a dotted key (``obstacles.0.name``: the first obstacle's)."""
    for part in key.split("."):
        sc = sc[int(part)] if part.isdigit() else getattr(sc, part)
    return sc


def _flat(value: Any) -> list[Any]:
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in _flat(v)]
    return [value]


# ------------------------------------------------------------ accepted runs complete, bounded
def _in_range(draw: Any, key: str) -> Any:
    """A value inside key's documented range, often at its edge."""
    f, tp = next((f, tp) for k, f, tp in FIELDS if k == key)
    meta = f.metadata
    lo = meta["ge"] if meta["ge"] is not None else meta["gt"]
    hi = meta["le"]
    if isinstance(lo, tuple) or isinstance(hi, tuple) or lo is None or hi is None:
        return None
    base = typing.get_args(tp)[0] if typing.get_origin(tp) is not None else tp
    if base is int:
        return draw(st.sampled_from([lo, hi]) | st.integers(lo, hi))
    edge_lo = lo if meta["ge"] is not None else math.nextafter(lo, math.inf)
    return draw(st.sampled_from([edge_lo, hi]) | st.floats(edge_lo, hi))


RUN_KEYS = [
    "controller.np",
    "controller.q_c",
    "controller.k",
    "controller.r_th_growth",
    "controller.eso_lambda",
    "controller.kf_accel_std",
    "vehicle.d11",
    "vehicle.d22",
    "vehicle.d33",
    "vehicle.fin_gain_n_per_hz",
    "vehicle.fin_time_constant_s",
    "vehicle.radius_m",
    "obstacles.0.noise_std_mps",
    "obstacles.0.noise_interval_s",
    "obstacles.0.radius_m",
    "disturbance.random_bandwidth_hz",
    "sensors.sonar.noise_std_m",
    "sensors.camera.latency_s",
    "current.period_s",
]


@st.composite
def _accepted_scenarios(draw: Any) -> dict[str, Any]:
    keys = draw(st.lists(st.sampled_from(RUN_KEYS), min_size=1, max_size=3, unique=True))
    overrides = {k: _in_range(draw, k) for k in keys}
    return {k: v for k, v in overrides.items() if v is not None}


@pytest.mark.slow
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides=_accepted_scenarios())
@example(overrides={"controller.np": 200, "vehicle.d33": 100.0})
@example(overrides={"vehicle.fin_gain_n_per_hz": 100.0, "vehicle.fin_time_constant_s": 0.001})
def test_accepted_scenarios_run_to_completion(overrides: dict[str, Any]) -> None:
    """An accepted scenario, run for 0.6 s (ideal sensors), completes or ends as diverged; it
    never raises. A watchdog turns a hang into a failure."""
    from twin.run.loop import ClosedLoop

    base = {
        "scenario.duration_s": 0.6,
        "sensors.camera.mode": "ideal",
        "obstacles.0.activation_distance_m": math.inf,
    }
    try:
        sc = load_scenario(POOL_LINE, {**base, **overrides})
    except ScenarioError as exc:  # a cross-field rule (e.g. safety radius below radius)
        _assert_one_line(str(exc) + "\n")
        return
    old = signal.signal(signal.SIGALRM, _hang)
    signal.alarm(240)
    try:
        result = ClosedLoop(sc).run()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    s = result.summary
    assert s["status"] in ("completed", "diverged"), s
    assert s["sim_s"] <= 0.6 + 1e-9
    json.loads(json.dumps(s, default=str))


def test_the_heaviest_scanning_sonar_runs_to_completion() -> None:
    """The most pings (1 ms each) with the most rays (50 x 50) at the finest step: bounded."""
    from twin.run.loop import ClosedLoop

    sc = load_scenario(
        POOL_LINE,
        {
            "scenario.duration_s": 0.3,
            "sensors.camera.mode": "ideal",
            "sensors.sonar.mode": "scanning",
            "sensors.sonar.range_m": 0.5,
            "sensors.sonar.ping_overhead_s": 0.0004,
            "sensors.sonar.rays_h": 50,
            "sensors.sonar.rays_v": 50,
            "sensors.sonar.step_deg": 0.1,
        },
    )
    s = ClosedLoop(sc).run().summary
    assert s["status"] == "completed"
    assert s["sensors"]["sonar"]["pings"] <= work_estimate(sc)["sonar_pings"] <= 1000 * 0.3 + 1


def _hang(signum: int, frame: object) -> None:
    raise TimeoutError("an accepted run did not finish within the watchdog")


# ---------------------------------------------------------------------------- every flag
FLAG_VALUES = st.sampled_from(
    ["-1", "0", "1", "nan", "inf", "-inf", "1e308", "5e-324", "1e-300", "100000000000000000000", "x",
     "", "3.5", "1\n2", "\x1b", "0x10", "1_000", " 7 "]
) | st.text(max_size=6)  # fmt: skip
FLAGS = ["run --seed", "drive --seed", "drive --seconds", "drive --fins", "study --workers", "study --seeds"]


@settings(max_examples=200, deadline=None)
@given(flag=st.sampled_from(FLAGS), value=FLAG_VALUES)
def test_every_numeric_flag_is_parsed_or_refused_in_one_line(flag: str, value: str) -> None:
    from twin.cli import build_parser

    command, name = flag.split()
    argv = [command, "x.toml", name, value] + (["1"] if name == "--fins" else [])
    err = io.StringIO()
    with redirect_stderr(err):
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2
            line = _assert_one_line(err.getvalue())
            assert line.startswith(f"twin {command}: "), line
            return
    got = getattr(args, name[2:])
    got = got[0] if name == "--fins" else got
    lo, hi = {"--seed": (0, 2**32 - 1), "--seconds": (5e-324, 3600), "--fins": (-100, 100),
              "--workers": (1, 256), "--seeds": (1, 100_000)}[name]  # fmt: skip
    assert lo <= got <= hi and math.isfinite(got), (flag, value, got)


def test_drive_checks_its_flags_as_run_does(tmp_path: Path) -> None:
    for args, needle in (
        (["--seconds", "-1"], "--seconds: '-1'"),
        (["--seconds", "1e308"], "--seconds: '1e308'"),
        (["--fins", "nan", "1"], "--fins: 'nan'"),
        (["--fins", "25", "1"], "--fins 25 1: LEFT = 25 Hz is beyond the fins' limit of +-20 Hz"),
        (["--seed", "-1"], "--seed: '-1'"),
        (["--set", "scenario.duration_s=1e308"], "scenario.duration_s = 1e+308: must be <= 3600"),
    ):
        code, out, err = _call(["drive", str(POOL_LINE), *args])
        assert code == 2 and out == "", (args, err)
        assert needle in _assert_one_line(err), err


# ----------------------------------------------------------------------------- messages
@pytest.mark.parametrize(
    "argv",
    [
        ["run", str(POOL_LINE), "--set", "vehi\ncle.d11=1"],
        ["run", str(POOL_LINE), "--set", "vehicle.d\x1b[2J11=1"],
        ["run", str(POOL_LINE), "--set", "vehicle.d11=1\x1b"],
        ["run", "no\nsuch\rfile.toml"],
        ["run", str(POOL_LINE), "--bogus\nflag"],
        ["plot", "/nonexistent\n/dir"],
        ["study", "a\u2028b.toml"],
    ],
)
def test_control_characters_are_escaped_in_every_message(argv: list[str], tmp_path: Path) -> None:
    os.chdir(tmp_path)
    code, out, err = _call(argv)
    assert code == 2 and out == ""
    _assert_one_line(err)
    assert list(tmp_path.iterdir()) == []


def test_a_section_name_with_a_newline_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('[scenario]\nname = "x"\n["bad\\nsection"]\nk = 1\n', encoding="utf-8")
    code, _, err = _call(["run", str(path), "--out", str(tmp_path / "o")])
    assert code == 2 and "unknown section" in _assert_one_line(err) and "bad\\nsection" in err
    assert not (tmp_path / "o").exists()


# -------------------------------------------------------------------------------- files
def test_files_are_checked_before_reading(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # opening it would block forever
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * (1 << 20) + b"\n")
    empty = tmp_path / "empty.toml"
    empty.write_bytes(b"")
    nameless = tmp_path / "nameless.toml"
    nameless.write_text("[scenario]\nseed = 3\n", encoding="utf-8")
    deep = tmp_path / "deep.toml"
    deep.write_text('[scenario]\nname = "x"\nd = ' + "[" * 100_000 + "]" * 100_000 + "\n", encoding="utf-8")
    dangling = tmp_path / "gone.toml"
    dangling.symlink_to(tmp_path / "nowhere.toml")
    for path, extra, needle in (
        ("/dev/zero", [], "is not a regular file"),
        (str(fifo), [], "is not a regular file"),
        (str(big), [], "a scenario file may have at most 1048576 bytes"),
        (str(empty), ["--set", "scenario.duration_s=3"], "a scenario needs a [scenario] table with its name"),
        (str(nameless), [], "scenario.name = None"),
        (str(tmp_path), [], "is a directory"),
        (str(dangling), [], "is a link to nowhere"),
        (str(deep), [], "nested too deeply"),  # tomllib's recursion, not a traceback
    ):
        t0 = time.monotonic()
        code, out, err = _call(["run", path, *extra, "--out", str(tmp_path / "o")])
        assert code == 2 and needle in _assert_one_line(err), (path, err)
        assert time.monotonic() - t0 < 60  # refused, not read (a generous hang guard)
    assert not (tmp_path / "o").exists()


def test_a_utf8_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + POOL_LINE.read_bytes())
    assert load_scenario(path).scenario.name == load_scenario(POOL_LINE).scenario.name
    study = tmp_path / "bom_study.toml"
    study.write_bytes(
        b'\xef\xbb\xbf[study]\nname = "bom"\nscenarios = ["' + str(POOL_LINE).encode() + b'"]\nseeds = 1\n'
    )
    from twin.study import load_study

    assert load_study(study).name == "bom"


# -------------------------------------------------------------------------- output paths
def _refused(tmp_path: Path, out: str, needle: str, *extra: str) -> None:
    before = _tree(tmp_path)
    argv = ["run", str(POOL_LINE), "--out", out, "--set", "scenario.duration_s=0.4", *extra]
    code, stdout, err = _call(argv)
    assert code == 2 and stdout == "", err
    assert needle in _assert_one_line(err), err
    assert _tree(tmp_path) == before, "a refused run left something behind"


def test_output_path_cases_are_refused_before_the_run(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "has_dir" / "summary.json").mkdir(parents=True)
    (tmp_path / "has_rrd" / "recording.rrd").mkdir(parents=True)
    _refused(tmp_path, "", "--out '': must name a directory")
    _refused(tmp_path, str(tmp_path / "file"), "exists and is not a directory")
    _refused(tmp_path, str(tmp_path / "file" / "sub"), "its parent")
    _refused(tmp_path, str(tmp_path / "dangling"), "is a link to nowhere")
    _refused(tmp_path, str(tmp_path / "dangling" / "sub"), "a link to nowhere")
    _refused(tmp_path, str(tmp_path / ("n" * 256)), "is 256 bytes; at most 255")
    _refused(tmp_path, str(tmp_path / "has_dir"), "summary.json is a directory")
    _refused(tmp_path, str(tmp_path / "has_rrd"), "recording.rrd is a directory")
    _refused(tmp_path, "/proc/twin-out/run", "cannot write there")  # unwritable even for root


def test_scenario_names_cannot_leave_runs(tmp_path: Path) -> None:
    os.chdir(tmp_path)
    for name in ("../x", "/abs", ".hidden", "a/b", "", "x" * 65):
        code, _, err = _call(["run", str(POOL_LINE), "--set", f"scenario.name={json.dumps(name)}"])
        assert code == 2 and "scenario.name" in _assert_one_line(err), (name, err)
    assert list(tmp_path.iterdir()) == []


def test_a_run_writes_whole_outputs_and_no_temporaries(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # a run never writes into the working directory (MUJOCO_LOG.TXT, say)
    out = tmp_path / "a" / "b" / "run"
    code, stdout, err = _call(["run", str(POOL_LINE), "--out", str(out), "--set", "scenario.duration_s=0.4"])
    assert code == 0, err
    assert _tree(tmp_path) == [
        "a", "a/b", "a/b/run", "a/b/run/recording.rrd", "a/b/run/summary.json", "a/b/run/timeseries.csv",
        "cwd",
    ]  # fmt: skip
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    # Again into the same directory without a recording: the earlier run's recording goes too.
    argv = ["run", str(POOL_LINE), "--out", str(out), "--no-record", "--set", "scenario.duration_s=0.4"]
    code, _, err = _call(argv)
    assert code == 0, err
    assert _tree(out) == ["summary.json", "timeseries.csv"]


@pytest.mark.slow
def test_an_interrupted_run_leaves_nothing_not_even_the_parents_it_made(tmp_path: Path) -> None:
    out = tmp_path / "new" / "deeper" / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin.cli", "run", str(POOL_LINE), "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 240
    while not list((tmp_path / "new" / "deeper").glob(".twin-*")):  # staged: the run is under way
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert list(tmp_path.iterdir()) == [], _tree(tmp_path)


def test_staging_into_an_existing_directory_keeps_other_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    staged = OutputDir(out, ("summary.json",))
    staged.path("summary.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == [staged.stage.name, "notes.txt"]
    staged.commit()
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "summary.json"]
    staged = OutputDir(out, ("summary.json",))
    staged.discard()
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "summary.json"]


# --------------------------------------------------------------------------- --connect
def test_connect_to_a_port_that_is_not_a_viewer_is_exit_2(tmp_path: Path) -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    accepted: list[socket.socket] = []
    threading.Thread(target=lambda: accepted.append(srv.accept()[0]), daemon=True).start()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        res = run_twin("run", str(POOL_LINE), "--connect", url, "--out", str(tmp_path / "o"), timeout=120)
    finally:
        srv.close()
    assert res.returncode == 2, res.stderr
    line = _assert_one_line(res.stderr)
    assert "--connect" in line and url in line, line
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------- studies
@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("seeds = 100000000000000000000", "study.seeds = 100000000000000000000: must be a seed count"),
        ("seeds = 1\nfirst_seed = -1", "study.first_seed = -1"),
        ("seeds = [1e308]", "study.seeds"),
        ('seeds = 1\ndescription = "' + "d" * 5000 + '"', "has 5000 characters; at most 4096"),
        ('seeds = 1\n[grid]\n"controller.bogus" = [1, 2]', "controller.bogus = 1: unknown key"),
        ("seeds = 1\n[grid]\n\"controller.q_c\" = [" + ", ".join(str(i) for i in range(10001)) + "]",
         "at most 10,000 cells"),
        ('seeds = 1\n[[reference]]\nscenario = "pool_line"\nsuccess_rate = 1e308',
         "reference.0.success_rate = 1e+308: must be <= 1 (allowed: [0, 1])"),
        ("seeds = 1\n[fixed]\n\"scenario.duration_s\" = 1e308", "scenario.duration_s = 1e+308"),
    ],
)  # fmt: skip
def test_hostile_study_files_are_refused_in_one_line(tmp_path: Path, body: str, needle: str) -> None:
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nname = "s"\nscenarios = ["{POOL_LINE}"]\n{body}\n', encoding="utf-8")
    code, out, err = _call(["study", str(study), "--out", str(tmp_path / "o")])
    assert code == 2 and out == "", err
    assert needle in _assert_one_line(err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_study_output_paths_are_checked(tmp_path: Path) -> None:
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nname = "s"\nscenarios = ["{POOL_LINE}"]\nseeds = 1\n', encoding="utf-8")
    (tmp_path / "file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for out, needle in (
        ("", "must name a directory"),
        (str(tmp_path / "file"), "exists and is not a directory"),
        (str(tmp_path / "dangling"), "link to nowhere"),
        (str(tmp_path / ("n" * 300)), "at most 255"),
    ):
        code, _, err = _call(["study", str(study), "--out", out])
        assert code == 2 and needle in _assert_one_line(err), (out, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling", "file", "s.toml"]


# ------------------------------------------------------------------- study files, property
STUDY_KEYS = [
    ("study", "name"),
    ("study", "description"),
    ("study", "scenarios"),
    ("study", "seeds"),
    ("study", "first_seed"),
    ("grid", '"controller.q_c"'),
    ("fixed", '"scenario.duration_s"'),
    ("report", "x"),
    ("report", "reference_label"),
    ("reference", "scenario"),
    ("reference", "success_rate"),
    ("reference", "clearance_m"),
    ("reference", "travelled_m"),
]


def _study_text(section: str, key: str, value: Any) -> str:
    tables: dict[str, dict[str, str]] = {
        "study": {"name": '"s"', "scenarios": json.dumps([str(POOL_LINE)]), "seeds": "2"},
        "grid": {'"controller.q_c"': "[100, 300]"},
        "fixed": {},
        "report": {"x": '"controller.q_c"'},
        "reference": {"scenario": '"pool_line"', "success_rate": "0.5"},
    }
    tables[section][key] = _toml(value)
    text = ""
    for name, table in tables.items():
        text += f"[[{name}]]\n" if name == "reference" else f"[{name}]\n"
        text += "".join(f"{k} = {v}\n" for k, v in table.items())
    return text


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(where=st.sampled_from(STUDY_KEYS), value=HOSTILE)
@example(where=("study", "seeds"), value=10**20)
@example(where=("study", "first_seed"), value=2**32 - 1)
@example(where=("grid", '"controller.q_c"'), value=[1e308, 0])
@example(where=("study", "name"), value="../up")
def test_any_value_of_any_study_key_is_loaded_or_refused_in_one_line(
    tmp_path_factory: pytest.TempPathFactory, where: tuple[str, str], value: Any
) -> None:
    from twin.study import MAX_CELLS, MAX_RUNS, load_study

    path = tmp_path_factory.mktemp("study") / "s.toml"
    path.write_text(_study_text(*where, value), encoding="utf-8")
    try:
        study = load_study(path)
    except ScenarioError as exc:
        msg = str(exc)
        _assert_one_line(msg + "\n")
        assert msg.startswith(str(path)), msg
        return
    cells = len(study.cells()) * len(study.scenario_files)
    assert 1 <= cells <= MAX_CELLS and 1 <= cells * len(study.seeds) <= MAX_RUNS
    assert all(0 <= s < 2**32 for s in study.seeds)
    assert re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", study.name)


@pytest.mark.parametrize(
    ("setup", "needle"),
    [
        ("empty", "must name a run's output directory"),
        ("missing", "no such directory"),
        ("file", "not a directory"),
        ("figures_file", "exists and is not a directory"),
        ("png_dir", "path.png is a directory"),
    ],
)
def test_plot_refuses_before_writing(tmp_path: Path, setup: str, needle: str) -> None:
    run = tmp_path / "run"
    run.mkdir()
    from twin.run.loop import timeseries_columns

    cols = timeseries_columns(0)
    (run / "timeseries.csv").write_text(",".join(cols) + "\n" + ",".join("0" for _ in cols) + "\n")
    arg = {"empty": "", "missing": str(tmp_path / "nope"), "file": str(run / "timeseries.csv")}.get(
        setup, str(run)
    )
    if setup == "figures_file":
        (run / "figures").write_text("x")
    if setup == "png_dir":
        (run / "figures" / "path.png").mkdir(parents=True)
    before = _tree(tmp_path)
    code, out, err = _call(["plot", arg])
    assert code == 2 and out == "" and needle in _assert_one_line(err), err
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["silent", "http", "bad_format", "refused"])
def test_ray_addresses_are_checked_before_anything_is_written(tmp_path: Path, kind: str) -> None:
    """--ray HOST:PORT must answer a Ray GCS call within 5 s (Ray itself waits for minutes on a
    port that is not one); the real GCS passing the same check is in test_study.py."""
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nname = "s"\nscenarios = ["{POOL_LINE}"]\nseeds = 1\n', encoding="utf-8")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]

    def serve() -> None:
        conn, _ = srv.accept()
        if kind == "http":
            conn.recv(1024)
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
        time.sleep(10)

    threading.Thread(target=serve, daemon=True).start()
    address = {"bad_format": "a\nb", "refused": "127.0.0.1:1"}.get(kind, f"127.0.0.1:{port}")
    t0 = time.monotonic()
    try:
        code, out, err = _call(["study", str(study), "--out", str(tmp_path / "o"), "--ray", address])
    finally:
        srv.close()
    assert code == 2 and out == "", err
    line = _assert_one_line(err)
    assert line.startswith("twin: --ray ") and ("a\\nb" in line if kind == "bad_format" else address in line)
    assert time.monotonic() - t0 < 60  # refused at once, not after Ray's minutes of retries
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


@settings(max_examples=300, deadline=None)
@given(
    item=st.text(max_size=40) | st.sampled_from(["=", "=1", "a=", "scenario.seed=", "x\n=1", ".=.", "a..b=1"])
)
def test_any_set_item_is_loaded_or_refused_in_one_line(item: str) -> None:
    from twin.cli import _parse_sets

    try:
        load_scenario(POOL_LINE, _parse_sets([item]))
    except ScenarioError as exc:
        _assert_one_line(str(exc) + "\n")


def test_a_bad_mujoco_gl_is_one_line_not_a_traceback(tmp_path: Path) -> None:
    """MuJoCo refuses an unknown MUJOCO_GL when it is imported; the command says so in one line."""
    env = {**os.environ, "MUJOCO_GL": "foo"}
    res = subprocess.run(
        [sys.executable, "-m", "twin.cli", "run", str(POOL_LINE), "--out", str(tmp_path / "o")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2 and res.stdout == "", res.stderr
    assert "MUJOCO_GL='foo'" in _assert_one_line(res.stderr)
    assert list(tmp_path.iterdir()) == []
