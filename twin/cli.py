"""The ``twin`` command.

    twin drive SCENARIO.toml [--seconds S] [--fins LEFT RIGHT] [--seed N] [--set key=value ...]

``drive`` is an open-loop drive: it holds the given fin frequencies and
prints where the vehicle went. Exit codes: 0 done, 2 bad input, 1 internal error.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence

from twin.scenario import ScenarioError, load_scenario


def _parse_sets(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ScenarioError(f"--set {item!r}: expected key=value, e.g. --set vehicle.d11=60")
        out[key.strip()] = value.strip()
    return out


def _cmd_drive(args: argparse.Namespace) -> int:
    from twin.sim import Twin

    sc = load_scenario(args.scenario, _parse_sets(args.set))
    tw = Twin(sc)
    tw.reset(seed=args.seed)
    left, right = args.fins
    tw.set_fin_frequencies(left, right)
    start = tw.truth()
    wall0 = time.perf_counter()
    tw.advance(args.seconds)
    wall = time.perf_counter() - wall0
    x, y, psi, u, v, r = tw.truth()
    print(f"scenario   {sc.scenario.name} (seed {tw.seed})")
    print(f"fins       left {left:g} Hz, right {right:g} Hz for {tw.time:.1f} s")
    print(f"start      x {start[0]:.3f} m, y {start[1]:.3f} m, psi {math.degrees(start[2]):.1f} deg")
    print(f"end        x {x:.3f} m, y {y:.3f} m, psi {math.degrees(psi):.1f} deg")
    print(f"velocity   u {u:.3f} m/s, v {v:.3f} m/s, r {r:.3f} rad/s")
    print(f"moved      {math.hypot(x - start[0], y - start[1]):.3f} m")
    print(f"contacts   obstacles {tw.contact_counts['obstacles']}, walls {tw.contact_counts['walls']}")
    print(f"wall time  {wall:.2f} s ({tw.time / max(wall, 1e-9):.0f}x real time)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="twin", description="UBVMS digital twin")
    sub = parser.add_subparsers(dest="command", required=True)
    drive = sub.add_parser("drive", help="open-loop drive at fixed fin frequencies")
    drive.add_argument("scenario", help="scenario TOML file")
    drive.add_argument("--seconds", type=float, default=20.0, help="simulated seconds (default 20)")
    drive.add_argument(
        "--fins",
        type=float,
        nargs=2,
        default=(12.0, 11.0),
        metavar=("LEFT", "RIGHT"),
        help="fin frequencies (Hz)",
    )
    drive.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    drive.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key"
    )
    drive.set_defaults(func=_cmd_drive)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``twin`` command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"twin: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
