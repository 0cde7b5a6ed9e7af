#!/usr/bin/env python
"""Regenerate ``models/`` (ur5_scene.xml + meshes/) from the installed example-robot-data.

Usage: ``python scripts/build_arm_model.py [--out DIR]`` (default: <repo>/models).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Build the scene; print the XML path and the files written. Returns the exit code."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    sys.path.insert(0, str(REPO))
    from robq_sim.plants.arm_model import MESH_SUBDIR, build_scene

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "models", help="output directory")
    args = parser.parse_args(argv)
    path = build_scene(args.out)
    print(path)
    for f in sorted((args.out / MESH_SUBDIR).glob("*.stl")):
        print(f"  {f.relative_to(args.out)} ({f.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
