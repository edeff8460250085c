"""Alignment (issue 7): depth sources, the aligners, C2F, bad cases.

Every scene is a real ray-cast panorama of library assets on a floor (align_helpers);
the generate stage is replaced by the exact asset so the true T is known.
"""

import json
import math
import shutil

import numpy as np
import pytest
import torch
import trimesh
from align_helpers import CAMERA_HEIGHT, placed_on_floor, render_inputs, run_stages, symmetric_yaws, yaw_error_deg

from pipeline.align.hypotheses import local_extents
from pipeline.align.refine import RenderCompareStep, coarse_to_fine
from pipeline.align.render_compare import weights_for
from pipeline.assets import AssetLibrary
from pipeline.config import PipelineConfig, load_config
from pipeline.geometry.surface import sample_surface
from pipeline.geometry.transforms import affine_from_rts, decompose_affine, yaw_of
from pipeline.priors.floor import floor_prior, lower_envelope, lowest_pixels, under_object, unwrap_columns
from pipeline.render.soft import soft_samples
from pipeline.stages.align import Targets
from pipeline.stages.base import StageContext
from pipeline.stages.oracle import distort
from pipeline.stages.refine import render_compare_step

DEPTH_STAGES = {"depth": "given", "crops": "perspective"}
#: (asset, yaw deg, horizontal distance m, longitude deg) of the known placements.
KNOWN = [("chair", 30.0, 2.2, 20.0), ("loungeSofa", -50.0, 2.8, -100.0), ("tableCoffee", 20.0, 2.0, -30.0)]


@pytest.fixture(autouse=True)
def _one_thread():
    # The tests share two cores with everything else; torch's own threads only contend.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _errors(T: np.ndarray, truth: np.ndarray, asset: str) -> tuple[float, float, float, float]:
    """(yaw error deg modulo symmetry, translation error m, relative error of the scale,
    largest relative error of one axis' scale).

    The scale of an anisotropic T is its uniform equivalent, det^(1/3); one axis, the
    depth of an object seen from the front, is hardly visible, so it has its own bound.
    """
    R, t, s = decompose_affine(T)
    R0, t0, s0 = decompose_affine(truth)
    sym = symmetric_yaws(AssetLibrary.default().load(asset))
    ratio = s / s0
    return (
        yaw_error_deg(yaw_of(R), yaw_of(R0), sym),
        float(np.linalg.norm(t - t0)),
        abs(float(np.prod(ratio)) ** (1 / 3) - 1),
        float(np.abs(ratio - 1).max()),
    )


def _place(asset: str, T: np.ndarray, backends: dict, tmp_path, config: PipelineConfig | None = None):
    inputs = render_inputs([("object_0", asset, T)])
    state = run_stages(inputs, config or PipelineConfig(), backends, tmp_path, assets={"object_0": asset})
    return state, state.objects["object_0"]


@pytest.mark.parametrize("asset,yaw,distance,lon", KNOWN)
def test_render_compare_recovers_a_known_placement_with_depth(asset, yaw, distance, lon, tmp_path):
    T = placed_on_floor(asset, yaw, distance, lon)
    _, obj = _place(asset, T, DEPTH_STAGES | {"align": "render-compare"}, tmp_path)
    assert obj.status == "placed", obj.error
    dyaw, dt, ds, ds_axis = _errors(obj.T, T, asset)
    assert dyaw < 10.0 and dt < 0.05 and ds < 0.05 and ds_axis < 0.15, (dyaw, dt, ds, ds_axis)


@pytest.mark.parametrize("aligner", ["icp", "opt"])
def test_baselines_recover_a_fully_visible_placement_with_depth(aligner, tmp_path):
    # The baselines fit the visible surface only (their known weakness, paper section 5):
    # they are held to the same tolerances on an object seen nearly whole, a chair.
    asset, yaw, distance, lon = KNOWN[0]
    T = placed_on_floor(asset, yaw, distance, lon)
    _, obj = _place(asset, T, DEPTH_STAGES | {"align": aligner}, tmp_path)
    assert obj.status == "placed", obj.error
    dyaw, dt, ds, ds_axis = _errors(obj.T, T, asset)
    assert dyaw < 10.0 and dt < 0.05 and ds < 0.05 and ds_axis < 0.15, (dyaw, dt, ds, ds_axis)


