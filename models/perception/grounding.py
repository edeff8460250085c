"""Open-vocabulary detection on one tile with Grounding DINO (`transformers`
`GroundingDinoForObjectDetection`), preprocessing and decoding done here in numpy/torch
(the library's image processors would pull in torchvision).

The prompt is the labels joined as "chair . coffee table ." (lower case, each label
ending with " ."), the form the model was trained on. Labels that do not fit the model's
`max_text_len` tokens go into further prompts. A query's score for a label is the mean
of its sigmoid token probabilities over that label's tokens; the query keeps its best
label when that score reaches the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: ImageNet statistics, Grounding DINO's (and SAM's) input normalisation.
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


@dataclass(frozen=True)
class Prompt:
    """One text prompt: its token ids and, per label, the token positions it spans."""

    labels: tuple[str, ...]
    input_ids: torch.Tensor  # (1, T) long
    attention_mask: torch.Tensor  # (1, T) long
    token_type_ids: torch.Tensor  # (1, T) long
    spans: tuple[tuple[int, ...], ...]  # per label, its token positions


def normalised(image: np.ndarray) -> torch.Tensor:
    """(1, 3, h, w) float32 of an (h, w, 3) uint8 RGB image, ImageNet-normalised."""
    x = (image.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]


def _prompt(tokenizer, labels: list[str]) -> Prompt:
    text = "".join(f"{label} . " for label in labels).strip()
    enc = tokenizer([text], return_tensors="pt", return_offsets_mapping=True)
    offsets = enc["offset_mapping"][0].tolist()
    spans, start = [], 0
    for label in labels:
        end = start + len(label)
        spans.append(tuple(k for k, (a, b) in enumerate(offsets) if b > a and a >= start and b <= end))
        start = end + 3  # " . "
    return Prompt(
        tuple(labels),
        enc["input_ids"],
        enc["attention_mask"],
        enc.get("token_type_ids", torch.zeros_like(enc["input_ids"])),
        tuple(spans),
    )


def prompts(tokenizer, labels: list[str], max_tokens: int) -> list[Prompt]:
    """The labels as few prompts as fit `max_tokens` tokens each (labels that the
    tokenizer turns into no token are dropped)."""
    out: list[Prompt] = []
    chunk: list[str] = []
    for label in labels:
        trial = _prompt(tokenizer, chunk + [label])
        if trial.input_ids.shape[1] > max_tokens and chunk:
            out.append(_prompt(tokenizer, chunk))
            chunk = [label]
        else:
            chunk.append(label)
    if chunk:
        out.append(_prompt(tokenizer, chunk))
    return [p for p in out if any(p.spans)]


@torch.no_grad()
def detect(model, image: np.ndarray, prompt: Prompt, threshold: float) -> list[tuple[np.ndarray, float, str]]:
    """Detections on an (s, s, 3) uint8 tile: [(box (x0, y0, x1, y1) tile pixels, score, label)]."""
    dev = next(model.parameters()).device
    side_h, side_w = image.shape[:2]
    pixels = normalised(image).to(dev)
    out = model(
        pixel_values=pixels,
        pixel_mask=torch.ones((1, side_h, side_w), dtype=torch.long, device=dev),
        input_ids=prompt.input_ids.to(dev),
        attention_mask=prompt.attention_mask.to(dev),
        token_type_ids=prompt.token_type_ids.to(dev),
    )
    prob = out.logits[0].sigmoid().float().cpu()  # (Q, max_text_len): token positions of the prompt
    per_label = torch.stack(
        [prob[:, list(span)].mean(dim=1) if span else torch.zeros(prob.shape[0]) for span in prompt.spans], dim=1
    )
    score, which = per_label.max(dim=1)
    cx, cy, w, h = out.pred_boxes[0].float().cpu().unbind(-1)  # normalised to the image
    boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=1).clamp(0, 1)
    boxes = boxes * torch.tensor([side_w, side_h, side_w, side_h], dtype=torch.float32)
    keep = (score >= threshold) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return [
        (boxes[q].numpy().astype(np.float64), float(score[q]), prompt.labels[int(which[q])])
        for q in torch.nonzero(keep).flatten().tolist()
    ]
