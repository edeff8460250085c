"""Storage, byte ranges, scene zips and settings, without a server."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from PIL import Image
from service_helpers import scene_zip

from api.errors import ApiError
from api.ranges import parse_range
from pipeline.errors import Pano3DError
from service.settings import Settings
from service.storage import LocalStorage, NotFound, check_key, job_key
from worker.scenezip import SceneZipError, ZipLimits, check_scene_zip, extract_scene_zip


def test_local_storage_put_stat_stream_list_delete(tmp_path):
    s = LocalStorage(tmp_path)
    data = bytes(range(256)) * 2000
    info = s.put("jobs/j1/outputs/scene.glb", data)
    assert info.size == len(data) and info.etag.startswith('"')
    s.put("jobs/j1/outputs/objects/a.glb", io.BytesIO(b"abc"))
    assert s.get("jobs/j1/outputs/scene.glb") == data
    assert b"".join(s.stream("jobs/j1/outputs/scene.glb", 1000, 300_000)) == data[1000:300_001]
    assert b"".join(s.stream("jobs/j1/outputs/scene.glb", len(data) - 3)) == data[-3:]
    assert [i.key for i in s.list("jobs/j1/")] == ["jobs/j1/outputs/objects/a.glb", "jobs/j1/outputs/scene.glb"]
    assert s.url("jobs/j1/outputs/scene.glb", "scene.glb", "model/gltf-binary") is None
    s.check()
    assert s.delete_prefix("jobs/j1/") == 2 and s.list("jobs/j1/") == []
    with pytest.raises(NotFound):
        s.stat("jobs/j1/outputs/scene.glb")
    assert not any(p.name.startswith(".put-") for p in tmp_path.rglob("*"))


def test_local_put_new_writes_in_place_once_and_leaves_nothing_when_it_fails(tmp_path):
    """put_new (a job's inputs): the file at its key, with the info stat gives; never over a
    file already there; and a source that fails midway leaves no half file behind."""
    s = LocalStorage(tmp_path)
    info = s.put_new("jobs/j1/inputs/masks/0.png", io.BytesIO(b"mask"))
    assert s.get("jobs/j1/inputs/masks/0.png") == b"mask" and s.stat("jobs/j1/inputs/masks/0.png") == info
    with pytest.raises(FileExistsError):
        s.put_new("jobs/j1/inputs/masks/0.png", b"other")
    assert s.get("jobs/j1/inputs/masks/0.png") == b"mask"

    class Broken(io.RawIOBase):
        def readable(self) -> bool:
            return True

        def readinto(self, b) -> int:
            raise OSError("the client went away")

    with pytest.raises(OSError, match="went away"):
        s.put_new("jobs/j1/inputs/panorama.png", Broken())
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == ["0.png"]


@pytest.mark.parametrize(
    "key", ["", "/etc/passwd", "jobs/../x", "jobs/./x", "jobs//x", "jobs/.hidden", "a\\b", "jobs/x/", "jobs/a b"]
)
def test_unsafe_keys_are_rejected(key):
    with pytest.raises(ValueError):
        check_key(key)


def test_job_keys_only_use_known_areas():
    assert job_key("j_1", "outputs", "objects/bed_0.glb") == "jobs/j_1/outputs/objects/bed_0.glb"
    with pytest.raises(ValueError):
        job_key("j_1", "work", "x")
    with pytest.raises(ValueError):
        job_key("j_1", "inputs", "../outputs/x")


@pytest.mark.parametrize(
    "header, expected",
    [
        (None, None),
        ("bytes=0-9", (0, 9)),
        ("bytes=5-", (5, 99)),
        ("bytes=-10", (90, 99)),
        ("bytes=90-500", (90, 99)),
        ("bytes=-500", (0, 99)),
        ("items=0-1", None),
        ("bytes=0-1,5-6", None),
        ("bytes=9-3", None),
        ("bytes=-", None),
    ],
)
def test_parse_range(header, expected):
    assert parse_range(header, 100) == expected


@pytest.mark.parametrize("header", ["bytes=100-", "bytes=100-200", "bytes=-0"])
def test_unsatisfiable_ranges(header):
    with pytest.raises(ApiError) as err:
        parse_range(header, 100)
    assert err.value.status == 416 and err.value.headers == {"Content-Range": "bytes */100"}


def _zip(members: dict[str, bytes], symlink: str | None = None) -> io.BytesIO:
    return io.BytesIO(scene_zip(members, symlink))


LIMITS = ZipLimits(max_bytes=1 << 20, max_files=10)


def test_scene_zip_root_folder_or_contents(tmp_path):
    nested = _zip(
        {
            "room/panoramas/pano.png": b"x",
            "room/masks/pano/bed_0.png": b"y",
            "__MACOSX/room/._x": b"",
            "other/masks/x.png": b"z",
        }
    )
    seen = []
    assert check_scene_zip(nested, LIMITS, lambda kind, name, f: seen.append((kind, name, f.read()))) is None
    assert seen == [("panorama", "room/panoramas/pano.png", b"x"), ("mask", "room/masks/pano/bed_0.png", b"y")]
    nested.seek(0)
    (tmp_path / "z.zip").write_bytes(nested.read())
    root = extract_scene_zip(tmp_path / "z.zip", tmp_path / "out", LIMITS)
    assert root == tmp_path / "out" / "room" and (root / "masks" / "pano" / "bed_0.png").read_bytes() == b"y"
    check_scene_zip(_zip({"panoramas/pano.jpg": b"x"}), LIMITS)


@pytest.mark.parametrize(
    "members, symlink, words",
    [
        ({"/abs/panoramas/p.png": b""}, None, "absolute"),
        ({"../panoramas/p.png": b""}, None, "parent"),
        ({"panoramas/p.png": b""}, "panoramas/link.png", "symbolic link"),
        ({"masks/pano/a.png": b""}, None, "no panoramas"),
        ({"a/panoramas/p.png": b"", "b/panoramas/p.png": b""}, None, "several"),
    ],
)
def test_unsafe_or_wrong_scene_zips(members, symlink, words):
    with pytest.raises(Pano3DError, match=words):
        check_scene_zip(_zip(members, symlink), LIMITS)


def test_settings_from_env_and_back():
    s = Settings.from_env({"PANO3D_REDIS_URL": "redis://h:1/2", "PANO3D_JOB_TIME_LIMIT": "100"})
    assert s.redis_url == "redis://h:1/2" and s.job_time_limit == 100
    assert s.visibility_timeout > s.hard_time_limit > s.soft_time_limit > s.job_time_limit
    assert Settings.from_env(s.to_env()) == s
    with pytest.raises(Pano3DError, match="PANO3D_JOB_TIME_LIMIT"):
        Settings.from_env({"PANO3D_JOB_TIME_LIMIT": "soon"})


def _lying_zip(size: int, declared: int) -> bytes:
    """A scene zip whose depth member inflates to `size` bytes but declares `declared`."""
    data = bytearray(scene_zip({"panoramas/pano.png": b"x", "masks/pano/a.png": b"y", "depth/pano.npy": bytes(size)}))
    local = data.rindex(b"PK\x03\x04")  # the depth member's local header (written last)
    central = data.rindex(b"PK\x01\x02")  # and its central directory entry (last too)
    assert data[central + 46 : central + 60] == b"depth/pano.npy"
    struct.pack_into("<I", data, local + 22, declared)
    struct.pack_into("<I", data, central + 24, declared)
    return bytes(data)


def test_a_zip_that_lies_about_its_sizes_never_unpacks_more(tmp_path):
    lying = _lying_zip(8 << 20, 1000)  # 8 MiB of zeros declared as 1000 bytes: passes the declared bounds
    limits = ZipLimits(max_bytes=1 << 20, max_files=10, max_ratio=200)
    with pytest.raises(SceneZipError, match="depth/pano.npy.*cannot be unpacked"):
        check_scene_zip(io.BytesIO(lying), limits)
    (tmp_path / "z.zip").write_bytes(lying)
    with pytest.raises(SceneZipError, match="cannot be unpacked"):
        extract_scene_zip(tmp_path / "z.zip", tmp_path / "out", limits)
    assert sum(p.stat().st_size for p in (tmp_path / "out").rglob("*") if p.is_file()) <= 1002


@pytest.mark.parametrize(
    "members, code, words",
    [
        ({"panoramas/p.png": b"x", "depth/p.npy": bytes(4 << 20)}, "zip_too_large", "times its compressed size"),
        (
            {"panoramas/p.png": b"x", **{f"masks/p/{k}.png": bytes(300_000) for k in range(5)}},
            "zip_too_large",
            "over the limit",
        ),
    ],
)
def test_zip_ratio_and_total_are_bounded(tmp_path, members, code, words):
    limits = ZipLimits(max_bytes=1 << 20, max_files=10, max_ratio=200)
    with pytest.raises(SceneZipError, match=words) as err:
        check_scene_zip(_zip(members), limits)
    assert err.value.code == code


def _png(array: np.ndarray, mode: str | None = None, **info) -> io.BytesIO:
    buf = io.BytesIO()
    image = Image.fromarray(array, mode) if mode else Image.fromarray(array)
    image.save(buf, "PNG", **info)
    buf.seek(0)
    return buf


def _saved(image: Image.Image) -> io.BytesIO:
    buf = io.BytesIO()
    image.save(buf, "PNG")
    buf.seek(0)
    return buf


@pytest.mark.parametrize(
    "make, inside",
    [
        (lambda: _png(np.zeros((8, 16), np.uint8)), False),
        (lambda: _png(np.full((8, 16), 127, np.uint8)), False),
        (lambda: _png(np.pad(np.full((1, 1), 128, np.uint8), ((0, 7), (0, 15)))), True),
        (lambda: _png(np.eye(8, 16, dtype=bool)), True),
        (lambda: _png(np.full((8, 16, 4), (255, 255, 255, 0), np.uint8)), False),  # white but transparent
        (lambda: _png(np.full((8, 16, 3), (0, 200, 0), np.uint8)), True),  # the brightest channel counts
        (lambda: _png(np.full((8, 16), 127 * 257, np.uint16)), False),
        (lambda: _png(np.full((8, 16), 40000, np.uint16)), True),
        (lambda: _saved(Image.fromarray(np.full((8, 16, 3), (0, 0, 200), np.uint8)).quantize(4)), True),  # palette
        (lambda: _png(np.full((8, 16, 2), (255, 100), np.uint8), "LA"), False),  # bright, but alpha 100
        (lambda: _png(np.pad(np.full((1, 1, 2), 200, np.uint8), ((7, 0), (15, 0), (0, 0))), "LA"), True),
    ],
)
def test_mask_inside_follows_the_pipelines_rule(make, inside):
    from api.images import mask_has_inside
    from pipeline.io.masks import read_mask

    data = make().getvalue()
    assert mask_has_inside(io.BytesIO(data)) is inside
    assert bool(read_mask(data).any()) is inside  # the rule the pipeline applies when it runs the job


def _chunk(tag: bytes, data: bytes) -> bytes:
    import zlib

    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def _filtered_png(pixels: np.ndarray, kinds: int | list[int]) -> bytes:
    """A single-channel 8- or 16-bit PNG of (h, w) uint8 or uint16 pixels whose rows are
    written through PNG row filters `kinds` (one for all rows, or one per row: 0 None,
    1 Sub, 2 Up, 3 Average, 4 Paeth), as an encoder may choose any of them."""
    import zlib

    h, w = pixels.shape
    bpp = pixels.dtype.itemsize
    rows = pixels.astype(f">u{bpp}").view(np.uint8).reshape(h, bpp * w).astype(np.int32)
    out = bytearray()
    for y in range(h):
        kind = kinds if isinstance(kinds, int) else kinds[y]
        x, up = rows[y], rows[y - 1] if y else np.zeros(bpp * w, np.int32)
        left = np.concatenate([np.zeros(bpp, np.int32), x[:-bpp]])
        corner = np.concatenate([np.zeros(bpp, np.int32), up[:-bpp]])
        if kind == 4:
            p = left + up - corner
            pa, pb, pc = abs(p - left), abs(p - up), abs(p - corner)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, corner))
        else:
            pred = [np.zeros_like(x), left, up, (left + up) // 2][kind]
        out += bytes([kind]) + ((x - pred) % 256).astype(np.uint8).tobytes()

    header = struct.pack(">IIBBBBB", w, h, 8 * bpp, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(bytes(out)))
        + _chunk(b"IEND", b"")
    )


def _mask(shape: tuple[int, int], value: int, where: list[tuple[int, int]]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    for yx in where:
        m[yx] = value
    return m


#: Row filters of an 8-row mask: one kind for all, and mixes as encoders write them.
MASK_FILTERS = [0, 1, 2, 3, 4, [0, 2, 2, 1, 2, 2, 4, 2], [1, 1, 3, 1, 1, 1, 1, 1], [2, 4, 3, 2, 4, 3, 0, 1]]
MASK_PIXELS = [
    ("empty", _mask((8, 16), 0, [])),
    ("dim only", _mask((8, 16), 127, [(2, 3), (7, 15)])),  # 0/127 masks: nothing inside
    ("one pixel of 128", _mask((8, 16), 128, [(3, 0)])),
    ("a blob of 255", _mask((8, 16), 255, [(y, x) for y in range(2, 6) for x in range(4, 9)])),
    ("last pixel", _mask((8, 16), 200, [(7, 15)])),
    ("dim and bright", _mask((8, 16), 90, [(0, 0), (6, 6)]) | _mask((8, 16), 250, [(5, 9)])),
]


@pytest.mark.parametrize("kinds", MASK_FILTERS, ids=str)
@pytest.mark.parametrize("name, pixels", MASK_PIXELS, ids=[m[0] for m in MASK_PIXELS])
def test_an_8_bit_masks_inside_pixel_is_read_off_its_rows_as_the_pipeline_reads_it(name, pixels, kinds):
    """The upload check decides "inside" from the rows filtered None or Sub when it can,
    and decodes the mask when only a decode tells; either way as the pipeline's reader."""
    from api.images import image_info
    from api.uploads import _Checker
    from pipeline.config import PipelineConfig
    from pipeline.io.masks import read_mask

    data = _filtered_png(pixels, kinds)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(data))), pixels)  # the encoder writes what it says
    inside = bool(read_mask(data).any())
    info = image_info("mask m.png", io.BytesIO(data), ("png",), 1 << 22)
    plain = all(k in (0, 1) for k in ([kinds] if isinstance(kinds, int) else kinds))
    if plain or not pixels.any():  # every row unfiltered here, or nothing to see
        assert info.bright is inside
    assert info.bright in (inside, None)
    checker = _Checker(Settings(), 0.5, 64, PipelineConfig())
    if inside:
        assert checker.mask("mask m.png", io.BytesIO(data)) == "png"
    else:
        with pytest.raises(ApiError, match="no pixel inside") as err:
            checker.mask("mask m.png", io.BytesIO(data))
        assert err.value.code == "empty_mask"