@pytest.mark.parametrize("asset,yaw,distance,lon", KNOWN)
def test_render_compare_without_depth_is_within_15_percent_of_the_distance(asset, yaw, distance, lon, tmp_path):
    T = placed_on_floor(asset, yaw, distance, lon)
    state, obj = _place(asset, T, {"depth": "floor-prior", "crops": "perspective", "align": "render-compare"}, tmp_path)
    assert state.depth is None and state.depth_source == "floor-prior"
    assert obj.status == "placed", obj.error
    got = float(np.hypot(*obj.T[:2, 3]))
    assert abs(got / np.hypot(*T[:2, 3]) - 1.0) < 0.15, got


def test_c2f_never_worsens_the_chamfer_stops_by_rule_and_records_its_steps(tmp_path):
    asset, yaw, distance, lon = KNOWN[0]
    T = placed_on_floor(asset, yaw, distance, lon)
    state, obj = _place(asset, T, DEPTH_STAGES, tmp_path)
    off = T.copy()
    off[:3, 3] += [0.08, -0.06, 0.0]  # a coarse placement, 10 cm off
    obj.place("align", off)
    config = PipelineConfig()
    target = Targets(state, config.refine.resolution, config.align.samples, 0, library=AssetLibrary.default())(obj)
    mesh = obj.asset.mesh
    refiner = RenderCompareStep(soft_samples(mesh, 1024), local_extents(mesh), weights_for(target))
    surface = sample_surface(mesh, 4000, seed=0).points
    for tau, k_max in ((0.0, 3), (1e-4, 5), (0.001, 5)):
        final, steps = coarse_to_fine(off, target, refiner.samples, surface, refiner, k_max, tau)
        assert 1 <= len(steps) <= k_max
        kept = [steps[0].chamfer_before] + [s.chamfer for s in steps if s.accepted]
        assert all(b <= a for a, b in zip(kept, kept[1:]))  # never worse
        assert all(not s.accepted or s.chamfer < s.chamfer_before for s in steps)
        last = steps[-1]
        gain = last.chamfer_before - last.chamfer if last.accepted else 0.0
        assert len(steps) == k_max or gain < tau  # the stop rule
        assert all(s.chamfer_before - s.chamfer >= tau for s in steps[:-1])  # no early stop
        assert np.linalg.norm(final[:3, 3] - T[:3, 3]) <= np.linalg.norm(off[:3, 3] - T[:3, 3]) + 1e-6
    # the stage records every step in the object's history
    ctx = StageContext("refine", config, tmp_path, None, lambda *a, **k: None, lambda: None)
    render_compare_step(state, ctx)
    refine_steps = [h for h in obj.history if h.stage == "refine"]
    assert refine_steps and [h.score["step"] for h in refine_steps] == list(range(len(refine_steps)))
    assert np.allclose(obj.T, refine_steps[-1].T)


def test_upright_off_allows_full_rotation(tmp_path):
    asset, yaw, distance, lon = KNOWN[0]
    T = placed_on_floor(asset, yaw, distance, lon)
    config = load_config(None, ["align.upright=false", "align.iterations=4"])
    _, obj = _place(asset, T, DEPTH_STAGES | {"align": "render-compare"}, tmp_path, config)
    assert obj.status == "placed", obj.error
    R, _, _ = decompose_affine(obj.T)
    assert abs(np.linalg.det(R) - 1.0) < 1e-6


# --- bad cases -------------------------------------------------------------------------


def _full_run(inputs, tmp_path, depth: str):
    backends = {
        "depth": depth,
        "crops": "perspective",
        "generate": "library-label",
        "align": "render-compare",
        "refine": "render-compare-step",
        "physics": "contact",
    }
    return run_stages(inputs, PipelineConfig(), backends, tmp_path)


@pytest.mark.parametrize("depth", ["given", "floor-prior"])
def test_bad_cases_are_placed_or_failed_with_a_reason(depth, tmp_path):
    lib = AssetLibrary.default()
    # at the camera's feet: the mask runs off the panorama's bottom edge
    s = float(lib.entry("rugRectangle").size[0])
    feet = placed_on_floor("rugRectangle", 0.0, 0.0, 0.0, scale=s)
    # behind the camera, across the seam (longitude 180 deg)
    seam = placed_on_floor("chair", 90.0, 2.0, 180.0)
    # far and small: a tiny mask
    tiny = placed_on_floor("computerMouse", 0.0, 3.0, 90.0)
    inputs = render_inputs(
        [("rug_0", "rugRectangle", feet), ("chair_0", "chair", seam), ("mouse_0", "computerMouse", tiny)]
    )
    masks = {i.name: i.mask for i in inputs.instances}
    W = masks["rug_0"].shape[1]
    assert masks["rug_0"][-1].any(), "the rug must touch the bottom edge"
    assert masks["chair_0"][:, 0].any() and masks["chair_0"][:, W - 1].any(), "the chair must cross the seam"
    assert 0 < masks["mouse_0"].sum() < 40, "the mouse must be tiny"
    state = _full_run(inputs, tmp_path, depth)
    for obj in state.objects.values():
        assert obj.status in ("placed", "failed")
        if obj.status == "failed":
            assert obj.error and len(obj.error) > 20, obj.error
        else:
            assert np.isfinite(obj.T).all()
    chair = state.objects["chair_0"]
    assert chair.status == "placed", chair.error
    lon = math.degrees(math.atan2(chair.T[0, 3], chair.T[1, 3]))
    assert abs(abs(lon) - 180.0) < 10.0


