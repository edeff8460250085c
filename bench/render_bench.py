"""Renderer benchmark (issue 3): ray caster, reference renders, soft renderer,
Gaussian rasterizer, plus the soft renderer's silhouette accuracy.

Writes its results into the "## Renderer (issue 3)" section of docs/benchmarks.md
(only that section is replaced; the rest of the file is kept).

    python bench/render_bench.py [--repeats 7] [--threads 2 1] [--quick] [--no-write] [--images DIR]

Timings are medians (and best) of repeated runs, end to end: building the scene and
its BVH is included in every mesh render.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image
from trimesh.visual.material import PBRMaterial
from trimesh.visual.texture import TextureVisuals

from pipeline.assets.frame import rotation_to_local
from pipeline.eval.benchmark import write_doc_section
from pipeline.geometry.camera import EquirectCamera
from pipeline.render import (
    UNLIT,
    RayCaster,
    SoftPose,
    reference_cameras,
    render_gaussians,
    render_mesh,
    render_reference_views,
    soft_render,
    soft_samples,
    surface_gaussians,
)
from pipeline.render.rays import ray_directions

REPO = Path(__file__).resolve().parents[1]
KENNEY = [REPO.parent / "shared" / "assets" / "kenney-furniture", REPO / "pipeline" / "assets" / "data" / "kenney"]
FURNITURE = (
    "bedDouble",
    "loungeSofa",
    "tableCoffee",
    "bookcaseOpen",
    "lampRoundFloor",
    "desk",
    "chairDesk",
    "kitchenFridge",
    "televisionModern",
    "pottedPlant",
)
SECTION = "## Renderer (issue 3)"


def kenney_file(name: str) -> Path:
    for folder in KENNEY:
        if (folder / f"{name}.glb").is_file():
            return folder / f"{name}.glb"
    sys.exit(f"Kenney model {name}.glb not found in {' or '.join(map(str, KENNEY))}")


def floor_texture() -> Image.Image:
    i, j = np.mgrid[0:512, 0:512] // 32
    wood = np.stack([150 + 40 * ((i + j) % 2), 110 + 20 * (i % 3), 70 + 10 * (j % 2)], -1)
    return Image.fromarray(wood.astype(np.uint8))


def room(camera_height: float = 1.6, size=(7.0, 6.0, 2.8)):
    """A textured floor, plain walls and ceiling, and 10 Kenney GLBs (as trimesh loads
    them: PBR materials, scene graphs) around a camera at the origin."""
    W, D, H = size
    floor = trimesh.Trimesh(
        [[-W / 2, -D / 2, 0], [W / 2, -D / 2, 0], [W / 2, D / 2, 0], [-W / 2, D / 2, 0]],
        [[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    floor.visual = TextureVisuals(
        uv=np.array([[0, 0], [4, 0], [4, 4], [0, 4.0]]), material=PBRMaterial(baseColorTexture=floor_texture())
    )
    shell = trimesh.creation.box([W, D, H])
    shell.invert()
    shell.visual.face_colors = [225, 220, 210, 255]
    T_floor, T_shell = np.eye(4), np.eye(4)
    T_floor[2, 3] = -camera_height + 1e-3
    T_shell[2, 3] = H / 2 - camera_height
    instances = [(floor, T_floor, 0), (shell, T_shell, 1)]
    R = rotation_to_local("+y")  # glTF axes -> world (+Z up)
    for k, name in enumerate(FURNITURE):
        scene = trimesh.load(kenney_file(name), force="scene")
        lo, hi = scene.bounds
        ang = 2 * math.pi * k / len(FURNITURE)
        T = np.eye(4)
        # Each model faces the camera: its front (-Y after R) turned towards the origin.
        T[:3, :3] = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]) @ R
        centre = T[:3, :3] @ ((lo + hi) / 2)
        T[:3, 3] = [-2.2 * math.sin(ang) - centre[0], 2.2 * math.cos(ang) - centre[1], -camera_height - lo[1]]
        instances.append((scene, T, 2 + k))
    return instances


@dataclass
class Timing:
    """Wall-clock median and best, and the median CPU time of this process (seconds).

    On a shared machine the wall time includes waiting for the cores; the CPU time is
    the work itself (with several torch threads it also counts their spin-waits).
    """

    median: float
    best: float
    cpu: float

    def ms(self) -> str:
        return f"{self.median * 1e3:.0f} ms ({self.best * 1e3:.0f}) | {self.cpu * 1e3:.0f} ms"

    def s(self) -> str:
        return f"{self.median:.2f} s ({self.best:.2f}) | {self.cpu:.2f} s"


def timed(fn, repeats: int):
    walls, cpus = [], []
    out = None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return Timing(statistics.median(walls), min(walls), statistics.median(cpus)), out


def bench_raycast(instances, repeats):
    cam = EquirectCamera(np.eye(4), 512)
    pano, res = timed(lambda: render_mesh(instances, cam), repeats)
    caster = RayCaster(instances)
    d = ray_directions(cam)[0].reshape(-1, 3).astype(np.float32)
    o = np.broadcast_to(cam.center, d.shape)
    rays, _ = timed(lambda: caster.intersect(o, d), repeats)
    ss2, _ = timed(lambda: render_mesh(instances, cam, supersample=2), max(3, repeats // 2))
    return {
        "pano": pano,
        "rays_per_s": len(d) / rays.median,
        "rays_per_s_cpu": len(d) / rays.cpu,
        "faces": caster.scene.face_count,
        "ss2": ss2,
        "image": res.rgb,
    }


def bench_reference(repeats):
    from pipeline.assets import load_mesh_file, normalize_to_local_frame

    asset = normalize_to_local_frame(load_mesh_file(kenney_file("loungeSofa")), up="+y")
    out = {}
    for res in (256, 518):
        out[res], views = timed(lambda: render_reference_views(asset, res), repeats)
    out["faces"] = len(asset.faces)
    out["image"] = np.concatenate(list(views.images), axis=1)
    return out


def bench_soft(repeats):
    from pipeline.assets import load_mesh_file, normalize_to_local_frame

    asset = normalize_to_local_frame(load_mesh_file(kenney_file("chairDesk")), up="+y")
    cam = reference_cameras(128)[0]
    samples = soft_samples(asset, 4096)
    out = {}
    for B in (1, 16):
        pose = SoftPose(
            torch.zeros(B, 3, requires_grad=True),
            torch.zeros(B, 3, requires_grad=True),
            yaw=torch.zeros(B, requires_grad=True),
        )

        def step():
            r = soft_render(samples, pose, cam)
            (r.silhouette.square().sum() + r.depth.sum() + r.color.sum()).backward()

        step()
        out[B], _ = timed(step, repeats * 3)
    return out


def soft_accuracy(counts=(4096, 16384)):
    from pipeline.assets import load_mesh_file, normalize_to_local_frame

    folder = next(f for f in KENNEY if any(f.glob("*.glb")))
    names = sorted(p.stem for p in folder.glob("*.glb"))
    cams = reference_cameras(128)
    ious = {n: [] for n in counts}
    with torch.no_grad():
        for name in names:
            caster = RayCaster(normalize_to_local_frame(load_mesh_file(folder / f"{name}.glb"), up="+y"))
            masks = np.stack([r.mask for r in caster.render_views(cams)])
            for n in counts:
                samples = soft_samples(caster.scene, n)
                pose = SoftPose(torch.zeros(1, 3), torch.zeros(1, 3))
                sil = np.stack([soft_render(samples, pose, c).silhouette[0].numpy() > 0.5 for c in cams])
                ious[n].append(((sil & masks).sum() / (sil | masks).sum(), name))
    return len(names), ious


def bench_splats(instances, repeats):
    t = time.perf_counter()
    g = surface_gaussians(instances, 500_000)
    build = time.perf_counter() - t
    out = {"build": build}
    for H in (256, 512):
        cam = EquirectCamera(np.eye(4), H)
        out[H], r = timed(lambda: render_gaussians(g, cam), repeats)
        mesh = render_mesh(instances, cam, light=UNLIT, supersample=2)
        sharp = render_gaussians(g, cam, blur=0.0).rgb
        out[f"psnr{H}"] = 10 * math.log10(1.0 / float(np.mean((sharp - mesh.rgb) ** 2)))
        out[f"image{H}"] = r.rgb
    return out


def ok(t: Timing, target: float) -> str:
    if t.median <= target:
        return "yes"
    verdict = f"**no**: {t.median / target:.1f}x the target"
    return verdict + (" (CPU time meets it)" if t.cpu <= target else "")


def run_suite(instances, repeats: int) -> dict:
    """All timings at the current torch thread count."""
    load0 = os.getloadavg()[0]
    r = bench_raycast(instances, repeats)
    print(f"raycast: pano 512x1024 {r['pano'].ms()}, {r['rays_per_s'] / 1e6:.1f} M rays/s, {r['faces']} faces")
    ref = bench_reference(repeats)
    print(f"reference: 256 {ref[256].ms()}, 518 {ref[518].ms()}")
    soft = bench_soft(repeats)
    print(f"soft: B=1 {soft[1].ms()}, B=16 {soft[16].ms()}")
    splat = bench_splats(instances, max(3, repeats // 2))
    print(f"splats: 256x512 {splat[256].s()}, 512x1024 {splat[512].s()}")
    return {
        "raycast": r,
        "reference": ref,
        "soft": soft,
        "splat": splat,
        "threads": torch.get_num_threads(),
        "load": (load0, os.getloadavg()[0]),
    }


def table(res: dict) -> list[str]:
    r, ref, soft, splat = res["raycast"], res["reference"], res["soft"], res["splat"]
    return [
        f"With {res['threads']} torch thread(s); load average {res['load'][0]:.1f} before, {res['load'][1]:.1f} after.",
        "",
        "| what | wall median (best) | CPU | target | met |",
        "|---|---|---|---|---|",
        f"| ray caster, equirect 512 x 1024, room + 10 Kenney GLBs ({r['faces']} faces) | {r['pano'].ms()} "
        f"| <= 500 ms | {ok(r['pano'], 0.5)} |",
        f"| same, 2 x 2 supersampled | {r['ss2'].ms()} | | |",
        f"| ray caster throughput (Embree first hits, same scene) | {r['rays_per_s'] / 1e6:.1f} M rays/s | "
        f"{r['rays_per_s_cpu'] / 1e6:.1f} M rays/s | | |",
        f"| 4 reference renders at 256 (loungeSofa, {ref['faces']} faces) | {ref[256].ms()} | <= 200 ms | "
        f"{ok(ref[256], 0.2)} |",
        f"| 4 reference renders at 518 | {ref[518].ms()} | | |",
        f"| soft renderer forward + backward, 128 x 128, 4096 samples, 1 pose | {soft[1].ms()} | <= 20 ms | "
        f"{ok(soft[1], 0.02)} |",
        f"| same, 16 poses in one batch | {soft[16].ms()} | | |",
        f"| Gaussian rasterizer, 500k splats of the room, equirect 256 x 512 | {splat[256].s()} | | |",
        f"| Gaussian rasterizer, 500k splats, equirect 512 x 1024 | {splat[512].s()} | <= 15 s | "
        f"{ok(splat[512], 15.0)} |",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument(
        "--threads",
        type=int,
        nargs="*",
        default=[],
        help="torch intra-op thread counts to measure, e.g. --threads 2 1 (default: torch's choice)",
    )
    ap.add_argument("--quick", action="store_true", help="skip the silhouette accuracy sweep over all Kenney models")
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone")
    ap.add_argument("--images", type=Path, default=None, help="folder to save preview PNGs into")
    args = ap.parse_args()
    instances = room()
    results = []
    for threads in args.threads or [torch.get_num_threads()]:
        torch.set_num_threads(threads)
        results.append(run_suite(instances, args.repeats))
    accuracy = None if args.quick else soft_accuracy()
    if args.images:
        args.images.mkdir(parents=True, exist_ok=True)
        last = results[-1]
        for name, img in (
            ("room_raycast", last["raycast"]["image"]),
            ("reference_518", last["reference"]["image"]),
            ("room_splats_512", last["splat"]["image512"]),
        ):
            Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(args.images / f"{name}.png")

    splat = results[-1]["splat"]
    command = " ".join(
        ["python bench/render_bench.py", f"--repeats {args.repeats}"]
        + ([f"--threads {' '.join(map(str, args.threads))}"] if args.threads else [])
        + (["--quick"] if args.quick else [])
    )
    lines = [
        SECTION,
        "",
        f"`{command}` on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
        f"{torch.__version__}. The 2 cores are shared with other work, so wall times include waiting for a core. "
        f"Wall time: median of {args.repeats} runs (best in brackets), end to end (scene flattening and BVH build "
        f"included); CPU: median CPU time of this process per run (the work itself; with 2 threads it also counts "
        f"their spin-waits).",
    ]
    for res in results:
        lines += [""] + table(res)
    lines += [
        "",
        f"Splats of the room (`surface_gaussians`, 500k, built in {splat['build']:.1f} s) rendered without "
        f"the 0.3 px^2 low-pass against the supersampled mesh render: PSNR {splat['psnr256']:.1f} dB at 256 x 512, "
        f"{splat['psnr512']:.1f} dB at 512 x 1024.",
    ]
    if accuracy is not None:
        n_models, ious = accuracy
        lines += [
            "",
            f"Soft silhouette (> 0.5) vs the ray-cast mask, 4 reference views at 128 x 128, all "
            f"{n_models} Kenney models (IoU per model over its 4 views):",
            "",
            "| samples | mean IoU | min IoU (model) | models >= 0.9 |",
            "|---|---|---|---|",
        ]
        for n, vals in ious.items():
            v = np.array([x for x, _ in vals])
            worst = min(vals)
            lines.append(f"| {n} | {v.mean():.3f} | {worst[0]:.3f} ({worst[1]}) | {(v >= 0.9).mean() * 100:.0f} % |")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_doc_section(REPO / "docs" / "benchmarks.md", SECTION, text)


if __name__ == "__main__":
    main()
