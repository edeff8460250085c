"""COCO run-length encoding of binary masks, without pycocotools.

A COCO RLE is ``{"size": [h, w], "counts": ...}`` describing the mask in column-major
(Fortran) order as alternating run lengths, starting with a run of zeros (possibly of
length 0). ``counts`` is either a list of ints ("uncompressed", what COCO uses for
iscrowd annotations) or a string ("compressed", what SAM and pycocotools write): each
count, after the first two, stored as the difference to the count two places earlier,
written as little-endian 5-bit groups in characters ``chr(48 + group)``, bit 0x20
meaning "more groups follow" and bit 0x10 of the last group being the sign.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import Pano3DError


def _runs(mask: np.ndarray) -> list[int]:
    """Alternating zero/one run lengths of a bool mask in column-major order."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    # Runs start with zeros: a mask whose first pixel is set begins with an empty run.
    return [0] + runs if flat.size and flat[0] else runs


def counts_to_string(counts: list[int]) -> str:
    """pycocotools' rleToString: delta-code then pack counts into printable characters."""
    out = []
    for i, c in enumerate(counts):
        x = int(c) - (int(counts[i - 2]) if i > 2 else 0)
        while True:
            group = x & 0x1F
            x >>= 5  # arithmetic shift: negative deltas end at -1
            more = x != -1 if group & 0x10 else x != 0
            out.append(chr(48 + (group | (0x20 if more else 0))))
            if not more:
                break
    return "".join(out)


def string_to_counts(text: str) -> list[int]:
    """pycocotools' rleFrString, the inverse of `counts_to_string`."""
    counts: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise ValueError("the string ends inside a count")
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"character {text[p]!r} at {p} is not part of an RLE string")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)  # sign-extend the last group
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def encode_rle(mask: np.ndarray, compressed: bool = True) -> dict:
    """(h, w) bool mask -> COCO RLE dict; string counts when `compressed`, else a list."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"a mask must be (h, w), got shape {mask.shape}")
    runs = _runs(mask)
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": counts_to_string(runs) if compressed else runs}


def decode_rle(rle: dict, where: str = "RLE") -> np.ndarray:
    """COCO RLE dict (string or list counts) -> (h, w) bool mask.

    Raises:
        Pano3DError: malformed size or counts, or counts that do not add up to h * w;
            `where` names the record in the message.
    """
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise Pano3DError(
            f'{where}: a segmentation must be an RLE object {{"size": [h, w], "counts": ...}}; '
            "polygon segmentations are not supported - export the masks as RLE"
        )
    size = rle["size"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise Pano3DError(f"{where}: RLE size must be [height, width] in pixels, got {size!r}")
    h, w = size
    counts = rle["counts"]
    try:
        if isinstance(counts, (bytes, str)):
            counts = string_to_counts(counts.decode("ascii") if isinstance(counts, bytes) else counts)
        elif not (isinstance(counts, list) and all(isinstance(c, int) for c in counts)):
            raise ValueError("counts must be a string or a list of integers")
    except (ValueError, UnicodeDecodeError) as exc:
        raise Pano3DError(
            f"{where}: unreadable RLE counts ({exc}); write them with pycocotools or SAM's coco_rle output"
        ) from None
    runs = np.asarray(counts, dtype=np.int64)
    if runs.size and (runs.min() < 0 or runs.sum() != h * w):
        raise Pano3DError(
            f"{where}: RLE counts cover {int(runs.sum())} pixels with {int((runs < 0).sum())} negative "
            f"runs, but size {h} x {w} has {h * w}; the size and counts do not belong together"
        )
    if not runs.size and h * w:
        raise Pano3DError(f"{where}: RLE counts are empty for a {h} x {w} mask; give at least one run")
    values = np.arange(runs.size) % 2 == 1
    flat = np.repeat(values, runs)
    return flat.reshape((h, w), order="F")