def test_rows_split_between_inflated_pieces_are_read_whole():
    """A 3001-byte row cut by the 1 MiB pieces the check inflates: the bright pixel at the
    end of the row that straddles the first cut is still seen, and one in a Sub row's end
    (a running sum over the whole row)."""
    from api.images import image_info

    h, w = 800, 3000
    cut_row = (1 << 20) // (w + 1)
    for kinds in (0, 1):
        pixels = np.full((h, w), 3, np.uint8)
        pixels[cut_row, -1] = 130
        info = image_info("mask m.png", io.BytesIO(_filtered_png(pixels, kinds)), ("png",), 1 << 22)
        assert info.bright is True
        info = image_info(
            "mask m.png", io.BytesIO(_filtered_png(np.full((h, w), 3, np.uint8), kinds)), ("png",), 1 << 22
        )
        assert info.bright is False


def _interlaced_rgb(pixels: np.ndarray) -> bytes:
    """An Adam7-interlaced 8-bit RGB PNG of (h, w, 3) uint8 pixels (Pillow writes none)."""
    import zlib

    h, w, _ = pixels.shape
    raw = b""
    for x0, y0, dx, dy in (
        (0, 0, 8, 8),
        (4, 0, 8, 8),
        (0, 4, 4, 8),
        (2, 0, 4, 4),
        (0, 2, 2, 4),
        (1, 0, 2, 2),
        (0, 1, 1, 2),
    ):
        sub = pixels[y0::dy, x0::dx]
        if sub.size:
            raw += b"".join(b"\0" + row.tobytes() for row in sub)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 1)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")


