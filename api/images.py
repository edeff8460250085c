"""Checking uploaded images before anything is queued: the format (by magic number,
never the name or declared type), the pixel count, the 2:1 shape of panoramas and
masks, and that the file is complete - cheaply: a PNG is read here in one pass, its
chunks and checksums verified and its image data inflated to nowhere (a zlib stream cut
short, or holding fewer rows than the header says, is a truncated image even with valid
chunks); a JPEG is decoded at 1/8 scale (its DCT allows that), a WebP's RIFF size must
match the file. A truncated upload is refused here instead of failing in the worker.

An image over the pixel cap is refused at its header, before its data is inflated: a
PNG's IHDR is read here, and for the other formats Pillow's decompression-bomb check
runs when it opens a header (above `Image.MAX_IMAGE_PIXELS` it warns, above twice that
it refuses; `install_pillow_limits` sets that limit to the service's cap and turns the
warning into an error). OpenEXR headers, which Pillow does not read, are parsed here for
their data window.

Masks, label maps and depth maps are also decoded here, with Pillow and numpy (the API
never loads OpenCV or the pipeline's modules), to refuse a mask with nothing inside, a
label map without ids and depth values the pipeline would refuse; the rules are the
pipeline's (pipeline.io.masks, pipeline.io.depth), restated for uploads. What
the completeness check sees on the way spares most of those decodes: a single-channel
16-bit depth PNG needs a non-zero pixel, and most single-channel 8-bit masks show their
inside pixel in rows that need no unfiltering (ImageInfo).

Image data is inflated by the library fastest for its kind (docs/benchmarks.md): a colour
image's by ISA-L (python-isal), which inflates a photograph's literals 1.6 times faster
than zlib-ng; a grey mask's or depth map's by zlib-ng, which inflates long runs of one
value three times faster than ISA-L and ten times faster than the zlib CPython links.
"""

from __future__ import annotations

import io
import math
import struct
import warnings
from dataclasses import dataclass
from typing import IO

import numpy as np
from isal import isal_zlib
from PIL import Image, UnidentifiedImageError
from zlib_ng import zlib_ng

from api.errors import ApiError
from pipeline.depth_values import checked_depth, no_valid_value, npy_depth
from pipeline.errors import Pano3DError

_RASTER = {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpg", b"II*\x00": "tif", b"MM\x00*": "tif"}
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_PILLOW_FORMATS = {"png": "PNG", "jpg": "JPEG", "webp": "WEBP"}
#: What a panorama may be (the pipeline decodes more; these are the formats served).
PANORAMA_FORMATS = ("jpg", "png", "webp", "exr")
_NAMES = {"jpg": "JPEG", "png": "PNG", "webp": "WebP", "exr": "OpenEXR", "tif": "TIFF", "hdr": "Radiance HDR"}
#: The inflaters' error classes (zlib-ng's stub declares an instance).
_INFLATE_ERRORS: tuple[type[Exception], ...] = (zlib_ng.error, isal_zlib.error)  # type: ignore[assignment]
#: PNG colour types of colour images (truecolour, with alpha), which ISA-L inflates faster.
_COLOUR = (2, 6)
#: Bytes of an EXR file searched for its header.
_EXR_HEADER = 1 << 16


@dataclass(frozen=True)
class ImageInfo:
    ext: str
    width: int
    height: int
    # Read off by the PNG completeness check for a single-channel image, not interlaced
    # (None for every other image). 16 bits: whether any pixel is non-zero (the depth rule).
    nonzero: bool | None = None
    # 8 bits: whether any pixel is above MASK_LEVEL (the mask rule); None also where only a
    # decode tells (_GreyRows).
    bright: bool | None = None


def install_pillow_limits(max_pixels: int) -> None:
    """Make Pillow refuse images over `max_pixels` at their header (process-wide)."""
    Image.MAX_IMAGE_PIXELS = max_pixels
    warnings.simplefilter("error", Image.DecompressionBombWarning)


def sniff(head: bytes) -> str | None:
    """File extension of an image format, from its first bytes."""
    for magic, ext in _RASTER.items():
        if head.startswith(magic):
            return ext
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    if head[:4] == _EXR_MAGIC:
        return "exr"
    if head.startswith((b"#?RADIANCE", b"#?RGBE")):
        return "hdr"
    return None


def image_info(what: str, f: IO[bytes], allowed: tuple[str, ...], max_pixels: int) -> ImageInfo:
    """Format and size of the image in `f` (left at its start); 415 for another format or
    a header that does not parse, 422 `image_too_large` over `max_pixels`."""
    head = f.read(64)
    f.seek(0)
    ext = sniff(head)
    if ext not in allowed:
        kinds = ", ".join(_NAMES[e] for e in allowed)
        found = f" (it is {_NAMES[ext]})" if ext else ""
        raise ApiError(
            415, "unsupported_media_type", f"{what} is not an image of a supported format{found}; send {kinds}"
        )
    nonzero = bright = None
    try:
        if ext == "png":
            width, height, nonzero, bright = _png_check(f, max_pixels)
        else:
            width, height = _exr_size(f) if ext == "exr" else _pillow_check(f, ext)
    except (Image.DecompressionBombWarning, Image.DecompressionBombError):
        raise _too_large(what, None, max_pixels) from None
    except _OverCap as over:
        raise _too_large(what, over.args, max_pixels) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, struct.error):
        raise ApiError(
            415,
            "unsupported_media_type",
            f"{what} starts like a {_NAMES[ext]} image but cannot be read to its end; the file is damaged or truncated",
        ) from None
    finally:
        f.seek(0)
    if width * height > max_pixels:  # EXR, which Pillow does not check, or a cap other than Pillow's
        raise _too_large(what, (width, height), max_pixels)
    return ImageInfo(ext, width, height, nonzero, bright)


