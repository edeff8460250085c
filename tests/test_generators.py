"""Object generators (issue 6): the library's template cache and appearance retrieval,
depth-lift, uploads, the generate stage backends and top-k placement.

Scenes are real ray-cast panoramas of library assets cropped by the crops stage; the
library is a six-asset copy of the shipped one with its own template cache in a temp
folder, so the tests build the cache in a few seconds and never touch ~/.cache.
"""

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline import registry
from pipeline.align.placement import align_top_k, placement_iou
from pipeline.assets import AssetLibrary
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.generators import DepthLiftGenerator, LibraryGenerator, UploadGenerator, object_yaw
from pipeline.generators import cache as template_cache
from pipeline.generators.depth_lift import lift_surface
from pipeline.generators.query import crop_query
from pipeline.generators.templates import TemplateSettings
from pipeline.generators.upload import match_uploads
from pipeline.geometry import affine_from_rts, yaw_matrix
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.surface import sample_surface
from pipeline.priors.sizes import typical_size
from pipeline.render.lighting import Light
from pipeline.render.raycast import RayCaster
from pipeline.scene import Asset, Instance, ObjectResult, Panorama, SceneInputs
from pipeline.stages import generate as generate_stage
from pipeline.stages.base import PipelineState, StageContext
from pipeline.stages.crops import crop_instance

SUBSET = ("chair", "chairRounded", "loungeSofa", "tableCoffee", "pottedPlant", "bedDouble")
PANO_H = 512
CROP = 256


def library_of(ids, folder) -> AssetLibrary:
    """A library of some shipped assets, copied with their catalogue entries into folder."""
    shipped = AssetLibrary.default()
    entries = []
    for i in ids:
        entry = shipped.entry(i)
        shutil.copy(shipped.folder / entry.file, folder / entry.file)
        entries.append(json.loads(entry.model_dump_json()))
    (folder / "catalogue.json").write_text(
        json.dumps({"format": "pano3d-asset-catalogue", "version": 1, "assets": entries})
    )
    return AssetLibrary.from_folder(folder)


@pytest.fixture(scope="module")
def tiny_library(tmp_path_factory) -> AssetLibrary:
    """Six shipped assets in their own folder and catalogue."""
    return library_of(SUBSET, tmp_path_factory.mktemp("library"))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def generator(tiny_library, cache_dir) -> LibraryGenerator:
    return LibraryGenerator(tiny_library, cache_dir=cache_dir)


def metric_T(lib: AssetLibrary, asset_id: str, centre, yaw: float) -> np.ndarray:
    """Local -> world: uniform catalogue scale, yaw about Z, centre in metres (floor at z = -1.5)."""
    s = max(lib.entry(asset_id).size)
    height = lib.load(asset_id).extents[2] * s
    return affine_from_rts(yaw_matrix(yaw), np.array([centre[0], centre[1], -1.5 + height / 2]), s)


def render_pano(parts: list[tuple[trimesh.Trimesh, np.ndarray]]):
    """A panorama of the parts (instance k = part k): rgb uint8, ray-length depth, instance ids."""
    caster = RayCaster([(m, T, k) for k, (m, T) in enumerate(parts)])
    r = caster.render(
        EquirectCamera(np.eye(4), PANO_H),
        supersample=2,
        light=Light(ambient=0.55, diffuse=0.45),
        background=(0.8, 0.8, 0.8),
    )
    rgb = np.clip(np.round(r.rgb * 255), 0, 255).astype(np.uint8)
    return rgb, r.depth.astype(np.float32), r.instance


def crop_of(lib, asset_id, centre, yaw, occluder=None):
    """The crops stage's view of one asset (optionally behind an occluder box), and its T."""
    T = metric_T(lib, asset_id, centre, yaw)
    parts = [(lib.load(asset_id), T)] + ([occluder] if occluder is not None else [])
    rgb, depth, instance = render_pano(parts)
    return crop_instance(rgb, instance == 0, depth, CROP, 0.1, 0.85), T


# -- template cache -------------------------------------------------------------------


def test_templates_are_cached_per_asset_content_and_settings(tiny_library, tmp_path, monkeypatch):
    settings = TemplateSettings(resolution=48, supersample=1)
    first = template_cache.library_templates(tiny_library, settings, ids=["chair"], cache_dir=tmp_path)
    files = list((tmp_path / "templates" / settings.key()).glob("*.npz"))
    assert len(files) == 1 and files[0].stem == template_cache.asset_hash(tiny_library, "chair")
    t = first["chair"]
    assert t.silhouette.shape == (24, settings.grid, settings.grid) and t.side.shape == (24,)
    assert (t.silhouette.max(axis=(1, 2)) > 0.9).all()  # every view sees the asset

    def no_render(*_):
        raise AssertionError("a cached asset was rendered again")

    monkeypatch.setattr(template_cache, "render_templates", no_render)
    again = template_cache.library_templates(tiny_library, settings, ids=["chair"], cache_dir=tmp_path)
    np.testing.assert_array_equal(again["chair"].silhouette, t.silhouette)
    assert TemplateSettings(resolution=64).key() != settings.key()


