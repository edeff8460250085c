"""Limits: a corpus of bad inputs, each refused with its documented 4xx JSON error before
anything is stored or queued; the per-key rate limit and active-job cap (429 with
Retry-After); CORS only for configured origins."""

from __future__ import annotations

import io
import json
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from deployment import CORS_ORIGIN, LIMITS
from PIL import Image
from service_helpers import EXAMPLE, FAST, assert_error, example_files, scene_zip, wait_job

from service.jobs import is_job_id

MIB = 1 << 20


def image(h: int, w: int, fmt: str = "PNG", mode: str = "RGB") -> bytes:
    buf = io.BytesIO()
    noise = np.random.default_rng(h * w).integers(0, 255, (h, w, 3), dtype=np.uint8)
    (Image.fromarray(noise) if mode == "RGB" else Image.new(mode, (w, h))).save(buf, fmt)
    return buf.getvalue()


PANO = (EXAMPLE / "panoramas" / "pano.png").read_bytes()
MASK = (EXAMPLE / "masks" / "pano" / "bed_0.png").read_bytes()
#: A real decompression bomb: 4 KB of PNG that decodes to 8192 x 4096 pixels, 64 times the deployment's cap.
BOMB = image(4096, 8192, mode="1")
JPEG = image(256, 512, "JPEG")
SCENE = {"panoramas/pano.png": PANO, "masks/pano/bed_0.png": MASK}
EMPTY_MASK = image(256, 512, mode="L")


def npy(values: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, values)
    return buf.getvalue()


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def rgb_png(width: int, height: int, data: bytes) -> bytes:
    """An 8-bit RGB PNG with valid chunks and checksums around the image data `data`."""
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", data)
        + chunk(b"IEND", b"")
    )


def short_png(width: int, height: int, rows: int) -> bytes:
    """A PNG whose image data holds `rows` of its `height` rows."""
    return rgb_png(width, height, zlib.compress(b"".join(b"\0" + bytes(3 * width) for _ in range(rows))))


def png_with_filter(width: int, height: int, kind: int) -> bytes:
    """A PNG whose last row says it is filtered by filter type `kind`."""
    rows = [b"\0" + bytes(3 * width)] * (height - 1) + [bytes([kind]) + bytes(3 * width)]
    return rgb_png(width, height, zlib.compress(b"".join(rows)))


def _deflated_zeros(size: int) -> tuple[bytes, int]:
    """(raw deflate stream, CRC-32) of `size` zero bytes (a multiple of 1 MiB, >= 2 MiB),
    built from one compressed block repeated: after a full flush every further block of
    zeros deflates to the same bytes, so this takes milliseconds, not a 1 GiB deflate."""
    block, n = bytes(MIB), size // MIB
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    first, second, third = (c.compress(block) + c.flush(zlib.Z_FULL_FLUSH) for _ in range(3))
    assert second == third
    crc = 0
    for _ in range(n):
        crc = zlib.crc32(block, crc)
    return first + second * (n - 1) + c.flush(), crc


def zip_bomb(size: int) -> bytes:
    """A scene zip (panorama, mask) whose depth member is `size` zero bytes, deflated."""
    members = [
        (name.encode(), data, 0, zlib.crc32(data), len(data))
        for name, data in (("panoramas/pano.png", PANO), ("masks/pano/bed_0.png", MASK))
    ]
    deflated, crc = _deflated_zeros(size)
    members.append((b"depth/pano.npy", deflated, 8, crc, size))
    out, central = bytearray(), bytearray()
    for name, data, method, crc, usize in members:
        central += (
            struct.pack(
                "<4s6H3I5H2I",
                b"PK\x01\x02",
                20,
                20,
                0,
                method,
                0,
                0,
                crc,
                len(data),
                usize,
                len(name),
                0,
                0,
                0,
                0,
                0,
                len(out),
            )
            + name
        )
        out += struct.pack("<4s5H3I2H", b"PK\x03\x04", 20, 0, method, 0, 0, crc, len(data), usize, len(name), 0)
        out += name + data
    end = struct.pack("<4s4H2IH", b"PK\x05\x06", 0, 0, len(members), len(members), len(central), len(out), 0)
    return bytes(out + central + end)


