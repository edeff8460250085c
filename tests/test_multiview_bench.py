"""`pano3d bench --views 2` on one small synthetic pair: each view alone, the better
single view, the fused scene with poses given and estimated (issue 24)."""

from __future__ import annotations

import json

import pytest

from pipeline.cli import main


def test_bench_views_scores_single_and_fused(tmp_path):
    scenes = tmp_path / "scenes"
    synth = ["synth", "--count", "1", "--seed", "3", "--size", "128", "--views", "2", "--objects", "4"]
    assert main([*synth, "--out", str(scenes)]) == 0
    out = tmp_path / "views.json"
    args = ["bench", "--scenes", str(scenes), "--views", "2", "--methods", "render-compare", "--depth", "gt"]
    # What is tested is the bench's bookkeeping, not the aligner: a short search will do.
    args += ["--set", "align.iterations=8", "--set", "align.yaws=4"]
    assert main([*args, "--out", str(out), "--markdown", str(tmp_path / "views.md"), "--quiet"]) == 0
    results = json.loads(out.read_text())
    assert results["meta"]["views"] == 2 and results["meta"]["failed_scenes"] == 0
    row = results["scenes"][0]["methods"]["render-compare"]
    gt = json.loads((scenes / "scene_0000" / "gt.json").read_text())
    assert set(row["views"]) == {"view_0", "view_1"}
    assert row["better_single"] == max(m["iou_b"] for m in row["views"].values())
    # every instance of the room is scored, failed where no view placed it
    assert row["given"]["n_objects"] == len(gt["instances"])
    assert all(m["n_objects"] == len(gt["instances"]) for m in row["views"].values())
    # the fused scene places every instance some view placed
    assert row["given"]["n_failed"] <= min(m["n_failed"] for m in row["views"].values())
    assert (row["estimated"] is None) == ("estimated_error" in row)
    summary = results["methods"]["render-compare"]
    assert summary["better_single"] == pytest.approx(row["better_single"], abs=1e-4)
    assert summary["given"] == pytest.approx(row["given"]["iou_b"], abs=1e-4)
    assert "| render-compare | 1 |" in (tmp_path / "views.md").read_text()