def test_the_cache_command_fills_the_cache_a_job_then_reads(tiny_library, tmp_path, monkeypatch, capsys):
    from pipeline.cli import main

    assert main(["cache", "--library", str(tiny_library.folder), "--cache-dir", str(tmp_path)]) == 0
    assert f"templates of {len(tiny_library.ids())} assets" in capsys.readouterr().out
    files = list((tmp_path / "templates" / TemplateSettings().key()).glob("*.npz"))
    assert len(files) == len(tiny_library.ids())

    def no_render(*_):
        raise AssertionError("a job rendered templates the cache command had made")

    monkeypatch.setattr(template_cache, "render_templates", no_render)
    LibraryGenerator(tiny_library, cache_dir=tmp_path).prepare()


def test_asset_hash_follows_the_mesh_bytes_and_the_entry(tiny_library, tmp_path):
    folder = tmp_path / "lib"
    shutil.copytree(tiny_library.folder, folder)
    before = template_cache.asset_hash(AssetLibrary.from_folder(folder), "chair")
    with open(folder / "chair.glb", "ab") as f:
        f.write(b"\0\0\0\0")
    assert template_cache.asset_hash(AssetLibrary.from_folder(folder), "chair") != before
    assert template_cache.asset_hash(tiny_library, "chair") != template_cache.asset_hash(tiny_library, "chairRounded")


def test_a_labelled_pool_renders_only_its_assets(tiny_library, tmp_path):
    view, _ = crop_of(tiny_library, "loungeSofa", (0.0, 2.5), 3.0)
    gen = LibraryGenerator(tiny_library, cache_dir=tmp_path)
    assert gen.generate(view, "couch", 0)[0].hints["asset_id"] == "loungeSofa"
    (folder,) = (tmp_path / "templates").iterdir()
    assert [p.stem for p in folder.glob("*.npz")] == [template_cache.asset_hash(tiny_library, "loungeSofa")]


def test_cache_root_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PANO3D_CACHE", str(tmp_path))
    assert template_cache.cache_root() == tmp_path
    monkeypatch.delenv("PANO3D_CACHE")
    assert template_cache.cache_root() == Path.home() / ".cache" / "pano3d"


# -- library retrieval ----------------------------------------------------------------


@pytest.mark.parametrize(
    "asset_id, centre, yaw_deg",
    [
        ("chairRounded", (1.2, 2.0), 150.0),
        ("loungeSofa", (-2.5, 0.8), 75.0),
        ("tableCoffee", (0.5, -2.2), 10.0),
    ],
)
def test_library_finds_the_asset_without_a_label_and_its_yaw(tiny_library, generator, asset_id, centre, yaw_deg):
    view, _ = crop_of(tiny_library, asset_id, centre, math.radians(yaw_deg))
    found = generator.generate(view, None, seed=0)
    assert [a.hints["asset_id"] for a in found][0] == asset_id
    assert len(found) == 3 and found[0].score >= found[1].score >= found[2].score
    best = found[0]
    assert best.source == f"library:{asset_id}" and 0.0 < best.score <= 1.0
    lo, hi = best.mesh.bounds
    assert abs((hi - lo).max() - 1.0) < 1e-6 and np.allclose(lo + hi, 0.0, atol=1e-6)
    assert best.hints["size"] == tuple(tiny_library.entry(asset_id).size)
    # The yaw hint turned into a world yaw is the placement's (the chair has no mirror symmetry).
    err = math.degrees(
        abs(math.remainder(object_yaw(view, best.hints["yaw_deg"]) - math.radians(yaw_deg), 2 * math.pi))
    )
    assert err < 15.0 or asset_id == "tableCoffee" and abs(err - 180.0) < 15.0


def test_label_restricts_the_pool_and_no_match_ranks_everything(tiny_library, generator):
    assert set(generator.pool("couch")) == {"loungeSofa"}
    assert set(generator.pool("chair")) == {"chair", "chairRounded"}
    assert set(generator.pool(None)) == set(SUBSET) == set(generator.pool("spaceship"))
    view, _ = crop_of(tiny_library, "chair", (1.5, 1.5), 2.0)
    assert {a.hints["asset_id"] for a in generator.generate(view, "dining chair", 0)} == {"chair", "chairRounded"}


def test_structure_is_left_out_without_a_label():
    lib = AssetLibrary.default()
    gen = LibraryGenerator(lib)  # the pool needs no templates
    pool = gen.pool(None)
    assert "wallWindow" not in pool and "doorway" not in pool and "bedDouble" in pool
    assert gen.pool("window") == lib.find("window")  # a label still reaches structure