_NOISE = np.random.default_rng(5).integers(0, 256, (300, 600, 3), dtype=np.uint8)
VALID_PNGS = [
    ("1-bit", lambda: _png(np.eye(64, 128, dtype=bool)).getvalue()),
    ("grey", lambda: _png(np.full((64, 128), 9, np.uint8)).getvalue()),
    ("grey + alpha", lambda: _png(np.full((64, 128, 2), 9, np.uint8), "LA").getvalue()),
    ("palette", lambda: _saved(Image.fromarray(_NOISE[:64, :128]).quantize(16)).getvalue()),
    ("RGBA", lambda: _png(np.full((64, 128, 4), 9, np.uint8)).getvalue()),
    ("16-bit grey", lambda: _png(np.full((64, 128), 999, np.uint16)).getvalue()),
    ("text chunk, optimized", lambda: _png(_NOISE[:64, :128], optimize=True, dpi=(72, 72)).getvalue()),
    ("noise in several IDAT chunks", lambda: _png(_NOISE).getvalue()),
    ("Adam7 interlaced", lambda: _interlaced_rgb(_NOISE[:37, :74])),
]


@pytest.mark.parametrize("name, make", VALID_PNGS, ids=[v[0] for v in VALID_PNGS])
def test_the_png_check_takes_every_kind_of_png_pillow_reads(name, make):
    from api.images import image_info

    data = make()
    with Image.open(io.BytesIO(data)) as im:
        im.load()
        size = im.size
    info = image_info("panorama", io.BytesIO(data), ("png",), 1 << 22)
    assert (info.width, info.height) == size