# --- the floor prior -------------------------------------------------------------------


def _pano_mask(H: int, cols: slice, rows: slice) -> np.ndarray:
    m = np.zeros((H, 2 * H), bool)
    m[rows, cols] = True
    return m


def test_floor_contact_distance_is_h_over_tan_of_minus_latitude():
    H = 128
    mask = _pano_mask(H, slice(120, 136), slice(60, 90))
    prior = floor_prior({"box_0": mask}, 1.5, {"box_0": None}, {"box_0": None})["box_0"]
    assert prior.kind == "floor" and prior.bottom_z == -1.5
    lat = math.pi * (0.5 - 90 / H)  # lower boundary of the lowest row
    assert prior.distance == pytest.approx(1.5 / math.tan(-lat), rel=0.02)
    assert np.allclose(prior.contacts[:, 2], -1.5)
    assert len(prior.points) > 0


def test_hidden_contact_and_support_are_detected():
    H = 128
    front = _pano_mask(H, slice(110, 150), slice(75, 95))  # a nearer object
    behind = _pano_mask(H, slice(120, 140), slice(50, 75))  # its lower boundary touches `front`
    masks = {"table_0": front, "chair_0": behind}
    sizes = {"table_0": np.array([1.2, 0.8, 0.75]), "chair_0": np.array([0.45, 0.45, 1.0])}
    p = floor_prior(masks, 1.5, {"table_0": "floor", "chair_0": "floor"}, sizes)
    assert p["table_0"].kind == "floor"
    assert p["chair_0"].kind == "hidden-floor" and p["chair_0"].bottom_z == -1.5
    assert p["chair_0"].distance > p["table_0"].distance
    p = floor_prior(masks, 1.5, {"table_0": "floor", "chair_0": "on-top-of"}, sizes)
    assert p["chair_0"].kind == "support" and p["chair_0"].support == "table_0"
    assert p["chair_0"].bottom_z == pytest.approx(-1.5 + 0.75)
    p = floor_prior(
        {"mirror_0": _pano_mask(H, slice(120, 136), slice(40, 60))},
        1.5,
        {"mirror_0": "wall-mounted"},
        {"mirror_0": np.array([0.6, 0.05, 0.8])},
    )
    assert p["mirror_0"].kind == "free" and p["mirror_0"].bottom_z is None and p["mirror_0"].distance > 0


def test_lower_envelope_drops_the_gap_between_legs_and_columns_unwrap_across_the_seam():
    H = 64
    m = np.zeros((H, 2 * H), bool)
    m[20:30, 40:60] = True  # a table top
    m[30:45, 40:43] = True  # two legs
    m[30:45, 57:60] = True
    cols, rows = lowest_pixels(m)
    keep = lower_envelope(cols, rows, 2 * H)
    assert set(cols[keep]) == set(range(40, 43)) | set(range(57, 60))
    u = unwrap_columns(np.array([126, 127, 0, 1]), 128)
    assert list(u) == [126, 127, 128, 129]


def test_depth_auto_uses_given_depth_else_the_floor_prior(tmp_path):
    T = placed_on_floor("chair", 0.0, 2.0, 0.0)
    inputs = render_inputs([("chair_0", "chair", T)])
    state = run_stages(inputs, PipelineConfig(), {"depth": "auto"}, tmp_path)
    assert state.depth_source == "given" and state.depth is not None
    inputs.panorama.depth = None
    state = run_stages(inputs, PipelineConfig(), {"depth": "auto"}, tmp_path)
    assert state.depth_source == "floor-prior" and state.depth is None
    assert state.constraints["chair_0"].kind == "floor"
    record = json.loads((tmp_path / "depth" / "floor_prior.json").read_text())
    assert record["objects"]["chair_0"]["kind"] == "floor"