def test_occluded_instance_is_still_found(tiny_library, generator):
    # A box in front hides the lower half of the sofa.
    occluder = trimesh.creation.box((3.0, 0.3, 0.55))
    occluder.visual.vertex_colors = [90, 90, 200, 255]
    T_box = affine_from_rts(yaw_matrix(0.0), np.array([0.0, 1.7, -1.5 + 0.275]), 1.0)
    view, _ = crop_of(tiny_library, "loungeSofa", (0.0, 2.6), math.pi, occluder=(occluder, T_box))
    assert crop_query(view, generator.settings).occluded
    assert generator.generate(view, None, 0)[0].hints["asset_id"] == "loungeSofa"


# -- depth-lift -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "asset_id, centre, yaw_deg",
    [("chair", (1.0, 1.6), 200.0), ("loungeSofa", (-2.0, -1.0), 40.0), ("bedDouble", (2.2, -0.8), 95.0)],
)
def test_depth_lift_is_watertight_and_on_the_visible_surface(tiny_library, asset_id, centre, yaw_deg):
    view, T = crop_of(tiny_library, asset_id, centre, math.radians(yaw_deg))
    closed, n_front, coverage = lift_surface(view)
    assert closed.is_watertight and closed.is_winding_consistent and closed.volume > 0
    assert coverage > 0.95
    (asset,) = DepthLiftGenerator(tiny_library).generate(view, tiny_library.entry(asset_id).label, 0)
    lo, hi = asset.mesh.bounds
    assert abs((hi - lo).max() - 1.0) < 1e-6 and np.allclose(lo + hi, 0.0, atol=1e-6)
    assert asset.mesh.is_watertight and asset.hints["yaw_deg"] == 0.0
    world = asset.mesh.copy()
    world.apply_transform(asset.hints["T"])
    n = len(closed.vertices) // 2  # the visible surface's vertices come first, then their copies
    np.testing.assert_allclose(world.vertices[:n], closed.vertices[:n], atol=1e-6)
    front = trimesh.Trimesh(world.vertices, world.faces[:n_front], process=False)
    truth = tiny_library.load(asset_id)
    truth.apply_transform(T)
    d, _ = cKDTree(sample_surface(truth, 300_000).points).query(sample_surface(front, 5000).points)
    assert np.median(d) < 0.01
    # The visible side faces -Y: the camera is on the -Y side of the local frame.
    camera_local = np.linalg.solve(asset.hints["T"], np.r_[view.camera.center, 1.0])[:3]
    assert camera_local[1] < -0.5


def test_depth_lift_cuts_depth_discontinuities(tiny_library):
    # Two chairs, one behind the other, in a single mask: two separate closed bodies.
    a = (tiny_library.load("chair"), metric_T(tiny_library, "chair", (0.0, 1.5), math.pi))
    b = (tiny_library.load("chair"), metric_T(tiny_library, "chair", (0.35, 3.5), math.pi))
    rgb, depth, instance = render_pano([a, b])
    view = crop_instance(rgb, instance >= 0, depth, CROP, 0.1, 0.85)
    closed, _, _ = lift_surface(view)
    assert closed.is_watertight
    bodies = closed.split(only_watertight=False)
    near = [m for m in bodies if m.bounds[0][1] < 2.4]
    far = [m for m in bodies if m.bounds[0][1] > 2.4]
    assert near and far and all(m.bounds[1][1] < 2.6 for m in near)


def test_depth_lift_without_depth_says_what_to_do(tiny_library):
    import dataclasses

    view, _ = crop_of(tiny_library, "chair", (1.0, 1.6), 0.0)
    with pytest.raises(Pano3DError, match="needs depth"):
        DepthLiftGenerator().generate(dataclasses.replace(view, depth=None), "chair", 0)


# -- upload and the stage backends ----------------------------------------------------


def stage_state(tiny_library, names_assets: dict[str, str], assets: dict[str, str]) -> PipelineState:
    crops = {}
    for k, (name, asset_id) in enumerate(names_assets.items()):
        crops[name], _ = crop_of(tiny_library, asset_id, (1.0 + k, 1.5), 0.5)
    inputs = SceneInputs(
        Panorama(np.zeros((8, 16, 3), np.uint8)),
        [Instance(n, n.rsplit("_", 1)[0]) for n in names_assets],
        assets=assets,
    )
    state = PipelineState(inputs=inputs, crops=crops)
    state.objects = {n: ObjectResult(n, n.rsplit("_", 1)[0]) for n in names_assets}
    return state