def _damaged(data: bytes, how: str) -> bytes:
    """`data`, a PNG, damaged one way: a flipped bit in its image data or in its pHYs chunk
    (which only the CRC tells), no IEND, an IHDR of bit depth 3 (checksum redone), or a
    text chunk before its IHDR."""
    if how.startswith("flipped bit"):
        at = data.index(b"IDAT" if how.endswith("data") else b"pHYs") + 6
        return data[:at] + bytes([data[at] ^ 1]) + data[at + 1 :]
    if how == "no IEND":
        return data[: data.index(b"IEND") - 4]
    header = data[16:29]
    if how == "bit depth 3":
        return data[:8] + _chunk(b"IHDR", header[:8] + b"\x03" + header[9:]) + data[33:]
    return data[:8] + _chunk(b"tEXt", b"a\0b") + data[8:]  # text first


@pytest.mark.parametrize("how", ["flipped bit in data", "flipped bit in pHYs", "no IEND", "bit depth 3", "text first"])
def test_a_damaged_png_is_refused_as_damaged(how):
    from api.images import image_info

    data = _damaged(_png(_NOISE[:64, :128], dpi=(72, 72)).getvalue(), how)
    with pytest.raises(ApiError, match="damaged or truncated") as err:
        image_info("panorama", io.BytesIO(data), ("png",), 1 << 22)
    assert err.value.status == 415


