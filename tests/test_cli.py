"""The ``twin`` command, run as a user runs it: a subprocess."""

from __future__ import annotations

import json

from conftest import run_twin


def test_drive_prints_where_the_vehicle_went() -> None:
    res = run_twin("drive", "scenarios/paper_curve_1obs.toml", "--seconds", "10", "--fins", "20", "20")
    assert res.returncode == 0, res.stderr
    end = next(line for line in res.stdout.splitlines() if line.startswith("end"))
    x = float(end.split()[2])
    assert 3.0 < x < 4.3  # at most 0.43 m/s for 10 s, less the build-up


def test_drive_bad_input_exits_2_with_one_line() -> None:
    for args in (
        ("drive", "scenarios/missing.toml"),
        ("drive", "scenarios/pool_line.toml", "--set", "vehicle.d11=-3"),
        ("drive", "scenarios/pool_line.toml", "--set", "vehicle.bogus=1"),
        ("drive", "scenarios/pool_line.toml", "--set", "novalue"),
    ):
        res = run_twin(*args)
        assert res.returncode == 2, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert res.stdout == ""


def test_summary_is_strict_json_when_a_figure_has_no_samples(tmp_path) -> None:
    """A camera that never finds the marker: the NMPC never solves, so its times are null, not NaN."""
    out = tmp_path / "run"
    res = run_twin(
        "run", "scenarios/pool_line.toml", "--out", str(out), "--no-record",
        "--set", "sensors.camera.blur_sigma_px=8", "--set", "scenario.duration_s=2",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr

    def refuse(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    summary = json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    assert summary["nmpc_ms"] == {"median": None, "p95": None, "max": None}
    assert summary["sensors"]["camera"]["misses"] == summary["sensors"]["camera"]["frames"] == 21
