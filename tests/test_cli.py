"""The ``twin`` command, run as a user runs it: a subprocess."""

from __future__ import annotations

import json

import pytest
from conftest import ROOT, run_twin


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


@pytest.mark.slow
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


def test_version_names_the_installed_package() -> None:
    from importlib.metadata import version

    res = run_twin("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"twin {version('ubvms-twin')}", res


def test_keys_prints_the_settings_table_rows() -> None:
    from twin.scenario.table import settings_rows, table_row

    every = run_twin("keys")
    assert every.returncode == 0, every.stderr
    lines = every.stdout.splitlines()
    assert lines[:2] == ["| key | default | allowed | meaning |", "|---|---|---|---|"]
    assert lines[2:] == [table_row(r) for r in settings_rows()]  # docs/scenarios.md's rows
    sonar = run_twin("keys", "sensors.sonar").stdout.splitlines()[2:]
    assert sonar and all(line.startswith("| `sensors.sonar.") for line in sonar)
    assert len(sonar) == sum(r[0].startswith("sensors.sonar.") for r in settings_rows())
    one = run_twin("keys", "controller.k").stdout.splitlines()[2:]
    assert len(one) == 1 and one[0].startswith("| `controller.k` | `10` | (0, 1000] |"), one


def test_keys_with_an_unknown_prefix_exits_2_offering_the_nearest() -> None:
    res = run_twin("keys", "controler.k")
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "did you mean controller.k?" in lines[0], res.stderr


def test_an_unknown_override_key_is_the_overrides_with_the_nearest_key(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--set names a key the scenario does not have: one line that says it came from the
    override and offers the key meant; nothing is written (in-process: the scenario is refused
    before any world is built)."""
    from twin.cli import main

    out = tmp_path / "out"
    for item, near in (
        ("controller.kk=1", "controller.k"),
        ("controler.k=1", "controller.k"),
        ("sensors.sonar.rangem=4", "sensors.sonar.range_m"),
        ("obstacles.0.radius=0.3", "obstacles.0.radius_m"),
    ):
        code = main(["run", f"{ROOT}/scenarios/paper_curve_1obs.toml", "--set", item, "--out", str(out)])
        captured = capsys.readouterr()
        assert code == 2 and captured.out == "", captured
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1, captured.err
        assert "scenarios/paper_curve_1obs.toml (override): " in lines[0], lines[0]
        assert f"(did you mean {near}?)" in lines[0], lines[0]
        assert not out.exists()


def test_an_unknown_key_in_a_file_offers_the_nearest(tmp_path) -> None:
    from twin.scenario import ScenarioError, load_scenario

    path = tmp_path / "s.toml"
    path.write_text('[scenario]\nname = "s"\n[controller]\nuse_esoo = false\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert msg.startswith(
        f"{path}: controller.use_esoo = False: unknown key (did you mean controller.use_eso?)"
    )
