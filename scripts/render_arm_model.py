#!/usr/bin/env python
"""Render the shipped UR5 scene offscreen at the home pose, as a default viewer would show it.

Usage: ``python scripts/render_arm_model.py [--gl egl|osmesa] [--model XML] [--out PNG] [--json]``

Renders the frame twice from the ``overview`` camera: with MuJoCo's default geom groups (0-2
shown, 3 hidden) and with the robot's visual group hidden as well. The pixels that differ by
more than :data:`PIXEL_TOLERANCE` (of 255) in any channel are the robot's. ``--out`` writes the
default frame as a PNG (``docs/ur5_scene.png`` is made by
``--width 400 --height 300 --out docs/ur5_scene.png``);
``--json`` prints ``{"backend", "width", "height", "robot_pixels", "robot_fraction"}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

__all__ = ["PIXEL_TOLERANCE", "main", "robot_pixels"]

REPO = Path(__file__).resolve().parents[1]
#: A channel difference (of 255) above which a pixel counts as changed: well above the
#: rasteriser's dithering/anti-aliasing noise between two renders of one scene (0-2 levels).
PIXEL_TOLERANCE = 8


def robot_pixels(model_path: Path, width: int, height: int):
    """(default frame (h, w, 3) uint8, mask (h, w) bool of the pixels the robot's visual
    group changes). Needs ``MUJOCO_GL`` set to an offscreen backend before the call."""
    import mujoco
    import numpy as np

    from robq_sim.plants.arm_model import HOME_QPOS, VISUAL_GROUP

    model = mujoco.MjModel.from_xml_path(str(model_path))
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height, width) as renderer:
        shown = mujoco.MjvOption()  # MuJoCo's defaults: geom groups 0, 1, 2 on, 3+ off
        renderer.update_scene(data, camera="overview", scene_option=shown)
        frame = renderer.render().copy()
        hidden = mujoco.MjvOption()
        hidden.geomgroup[VISUAL_GROUP] = 0
        renderer.update_scene(data, camera="overview", scene_option=hidden)
        without = renderer.render().copy()
    diff = np.abs(frame.astype(np.int16) - without.astype(np.int16)).max(axis=2)
    return frame, diff > PIXEL_TOLERANCE


def main(argv: list[str] | None = None) -> int:
    """Render; write the PNG and/or print the JSON summary. Returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gl", choices=["egl", "osmesa"], default="egl",
                        help="offscreen OpenGL backend (MUJOCO_GL); default egl")
    parser.add_argument("--model", type=Path, default=REPO / "models" / "ur5_scene.xml",
                        help="scene XML (default: the shipped models/ur5_scene.xml)")
    parser.add_argument("--width", type=int, default=480, help="pixels (default 480)")
    parser.add_argument("--height", type=int, default=360, help="pixels (default 360)")
    parser.add_argument("--out", type=Path, default=None, help="write the frame here (PNG)")
    parser.add_argument("--json", action="store_true", help="print the pixel counts as JSON")
    args = parser.parse_args(argv)
    os.environ["MUJOCO_GL"] = args.gl  # read by mujoco when it is first imported
    if args.gl == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    sys.path.insert(0, str(REPO))
    frame, mask = robot_pixels(args.model, args.width, args.height)
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        args.out.parent.mkdir(parents=True, exist_ok=True)
        plt.imsave(args.out, frame)
    count = int(mask.sum())
    summary = {"backend": args.gl, "width": args.width, "height": args.height,
               "robot_pixels": count, "robot_fraction": count / mask.size}
    print(json.dumps(summary) if args.json else
          f"{args.gl}: {count} robot pixels ({100 * count / mask.size:.1f}% of the frame)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
