"""Object plausibility checks (pipeline/physics/checks.py) and the real-photo bench."""

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.physics.checks import scene_checks
from pipeline.scene import Asset, Layout, ObjectResult

REPO = Path(__file__).resolve().parents[1]
#: ../shared as seen from the repository (PANO3D_SHARED overrides, for a worktree elsewhere).
SHARED = Path(os.environ.get("PANO3D_SHARED", REPO.parent / "shared")) / "panoramas"
ROOM = Layout(
    camera_height=1.6, ceiling_height=2.7, polygon=np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
)


def placed(name: str, label: str, centre, size, iou: float = 0.8) -> ObjectResult:
    """A unit-cube asset scaled to `size` (w, d, h) metres with its centre at `centre`."""
    o = ObjectResult(name, label)
    o.asset = Asset("test:box", mesh=trimesh.creation.box((1.0, 1.0, 1.0)))
    T = np.diag([*size, 1.0])
    T[:3, 3] = centre
    o.place("align", T)
    o.mask_iou = iou
    return o


def test_a_plausible_scene_passes_every_check():
    objs = [
        placed("table_0", "table", (0.0, 1.0, -1.6 + 0.375), (1.2, 0.8, 0.75)),
        placed("lamp_0", "table lamp", (0.0, 1.0, -0.85 + 0.2), (0.3, 0.3, 0.4)),
        placed("mirror_0", "mirror", (0.0, 1.97, 0.0), (0.6, 0.05, 0.9)),
    ]
    checks = scene_checks(objs, ROOM, 1.6)
    assert [c.passed for c in checks] == [True, True, True], [c.reasons for c in checks]
    assert [c.support for c in checks] == ["floor", "table_0", "wall"]


def test_each_failure_is_reported_with_its_reason():
    objs = [
        placed("bed_0", "bed", (0.0, 1.0, -1.6 + 1.05), (4.5, 5.3, 2.1)),  # far too big
        placed("chair_0", "chair", (0.5, 0.5, -1.6 + 1.0 + 0.45), (0.5, 0.5, 0.9)),  # 1 m up in the air
        placed("box_0", "box", (3.5, 0.0, -1.6 + 0.2), (0.4, 0.4, 0.4)),  # beyond the wall
        placed("trash_can_0", "trash can", (1.0, -1.0, -1.6 + 0.3), (0.3, 0.3, 0.6), iou=0.1),
        placed("mirror_0", "mirror", (0.0, 0.5, 0.0), (0.6, 0.05, 0.9)),
    ]  # mid-room
    c = {x.name: x for x in scene_checks(objs, ROOM, 1.6)}
    assert c["bed_0"].size is False and "height 2.10 m" in " ".join(c["bed_0"].reasons)
    assert c["chair_0"].supported is False and "floating" in c["chair_0"].reasons[0]
    assert c["box_0"].inside is False and c["box_0"].supported
    assert c["trash_can_0"].visible is False and c["trash_can_0"].size
    assert c["mirror_0"].supported is False
    assert not any(x.passed for x in c.values())


def test_a_failed_object_fails_every_check():
    o = ObjectResult("x_0", "chair")
    o.fail("align", "broken")
    (c,) = scene_checks([o], ROOM, 1.6)
    assert not (c.visible or c.size or c.supported or c.inside) and c.reasons == ["align: broken"]


@pytest.mark.skipif(
    not (SHARED / "bathroom_mp3d.boxes.json").exists(),
    reason="needs ../shared/panoramas/bathroom_mp3d (the real-photo development set)",
)
def test_real_bench_runs_a_boxed_panorama_and_scores_every_object(tmp_path, capsys):
    sys.path.insert(0, str(REPO / "bench"))
    import real_bench

    for f in ("bathroom_mp3d.png", "bathroom_mp3d.boxes.json"):
        shutil.copy(SHARED / f, tmp_path / f)
    (tmp_path / "no_boxes.png").write_bytes((SHARED / "bathroom_mp3d.png").read_bytes())  # no boxes: skipped
    out = tmp_path / "out"
    assert (
        real_bench.main(
            [
                str(tmp_path),
                "--out",
                str(out),
                "--json",
                str(tmp_path / "r.json"),
                "--set",
                "background.gaussian_height=64",
            ]
        )
        == 0
    )
    rows = json.loads((tmp_path / "r.json").read_text())["rows"]
    boxes = json.loads((SHARED / "bathroom_mp3d.boxes.json").read_text())
    assert sorted(r["name"] for r in rows) == sorted(boxes)
    for r in rows:
        assert r["passed"] == bool(r["visible"] and r["size"] and r["supported"] and r["inside"])
    assert (out / "bathroom_mp3d" / "checks_topdown.png").exists()
    assert (out / "bathroom_mp3d" / "preview" / "novel_view.png").exists()
    assert "all four" in capsys.readouterr().out


def test_a_stand_in_of_another_kind_is_a_weak_match_with_its_kind_and_score():
    from pipeline.assets import AssetLibrary
    from pipeline.export.diagnostics import match_of, weak_match
    from pipeline.generators.base import HINT_ASSET_ID

    lib = AssetLibrary.default()
    o = placed("filing_cabinet_1", "filing cabinet", (0.0, 1.0, -1.6 + 0.5), (0.5, 0.6, 1.0))
    o.asset = Asset("library:trashcan", mesh=o.asset.mesh, score=0.25, hints={HINT_ASSET_ID: "trashcan"})
    assert match_of(o) == {"kind": lib.entry("trashcan").label, "score": 0.25, "stand_in": True}
    assert "'trash can' stands in" in weak_match(o)
    o.label = "trash can"
    assert weak_match(o) is None and match_of(o)["stand_in"] is False
    o.label = "filing cabinet"
    o.asset = Asset("proxy:box", mesh=o.asset.mesh, score=0.0)
    assert match_of(o) == {"kind": "proxy", "score": 0.0, "stand_in": False}
    assert "no 'filing cabinet'; a box at its typical size" in weak_match(o)