def stage_context(tmp_path, tiny_library, cache_dir, **generate) -> StageContext:
    config = PipelineConfig.model_validate(
        {"generate": {"library": str(tiny_library.folder), "cache_dir": str(cache_dir), **generate}}
    )
    return StageContext("generate", config, tmp_path, None, lambda *a, **k: None, lambda: None)


def test_upload_uses_the_file_for_its_instance_and_fails_a_broken_one_alone(
    tiny_library, cache_dir, generator, tmp_path
):
    box = trimesh.creation.box((0.4, 2.0, 0.8))  # glTF axes: tall along +Y
    box.apply_translation((5.0, 1.0, -3.0))
    box.export(tmp_path / "sculpture_0.glb")
    (tmp_path / "crate_0.glb").write_bytes(b"glTF not really")
    state = stage_state(
        tiny_library,
        {"sculpture_0": "chair", "crate_0": "chair", "chair_0": "chairRounded"},
        {"sculpture_0": str(tmp_path / "sculpture_0.glb"), "crate_0": str(tmp_path / "crate_0.glb")},
    )
    out = generate_stage.upload(state, stage_context(tmp_path, tiny_library, cache_dir))
    objects = out["objects"]
    sculpture = objects["sculpture_0"].asset
    assert sculpture.source == "upload:sculpture_0.glb" and out["candidates"]["sculpture_0"] == [sculpture]
    np.testing.assert_allclose(sculpture.mesh.extents, [0.2, 0.4, 1.0], atol=1e-6)  # +Y up became +Z
    np.testing.assert_allclose(sculpture.mesh.bounds.sum(axis=0), 0.0, atol=1e-6)
    assert objects["crate_0"].status == "failed" and "crate_0.glb" in objects["crate_0"].error
    assert objects["chair_0"].asset.source.startswith("library:")  # no upload: the library


def test_uploaded_obj_axes_come_from_the_config(tmp_path):
    box = trimesh.creation.box((0.4, 0.6, 1.0))  # tall along +Z
    box.export(tmp_path / "thing.obj")
    (asset,) = UploadGenerator(tmp_path / "thing.obj", up="+z").generate(None, None, 0)
    np.testing.assert_allclose(asset.mesh.extents, [0.4, 0.6, 1.0], atol=1e-6)


def test_match_uploads_by_instance_name(tmp_path):
    for name in ("Chair_0.GLB", "sofa_1.obj", "notes.txt", "lamp_9.ply"):
        (tmp_path / name).write_bytes(b"")
    matched, unmatched = match_uploads(tmp_path, ["chair_0", "sofa_1", "bed_0"])
    assert matched == {"chair_0": str(tmp_path / "Chair_0.GLB"), "sofa_1": str(tmp_path / "sofa_1.obj")}
    assert unmatched == ["lamp_9.ply"]


def test_library_stage_ranks_within_the_labels_kind_and_never_substitutes_another(
    tiny_library, cache_dir, generator, tmp_path
):
    """A label the library has gets its own kind (after a depth-lift when the best
    score is under lift_below = 1). A label the size table knows and the library lacks
    (a filing cabinet) gets a proxy: the depth-lift of its crop's depth, then a box at
    its typical size coloured from the crop; no depth, the box alone. Only a label
    nothing knows is ranked against the whole library."""
    names = {"sofa_0": "loungeSofa", "filing_cabinet_0": "chair", "gizmo_0": "chair"}
    state = stage_state(tiny_library, names, {})
    out = generate_stage.library(state, stage_context(tmp_path, tiny_library, cache_dir, lift_below=1.0))
    found = out["candidates"]
    assert [a.source for a in found["sofa_0"]][:2] == ["depth-lift", "library:loungeSofa"]
    assert all(a.source.startswith("library:") for a in found["sofa_0"][1:])
    assert out["objects"]["sofa_0"].asset is found["sofa_0"][0]
    assert [a.source for a in found["filing_cabinet_0"]] == ["depth-lift", "proxy:box"]
    assert found["gizmo_0"][0].source == "depth-lift" and found["gizmo_0"][1].source.startswith("library:")
    state = stage_state(tiny_library, names, {})
    state.crops = {n: dataclasses.replace(v, depth=None) for n, v in state.crops.items()}
    out = generate_stage.library(state, stage_context(tmp_path, tiny_library, cache_dir, lift_below=1.0))
    assert [a.source for a in out["candidates"]["filing_cabinet_0"]] == ["proxy:box"]
    assert out["candidates"]["gizmo_0"][0].source.startswith("library:")
    assert out["candidates"]["sofa_0"][0].hints["asset_id"] == "loungeSofa"


