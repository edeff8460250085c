"""The README's curl walk-through and `pano3d submit`, run as written."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest
import trimesh
from service_helpers import FAST, REPO

README_SERVER = "http://127.0.0.1:8000"


def walkthrough() -> str:
    text = (REPO / "README.md").read_text()
    section = text.split("## Service", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```sh\n(.*?)```", section, re.S).group(1)


@pytest.mark.skipif(shutil.which("curl") is None, reason="the walk-through uses curl")
def test_readme_curl_walkthrough_works_as_written(server, tmp_path):
    (tmp_path / "examples").symlink_to(REPO / "examples")
    script = walkthrough().replace(README_SERVER, server)
    r = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=240
    )
    assert r.returncode == 0, r.stderr
    assert "event: done" in r.stdout and '"status":"succeeded"' in r.stdout.rsplit("event: done", 1)[1]
    assert not (tmp_path / "scene.glb").exists()  # the walk-through writes into out/, not the repository root
    scene = trimesh.load(tmp_path / "out" / "curl" / "scene.glb")
    assert {"bed_0", "wardrobe_0", "nightstand_0", "nightstand_1"} <= set(scene.graph.nodes)


def test_pano3d_submit_a_scene_folder_and_download(server, tmp_path):
    out = tmp_path / "out"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "submit",
            str(REPO / "examples" / "bedroom"),
            "--server",
            server,
            "--options",
            json.dumps(FAST),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr
    assert "succeeded" in r.stdout and "export" in r.stderr  # progress lines go to stderr
    listed, written = re.search(r"succeeded: (\d+) files", r.stdout), re.search(r"wrote (\d+) files", r.stdout)
    assert listed and written and listed.group(1) == written.group(1), r.stdout  # the files it lists, it writes
    assert (out / "scene.glb").is_file() and (out / "transforms.json").is_file()
    assert sorted(p.name for p in (out / "objects").glob("*.glb")) == [
        "bed_0.glb",
        "nightstand_0.glb",
        "nightstand_1.glb",
        "wardrobe_0.glb",
    ]


def test_pano3d_submit_reports_service_errors(server, tmp_path):
    bad = tmp_path / "pano.png"
    bad.write_bytes(b"not an image")
    masks = tmp_path / "masks"
    masks.mkdir()
    command = [sys.executable, "-m", "pipeline.cli", "submit", str(bad), "--masks", str(masks), "--server", server]
    r = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "holds no <instance>.png" in r.stderr
    (masks / "a.png").write_bytes(b"x")
    r = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "415 unsupported_media_type" in r.stderr and "Traceback" not in r.stderr