def test_the_floor_prior_reads_the_selected_library(tmp_path):
    """generate.library is the library of every stage: a library whose chair hangs on
    the wall makes the floor prior leave the chair off the floor."""
    shipped = AssetLibrary.default()
    entry = json.loads(shipped.entry("chair").model_dump_json()) | {"placement": "wall-mounted"}
    folder = tmp_path / "library"
    folder.mkdir()
    shutil.copy(shipped.folder / entry["file"], folder / entry["file"])
    (folder / "catalogue.json").write_text(
        json.dumps({"format": "pano3d-asset-catalogue", "version": 1, "assets": [entry]})
    )
    inputs = render_inputs([("chair_0", "chair", placed_on_floor("chair", 0.0, 2.0, 0.0))])
    inputs.panorama.depth = None
    config = PipelineConfig.model_validate({"generate": {"library": str(folder)}})
    state = run_stages(inputs, config, {"depth": "floor-prior"}, tmp_path / "work")
    assert state.constraints["chair_0"].kind == "free"
    assert "wall-mounted" in state.constraints["chair_0"].reason
    state = run_stages(inputs, PipelineConfig(), {"depth": "floor-prior"}, tmp_path / "shipped")
    assert state.constraints["chair_0"].kind == "floor"


def test_oracle_distortion_is_seeded_and_stays_in_the_local_frame():
    mesh = AssetLibrary.default().load("chair")
    a, da = distort(mesh, np.random.default_rng(3))
    b, db = distort(mesh, np.random.default_rng(3))
    assert da == db and np.allclose(a.vertices, b.vertices)
    assert da["turn_deg"] in (0, 90, 180, 270) and all(0.8 <= s <= 1.25 for s in da["stretch"])
    assert np.isclose(a.extents.max(), 1.0) and np.allclose(a.bounds.sum(axis=0), 0.0, atol=1e-9)


def test_camera_height_default_drives_the_floor_prior(tmp_path):
    T = placed_on_floor("chair", 0.0, 2.0, 0.0)
    inputs = render_inputs([("chair_0", "chair", T)])
    inputs.panorama.depth = None
    inputs.camera_height = None
    state = run_stages(inputs, PipelineConfig(), {"depth": "floor-prior"}, tmp_path)
    assert state.camera_height == pytest.approx(1.6)
    assert state.constraints["chair_0"].bottom_z == pytest.approx(-1.6)
    assert CAMERA_HEIGHT == 1.5  # the scene's true height: the default is only a fallback


def test_compose_on_a_panorama_with_masks_and_nothing_else_uses_the_new_defaults(tmp_path):
    from PIL import Image

    from pipeline.cli import main

    T = placed_on_floor("chair", 30.0, 2.2, 20.0)
    inputs = render_inputs([("chair_0", "chair", T)])
    Image.fromarray(inputs.panorama.rgb).save(tmp_path / "pano.png")
    (tmp_path / "masks").mkdir()
    Image.fromarray((inputs.instances[0].mask * 255).astype(np.uint8)).save(tmp_path / "masks" / "chair_0.png")
    out = tmp_path / "out"
    args = [
        "compose",
        str(tmp_path / "pano.png"),
        "--masks",
        str(tmp_path / "masks"),
        "-o",
        str(out),
        "--quiet",
        "--workdir",
        str(tmp_path / "work"),
        "--set",
        "export.previews=false",
    ]
    assert main(args) == 0
    chair = json.loads((out / "transforms.json").read_text())["objects"][0]
    assert chair["status"] == "placed"
    prior = json.loads((tmp_path / "work" / "depth" / "floor_prior.json").read_text())
    assert prior["objects"]["chair_0"]["kind"] == "floor"
    config = PipelineConfig()
    assert (config.depth.backend, config.align.backend, config.refine.backend, config.physics.backend) == (
        "auto",
        "render-compare",
        "render-compare-step",
        "contact",
    )


def test_a_wrong_layout_is_not_trusted():
    from pipeline.priors.floor import layout_agrees

    H = 128
    mirror = _pano_mask(H, slice(124, 132), slice(50, 60))  # 22 deg wide at most
    size = np.array([0.47, 0.22, 0.68])
    near_wall = np.array([[-1.0, 0.5], [1.0, 0.5], [1.0, 1.0], [-1.0, 1.0]])  # a wall 0.5 m ahead
    p = floor_prior({"mirror_0": mirror}, 1.5, {"mirror_0": "wall-mounted"}, {"mirror_0": size}, near_wall)
    alone = floor_prior({"mirror_0": mirror}, 1.5, {"mirror_0": "wall-mounted"}, {"mirror_0": size})
    assert p["mirror_0"].distance == pytest.approx(alone["mirror_0"].distance)  # the wall disagrees with the size
    box_mask = _pano_mask(H, slice(120, 136), slice(60, 90))
    priors = floor_prior({"box_0": box_mask}, 1.5, {"box_0": None}, {"box_0": None})
    assert layout_agrees(np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]]), priors)
    assert not layout_agrees(near_wall * 0.2, priors)