def test_the_box_proxy_has_the_labels_proportions_and_the_crops_colours(tiny_library):
    from pipeline.generators.proxy import box_proxy

    view, _ = crop_of(tiny_library, "chair", (1.0, 1.5), 0.5)
    size = typical_size("filing cabinet")
    asset = box_proxy(view, size)
    mesh = asset.mesh
    np.testing.assert_allclose(mesh.extents, size / size.max(), atol=1e-9)
    assert mesh.is_watertight and asset.hints["size"] == pytest.approx(tuple(size)) and asset.score == 0.0
    alpha = view.rgba[..., 3] > 127
    front = np.isclose(mesh.vertices[:, 1], mesh.vertices[:, 1].min())
    shown = mesh.visual.vertex_colors[front, :3].astype(float).mean(axis=0)
    assert np.abs(shown - view.rgba[alpha][:, :3].astype(float).mean(axis=0)).max() < 40


def test_generate_backends_are_registered_and_library_is_the_default():
    names = {b.name for b in registry.backends("generate")}
    assert {"library", "depth-lift", "upload", "library-label"} <= names
    assert PipelineConfig().generate.backend == "library" and PipelineConfig().generate.top_k == 1


# -- top-k placement ------------------------------------------------------------------


def test_top_k_keeps_the_candidate_whose_silhouette_fits(tiny_library):
    view, T = crop_of(tiny_library, "chairRounded", (1.2, 2.0), 1.0)
    right = Asset("library:chairRounded", mesh=tiny_library.load("chairRounded"))
    wrong = Asset("library:tableCoffee", mesh=tiny_library.load("tableCoffee"))
    assert placement_iou(right.mesh, T, view) > 0.8 > placement_iou(wrong.mesh, T, view)
    obj = ObjectResult("chair_0", "chair", asset=wrong)
    align_top_k(obj, [wrong, right], 2, view, lambda o: o.place("align", T))
    assert obj.asset is right and obj.status == "placed" and len(obj.history) == 1
    assert obj.history[0].score["candidate_iou"] > 0.8


# -- depth relief -----------------------------------------------------------------------

KITCHEN = ("kitchenSink", "kitchenCabinet", "kitchenStove")


@pytest.fixture(scope="module")
def kitchen_library(tmp_path_factory) -> AssetLibrary:
    """Three kitchen units of one size and silhouette: a sink, a plain cabinet, a stove."""
    return library_of(KITCHEN, tmp_path_factory.mktemp("kitchen"))


def test_relief_maps_are_scale_free_and_compare_offset_free():
    from pipeline.generators.appearance import relief
    from pipeline.generators.retrieval import relief_similarity

    mask = np.zeros((64, 64), bool)
    mask[8:56, 8:56] = True
    ramp = np.tile(np.linspace(2.0, 3.0, 64, dtype=np.float32), (64, 1))  # a plane receding to the right
    rel, cover = relief(ramp, mask, (8, 8, 48), 1.0, 8)
    rel10, _ = relief(10 * ramp, mask, (8, 8, 48), 10.0, 8)  # same shape ten times larger
    np.testing.assert_allclose(rel, rel10, atol=1e-5)
    assert rel[:, 0].mean() < 0 < rel[:, -1].mean() and (cover > 0.99).all()
    assert relief_similarity(rel + 0.2, cover, rel, cover) == pytest.approx(1.0)  # a shifted median is no difference
    flat = np.zeros_like(rel)
    assert relief_similarity(flat, cover, rel, cover) < 0.6


def test_depth_relief_tells_a_sink_from_a_cabinet_and_its_front_from_its_back(kitchen_library, tmp_path):
    # Seen from above the sink's basin is a hollow in the crop depth; in the unlit albedo
    # templates it has the counter's colour and the same outline as the plain cabinet.
    gen = LibraryGenerator(kitchen_library, cache_dir=tmp_path)
    view, _ = crop_of(kitchen_library, "kitchenSink", (1.2, 1.0), math.radians(200.0))
    found = gen.rank(view, list(KITCHEN))
    assert found[0].asset_id == "kitchenSink"
    err = math.degrees(abs(math.remainder(object_yaw(view, found[0].yaw_deg) - math.radians(200.0), 2 * math.pi)))
    assert err < 20.0
    # Without depth nothing measures the basin: the sink's lead, if any, shrinks.
    import dataclasses

    flat = gen.rank(dataclasses.replace(view, depth=None), list(KITCHEN))
    lead = {m.asset_id: m.score for m in found}
    lead_flat = {m.asset_id: m.score for m in flat}
    assert (lead["kitchenSink"] / lead["kitchenCabinet"]) > (lead_flat["kitchenSink"] / lead_flat["kitchenCabinet"])


# -- metric cues: elevation, height, placement ---------------------------------------

SHELVES = ("bookcaseOpenLow", "kitchenCabinetUpper")


@pytest.fixture(scope="module")
def shelf_library(tmp_path_factory) -> AssetLibrary:
    """A low shelving unit that stands on the floor and a wall cabinet of its size and outline."""
    return library_of(SHELVES, tmp_path_factory.mktemp("shelves"))


