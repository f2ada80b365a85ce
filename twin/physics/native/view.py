"""Open an MJCF that uses the twin's native plugins in MuJoCo's viewer.

    python -m twin.physics.native.view [MJCF]            # default: models/ubvms/scene.xml
    python -m twin.physics.native.view --check [MJCF]    # load, compile, step 1 s; no window

MuJoCo's own ``python -m mujoco.viewer --mjcf ...`` cannot open such a file: it does not know
the ``ubvms.*`` plugins. This loads the plugin library first (:func:`twin.physics.native.load`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import mujoco

from twin.physics import native
from twin.scenario.model_file import SCENE_XML


def compile_model(path: Path) -> mujoco.MjModel:
    """Load the plugin library and compile ``path``."""
    native.load()
    return mujoco.MjModel.from_xml_path(str(path))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m twin.physics.native.view", description=__doc__.splitlines()[0]
    )
    parser.add_argument("mjcf", nargs="?", type=Path, default=SCENE_XML, help=f"default: {SCENE_XML}")
    parser.add_argument(
        "--check", action="store_true", help="load, compile and step 1 s without opening a window"
    )
    args = parser.parse_args(argv)
    if not args.mjcf.is_file():
        parser.error(f"{args.mjcf}: no such file")
    try:
        model = compile_model(args.mjcf)
    except (native.PluginLibraryError, ValueError) as exc:
        print(f"twin.physics.native.view: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    if args.check:
        data = mujoco.MjData(model)
        mujoco.mj_step(model, data, nstep=max(1, round(1.0 / model.opt.timestep)))
        print(
            f"{args.mjcf}: compiled ({model.nbody} bodies, {model.nplugin} plugin instance(s)), "
            f"stepped to t = {data.time:.3f} s"
        )
        return 0
    from mujoco import viewer  # needs a display

    def loader() -> tuple[mujoco.MjModel, mujoco.MjData]:  # the viewer's reload compiles it again
        m = compile_model(args.mjcf)
        return m, mujoco.MjData(m)

    del model
    viewer.launch(loader=loader)
    return 0


if __name__ == "__main__":
    sys.exit(main())
