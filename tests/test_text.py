"""Prompt -> room type and object counts (pipeline.synth.text)."""

import pytest

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.synth.text import layout_from_text

CASES = [
    # prompt, room type, objects, unknown words
    (
        "a cozy bedroom with a double bed, two nightstands and a floor lamp",
        "bedroom",
        [("bed", 1), ("nightstand", 2), ("floor lamp", 1)],
        [],
    ),
    (
        "a living room with a sofa, a coffee table, a tv and two armchairs",
        "living room",
        [("sofa", 1), ("coffee table", 1), ("television", 1), ("armchair", 2)],
        [],
    ),
    ("A bright living room with a couch and a television", "living room", [("sofa", 1), ("television", 1)], []),
    ("a bedroom with a bed and a pair of bedside tables", "bedroom", [("bed", 1), ("nightstand", 2)], []),
    ("bedroom: queen bed, 2 night stands, wardrobe", "bedroom", [("bed", 1), ("nightstand", 2), ("wardrobe", 1)], []),
    (
        "an office with two desks, two office chairs and a bookshelf",
        "office",
        [("desk", 2), ("office chair", 2), ("bookcase", 1)],
        [],
    ),
    (
        "a home office with a desk, a swivel chair, a monitor and a laptop",
        "office",
        [("desk", 1), ("office chair", 1), ("computer monitor", 1), ("laptop", 1)],
        [],
    ),
    ("a dining room with a dining table and six chairs", "dining room", [("dining table", 1), ("dining chair", 6)], []),
    ("a round table with four chairs", "dining room", [("round table", 1), ("dining chair", 4)], []),
    (
        "a modern kitchen with a fridge, a stove, a kitchen sink and a microwave",
        "kitchen",
        [("fridge", 1), ("stove", 1), ("kitchen sink", 1), ("microwave", 1)],
        [],
    ),
    (
        "a kitchen with a refrigerator, an oven and three bar stools",
        "kitchen",
        [("fridge", 1), ("stove", 1), ("bar stool", 3)],
        [],
    ),
    (
        "a bathroom with a toilet, a washbasin, a bath tub and a mirror",
        "bathroom",
        [("toilet", 1), ("sink", 1), ("bathtub", 1), ("mirror", 1)],
        [],
    ),
    (
        "a toilet, a shower and a washing machine",
        "bathroom",
        [("toilet", 1), ("shower", 1), ("washing machine", 1)],
        [],
    ),
    ("twelve dining chairs around a long table", "dining room", [("dining chair", 12), ("dining table", 1)], []),
    ("a kid's room with bunk beds and a rug", "bedroom", [("bunk bed", 2), ("rug", 1)], []),
    ("twin beds and a nightstand", "bedroom", [("single bed", 2), ("nightstand", 1)], []),
    ("a lounge with an L-shaped sofa and cushions", "living room", [("corner sofa", 1), ("cushion", 2)], []),
    ("a living room with a piano, a sofa and an aquarium", "living room", [("sofa", 1)], ["piano", "aquarium"]),
    ("a room with a sofa and no tv", "living room", [("sofa", 1)], []),
    ("a bedroom with a bed and a window", "bedroom", [("bed", 1)], ["window"]),
    ("a chair, another chair and 2 more chairs", "dining room", [("dining chair", 4)], []),
    (
        "a study with a desk, a desk lamp and a dozen books",
        "office",
        [("desk", 1), ("table lamp", 1), ("books", 12)],
        [],
    ),
    (
        "a TV room with a loveseat, a tv stand and a flat-screen TV",
        "living room",
        [("loveseat", 1), ("tv cabinet", 1), ("television", 1)],
        [],
    ),
    ("a bedroom", "bedroom", [], []),
    ("A FRIDGE AND A MICROWAVE", "kitchen", [("fridge", 1), ("microwave", 1)], []),
    (
        "a spacious, beautifully decorated living room with three potted plants and a large bookcase",
        "living room",
        [("potted plant", 3), ("bookcase", 1)],
        [],
    ),
    (
        "a dining room with a sideboard, a bench and a ceiling light",
        "dining room",
        [("tv cabinet", 1), ("bench", 1), ("ceiling lamp", 1)],
        [],
    ),
    (
        "a cosy reading corner with an armchair, a footstool and a standing lamp",
        "living room",
        [("armchair", 1), ("ottoman", 1), ("floor lamp", 1)],
        ["reading"],
    ),
    ("a desk, an office chair and a bin", "office", [("desk", 1), ("office chair", 1), ("trash can", 1)], []),
    ("a bathroom with two sinks and a bathroom cabinet", "bathroom", [("sink", 2), ("bathroom cabinet", 1)], []),
]


@pytest.mark.parametrize("prompt,room,objects,unknown", CASES, ids=[c[0][:40] for c in CASES])
def test_prompt(prompt, room, objects, unknown):
    layout = layout_from_text(prompt)
    assert (layout.room_type, layout.objects, layout.unknown_words) == (room, objects, unknown)


def test_labels_are_catalogue_labels():
    lib = AssetLibrary.default()
    labels = {lib.entry(i).label for i in lib.ids()}
    for prompt, *_ in CASES:
        assert {label for label, _ in layout_from_text(prompt).objects} <= labels


@pytest.mark.parametrize("prompt", ["", "   \n\t "])
def test_empty_prompt(prompt):
    with pytest.raises(Pano3DError, match="prompt is empty"):
        layout_from_text(prompt)


def test_nothing_mappable():
    with pytest.raises(Pano3DError, match="not understood: spaceship, laser") as err:
        layout_from_text("a shiny spaceship with a laser")
    assert "bedroom" in str(err.value)  # tells the user what it does understand