def raised_crop(lib, asset_id, centre, yaw, lift: float, camera_height: float | None = 1.5, occluder=None):
    """crop_of with the asset `lift` metres above the floor and the camera height passed on."""
    T = metric_T(lib, asset_id, centre, yaw)
    T[2, 3] += lift
    parts = [(lib.load(asset_id), T)] + ([occluder] if occluder is not None else [])
    rgb, depth, instance = render_pano(parts)
    return crop_instance(rgb, instance == 0, depth, CROP, 0.1, 0.85, camera_height)


@pytest.mark.parametrize("asset_id, lift", [("bookcaseOpenLow", 0.0), ("kitchenCabinetUpper", 1.1)])
def test_query_measures_elevation_and_height_from_depth_and_camera_height(shelf_library, asset_id, lift):
    view = raised_crop(shelf_library, asset_id, (0.4, 2.2), math.radians(170.0), lift)
    assert view.camera_height == 1.5
    q = crop_query(view, TemplateSettings())
    assert q.elevation_m == pytest.approx(lift, abs=0.03)
    assert q.height_m == pytest.approx(shelf_library.entry(asset_id).size[2], rel=0.05)
    # Without the camera height there is no floor to measure from, and no depth keeps none.
    unknown = crop_query(
        raised_crop(shelf_library, asset_id, (0.4, 2.2), math.radians(170.0), lift, None), TemplateSettings()
    )
    assert unknown.elevation_m is None and unknown.height_m is None
    rgb, _, instance = render_pano([(shelf_library.load(asset_id), metric_T(shelf_library, asset_id, (0.4, 2.2), 0.0))])
    assert crop_instance(rgb, instance == 0, None, CROP, 0.1, 0.85, 1.5).camera_height is None


@pytest.mark.parametrize("asset_id", ["bookcaseOpenLow", "lampRoundFloor"])
def test_a_hidden_bottom_leaves_elevation_unknown(tmp_path, asset_id):
    # A low box in front hides the shelf's lower half, or only the foot of the lamp's
    # pole: most of the lamp's outline is free, its bottom is not.
    lib = library_of((asset_id,), tmp_path)
    occluder = trimesh.creation.box((2.0, 0.2, 0.5))
    occluder.visual.vertex_colors = [90, 90, 200, 255]
    box = (occluder, affine_from_rts(yaw_matrix(0.0), np.array([0.4, 1.6, -1.5 + 0.25]), 1.0))
    view = raised_crop(lib, asset_id, (0.4, 2.2), math.radians(170.0), 0.0, occluder=box)
    q = crop_query(view, TemplateSettings())
    assert q.elevation_m is None and q.height_m is None
    free = crop_query(raised_crop(lib, asset_id, (0.4, 2.2), math.radians(170.0), 0.0), TemplateSettings())
    assert free.elevation_m == pytest.approx(0.0, abs=0.03)


@pytest.mark.parametrize("asset_id, lift", [("bookcaseOpenLow", 0.0), ("kitchenCabinetUpper", 1.1)])
def test_placement_tells_a_wall_cabinet_from_a_floor_shelf(shelf_library, tmp_path, asset_id, lift):
    from pipeline.generators.retrieval import placement_similarity

    gen = LibraryGenerator(shelf_library, cache_dir=tmp_path)
    view = raised_crop(shelf_library, asset_id, (-0.6, 2.0), math.radians(160.0), lift)
    found = gen.rank(view, list(SHELVES))
    assert found[0].asset_id == asset_id
    other = found[1].asset_id
    # The factor is what separates them: without the floor both would score alike.
    blind = {m.asset_id: m.score for m in gen.rank(dataclasses.replace(view, camera_height=None), list(SHELVES))}
    lead = {m.asset_id: m.score for m in found}
    assert lead[asset_id] / lead[other] > blind[asset_id] / blind[other]
    # Hanging, standing, either: a bottom on the floor rules out hanging, a raised one
    # (a stand, or a bottom hidden by something barely in front) only argues against standing.
    codes = np.array([1.0, -1.0, 0.0])
    assert placement_similarity(codes, 0.0).tolist() == pytest.approx([0.3, 1.0, 1.0])
    assert placement_similarity(codes, 1.0).tolist() == pytest.approx([1.0, 0.6, 1.0])
    assert placement_similarity(codes, 0.2).tolist() == pytest.approx([0.65, 0.8, 1.0])
    assert placement_similarity(codes, None).tolist() == [1.0, 1.0, 1.0]


# -- room context ---------------------------------------------------------------------


