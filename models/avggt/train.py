"""Train Alignment-VGGT on synthetic rooms: `python -m models.avggt.train --out DIR ...`.

Samples come from `models.avggt.data` (pano3d synth rooms, the pipeline's crops,
`oracle` / `library-loo` assets, reference renders, exact or pseudo-geometry labels),
cached in `--data`. The losses are `models.avggt.losses` (camera pose encoding, scale,
the paper's PGD and Chamfer terms). Every step's batch and augmentation follow from
(`--seed`, step), so a resumed run reproduces the uninterrupted one.

In `--out`: `last.safetensors` + `state.pt` (optimizer, step, curves) every
`--save-every` steps, from which a rerun with the same `--out` resumes; `model.safetensors`
at the end, with its model card (config, data seeds, command, validation figures) in
the metadata and beside it as `model_card.json`.

GPU fine-tuning from VGGT-1B (documented, not run here):
    python -m models.avggt.train --preset avggt-1b --init /path/to/vggt-1b/model.pt \\
        --device cuda --freeze patch_embed,frame_blocks --checkpointing --lr 1e-4 --batch 1 \\
        --out runs/avggt-1b
`--init` fills aggregator.* and camera_head.* from the VGGT checkpoint (the conditioning
and scale head start at their zero initialisation); `--freeze patch_embed,frame_blocks`
is the paper's best fine-tuning setting (DINO and frame attention frozen, supplementary
Table "-D-F").
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from models.avggt.augment import NONE, Augment
from models.avggt.config import PRESETS, AVGGTConfig
from models.avggt.data import GENERATORS, RoomSettings, Samples, room_samples
from models.avggt.decode import decode_transform, target_encodings
from models.avggt.inputs import network_inputs
from models.avggt.loading import build, init_from_vggt, load, save
from models.avggt.losses import Targets, losses, placement_errors
from pipeline.errors import Pano3DError


@dataclass
class TrainSettings:
    out: Path
    data: Path
    preset: str = "small"
    config: dict = field(default_factory=dict)  # overrides of the preset's fields
    train_seeds: list[int] = field(default_factory=lambda: list(range(0, 40)))
    val_seeds: list[int] = field(default_factory=lambda: list(range(1000, 1005)))
    generators: list[str] = field(default_factory=lambda: list(GENERATORS))
    pano_size: int = 512
    n_objects: int = 8
    fit_starts: int = 4  # pseudo-geometry fit budget of the library-loo labels
    fit_iterations: int = 40
    steps: int = 2000
    stop_at: int | None = None  # end this run (checkpointed) at this step; a rerun resumes
    batch: int = 4
    lr: float = 3e-4
    weight_decay: float = 0.05
    warmup: float = 0.05  # share of the steps with a linear warm-up
    clip: float = 1.0
    seed: int = 0
    save_every: int = 100
    val_every: int = 200
    log_every: int = 10
    augment: bool = True
    device: str = "cpu"
    threads: int | None = None
    init: Path | None = None
    freeze: list[str] = field(default_factory=list)
    checkpointing: bool = False  # activation checkpointing of the aggregator blocks (memory for compute)
    command: str = ""

    def model_config(self) -> AVGGTConfig:
        if self.preset not in PRESETS:
            raise Pano3DError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        return replace(PRESETS[self.preset], **self.config)

    def room_settings(self) -> RoomSettings:
        return RoomSettings(
            side=self.model_config().img_size,
            pano_size=self.pano_size,
            n_objects=self.n_objects,
            fit_starts=self.fit_starts,
            fit_iterations=self.fit_iterations,
        )


def _tensor(a, device, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)


def make_batch(
    samples: Samples, index: np.ndarray, augment: Augment, rng: np.random.Generator, device: str
) -> tuple[dict[str, torch.Tensor], Targets]:
    """Network inputs (images [B, S, 3, H, W], pose_enc, pose_known, depth, depth_known)
    and targets of the samples `index`, with frame 0 augmented."""
    images, depths = samples.images[index].copy(), samples.depths[index].copy()
    for k, i in enumerate(index):
        images[k, 0], _, depths[k, 0] = augment(samples.images[i, 0], samples.masks[i, 0], samples.depths[i, 0], rng)
    f64 = lambda a: _tensor(a, device, torch.float64)  # noqa: E731  (pose algebra in double)
    crop_c2w, crop_fov = f64(samples.crop_c2w[index]), f64(samples.crop_fov[index])
    render_c2w, render_fov = f64(samples.render_c2w[index]), f64(samples.render_fov[index])
    T = f64(samples.T[index])
    poses, scale = target_encodings(T, crop_c2w, crop_fov, render_c2w, render_fov)
    inputs = network_inputs(images, depths, crop_fov, render_c2w, render_fov, device)
    targets = Targets(
        poses.float(),
        scale.float(),
        T.float(),
        crop_c2w.float(),
        render_c2w.float(),
        _tensor(samples.asset_points[index], device),
        _tensor(samples.gt_points[index], device),
    )
    return inputs, targets


def lr_at(step: int, s: TrainSettings) -> float:
    """Linear warm-up, then cosine decay to 1 % (step counts from 0)."""
    warm = max(1, int(round(s.warmup * s.steps)))
    if step < warm:
        return s.lr * (step + 1) / warm
    progress = (step - warm) / max(1, s.steps - warm)
    return s.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress)))


@torch.no_grad()
def validate(model, samples: Samples, device: str, batch: int = 8) -> dict[str, float]:
    """Mean loss terms and placement errors over every validation sample (no augmentation)."""
    was_training = model.training
    model.eval()
    terms: dict[str, list[float]] = {}
    errors: dict[str, list[torch.Tensor]] = {}
    rng = np.random.default_rng(0)
    for start in range(0, len(samples), batch):
        index = np.arange(start, min(start + batch, len(samples)))
        inputs, y = make_batch(samples, index, NONE, rng, device)
        out = model(**inputs)
        for k, v in losses(out.pose_list, out.scale_list, y).items():
            terms.setdefault(k, []).append(float(v.detach()) * len(index))
        T_hat = decode_transform(
            out.poses.double(),
            out.scale.double() if out.scale_list else torch.ones_like(y.scale).double(),
            y.crop_c2w.double(),
            y.render_c2w.double(),
        )
        for k, v in placement_errors(T_hat, y.T.double(), y.asset_points.double()).items():
            errors.setdefault(k, []).append(v)
    model.train(was_training)
    result = {f"val_{k}": sum(v) / len(samples) for k, v in terms.items()}
    for k, values in errors.items():
        cat = torch.cat(values)
        result[f"val_{k}_mean"] = float(cat.mean())
        result[f"val_{k}_median"] = float(cat.median())
    return result


def _freeze(model, names: list[str]) -> None:
    for name in names:
        module = getattr(model.aggregator, name, None)
        if module is None:
            raise Pano3DError(
                f"--freeze {name}: the aggregator has no part {name!r} (patch_embed, frame_blocks, global_blocks)"
            )
        module.requires_grad_(False)


def train(s: TrainSettings, log: Callable[[str], None] = print) -> dict:
    """Train (or resume) to `s.steps` (or `s.stop_at`); returns the summary written to the card."""
    if s.threads:
        torch.set_num_threads(s.threads)
    if s.device.startswith("cuda") and not torch.cuda.is_available():
        raise Pano3DError("--device cuda: no CUDA device here; train on cpu or on a GPU machine")
    cfg = s.model_config()
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    rooms = s.room_settings()
    log(f"data: {len(s.train_seeds)} training and {len(s.val_seeds)} validation room(s), {', '.join(s.generators)}")
    train_set = room_samples(s.train_seeds, s.generators, rooms, Path(s.data), log)
    val_set = room_samples(s.val_seeds, s.generators, rooms, Path(s.data), log)
    if set(s.train_seeds) & set(s.val_seeds):
        raise Pano3DError("training and validation room seeds overlap; validation must be held out")

    state_path, last_path = out / "state.pt", out / "last.safetensors"
    torch.manual_seed(s.seed)
    if state_path.exists() and last_path.exists():
        model = load(last_path, cfg)
        resume = torch.load(state_path, map_location="cpu", weights_only=False)
        start = int(resume["step"])
        log(f"resuming from step {start} ({last_path})")
    else:
        model = build(cfg)
        if s.init:
            kept = init_from_vggt(model, s.init)
            log(f"initialised from {s.init} ({len(kept)} A-VGGT key(s) keep their initialisation)")
        resume, start = None, 0
    model.to(s.device).train()
    model.aggregator.gradient_checkpointing = s.checkpointing
    _freeze(model, s.freeze)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=s.lr, weight_decay=s.weight_decay)
    history: dict[str, list[dict[str, float]]] = {"train": [], "val": []}
    if resume is not None:
        opt.load_state_dict(resume["optimizer"])
        history = resume["history"]
    augment = Augment() if s.augment else NONE
    end = min(s.steps, s.stop_at) if s.stop_at is not None else s.steps
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if s.device.startswith("cuda")
        else torch.autocast("cpu", enabled=False)
    )
    t0, step = time.perf_counter(), start

    def checkpoint() -> None:
        save(model, last_path, {"step": step})
        tmp = state_path.with_name("state.pt.tmp")
        torch.save({"step": step, "optimizer": opt.state_dict(), "history": history}, tmp)
        tmp.replace(state_path)

    for step in range(start, end):
        rng = np.random.default_rng([s.seed, step])
        index = rng.choice(len(train_set), size=min(s.batch, len(train_set)), replace=False)
        inputs, y = make_batch(train_set, index, augment, rng, s.device)
        for group in opt.param_groups:
            group["lr"] = lr_at(step, s)
        with amp:
            out_ = model(**inputs)
        terms = losses(out_.pose_list, out_.scale_list, y)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, s.clip)
        opt.step()
        values = {k: round(float(v.detach()), 6) for k, v in terms.items()}
        history["train"].append({"step": step + 1, **values})
        done = step + 1
        if done % s.log_every == 0 or done == end:
            rate = (time.perf_counter() - t0) / (done - start)
            log(
                f"step {done}/{s.steps} loss {values['loss']:.4f} (cam {values['cam']:.3f} scale {values['scale']:.3f} "
                f"pgd {values['pgd']:.3f} cd {values['cd']:.4f}) lr {lr_at(step, s):.2e} "
                f"{rate:.2f} s/step, ETA {rate * (end - done) / 60:.1f} min"
            )
        if done % s.val_every == 0 or done == s.steps:
            v = validate(model, val_set, s.device)
            history["val"].append({"step": done, **{k: round(x, 6) for k, x in v.items()}})
            log(
                f"validation at step {done}: loss {v['val_loss']:.4f}, rotation {v['val_rot_deg_median']:.1f} deg "
                f"(median), centre {v['val_centre_m_mean']:.3f} m, scale {100 * v['val_scale_rel_mean']:.1f} %"
            )
        if done % s.save_every == 0 or done == end:
            step = done
            checkpoint()
    step = max(end, start)
    summary = {
        "config": cfg.to_dict(),
        "preset": s.preset,
        "step": step,
        "steps": s.steps,
        "data": {
            "train_seeds": s.train_seeds,
            "val_seeds": s.val_seeds,
            "generators": s.generators,
            "rooms": asdict(rooms),
            "train_samples": len(train_set),
            "val_samples": len(val_set),
            "exact_labels": int(train_set.exact.sum()),
        },
        "training": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in asdict(s).items()
            if k not in ("config", "train_seeds", "val_seeds", "generators")
        },
        "command": s.command,
        "validation": history["val"][-1] if history["val"] else None,
        "val_curve": history["val"],
        "train_curve": history["train"][:: max(1, len(history["train"]) // 200)],
        "seconds_this_run": round(time.perf_counter() - t0, 1),
        "torch": torch.__version__,
    }
    if step >= s.steps:
        save(model, out / "model.safetensors", summary)
        (out / "model_card.json").write_text(json.dumps(summary, indent=1, default=str))
        log(f"wrote {out / 'model.safetensors'}")
    return summary


def _seeds(text: str) -> list[int]:
    """ "0:40" (range) or "1,2,5"."""
    try:
        if ":" in text:
            a, b = text.split(":")
            return list(range(int(a), int(b)))
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be A:B or a comma list of integers, not {text!r}") from None


def parser() -> argparse.ArgumentParser:
    d = TrainSettings(out=Path("."), data=Path("."))
    p = argparse.ArgumentParser(
        prog="python -m models.avggt.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Resume: rerun with the same --out. See docs/avggt.md.",
    )
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, model.safetensors, card)")
    p.add_argument(
        "--data",
        type=Path,
        default=Path("~/.cache/pano3d/avggt-data").expanduser(),
        help="sample cache folder (default %(default)s)",
    )
    p.add_argument("--preset", default=d.preset, choices=sorted(PRESETS), help="model size (default %(default)s)")
    p.add_argument(
        "--set",
        dest="config",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a configuration field, e.g. --set depth=2 (JSON values)",
    )
    p.add_argument("--train-seeds", type=_seeds, default=d.train_seeds, help="room seeds, A:B or a,b (default 0:40)")
    p.add_argument("--val-seeds", type=_seeds, default=d.val_seeds, help="held-out room seeds (default 1000:1005)")
    p.add_argument("--generators", default=",".join(d.generators), help="oracle and/or library-loo (default both)")
    p.add_argument("--pano-size", type=int, default=d.pano_size, help="panorama height of the rooms")
    p.add_argument("--objects", type=int, default=d.n_objects, help="objects asked for per room")
    p.add_argument(
        "--fit-starts", type=int, default=d.fit_starts, help="library-loo label fit: starts (default %(default)s)"
    )
    p.add_argument(
        "--fit-iterations",
        type=int,
        default=d.fit_iterations,
        help="library-loo label fit: Adam steps per phase (default %(default)s)",
    )
    for name in ("steps", "batch", "seed", "save_every", "val_every", "log_every"):
        p.add_argument(
            "--" + name.replace("_", "-"), type=int, default=getattr(d, name), help=f"(default {getattr(d, name)})"
        )
    p.add_argument("--stop-at", type=int, default=None, help="end this run at this step (checkpointed); rerun resumes")
    for name in ("lr", "weight_decay", "warmup", "clip"):
        p.add_argument(
            "--" + name.replace("_", "-"), type=float, default=getattr(d, name), help=f"(default {getattr(d, name)})"
        )
    p.add_argument("--no-augment", action="store_true", help="train without crop augmentation")
    p.add_argument("--device", default="cpu", help="cpu or cuda (bf16 autocast for the aggregator on cuda)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from VGGT-1B weights (model.pt or .safetensors; needs --preset avggt-1b)",
    )
    p.add_argument(
        "--checkpointing",
        action="store_true",
        help="activation checkpointing of the aggregator blocks (less memory, for large models)",
    )
    p.add_argument("--freeze", default="", help="aggregator parts to freeze, e.g. patch_embed,frame_blocks")
    return p


def settings_from_args(argv: list[str]) -> TrainSettings:
    a = parser().parse_args(argv)
    overrides = {}
    for item in a.config:
        key, sep, value = item.partition("=")
        if not sep:
            raise Pano3DError(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return TrainSettings(
        out=a.out,
        data=a.data,
        preset=a.preset,
        config=overrides,
        train_seeds=a.train_seeds,
        val_seeds=a.val_seeds,
        generators=[g for g in a.generators.split(",") if g],
        pano_size=a.pano_size,
        n_objects=a.objects,
        fit_starts=a.fit_starts,
        fit_iterations=a.fit_iterations,
        steps=a.steps,
        stop_at=a.stop_at,
        batch=a.batch,
        lr=a.lr,
        weight_decay=a.weight_decay,
        warmup=a.warmup,
        clip=a.clip,
        seed=a.seed,
        save_every=a.save_every,
        val_every=a.val_every,
        log_every=a.log_every,
        augment=not a.no_augment,
        device=a.device,
        threads=a.threads,
        init=a.init,
        freeze=[f for f in a.freeze.split(",") if f],
        checkpointing=a.checkpointing,
        command=" ".join(["python -m models.avggt.train", *map(shlex.quote, argv)]),
    )


def main(argv: list[str] | None = None) -> int:
    try:
        train(settings_from_args(sys.argv[1:] if argv is None else argv), log=lambda m: print(m, flush=True))
    except Pano3DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
