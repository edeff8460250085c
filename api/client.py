"""`pano3d submit`: send a panorama, a scene folder or zip, or a prompt to a running
service; optionally follow its progress (resuming the event stream after a dropped
connection) and download the results."""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import httpx

from pipeline.errors import Pano3DError

#: Reconnects of the event stream before giving up.
MAX_RECONNECTS = 20


@dataclass(frozen=True)
class SseEvent:
    id: str | None
    event: str
    data: str


def iter_sse(lines: Iterator[str]) -> Iterator[SseEvent]:
    """Parse a text/event-stream (comments skipped, multi-line data joined)."""
    eid: str | None = None
    event = "message"
    data: list[str] = []
    for line in lines:
        if line == "":
            if data:
                yield SseEvent(eid, event, "\n".join(data))
            eid, event, data = None, "message", []
        elif line.startswith(":"):
            continue
        else:
            name, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if name == "id":
                eid = value
            elif name == "event":
                event = value
            elif name == "data":
                data.append(value)


def zip_folder(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, path.relative_to(folder).as_posix())
    return buf.getvalue()


def _files(args: argparse.Namespace) -> tuple[list[tuple[str, tuple[str, bytes]]], dict[str, str]]:
    source = Path(args.source)
    if not source.exists():
        raise Pano3DError(f"{source} does not exist; give a panorama image, a scene folder or a scene zip")
    files: list[tuple[str, tuple[str, bytes]]] = []
    if source.is_dir():
        files.append(("scene", (source.name + ".zip", zip_folder(source))))
    elif source.suffix.lower() == ".zip":
        files.append(("scene", (source.name, source.read_bytes())))
    else:
        files.append(("panorama", (source.name, source.read_bytes())))
    if args.masks:
        masks = sorted(Path(args.masks).glob("*.png"))
        if not masks:
            raise Pano3DError(f"--masks {args.masks} holds no <instance>.png files")
        files += [("masks", (m.name, m.read_bytes())) for m in masks]
    for slot in ("boxes", "label_map", "labels", "coco", "depth"):
        value = getattr(args, slot)
        if value:
            files.append((slot, (Path(value).name, Path(value).read_bytes())))
    data = {"options": args.options} if args.options else {}
    return files, data


def submit(args: argparse.Namespace) -> int:
    server = args.server.rstrip("/")
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    # Redirects are followed for S3 downloads (presigned URLs); httpx drops the
    # Authorization header when a redirect leaves the server's origin.
    with httpx.Client(
        base_url=server, headers=headers, follow_redirects=True, timeout=httpx.Timeout(60.0, read=None)
    ) as client:
        try:
            if args.prompt is not None:
                if args.source:
                    raise Pano3DError("give either a panorama/scene or --prompt, not both")
                body = {"prompt": args.prompt, "seed": args.seed, "size": args.size}
                if args.options:
                    body["options"] = json.loads(args.options)
                r = client.post("/v1/jobs/text", json=body)
            else:
                if not args.source:
                    raise Pano3DError("give a panorama image, a scene folder or zip, or --prompt TEXT")
                files, data = _files(args)
                r = client.post("/v1/jobs", files=files, data=data)
        except httpx.TransportError as exc:
            raise Pano3DError(f"cannot reach the service at {server} ({exc}); start it with `pano3d serve`") from None
        except json.JSONDecodeError as exc:
            raise Pano3DError(f"--options is not valid JSON: {exc}") from None
        job = _json_or_error(r)
        print(f"job {job['id']} {job['status']}: {server}{job['urls']['self']}", flush=True)
        if not (args.wait or args.out):
            return 0
        final = follow(client, job)
        _report(final)
        if args.out and final["status"] == "succeeded":
            download(client, final, Path(args.out))
        return 0 if final["status"] == "succeeded" else 1


def _json_or_error(r: httpx.Response) -> dict[str, Any]:
    try:
        body: dict[str, Any] = r.json()
    except ValueError:
        raise Pano3DError(f"the service answered {r.status_code} without JSON: {r.text[:200]}") from None
    if r.status_code >= 400:
        raise Pano3DError(f"{r.status_code} {body.get('code', '')}: {body.get('message', r.text[:200])}")
    return body


def follow(client: httpx.Client, job: dict[str, Any]) -> dict[str, Any]:
    """Draw the job's progress until its done event; returns the final job object."""
    from pipeline.commands.compose import ProgressPrinter
    from pipeline.progress import ProgressEvent

    printer = ProgressPrinter()
    last_id: str | None = None
    for attempt in range(MAX_RECONNECTS + 1):
        headers = {"Last-Event-ID": last_id} if last_id else {}
        try:
            with client.stream("GET", job["urls"]["events"], headers=headers) as r:
                if r.status_code != 200:
                    r.read()
                    _json_or_error(r)
                for e in iter_sse(r.iter_lines()):
                    last_id = e.id or last_id
                    if e.event == "progress":
                        printer(ProgressEvent(**json.loads(e.data)))
                    elif e.event == "done":
                        final: dict[str, Any] = json.loads(e.data)
                        return final
        except httpx.TransportError as exc:
            print(f"\nevent stream interrupted ({exc}); reconnecting", file=sys.stderr)
            time.sleep(min(2**attempt, 10) * 0.5)
    raise Pano3DError(
        f"lost the event stream of job {job['id']} {MAX_RECONNECTS} times; check it with GET {job['urls']['self']}"
    )


def _report(job: dict[str, Any]) -> None:
    for o in job["objects"]:
        note = o["error"] or o["source"] or ""
        print(f"  {o['name']:<24} {o['label']:<16} {o['status']:<8} {note}")
    if job["error"]:
        print(f"job {job['id']} {job['status']}: {job['error']['code']}: {job['error']['message']}", file=sys.stderr)
    else:
        print(f"job {job['id']} {job['status']}: {len(job['outputs'])} files")


def download(client: httpx.Client, job: dict[str, Any], out: Path) -> None:
    """Every output into `out` (the job's scene.zip, made on request, holds the same files)."""
    written = 0
    for f in job["outputs"]:
        rel = PurePosixPath(f["name"])
        if rel.is_absolute() or ".." in rel.parts:
            continue
        target = out.joinpath(*rel.parts)
        target.parent.mkdir(parents=True, exist_ok=True)
        with client.stream("GET", f["url"]) as r, open(target, "wb") as fh:
            if r.status_code != 200:
                raise Pano3DError(f"downloading {f['name']} failed with {r.status_code}")
            for chunk in r.iter_bytes():
                fh.write(chunk)
        written += 1
    print(f"wrote {written} files to {out}")
