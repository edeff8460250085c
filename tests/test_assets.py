"""Asset library: the shipped Kenney catalogue, loading in the local frame, user folders, errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from pipeline.assets import AssetLibrary, load_mesh_file, normalize_to_local_frame
from pipeline.assets.catalogue import read_catalogue
from pipeline.errors import Pano3DError
from pipeline.synth.room_types import ROOM_TYPES

DATA = Path(__file__).resolve().parents[1] / "pipeline" / "assets" / "data" / "kenney"
CATEGORIES = {
    "bed",
    "seating",
    "table",
    "storage",
    "lamp",
    "appliance",
    "bathroom",
    "kitchen",
    "decor",
    "plant",
    "electronics",
    "structure",
}


@pytest.fixture(scope="module")
def lib():
    return AssetLibrary.default()


@pytest.fixture(scope="module")
def meshes(lib):
    return {i: lib.load(i) for i in lib.ids()}


def test_shipped_library_is_the_140_kenney_models_with_license(lib):
    stems = sorted(p.stem for p in DATA.glob("*.glb"))
    assert len(stems) == 140 and sorted(lib.ids()) == stems
    assert "Kenney" in (DATA / "License.txt").read_text() and "CC0" in lib.catalogue.license
    assert sum(p.stat().st_size for p in DATA.iterdir()) < 5e6


def test_catalogue_schema(lib):
    read_catalogue(DATA)  # validates
    label_of_phrase = {}
    for i in lib.ids():
        e = lib.entry(i)
        assert e.id == i and e.file == f"{i}.glb"
        assert e.category in CATEGORIES and set(e.rooms) <= set(ROOM_TYPES) and e.rooms
        assert (e.up, e.front) == ("+y", "+z")
        assert e.label == e.label.strip().lower() and e.label.replace(" ", "").isalpha()
        for phrase in (e.label, *e.synonyms):
            # one phrase, one label: prompts and find() must not be ambiguous
            assert label_of_phrase.setdefault(phrase, e.label) == e.label, phrase
        if e.category == "structure":
            assert not e.furniture


def test_every_asset_loads_in_the_local_frame_with_colours(meshes):
    for i, m in meshes.items():
        lo, hi = m.bounds
        assert abs((hi - lo).max() - 1.0) < 1e-6, i
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-6, err_msg=i)
        assert m.visual.kind == "vertex" and len(m.visual.vertex_colors) == len(m.vertices), i
        rgb = np.unique(m.visual.vertex_colors[:, :3], axis=0)
        assert any(len(set(c)) > 1 or c[0] not in (0, 255) for c in rgb.tolist()), f"{i}: only black/white"


def test_local_extents_match_catalogue_proportions(lib, meshes):
    # The catalogue's (width, depth, height) came from the glTF (x, z, y) extents, so this
    # checks that loading turned glTF +Y into +Z and kept X as width.
    for i, m in meshes.items():
        size = np.array(lib.entry(i).size)
        np.testing.assert_allclose(m.extents / m.extents.max(), size / size.max(), atol=0.01, err_msg=i)


def test_kenney_material_colours_survive(meshes):
    colours = {tuple(c) for c in meshes["bedDouble"].visual.vertex_colors.tolist()}
    assert (241, 94, 87, 255) in colours and (248, 255, 255, 255) in colours  # the red blanket, white sheets


BACKED = [
    "chair",
    "chairDesk",
    "chairRounded",
    "bench",
    "bedDouble",
    "bedSingle",
    "loungeSofa",
    "loungeChair",
    "loungeDesignSofa",
    "loungeChairRelax",
    "toilet",
    "toiletSquare",
    "laptop",
    "bathroomSink",
]


@pytest.mark.parametrize("asset_id", BACKED)
def test_front_faces_minus_y(meshes, asset_id):
    # Backrests, headboards, toilet tanks, laptop screens: the tallest part is at the back (+Y).
    v = np.asarray(meshes[asset_id].vertices)
    top = v[:, 2] > v[:, 2].max() - 0.1 * np.ptp(v[:, 2])
    assert v[top, 1].mean() > 0.05


HEIGHTS = {  # label: plausible real height range in metres
    "bed": (0.5, 1.3),
    "single bed": (0.5, 1.3),
    "dining chair": (0.75, 1.1),
    "office chair": (0.9, 1.3),
    "sofa": (0.7, 1.0),
    "armchair": (0.7, 1.1),
    "dining table": (0.68, 0.8),
    "coffee table": (0.3, 0.5),
    "desk": (0.65, 0.8),
    "nightstand": (0.4, 0.7),
    "wardrobe": (1.7, 2.3),
    "bookcase": (1.0, 2.2),
    "fridge": (1.4, 2.0),
    "toilet": (0.6, 0.9),
    "kitchen cabinet": (0.8, 0.95),
    "floor lamp": (1.3, 1.9),
    "television": (0.35, 0.9),
    "tv cabinet": (0.4, 0.7),
    "bathtub": (0.45, 0.7),
    "door": (1.9, 2.2),
}


def test_sizes_plausible(lib):
    seen = set()
    for i in lib.ids():
        e = lib.entry(i)
        assert all(0.01 <= s <= 4.0 for s in e.size), i
        assert e.size_min[0] >= 0.7 * e.size[0] and e.size_max[0] <= 1.3 * e.size[0], i
        if e.label in HEIGHTS:
            lo, hi = HEIGHTS[e.label]
            assert lo <= e.size[2] <= hi, (i, e.size)
            seen.add(e.label)
    assert seen == set(HEIGHTS)
    w, d, _ = lib.entry("bedDouble").size
    assert 1.4 <= w <= 1.9 and 1.8 <= d <= 2.2


def test_metric_scale_and_load_metric(lib):
    m = lib.load_metric("bedDouble")
    np.testing.assert_allclose(m.extents, lib.entry("bedDouble").size, atol=1e-9)
    np.testing.assert_allclose(m.bounds.mean(axis=0), 0.0, atol=1e-9)
    rug = lib.metric_scale("rugRound")
    assert np.all(np.isfinite(rug)) and np.all(rug > 0)


def test_find_is_case_and_hyphen_insensitive(lib):
    assert set(lib.find("Couch")) == {"loungeSofa", "loungeDesignSofa"}
    assert lib.find("SOFA") == lib.find("couch")
    assert set(lib.find("bedside-table")) == {"cabinetBed", "cabinetBedDrawer", "cabinetBedDrawerTable"}
    assert set(lib.find("TV")) == {"televisionModern", "televisionVintage"}
    assert lib.find("double bed") == ["bedDouble"]
    assert lib.find("unicorn") == []


def test_unknown_id_suggests_close_ones(lib):
    with pytest.raises(Pano3DError, match="bedDouble"):
        lib.entry("bedDoubel")


def test_cache_returns_independent_copies(lib):
    a = lib.load("chair")
    a.apply_translation([5.0, 0.0, 0.0])
    b = lib.load("chair")
    assert b is not a and abs(b.bounds.mean(axis=0)).max() < 1e-6


def test_normalize_to_local_frame_axes():
    # A glTF-style box: 0.2 wide (x), 0.6 tall (y), 0.4 deep (z), with its front at +z.
    mesh = trimesh.creation.box(extents=(0.2, 0.6, 0.4))
    mesh.apply_translation([1.0, 2.0, 3.0])
    local = normalize_to_local_frame(mesh, up="y", front="+z")
    np.testing.assert_allclose(local.extents, [0.2 / 0.6, 0.4 / 0.6, 1.0], atol=1e-12)
    # glTF (x, y, z) -> local (x, -z, y): the +z corner goes to -Y, the +y one to +Z.
    triangle = trimesh.Trimesh([[0, 0, 1], [0, 1, 0], [1, 0, 0]], [[0, 1, 2]], process=False)
    v = normalize_to_local_frame(triangle, up="y").vertices
    assert v[0, 1] == v[:, 1].min() and v[1, 2] == v[:, 2].max() and v[2, 0] == v[:, 0].max()
    z_up = normalize_to_local_frame(mesh, up="z")  # default front -y: no rotation
    np.testing.assert_allclose(z_up.extents, [0.2 / 0.6, 1.0, 0.4 / 0.6], atol=1e-12)
    with pytest.raises(Pano3DError, match="parallel"):
        normalize_to_local_frame(mesh, up="y", front="-y")


def _write_catalogue(folder: Path, assets: list[dict]) -> None:
    doc = {"format": "pano3d-asset-catalogue", "version": 1, "name": "test", "assets": assets}
    (folder / "catalogue.json").write_text(json.dumps(doc))


def _entry(asset_id, file, label, size, **extra):
    size = list(size)
    return {
        "id": asset_id,
        "file": file,
        "label": label,
        "category": "seating",
        "placement": "floor",
        "size": size,
        "size_min": [s * 0.8 for s in size],
        "size_max": [s * 1.2 for s in size],
        **extra,
    }


@pytest.fixture
def user_folder(tmp_path):
    # A red stool as Z-up GLB, a textured + a plain part in one GLB, a blue OBJ, a green PLY.
    stool = trimesh.creation.box(extents=(0.4, 0.4, 0.6))
    stool.visual.face_colors = [200, 30, 30, 255]
    trimesh.Scene(stool).export(tmp_path / "stool.glb")

    board = trimesh.creation.box(extents=(1.0, 0.1, 0.5))
    board.visual = TextureVisuals(
        uv=np.random.default_rng(0).random((len(board.vertices), 2)),
        material=PBRMaterial(baseColorTexture=Image.new("RGB", (8, 8), (10, 200, 10))),
    )
    leg = trimesh.creation.box(extents=(0.1, 0.1, 0.5))
    leg.apply_translation([0, 0, -0.5])
    leg.visual.face_colors = [0, 0, 250, 255]
    trimesh.Scene([board, leg]).export(tmp_path / "sign.glb")

    crate = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    crate.visual.face_colors = [20, 20, 220, 255]
    crate.export(tmp_path / "crate.obj")
    ball = trimesh.creation.icosphere(subdivisions=2)
    ball.visual.vertex_colors = [30, 180, 30, 255]
    ball.export(tmp_path / "ball.ply")

    _write_catalogue(
        tmp_path,
        [
            _entry("stool", "stool.glb", "Stool", (0.4, 0.4, 0.6), up="+z", front="-y", synonyms=["Tabouret"]),
            _entry("sign", "sign.glb", "sign", (1.0, 0.1, 1.0), up="+z", front="-y"),
            _entry("crate", "crate.obj", "crate", (0.5, 0.5, 0.5), up="+z", front="-y"),
            _entry("ball", "ball.ply", "ball", (0.3, 0.3, 0.3), up="+z", front="-y"),
        ],
    )
    return tmp_path


def test_from_folder(user_folder):
    lib = AssetLibrary.from_folder(user_folder)
    assert lib.ids() == ["stool", "sign", "crate", "ball"]
    assert lib.find("tabouret") == ["stool"] and lib.entry("stool").label == "stool"
    stool = lib.load("stool")
    np.testing.assert_allclose(stool.extents, [0.4 / 0.6, 0.4 / 0.6, 1.0], atol=1e-9)
    assert {tuple(c) for c in stool.visual.vertex_colors.tolist()} == {(200, 30, 30, 255)}
    np.testing.assert_allclose(lib.load_metric("stool").extents, [0.4, 0.4, 0.6], atol=1e-9)
    assert {tuple(c) for c in lib.load("crate").visual.vertex_colors[:, :3].tolist()} == {(20, 20, 220)}
    assert {tuple(c) for c in lib.load("ball").visual.vertex_colors[:, :3].tolist()} == {(30, 180, 30)}


def test_cache_is_bounded(user_folder):
    lib = AssetLibrary.from_folder(user_folder, cache_size=2)
    extents = [lib.load(i).extents for i in lib.ids()] + [lib.load(i).extents for i in lib.ids()]
    assert len(lib._cache) == 2
    np.testing.assert_allclose(extents[:4], extents[4:])


def test_textures_survive_as_an_atlas(user_folder):
    sign = AssetLibrary.from_folder(user_folder).load("sign")
    assert isinstance(sign.visual, TextureVisuals)
    atlas = np.asarray(sign.visual.material.baseColorTexture.convert("RGB")).reshape(-1, 3)
    colours = {tuple(c) for c in atlas.tolist()}
    assert (10, 200, 10) in colours and (0, 0, 250) in colours
    sampled = sign.visual.to_color().vertex_colors[:, :3]
    blue, green = (sampled == [0, 0, 250]).all(axis=1), (sampled == [10, 200, 10]).all(axis=1)
    assert blue.sum() == 8 and green.sum() == len(sampled) - 8  # the leg's 8 vertices, the board's


def test_bad_catalogue_entries_are_explained(user_folder):
    doc = json.loads((user_folder / "catalogue.json").read_text())
    doc["assets"][0]["placement"] = "hanging"
    (user_folder / "catalogue.json").write_text(json.dumps(doc))
    with pytest.raises(Pano3DError, match="placement"):
        AssetLibrary.from_folder(user_folder)
    doc["assets"][0]["placement"] = "floor"
    doc["assets"][0]["file"] = "missing.glb"
    (user_folder / "catalogue.json").write_text(json.dumps(doc))
    with pytest.raises(Pano3DError, match="missing.glb"):
        AssetLibrary.from_folder(user_folder)
    with pytest.raises(Pano3DError, match="catalogue.json"):
        AssetLibrary.from_folder(user_folder / "nowhere")


def test_broken_mesh_files_give_clear_errors(tmp_path):
    (tmp_path / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(Pano3DError, match="broken.glb: could not be read as GLB"):
        load_mesh_file(tmp_path / "broken.glb")
    with pytest.raises(Pano3DError, match="does not exist"):
        load_mesh_file(tmp_path / "absent.obj")
    (tmp_path / "model.fbx").write_bytes(b"x")
    with pytest.raises(Pano3DError, match="unsupported mesh format"):
        load_mesh_file(tmp_path / "model.fbx")
    trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export(tmp_path / "splat.ply")
    with pytest.raises(Pano3DError, match="no triangles"):
        load_mesh_file(tmp_path / "splat.ply")
