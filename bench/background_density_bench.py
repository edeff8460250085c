"""Background splat density: the background rows of two or more composed scenes' scene.ply
(the same room at different `background.merge_levels` / `background.merge_tolerance`)
re-rendered as panoramas, and the PSNR of each against the first.

Each background is rendered by `pipeline.render.splat` into an equirectangular camera
(`--height` rows) at the panorama centre and at `--offset` metres from it along +-x and
+-y (the views a viewer walking about the room sees); the objects are left out, since
their rows are the same in every scene and would only raise the PSNR.

    pano3d compose room -o out0 --workdir work --quiet --set background.merge_levels=0
    pano3d compose room -o out1 --workdir work --quiet
    python bench/background_density_bench.py out0 out1 [--png panoramas.png]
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
from pipeline.geometry.camera import EquirectCamera  # noqa: E402
from pipeline.geometry.gaussians import Gaussians, transform_gaussians  # noqa: E402
from pipeline.render.splat import render_gaussians  # noqa: E402
from pipeline.threads import set_threads  # noqa: E402


def background(folder: Path) -> tuple[Gaussians, int]:
    """scene.ply's background rows in the world frame, and the file's size in bytes."""
    t = json.loads((folder / "transforms.json").read_text())
    start, stop = t["scene_ply"]["background"]
    g = read_ply(folder / "scene.ply")
    rows = Gaussians(*(np.asarray(getattr(g, f))[start:stop] for f in Gaussians.__dataclass_fields__))
    return transform_gaussians(rows, np.linalg.inv(world_to_axes(t["axes"]["export"]))), (
        folder / "scene.ply"
    ).stat().st_size


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("outputs", nargs="+", type=Path, help="composed scene folders; the first is the reference")
    p.add_argument("--height", type=int, default=512, help="rows of the rendered panoramas")
    p.add_argument("--offset", type=float, default=0.4, help="metres from the centre of the four other views")
    p.add_argument("--png", type=Path, help="also write the centre panoramas here, one above the other")
    args = p.parse_args()
    if len(args.outputs) < 2:
        p.error("give at least two scene folders")
    set_threads(1)
    d = args.offset
    positions = [(0.0, 0.0, 0.0), (d, 0.0, 0.0), (-d, 0.0, 0.0), (0.0, d, 0.0), (0.0, -d, 0.0)]
    scenes = [background(o) for o in args.outputs]
    renders: list[list[np.ndarray]] = []
    for g, _ in scenes:
        views = []
        for position in positions:
            c2w = np.eye(4)
            c2w[:3, 3] = position
            views.append(render_gaussians(g, EquirectCamera(c2w, args.height)).rgb)
        renders.append(views)
    print(f"{args.outputs[0]}: {len(scenes[0][0])} background Gaussians, scene.ply {scenes[0][1] / 1e6:.1f} MB")
    for o, (g, size), views in zip(args.outputs[1:], scenes[1:], renders[1:], strict=True):
        psnr = [
            10 * math.log10(1.0 / max(float(((v - r) ** 2).mean()), 1e-12))
            for v, r in zip(views, renders[0], strict=True)
        ]
        print(
            f"{o}: {len(g)} background Gaussians, scene.ply {size / 1e6:.1f} MB; PSNR against {args.outputs[0]} "
            f"(centre, +x, -x, +y, -y): {' '.join(f'{x:.1f}' for x in psnr)} dB; "
            f"mean {np.mean(psnr):.1f} dB, min {min(psnr):.1f} dB"
        )
    if args.png:
        from PIL import Image

        Image.fromarray(np.clip(np.concatenate([v[0] for v in renders], 0) * 255, 0, 255).astype(np.uint8)).save(
            args.png
        )


if __name__ == "__main__":
    main()