def test_floor_far_behind_a_hanging_object_is_not_its_contact():
    # A small mask just below the horizon: its floor point would be ~10 m away, making a
    # 0.5 m television several metres wide - it hangs (or stands on something unseen).
    H = 128
    tv = _pano_mask(H, slice(124, 132), slice(58, 63))
    size = {"tv_0": np.array([0.5, 0.1, 0.4])}
    p = floor_prior({"tv_0": tv}, 1.5, {"tv_0": "on-top-of"}, size)["tv_0"]
    assert p.kind == "free" and p.distance < 3.0


def test_bound_transform_shrinks_the_unseen_back_and_keeps_the_near_face_and_bottom():
    from pipeline.align.bounds import bound_transform
    from pipeline.geometry.boxes import oriented_box_of_mesh
    from pipeline.priors.sizes import size_range

    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    T = affine_from_rts(np.eye(3), [0.0, 3.0, -1.0], 1.2)  # a 1.2 m cube 2.4 m in front of the camera
    tv = size_range("television")
    out = oriented_box_of_mesh(cube, bound_transform(T, np.ones(3), tv))
    before = oriented_box_of_mesh(cube, T)
    assert tv.violations(np.asarray(out.extents)) == []
    assert out.centre[1] - out.extents[1] / 2 == pytest.approx(before.centre[1] - before.extents[1] / 2)  # near face
    assert out.centre[2] - out.extents[2] / 2 == pytest.approx(before.centre[2] - before.extents[2] / 2)  # bottom
    assert np.allclose(bound_transform(T, np.ones(3), None), T)


def test_render_compare_keeps_a_proportion_mismatched_shape_within_its_labels_size(tmp_path):
    """A closed box stands in for a flat television: fitted freely to the TV's silhouette
    and depth it comes out about as deep as it is wide; the label's bound keeps it thin."""
    from pipeline.geometry.boxes import oriented_box_of_mesh
    from pipeline.priors.sizes import size_range

    inputs = render_inputs([("television_0", "televisionModern", placed_on_floor("televisionModern", 0, 2.5, 0))])
    config = PipelineConfig()
    state = run_stages(
        inputs,
        config,
        {"depth": "auto", "crops": "perspective", "align": "render-compare"},
        tmp_path,
        assets={"television_0": "cardboardBoxClosed"},
    )
    obj = state.objects["television_0"]
    box = oriented_box_of_mesh(obj.asset.mesh, obj.T)
    assert size_range("television").violations(np.asarray(box.extents)) == [], box.extents


def test_floor_seen_below_an_overhang_at_an_objects_side_is_not_its_contact():
    # A cabinet whose mask has one column at its side reaching only down to the horizon's
    # vicinity (its counter top's edge): the floor below that pixel lies metres behind it.
    H = 128
    cabinet = _pano_mask(H, slice(120, 140), slice(60, 92))
    cabinet[60:67, 119] = True  # the overhang's edge column, its bottom 3 rows below the horizon
    size = {"sink_cabinet_0": np.array([1.0, 0.55, 0.85])}
    p = floor_prior({"sink_cabinet_0": cabinet}, 1.5, {"sink_cabinet_0": "against-wall"}, size)["sink_cabinet_0"]
    assert p.kind == "floor"
    reach = np.hypot(p.contacts[:, 0], p.contacts[:, 1])
    assert reach.max() < 2.0 * reach.min()  # no contact near the horizon, ~10 m away
    assert under_object(p.contacts, None).all()


def test_nearest_finds_the_closest_point_of_each_batch_member():
    from pipeline.align.objective import nearest

    g = torch.Generator().manual_seed(3)
    points, others = torch.rand(3, 200, 3, generator=g), torch.rand(3, 500, 3, generator=g)
    index = nearest(points.requires_grad_(), others)
    assert index.shape == (3, 200) and index.dtype == torch.long
    found = ((points - torch.gather(others, 1, index[..., None].expand(-1, -1, 3))) ** 2).sum(-1)
    brute = torch.cdist(points, others).min(dim=-1).values ** 2
    assert torch.allclose(found, brute, atol=1e-5)