def test_room_belief_leaves_each_object_out_and_weighs_votes_by_score():
    from pipeline.generators.context import ROOM_PRIOR, leave_one_out, room_votes

    rooms = ("bathroom", "bedroom", "kitchen")
    votes = {
        "toilet_0": room_votes(("bathroom",), 0.8),
        "sink_0": room_votes(("bathroom", "kitchen"), 0.6),
        "bed_0": room_votes(("bedroom",), 0.2),
    }
    assert votes["sink_0"] == {"bathroom": 0.3, "kitchen": 0.3}
    beliefs = leave_one_out(votes, rooms)
    toilet = beliefs["toilet_0"].probabilities  # the sink and the bed, not its own vote
    total = 3 * ROOM_PRIOR + 0.6 + 0.2
    assert toilet == pytest.approx(
        {
            "bathroom": (ROOM_PRIOR + 0.3) / total,
            "bedroom": (ROOM_PRIOR + 0.2) / total,
            "kitchen": (ROOM_PRIOR + 0.3) / total,
        }
    )
    assert max(beliefs["bed_0"].probabilities, key=beliefs["bed_0"].probabilities.get) == "bathroom"
    alone = leave_one_out({"chair_0": room_votes(("office",), 0.9)}, rooms)["chair_0"].probabilities
    assert alone == pytest.approx({r: 1 / 3 for r in rooms})  # nobody else: no opinion


def test_context_factor_is_one_in_the_likely_room_and_the_floor_in_none():
    from pipeline.generators.context import CONTEXT_FLOOR, RoomBelief, known_room

    belief = RoomBelief({"bathroom": 0.6, "living room": 0.3, "bedroom": 0.1})
    assert belief.factor(("bathroom",)) == 1.0
    assert belief.factor(("living room", "bathroom")) == 1.0  # its most likely room counts
    assert belief.factor(("living room",)) == pytest.approx(CONTEXT_FLOOR + (1 - CONTEXT_FLOOR) * 0.5)
    assert belief.factor(()) == 1.0  # an asset that names no room type
    certain = known_room(("bathroom", "kitchen"), " Kitchen ")
    assert certain.factor(("bathroom",)) == CONTEXT_FLOOR and certain.factor(("kitchen",)) == 1.0
    assert known_room(("living room",), "Living  Room").factor(("living room",)) == 1.0
    with pytest.raises(Pano3DError, match="not a room type.*bathroom, kitchen"):
        known_room(("bathroom", "kitchen"), "garage")
    with pytest.raises(Pano3DError, match="entries list none"):
        known_room((), "kitchen")


def test_the_config_checks_a_room_of_the_shipped_library():
    from pipeline.config import config_from_dict

    assert config_from_dict({"generate": {"room": " Living  Room "}}).generate.room == "living room"
    assert config_from_dict({"generate": {"room": "dining_room"}}).generate.room == "dining room"
    with pytest.raises(Pano3DError, match="generate.room='garage' is not a room type.*bathroom, bedroom"):
        config_from_dict({"generate": {"room": "garage"}})


CONTEXT_LIBRARY = ("tableCoffeeGlass", "bathtub", "toilet", "loungeSofa", "bedDouble")


@pytest.fixture(scope="module")
def context_library(tmp_path_factory) -> AssetLibrary:
    """A glass coffee table (living room) and a bathtub (bathroom): look-alike outlines."""
    return library_of(CONTEXT_LIBRARY, tmp_path_factory.mktemp("context"))


def unlabelled_state(library, crops_of: dict[str, str]) -> PipelineState:
    """A stage state of shipped assets' crops whose labels ("thing") match no asset."""
    shipped = AssetLibrary.default()
    crops = {
        name: crop_of(shipped, asset_id, (1.0 + k, 1.5), 0.5)[0] for k, (name, asset_id) in enumerate(crops_of.items())
    }
    inputs = SceneInputs(Panorama(np.zeros((8, 16, 3), np.uint8)), [Instance(n, "thing") for n in crops_of])
    state = PipelineState(inputs=inputs, crops=crops)
    state.objects = {n: ObjectResult(n, "thing") for n in crops_of}
    return state


def test_a_known_room_decides_between_look_alikes(context_library, cache_dir, tmp_path):
    """A dining table (not in the library) is nearer the glass coffee table than the bathtub
    by appearance; in a bathroom the bathtub comes first, and scores stay appearance scores."""

    def first(**generate):
        state = unlabelled_state(context_library, {"table_0": "tableGlass"})
        out = generate_stage.library(
            state, stage_context(tmp_path, context_library, cache_dir, lift_below=0.0, **generate)
        )
        return [(a.hints["asset_id"], a.score) for a in out["candidates"]["table_0"]]

    plain = first(context=False)
    assert plain[0][0] == "tableCoffeeGlass"
    assert first(room="living room") == plain
    in_bathroom = first(room="bathroom")
    assert in_bathroom[0][0] == "bathtub" and dict(in_bathroom)["bathtub"] == pytest.approx(dict(plain)["bathtub"])
    with pytest.raises(Pano3DError, match="generate.room='garage' is not a room type"):  # before any ranking
        generate_stage.library(
            unlabelled_state(context_library, {"table_0": "tableGlass"}),
            stage_context(tmp_path, context_library, cache_dir, room="garage"),
        )