BOMB_ZIP = zip_bomb(1 << 30)
#: 6 MiB of low-entropy bytes: a ratio of about 7, over the 4 MiB total as they unpack.
DENSE = np.random.default_rng(0).integers(0, 2, 6 * MIB, dtype=np.uint8).tobytes()
DEPTH_SHAPE = (256, 512)


def upload(panorama: bytes = PANO, masks: tuple[tuple[str, bytes], ...] = (("bed_0.png", MASK),), **data) -> dict:
    files = [("panorama", ("pano", panorama))] + [("masks", m) for m in masks]
    return {"files": files, "data": data}


def scene(members: dict[str, bytes], symlink: str | None = None) -> dict:
    return {"files": [("scene", ("scene.zip", scene_zip(members, symlink)))]}


def multipart_stream(size: int):
    """A chunked multipart body of `size` bytes, sent without Content-Length."""
    yield b'--b\r\nContent-Disposition: form-data; name="panorama"; filename="p.png"\r\n\r\n'
    chunk = b"\0" * 65536
    for _ in range(size // len(chunk)):
        yield chunk
    yield b"\r\n--b--\r\n"


# (case, path, request arguments, status, code, words in the message)
CORPUS = [
    (
        "not an image",
        "/v1/jobs",
        upload(b"this is not an image at all"),
        415,
        "unsupported_media_type",
        ["panorama is not an image"],
    ),
    (
        "truncated JPEG",
        "/v1/jobs",
        upload(JPEG[: len(JPEG) * 3 // 5]),
        415,
        "unsupported_media_type",
        ["JPEG", "truncated"],
    ),
    ("truncated PNG", "/v1/jobs", upload(PANO[:-100]), 415, "unsupported_media_type", ["PNG", "truncated"]),
    ("TIFF panorama", "/v1/jobs", upload(image(256, 512, "TIFF")), 415, "unsupported_media_type", ["it is TIFF"]),
    ("decompression bomb", "/v1/jobs", upload(BOMB), 422, "image_too_large", ["524,288"]),
    ("just over the pixel cap", "/v1/jobs", upload(image(550, 1100)), 422, "image_too_large", ["limit"]),
    ("3:1 panorama", "/v1/jobs", upload(image(128, 384)), 422, "not_equirectangular", ["384 x 128", "2:1"]),
    (
        "mask of another size",
        "/v1/jobs",
        upload(masks=(("bed_0.png", image(100, 100)),)),
        422,
        "mask_size",
        ["100 x 100"],
    ),
    (
        "mask named ../x.png",
        "/v1/jobs",
        upload(masks=(("../x.png", MASK),)),
        422,
        "invalid_request",
        ["<instance>.png"],
    ),
    ("zip with an absolute path", "/v1/jobs", scene({**SCENE, "/tmp/x.png": MASK}), 422, "unsafe_zip", ["absolute"]),
    ("zip with a parent path", "/v1/jobs", scene({**SCENE, "masks/../../x.png": MASK}), 422, "unsafe_zip", ["parent"]),
    (
        "zip with a symlink",
        "/v1/jobs",
        scene(SCENE, symlink="masks/pano/link.png"),
        422,
        "unsafe_zip",
        ["symbolic link"],
    ),
    (
        "zip of 8 MiB zeros",
        "/v1/jobs",
        scene({**SCENE, "depth/pano.npy": b"\0" * (8 * MIB)}),
        422,
        "zip_too_large",
        ["times its compressed size"],
    ),
    (
        "1 GiB zip bomb",
        "/v1/jobs",
        {"files": [("scene", ("bomb.zip", BOMB_ZIP))]},
        422,
        "zip_too_large",
        ["'depth/pano.npy'", "times its compressed size"],
    ),
    (
        "zip over the total size",
        "/v1/jobs",
        scene({**SCENE, "extra.bin": DENSE}),
        422,
        "zip_too_large",
        ["over the limit of 4 MiB"],
    ),
    ("zip without masks", "/v1/jobs", scene({"panoramas/pano.png": PANO}), 422, "no_instances", ["masks/<view>/"]),
    (
        "zip with an empty mask",
        "/v1/jobs",
        scene({**SCENE, "masks/pano/lamp_0.png": EMPTY_MASK}),
        422,
        "empty_mask",
        ["masks/pano/lamp_0.png"],
    ),
    (
        "PNG with short image data",
        "/v1/jobs",
        upload(short_png(512, 256, 100)),
        415,
        "unsupported_media_type",
        ["PNG", "truncated"],
    ),
    (
        "PNG whose image data does not inflate",
        "/v1/jobs",
        upload(rgb_png(512, 256, b"\x78\x9c\xff\xff not a deflate stream")),
        415,
        "unsupported_media_type",
        ["PNG", "damaged"],
    ),
    (
        "PNG row of filter type 7",
        "/v1/jobs",
        upload(png_with_filter(512, 256, 7)),
        415,
        "unsupported_media_type",
        ["PNG", "damaged"],
    ),
    ("no instances", "/v1/jobs", upload(masks=()), 422, "no_instances", ["masks", "label_map", "coco", "boxes"]),
    (
        "empty mask",
        "/v1/jobs",
        upload(masks=(("bed_0.png", MASK), ("lamp_0.png", EMPTY_MASK))),
        422,
        "empty_mask",
        ["lamp_0.png"],
    ),
    (
        "65 masks",
        "/v1/jobs",
        upload(masks=tuple((f"m{k}.png", MASK) for k in range(65))),
        422,
        "too_many_instances",
        ["65", "inputs.max_instances = 64"],
    ),
    (
        "more masks than the job's cap",
        "/v1/jobs",
        upload(masks=(("a.png", MASK), ("b.png", MASK)), options=json.dumps({"inputs": {"max_instances": 1}})),
        422,
        "too_many_instances",
        ["inputs.max_instances = 1"],
    ),
    (
        "negative depth",
        "/v1/jobs",
        {**upload(), "files": upload()["files"] + [("depth", ("d.npy", npy(np.full(DEPTH_SHAPE, -1.0, np.float32))))]},
        422,
        "invalid_depth",
        ["d.npy", "negative"],
    ),
    (
        "depth without a valid value",
        "/v1/jobs",
        {
            **upload(),
            "files": upload()["files"] + [("depth", ("d.npy", npy(np.full(DEPTH_SHAPE, np.nan, np.float32))))],
        },
        422,
        "invalid_depth",
        ["d.npy", "no valid value"],
    ),
    (
        "16-bit PNG depth of zeros only",
        "/v1/jobs",
        {**upload(), "files": upload()["files"] + [("depth", ("d.png", image(*DEPTH_SHAPE, mode="I;16")))]},
        422,
        "invalid_depth",
        ["d.png", "no valid value"],
    ),
    (
        "depth of another aspect",
        "/v1/jobs",
        {**upload(), "files": upload()["files"] + [("depth", ("d.npy", npy(np.ones((100, 100), np.float32))))]},
        422,
        "invalid_depth",
        ["100 x 100", "2:1"],
    ),
    (
        "integer depth",
        "/v1/jobs",
        {**upload(), "files": upload()["files"] + [("depth", ("d.npy", npy(np.ones(DEPTH_SHAPE, np.int32))))]},
        422,
        "invalid_depth",
        ["int32"],
    ),
    (
        "truncated depth",
        "/v1/jobs",
        {
            **upload(),
            "files": upload()["files"] + [("depth", ("d.npy", npy(np.ones(DEPTH_SHAPE, np.float32))[:-1000]))],
        },
        422,
        "invalid_depth",
        ["d.npy"],
    ),
    (
        "Infinity in options",
        "/v1/jobs",
        upload(options='{"crops": {"size": Infinity}}'),
        422,
        "invalid_request",
        ["Infinity", "finite"],
    ),
    (
        "NaN in boxes",
        "/v1/jobs",
        {"files": [("panorama", ("pano", PANO)), ("boxes", ("b.json", b'{"bed_0": [0, 0, NaN, 9]}'))]},
        422,
        "invalid_request",
        ["boxes", "NaN"],
    ),
    (
        "1e999 in coco",
        "/v1/jobs",
        {"files": [("panorama", ("pano", PANO)), ("coco", ("c.json", b'{"x": 1e999}'))]},
        422,
        "invalid_request",
        ["coco", "finite"],
    ),
    (
        "NaN in a text job's options",
        "/v1/jobs/text",
        {
            "content": b'{"prompt": "a bed", "options": {"crops": {"size": NaN}}}',
            "headers": {"Content-Type": "application/json"},
        },
        422,
        "invalid_options",
        ["crops.size", "finite"],
    ),
    (
        "zip of too many files",
        "/v1/jobs",
        scene({**SCENE, **{f"masks/pano/m{k}.png": MASK for k in range(60)}}),
        422,
        "zip_too_large",
        ["members"],
    ),
    (
        "zip hiding a decompression bomb",
        "/v1/jobs",
        scene({"panoramas/pano.png": BOMB}),
        422,
        "image_too_large",
        ["panoramas/pano.png"],
    ),
    (
        "oversize body with Content-Length",
        "/v1/jobs",
        upload(b"\x89PNG\r\n\x1a\n" + b"\0" * (3 * MIB)),
        413,
        "too_large",
        ["2 MiB"],
    ),
    (
        "oversize body without Content-Length",
        "/v1/jobs",
        {"content": multipart_stream(3 * MIB), "headers": {"Content-Type": "multipart/form-data; boundary=b"}},
        413,
        "too_large",
        ["2 MiB"],
    ),
    (
        "oversize JSON without Content-Length",
        "/v1/jobs/text",
        {"content": (b"x" * 65536 for _ in range(48)), "headers": {"Content-Type": "application/json"}},
        413,
        "too_large",
        ["2 MiB"],
    ),
    (
        "malformed options",
        "/v1/jobs",
        upload(options="{not json"),
        422,
        "invalid_request",
        ["options is not valid JSON"],
    ),
    (
        "unknown option keys",
        "/v1/jobs",
        upload(options=json.dumps({"alignn": {"upright": True}})),
        422,
        "invalid_options",
        ["alignn"],
    ),
    (
        "unknown option keys (text)",
        "/v1/jobs/text",
        {"json": {"prompt": "a bed", "options": {"crops": {"sise": 1}}}},
        422,
        "invalid_options",
        ["crops.sise"],
    ),
    ("empty prompt", "/v1/jobs/text", {"json": {"prompt": ""}}, 422, "invalid_request", ["prompt"]),
    (
        "1 MB prompt",
        "/v1/jobs/text",
        {"json": {"prompt": "a bed " * 180_000}},
        422,
        "invalid_request",
        ["prompt", "2000 characters"],
    ),
]


def written_files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def corpus(deployment):
    """Every corpus case sent once; then a valid job. Returns the answers, what the
    bucket and the data folder hold afterwards, and the valid job's final state."""
    answers = {}
    with deployment.client("corpus") as c:
        for case, path, kwargs, *_ in CORPUS:
            answers[case] = c.post(path, **kwargs)
        r = c.post("/v1/jobs", files=example_files(), data={"options": json.dumps(FAST)})
        assert r.status_code == 202, r.text
        final = wait_job(c, r.json()["id"])
    keys = [o.key for o in deployment.storage().list("")]
    return answers, keys, written_files(deployment.settings.data_dir.parent), final


@pytest.mark.parametrize("case, path, kwargs, status, code, words", CORPUS, ids=[c[0] for c in CORPUS])
def test_bad_input_gets_its_documented_error(corpus, case, path, kwargs, status, code, words):
    assert_error(corpus[0][case], status, code, *words)


def test_the_corpus_wrote_nothing_and_the_next_job_succeeds(corpus, deployment):
    _, keys, files, final = corpus
    assert final["status"] == "succeeded", final["error"]
    assert len(CORPUS) >= 15
    # Every stored object is inside a job's area, of a job that exists.
    jobs = {k.split("/")[1] for k in keys}
    assert all(k.startswith("jobs/") for k in keys) and final["id"] in jobs
    assert all(is_job_id(j) and deployment.redis.exists(f"pano3d:job:{j}") for j in jobs)
    data = deployment.settings.data_dir
    for f in files:  # the data folder: only job work areas (S3 holds the files)
        rel = f.relative_to(data.parent)
        assert rel.parts[0] != "data" or (rel.parts[1] == "work" and is_job_id(rel.parts[2])), rel
    assert not any(f.name == "x.png" for f in files) and not Path("/tmp/x.png").exists()


def test_rate_limit_is_429_with_retry_after(deployment):
    with deployment.client("rate") as c:

        def one(_):
            return c.get("/v1/jobs", params={"limit": 1})

        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(one, range(LIMITS["rate_burst"] + 60)))
        limited = [r for r in answers if r.status_code == 429]
        assert limited and all(r.status_code in (200, 429) for r in answers)
        assert sum(r.status_code == 200 for r in answers) >= LIMITS["rate_burst"]
        r = limited[0]
        assert r.json()["code"] == "rate_limited" and "per second" in r.json()["message"]
        assert int(r.headers["retry-after"]) >= 1
    # Another key is not affected.
    with deployment.client("bob") as other:
        assert other.get("/v1/jobs", params={"limit": 1}).status_code == 200


def test_active_job_cap_is_429_with_retry_after(deployment):
    body = {"prompt": "a bedroom with a double bed", "size": 128, "options": FAST}
    with deployment.client("cap") as c:
        first = [c.post("/v1/jobs/text", json={**body, "seed": k}) for k in range(LIMITS["max_active_jobs"])]
        assert all(r.status_code == 202 for r in first), [r.text for r in first]
        over = c.post("/v1/jobs/text", json={**body, "seed": 99})
        assert over.status_code == 429 and over.json()["code"] == "too_many_active_jobs"
        assert int(over.headers["retry-after"]) >= 1
        for r in first:  # ending one frees its slot
            assert c.delete(f"/v1/jobs/{r.json()['id']}").status_code in (200, 202)
        for r in first:
            assert wait_job(c, r.json()["id"])["status"] in ("canceled", "succeeded")
        again = c.post("/v1/jobs/text", json={**body, "seed": 100})
        assert again.status_code == 202, again.text
        c.delete(f"/v1/jobs/{again.json()['id']}")
        wait_job(c, again.json()["id"])


def test_cors_only_for_configured_origins(deployment, client):
    preflight = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"}
    with deployment.client(None) as c:
        ok = c.options("/v1/jobs", headers={"Origin": CORS_ORIGIN, **preflight})
        assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == CORS_ORIGIN
        assert "authorization" in ok.headers["access-control-allow-headers"].lower()
        other = c.options("/v1/jobs", headers={"Origin": "https://elsewhere.example", **preflight})
        assert "access-control-allow-origin" not in other.headers
        simple = c.get("/healthz", headers={"Origin": CORS_ORIGIN})
        assert simple.headers["access-control-allow-origin"] == CORS_ORIGIN
    # The session's service has no origins configured: no CORS headers at all.
    r = client.options("/v1/jobs", headers={"Origin": CORS_ORIGIN, **preflight})
    assert "access-control-allow-origin" not in r.headers
