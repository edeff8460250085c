"""bench/layout_bench.py (issue 18): its IoUs, and a run on a rendered room written in
the real rooms' gt_real.json format; the real rooms themselves when ../shared has them."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_background import render_room

from pipeline.eval.benchmark import write_doc_section

REPO = Path(__file__).parents[1]
SHARED_REAL = REPO.parent / "shared" / "real"


def _bench():
    spec = importlib.util.spec_from_file_location("layout_bench", REPO / "bench" / "layout_bench.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ious_of_known_rooms():
    bench = _bench()
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    half = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0]])
    assert bench.floor_iou(square, half) == pytest.approx(0.5)
    assert bench.floor_iou(square, square + 10.0) == 0.0
    # Same floor, ceilings 2 and 3 m above it: the volumes overlap by 2/3.
    assert bench.room_iou_3d(square, -1.0, 1.0, square, -1.0, 2.0) == pytest.approx(2.0 / 3.0)
    assert bench.room_iou_3d(square, -1.0, 1.0, half, -1.0, 1.0) == pytest.approx(0.5)


def test_bench_scores_a_room_in_both_settings(tmp_path, capsys):
    bench = _bench()
    polygon = np.array([[-2.0, -1.5], [3.0, -1.5], [3.0, 2.5], [-2.0, 2.5]])
    room = tmp_path / "rooms" / "rect"
    (room / "panoramas").mkdir(parents=True)
    Image.fromarray(render_room(polygon)).save(room / "panoramas" / "pano.png")
    (room / "gt_real.json").write_text(
        json.dumps({"camera_height": 1.5, "room": {"polygon": polygon.tolist(), "height": 2.7}})
    )
    (tmp_path / "rooms" / "no_layout").mkdir()
    (tmp_path / "rooms" / "no_layout" / "gt_real.json").write_text("{}")
    rows = [
        {"room": name, **{s: bench.score(rgb, truth, s) for s in bench.SETTINGS}}
        for name, rgb, truth in bench.real_rooms(tmp_path / "rooms")
    ]
    assert [r["room"] for r in rows] == ["rect"]
    given, image = rows[0]["given"], rows[0]["image"]
    assert given["iou2d"] > 0.95 and given["iou3d"] > 0.9 and abs(given["ceil"]) < 0.1
    assert image["source"] == "estimate+priors" and np.isfinite(image["cam"]) and image["iou2d"] > 0.5
    text = bench.report(rows, "python bench/layout_bench.py")
    assert text.startswith(bench.SECTION) and "| rect |" in text and "| rooms failed outright | 0 | 0 | 0 |" in text
    doc = tmp_path / "benchmarks.md"
    doc.write_text("# Benchmarks\n\n## Other\n\nkept\n")
    write_doc_section(doc, bench.SECTION, text)
    write_doc_section(doc, bench.SECTION, text)
    assert doc.read_text().count(bench.SECTION) == 1 and "kept" in doc.read_text()


@pytest.mark.skipif(not SHARED_REAL.is_dir(), reason="../shared/real (real rooms with human layouts) is absent")
def test_bench_reads_the_real_rooms():
    bench = _bench()
    rooms = list(bench.real_rooms(SHARED_REAL))
    assert len(rooms) >= 8
    for name, rgb, truth in rooms:
        assert rgb.shape[1] == 2 * rgb.shape[0] and len(truth["polygon"]) >= 4, name


def test_tilt_section_reports_the_worst_error_and_the_twins():
    bench = _bench()
    tilted = [
        {"room": "synth 0", "roll": 5.0, "pitch": -3.0, "found": (5.2, -3.1), "error": 0.2},
        {"room": "synth 1", "roll": -12.0, "pitch": 9.0, "found": (-12.0, 9.7), "error": 0.7},
    ]
    twins = [{"room": "synth 0", "level": 0.61, "tilted": 0.60}]
    text = bench.tilt_report(tilted, twins)
    assert "largest error 0.70 deg" in text and "| synth 1 | -12.00 / +9.00 | -12.00 / +9.70 |" in text
    assert "| synth 0 | 0.610 | 0.600 | -0.010 |" in text
    assert bench.tilt_report([], []) == ""
