"""The label size table (pipeline/priors/sizes.py) and its documented copy."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.assets import AssetLibrary
from pipeline.priors.sizes import HARD_FACTOR, key, markdown_table, size_range, size_table

DOCS = Path(__file__).resolve().parents[1] / "docs" / "backends.md"


def test_every_catalogue_label_and_synonym_has_a_range_holding_its_assets():
    lib = AssetLibrary.default()
    for asset_id in lib.ids():
        e = lib.entry(asset_id)
        for name in (e.label, *e.synonyms):
            assert size_range(name) is not None, name
        r = size_range(e.label)
        assert r.label == key(e.label)
        # The synthetic rooms scale assets within [size_min, size_max]: always in range.
        for size in (e.size_min, e.size, e.size_max):
            assert r.violations(np.asarray(size)) == [], (asset_id, size)


@pytest.mark.parametrize(
    "label",
    [
        "backpack",
        "box",
        "storage container",
        "filing cabinet",
        "mirror",
        "picture",
        "plant",
        "lamp",
        "radiator",
        "tv stand",
        "wall tv",
    ],
)
def test_labels_the_library_lacks_have_ranges(label):
    r = size_range(label)
    assert r is not None
    assert np.all(r.lo <= r.typical) and np.all(r.typical <= r.hi)


def test_unknown_words_fall_back_to_the_head_noun_and_nothing_matches_nonsense():
    assert size_range("big wooden box").label == "box"
    assert size_range("Filing_Cabinet").label == "filing cabinet"
    assert size_range("xyzzy") is None


def test_violations_are_orientation_free_and_name_the_side():
    bed = size_range("bed")
    assert bed.violations(np.array([1.6, 2.0, 0.6])) == []
    assert bed.violations(np.array([2.0, 1.6, 0.6])) == []  # turned a quarter
    bad = bed.violations(np.array([4.5, 5.3, 2.1]))  # the 4.5 x 5.3 x 2.1 m bed
    assert len(bad) == 3 and "height 2.10 m" in " ".join(bad)
    lo, hi = bed.bounds_for(np.array([2.0, 1.6, 0.6]))
    assert hi[0] == pytest.approx(bed.hi[1] * HARD_FACTOR)  # x is the longer side here


def test_docs_hold_the_table():
    assert markdown_table() in DOCS.read_text(), "docs/backends.md: paste pipeline.priors.sizes.markdown_table()"
    assert len(size_table()) > 60