def check_two_to_one(what: str, info: ImageInfo, tolerance: float, code: str, rule: str) -> None:
    """422 `code` unless the image is 2:1 within `tolerance` (relative); `rule` says why it must be."""
    if abs(info.width / (2.0 * info.height) - 1.0) > tolerance:
        raise ApiError(
            422,
            code,
            f"{what} is {info.width} x {info.height} pixels; {rule} "
            f"(width = 2 x height, within {tolerance:.0%}), e.g. "
            f"{2 * info.height} x {info.height}",
        )


def _pillow_check(f: IO[bytes], ext: str) -> tuple[int, int]:
    """(width, height) of a complete JPEG or WebP; raises on a damaged or truncated one."""
    with Image.open(f, formats=[_PILLOW_FORMATS[ext]]) as im:
        width, height = im.size
        if ext == "jpg":
            im.draft(im.mode, (max(1, width // 8), max(1, height // 8)))
            im.load()
    if ext == "webp":
        size = f.seek(0, 2)
        f.seek(4)
        (riff_size,) = struct.unpack("<I", f.read(4))
        if riff_size + 8 > size:
            raise ValueError("truncated WebP")
    return width, height


class _OverCap(Exception):
    """A PNG header over the pixel cap: (width, height)."""


#: Channels of each PNG colour type (grey, RGB, palette, grey+alpha, RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
#: The bit depths each colour type allows.
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
#: Adam7 passes: (x0, y0, dx, dy).
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
#: A mask pixel is inside above this level of 255 (pipeline.io.masks).
MASK_LEVEL = 127


def _png_raw_size(width: int, height: int, depth: int, colour: int, interlace: int) -> int:
    """Bytes of the filtered scanlines a PNG's IHDR promises (a filter byte per row)."""
    bits = _PNG_CHANNELS[colour] * depth
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    total = 0
    for x0, y0, dx, dy in passes:
        w, h = math.ceil((width - x0) / dx), math.ceil((height - y0) / dy)
        if w > 0 and h > 0:
            total += h * (1 + math.ceil(w * bits / 8))
    return total


def _png_check(f: IO[bytes], max_pixels: int) -> tuple[int, int, bool | None, bool | None]:
    """(width, height, ImageInfo.nonzero, ImageInfo.bright) of a complete PNG; ValueError
    for a damaged or truncated one, _OverCap for a header over `max_pixels` (before any
    data is inflated).

    Complete: every chunk's CRC matches, IHDR comes first and is valid, and the IDAT
    stream inflates (in bounded pieces, kept nowhere) to exactly the rows the header
    promises, each starting with one of the five filter types. (Pillow's open and verify
    read the chunks in Python: several times this pass's CPU for a small mask.)

    Non-zero needs no unfiltering: each of PNG's five row filters predicts 0 from zero
    neighbours, so an image is all zeros exactly when its filtered bytes are, but for
    each row's filter-type byte."""
    f.seek(8)
    inflate, produced, expected, stride, interlace = None, 0, None, 0, 0
    width = height = 0
    nonzero, grey = None, None
    while True:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError("PNG ends before IEND")
        length, kind = struct.unpack(">I4s", head)
        data = f.read(length)
        crc = f.read(4)
        if len(data) < length or len(crc) < 4:
            raise ValueError("PNG ends inside a chunk")
        if struct.unpack(">I", crc)[0] != zlib_ng.crc32(data, zlib_ng.crc32(kind)):
            raise ValueError(f"PNG chunk {kind!r} fails its CRC")
        if (kind == b"IHDR") != (expected is None):
            raise ValueError("a PNG starts with its one IHDR chunk")
        if kind == b"IHDR":
            if length != 13:
                raise ValueError("PNG IHDR of the wrong size")
            width, height, bit_depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", data)
            if not (
                width
                and height
                and bit_depth in _PNG_DEPTHS.get(colour, ())
                and compression == filtering == 0
                and interlace in (0, 1)
            ):
                raise ValueError("PNG IHDR is not valid")
            if width * height > max_pixels:
                raise _OverCap(width, height)
            expected = _png_raw_size(width, height, bit_depth, colour, interlace)
            stride = _png_raw_size(width, 1, bit_depth, colour, 0)
            single = colour == 0 and not interlace
            nonzero = False if single and bit_depth == 16 else None
            grey = _GreyRows(stride) if single and bit_depth == 8 else None
            inflate = (isal_zlib if colour in _COLOUR else zlib_ng).decompressobj()
        elif kind == b"IDAT":
            assert inflate is not None  # made at IHDR, which comes first
            while data:
                try:
                    piece = inflate.decompress(data, 1 << 20)
                except _INFLATE_ERRORS as exc:
                    raise ValueError(f"PNG image data does not inflate ({exc})") from None
                if not interlace:
                    _check_filter_types(piece, produced, stride)
                if nonzero is False:
                    nonzero = _pixel_byte(piece, produced, stride)
                if grey is not None:
                    grey.add(piece)
                produced += len(piece)
                data = inflate.unconsumed_tail
        elif kind == b"IEND":
            break
    if inflate is None or not inflate.eof or produced != expected:
        raise ValueError("PNG image data is incomplete")
    return width, height, nonzero, grey.bright() if grey is not None else None


def _check_filter_types(piece: bytes, offset: int, stride: int) -> None:
    """ValueError unless each row that starts in `piece` (filtered rows of `stride` bytes,
    from byte `offset` of them on) starts with one of PNG's five filter types."""
    types = np.frombuffer(piece, np.uint8)[-offset % stride :: stride]
    if types.size and int(types.max()) > 4:
        raise ValueError(f"PNG row filter type {int(types.max())} is not one of the five (0-4)")


def _pixel_byte(piece: bytes, offset: int, stride: int) -> bool:
    """Whether `piece`, a PNG's filtered rows of `stride` bytes from byte `offset` of them
    on, holds a non-zero byte that is not a row's filter type."""
    a = np.frombuffer(piece, np.uint8)
    if not a.any():
        return False
    a = a.copy()
    a[-offset % stride :: stride] = 0
    return bool(a.any())


class _GreyRows:
    """Whether a single-channel 8-bit PNG has a pixel above MASK_LEVEL, from its filtered
    rows fed in pieces, without unfiltering the rows that depend on the row above.

    Rows filtered None or Sub are unfiltered here (a copy; a running sum mod 256). Up,
    Average and Paeth rows predict from the reconstructed neighbours, so a row of them
    whose filtered bytes are all zero holds no value above those neighbours' largest; when
    every such row is all zero, the None and Sub rows hold the image's largest value.
    Otherwise and with no bright None or Sub row, bright() is None: a decode must tell."""

    def __init__(self, stride: int):
        self.stride = stride
        self.carry = b""  # the start of a row cut by the end of a piece
        self.found = False
        self.unknown = False  # a non-zero Up, Average or Paeth row

    def add(self, piece: bytes) -> None:
        if self.found:
            return
        buf = self.carry + piece if self.carry else piece
        n = len(buf) // self.stride
        self.carry = buf[n * self.stride :]
        rows = np.frombuffer(buf, np.uint8, n * self.stride).reshape(n, self.stride)
        filters, values = rows[:, 0], rows[:, 1:]
        plain = values[filters == 0]
        sub = values[filters == 1]
        self.found = bool(plain.size and plain.max() > MASK_LEVEL) or bool(
            sub.size and np.cumsum(sub, axis=1, dtype=np.uint8).max() > MASK_LEVEL
        )
        self.unknown = self.unknown or bool(values[filters > 1].any())

    def bright(self) -> bool | None:
        return True if self.found else None if self.unknown else False


def _exr_size(f: IO[bytes]) -> tuple[int, int]:
    """(width, height) of the data window of an OpenEXR header; ValueError when there is none."""
    data = f.read(_EXR_HEADER)
    pos = 8  # magic and version
    while True:
        end = data.index(b"\0", pos)
        if end == pos:  # an empty attribute name ends the header
            raise ValueError("no dataWindow")
        type_end = data.index(b"\0", end + 1)
        (size,) = struct.unpack_from("<i", data, type_end + 1)
        value = data[type_end + 5 : type_end + 5 + size]
        if data[pos:end] == b"dataWindow" and len(value) == 16:
            x0, y0, x1, y1 = struct.unpack("<4i", value)
            return x1 - x0 + 1, y1 - y0 + 1
        pos = type_end + 5 + size


def _too_large(what: str, size: tuple[int, int] | None, max_pixels: int) -> ApiError:
    dims = f" ({size[0]} x {size[1]} pixels)" if size else ""
    return ApiError(
        422,
        "image_too_large",
        f"{what} has more pixels{dims} than the limit of {max_pixels:,} "
        "(PANO3D_MAX_IMAGE_PIXELS; 16384 x 8192 by default); send a smaller image",
    )


def _expanded(im: Image.Image) -> Image.Image:
    """A palette image as the colours (and transparency) it stands for; others as they are."""
    return im.convert("RGBA" if "transparency" in im.info else "RGB") if im.mode == "P" else im


def _pixels(f: IO[bytes]) -> tuple[np.ndarray, str]:
    """The decoded pixels of a PNG (already checked) and its Pillow mode; palettes expanded."""
    with Image.open(f) as opened:
        im = _expanded(opened)
        return np.asarray(im), im.mode


def mask_has_inside(f: IO[bytes]) -> bool:
    """Whether a mask PNG has a pixel inside: its brightest colour channel > 127 (of 255,
    or the same level of 16 bits), and its alpha > 127 where it has one."""
    with Image.open(f) as opened:
        im = _expanded(opened)
        if im.mode in ("LA", "RGBA"):  # colour and alpha must be inside at the same pixel
            px = np.asarray(im)
            level = MASK_LEVEL if px.dtype == np.uint8 else MASK_LEVEL * 257
            return bool(((px[..., :-1].max(axis=2) > level) & (px[..., -1] > level)).any())
        # Some pixel's brightest band is above the level exactly when some band's maximum is:
        # one pass per band in Pillow, without the array copies (16 MB for a 4096 x 2048 mask).
        extrema = im.getextrema()
        bands = extrema if isinstance(extrema[0], tuple) else (extrema,)
        level = 0 if im.mode == "1" else MASK_LEVEL if im.mode in ("L", "RGB") else MASK_LEVEL * 257
        return any(high > level for _, high in bands)


def label_ids(f: IO[bytes]) -> int:
    """How many instance ids (non-zero values) a label map PNG holds."""
    px, _ = _pixels(f)
    ids = px[..., 0] if px.ndim == 3 else px
    return int(np.unique(ids[ids > 0]).size)


class DepthError(ValueError):
    """Depth values the pipeline would refuse; the message says why."""


def depth_shape(what: str, f: IO[bytes], info: ImageInfo | None) -> tuple[int, int] | None:
    """(h, w) of a depth .npy (info None) or 16-bit PNG whose values are checked as the
    pipeline checks them; None for EXR (Pillow cannot decode it; the worker checks it).
    A single-channel 16-bit PNG's millimetres can be neither negative nor NaN, so it only
    needs a non-zero pixel, which its completeness check has already seen."""
    if info is not None and info.ext == "exr":
        return None
    if info is not None and info.nonzero is not None:  # read off for this case alone
        if not info.nonzero:
            raise DepthError(no_valid_value(what))
        return info.height, info.width
    try:
        arr = npy_depth(io.BytesIO(f.read()), what) if info is None else _png_depth(what, f)
        h, w = checked_depth(arr, what).shape
        return h, w
    except Pano3DError as exc:
        raise DepthError(str(exc)) from None


def _png_depth(what: str, f: IO[bytes]) -> np.ndarray:
    """(h, w) float32 metres, NaN where 0, of a single-channel 16-bit PNG in millimetres."""
    px, _ = _pixels(f)
    if px.ndim == 3 and not all(np.array_equal(px[..., 0], px[..., c]) for c in range(1, px.shape[2])):
        raise DepthError(
            f"{what} has {px.shape[2]} different channels; depth must be a single-channel image "
            "(16-bit PNG in millimetres)"
        )
    px = px[..., 0] if px.ndim == 3 else px
    if px.dtype == np.uint8 or px.dtype == np.bool_:
        raise DepthError(
            f"{what} is an 8-bit image; 8 bits cannot hold millimetres - send a 16-bit PNG in "
            "millimetres (0 = unknown) or a .npy in metres"
        )
    depth: np.ndarray = np.where(px == 0, np.nan, px.astype(np.float32) / 1000.0)
    return depth