def test_the_other_objects_point_to_the_room(context_library, cache_dir, tmp_path):
    """With a toilet beside it and no room given, the dining-table crop is read as
    bathroom furniture; each object's belief leaves its own vote out."""
    from pipeline.stages.generate import library_generator, room_beliefs

    state = unlabelled_state(context_library, {"table_0": "tableGlass", "toilet_0": "toilet", "toilet_1": "toilet"})
    ctx = stage_context(tmp_path, context_library, cache_dir, lift_below=0.0)
    out = generate_stage.library(state, ctx)
    assert [a.hints["asset_id"] for a in out["candidates"]["table_0"]][0] == "bathtub"
    assert out["objects"]["toilet_0"].asset.hints["asset_id"] == "toilet"
    gen = library_generator(str(context_library.folder), str(cache_dir), 3)
    ranked = {n: gen.matches(v, None) for n, v in state.crops.items()}
    beliefs = room_beliefs(gen, ranked)
    table = beliefs["table_0"].probabilities
    assert max(table, key=table.get) == "bathroom"


def test_the_two_passes_report_progress_forward(context_library, cache_dir, tmp_path):
    from pipeline.stages.generate import RANK_SHARE

    seen = []
    state = unlabelled_state(context_library, {"table_0": "tableGlass", "toilet_0": "toilet"})
    ctx = dataclasses.replace(
        stage_context(tmp_path, context_library, cache_dir),
        report=lambda f, name, k, n: seen.append((round(f, 6), name)),
    )
    generate_stage.library(state, ctx)
    assert seen == [
        (0.0, "table_0"),
        (RANK_SHARE / 2, "toilet_0"),
        (RANK_SHARE, "table_0"),
        (RANK_SHARE + (1 - RANK_SHARE) / 2, "toilet_0"),
    ]


def test_generator_bench_runs_rooms_as_the_stage_and_never_offers_the_removed_asset(tmp_path):
    """bench/generator_bench.py on two real rendered rooms and a library of their assets."""
    import importlib.util

    from pipeline.cli import main
    from pipeline.config import CropConfig

    spec = importlib.util.spec_from_file_location(
        "generator_bench", Path(__file__).parents[1] / "bench" / "generator_bench.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rooms = tmp_path / "rooms"
    assert main(["synth", "--count", "2", "--seed", "21", "--objects", "4", "--jobs", "1", "--out", str(rooms)]) == 0
    items = [item for scene in sorted(rooms.glob("scene_*")) for item in bench.instance_views(scene, CropConfig())[0]]
    lib_dir = tmp_path / "library"
    lib_dir.mkdir()
    library = library_of(sorted({inst["asset"] for inst, _ in items}), lib_dir)
    gen = LibraryGenerator(library, cache_dir=tmp_path / "cache")
    rows: list[dict] = []
    result = bench.measure(gen, items, True, 0.2, rows)
    assert result["objects"] == len(items) == len(rows) >= 4
    assert 0.0 <= result["category_removed"] <= 1.0 and result["seconds_median"] > 0
    for row in rows:
        assert row["chosen_removed"] != row["asset"]
        assert row["asset"] not in [m[0] for m in row["removed"]]
        assert row["present"][0][0] in library.ids()
    plain = bench.measure(gen, items, True, 0.2, use_context=False)
    assert plain["objects"] == result["objects"]
    # an object whose best match is another asset still has its own asset lower down
    scene = [(inst, view) for inst, view in items if inst["scene"] == items[0][0]["scene"]]
    ranked = {inst["name"]: gen.matches(view, None) for inst, view in scene}
    inst = scene[0][0]
    right = next(m for m in ranked[inst["name"]] if m.asset_id == inst["asset"])
    others = [m for m in ranked[inst["name"]] if m is not right]
    ranked[inst["name"]] = [others[0], right] + others[1:]
    without = bench.rankings_without(gen, scene, ranked, inst["asset"], inst["name"])
    assert inst["asset"] not in [m.asset_id for m in without[inst["name"]]]


def test_occlusion_correlation_is_scipys_valid_correlation():
    from scipy.signal import correlate

    from pipeline.generators.occlusion import correlate_valid

    rng = np.random.default_rng(3)
    image, kernel = rng.random((37, 29), dtype=np.float32), rng.random((16, 16), dtype=np.float32)
    ours = correlate_valid(image, kernel)
    assert ours.shape == (22, 14) and ours.dtype == np.float32
    np.testing.assert_allclose(ours, correlate(image, kernel, mode="valid"), rtol=1e-5)