def test_a_png_over_the_pixel_cap_is_refused_at_its_header():
    """The cap is checked before the image data: a 1-bit 8192 x 4096 PNG of 4 kB would
    inflate to 4 MB, and its IDAT here is not even a deflate stream."""
    from api.images import image_info

    header = struct.pack(">IIBBBBB", 8192, 4096, 1, 0, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", b"junk") + _chunk(b"IEND", b"")
    with pytest.raises(ApiError, match="8192 x 4096 pixels") as err:
        image_info("panorama", io.BytesIO(data), ("png",), 1 << 22)
    assert err.value.code == "image_too_large"


SMALL = [((8, 16), kind, where) for kind in range(5) for where in (None, (0, 0), (0, 15), (5, 7), (7, 15))]
#: Rows of 2403 bytes inflated in 1 MiB pieces: the second piece starts 868 bytes into a row.
LARGE = [((600, 1201), kind, where) for kind in (1, 4) for where in (None, (599, 1200))]


@pytest.mark.parametrize("shape, kind, where", SMALL + LARGE)
def test_a_16_bit_depth_png_needs_one_measured_pixel_whatever_its_row_filters(tmp_path, shape, kind, where):
    """The upload check reads "no valid value" off the filtered rows without decoding them;
    the pipeline, which decodes them, must agree for every filter, the value 1 mm (a single
    low byte), pixels at a row's start and end, and rows split between inflated pieces."""
    from api.images import DepthError, depth_shape, image_info
    from pipeline.io.depth import load_depth

    mm = np.zeros(shape, np.uint16)
    if where:
        mm[where] = 1
    data = _filtered_png(mm, kind)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(data))), mm)  # the encoder writes what it says
    f = io.BytesIO(data)
    info = image_info("depth d.png", f, ("png",), 1 << 22)
    assert info.nonzero is (where is not None)
    path = tmp_path / "d.png"
    path.write_bytes(data)
    if where:
        assert depth_shape("depth d.png", f, info) == shape
        depth, _ = load_depth(path, shape)
        assert np.nansum(depth) == pytest.approx(0.001)
    else:
        with pytest.raises(DepthError, match="no valid value"):
            depth_shape("depth d.png", f, info)
        with pytest.raises(Pano3DError, match="no valid value"):
            load_depth(path, shape)
