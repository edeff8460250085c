"""Object splat density: close-ups of each object's Gaussians in two or more composed
scenes (the same room exported at different `export.object_gaussians_per_pixel`), and the
PSNR of each against the first.

For every object of the first scene: a pinhole camera (384 x 288, 60 deg) on the line from
the object to the panorama centre, at 1.2 x the object's size (at least 0.6 m) from it,
renders all of scene.ply (background and objects, `pipeline.render.splat`). novel_view.png
cannot show the density: it thins the objects to a fixed budget.

    pano3d compose room -o out1 --workdir work --quiet
    pano3d compose room -o out03 --workdir work --quiet --set export.object_gaussians_per_pixel=0.3
    python bench/density_bench.py out1 out03 [--png closeups.png]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.export.axes import world_to_axes  # noqa: E402
from pipeline.export.ply import read_ply  # noqa: E402
from pipeline.geometry.camera import PinholeCamera  # noqa: E402
from pipeline.geometry.gaussians import Gaussians, transform_gaussians  # noqa: E402
from pipeline.render.splat import render_gaussians  # noqa: E402
from pipeline.threads import set_threads  # noqa: E402

SIZE = (384, 288)
FOV_DEG = 60.0
BACKGROUND = (0.85, 0.85, 0.85)


def scene(folder: Path) -> tuple[Gaussians, dict]:
    """scene.ply in the world frame, and transforms.json's rows of it."""
    t = json.loads((folder / "transforms.json").read_text())
    g = read_ply(folder / "scene.ply")
    return transform_gaussians(g, np.linalg.inv(world_to_axes(t["axes"]["export"]))), t["scene_ply"]


def close_up(g: Gaussians, rows: tuple[int, int]) -> PinholeCamera:
    means = np.asarray(g.means)[rows[0] : rows[1]]
    centre = means.mean(0)
    size = float(np.ptp(means, 0).max())
    position = centre - centre / np.linalg.norm(centre) * max(1.2 * size, 0.6)
    position[2] = max(position[2], centre[2])  # never from below the object's middle
    v = centre - position
    lon, lat = math.atan2(v[0], v[1]), math.atan2(v[2], float(np.linalg.norm(v[:2])))
    return PinholeCamera.look(math.degrees(lon), math.degrees(lat), FOV_DEG, *SIZE, position=position)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("outputs", nargs="+", type=Path, help="composed scene folders; the first is the reference")
    p.add_argument("--png", type=Path, help="also write the close-ups here (one row per object)")
    args = p.parse_args()
    if len(args.outputs) < 2:
        p.error("give at least two scene folders")
    set_threads(1)
    scenes = [scene(o) for o in args.outputs]
    ref, rows = scenes[0]
    psnr: dict[Path, list[float]] = {o: [] for o in args.outputs[1:]}
    tiles = []
    for name, span in rows["objects"].items():
        camera = close_up(ref, span)
        images = [render_gaussians(g, camera, background=BACKGROUND).rgb for g, _ in scenes]
        for o, image in zip(args.outputs[1:], images[1:], strict=True):
            psnr[o].append(10 * math.log10(1.0 / max(float(((image - images[0]) ** 2).mean()), 1e-12)))
        tiles.append(np.concatenate(images, 1))
        print(name, " ".join(f"{psnr[o][-1]:.1f} dB" for o in args.outputs[1:]))
    for o, values in psnr.items():
        print(f"{o}: PSNR against {args.outputs[0]}: mean {np.mean(values):.1f} dB, min {min(values):.1f} dB")
    if args.png:
        from PIL import Image

        Image.fromarray(np.clip(np.concatenate(tiles, 0) * 255, 0, 255).astype(np.uint8)).save(args.png)


if __name__ == "__main__":
    main()
