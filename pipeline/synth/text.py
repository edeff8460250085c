"""Procedural text-to-scene, first step: an English prompt -> room type and object counts.

"a cozy bedroom with a double bed, two nightstands and a floor lamp"
    -> TextLayout(room_type="bedroom", objects=[("bed", 1), ("nightstand", 2), ("floor lamp", 1)])

The vocabulary is the asset library's catalogue: every label and synonym of a
non-structural entry (walls, floors, doors and stairs are not objects a prompt asks
for), in singular and plural. Parsing is a left-to-right longest-phrase match:
- a number word or numeral ("two", "3", "a pair of", "a dozen"; "a"/"an" = 1) sets the
  count of the next object; a plural without a number means 2; "no"/"without" drops it;
- room nouns ("bedroom", "living room", "study", ...) give the room type (the first one
  wins); without one it is the room type most of the objects are typical for;
- stop words and adjectives (a fixed list plus adjective suffixes such as -ful, -ous,
  -ed) are ignored; every other word is reported in unknown_words.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.synth.room_types import ROOM_NOUNS, ROOM_TYPES


@dataclass
class TextLayout:
    """What a prompt asks for: room type, (catalogue label, count) in order of first
    mention, and the words that mapped to nothing."""

    room_type: str
    objects: list[tuple[str, int]] = field(default_factory=list)
    unknown_words: list[str] = field(default_factory=list)


_NUMBERS = {
    "a": 1,
    "an": 1,
    "one": 1,
    "single": 1,
    "another": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "eleven": 11,
    "twelve": 12,
    "pair": 2,
    "couple": 2,
    "both": 2,
    "few": 3,
    "several": 3,
    "dozen": 12,
    "no": 0,
    "without": 0,
}
_STOP_WORDS = frozenset(
    """
    the and or plus also with of in on at by for to from into onto near next beside besides behind between
    under over above below against along around across opposite facing front back left right side middle
    center centre corner wall walls floor ceiling area space room rooms place home house apartment is are
    be has have having there here that which it its this these those my our your their his her i we you
    want like would please make create generate render show give me us design scene featuring containing
    contains including includes style very quite really so too lots lot each every other some many more
    just only all any as well set up furnished interior
""".split()
)
_ADJECTIVES = frozenset(
    """
    cozy cosy comfy small large big little tiny huge giant wide narrow long short tall low high new old
    modern contemporary classic vintage retro rustic minimalist minimal industrial scandinavian nordic
    bohemian elegant luxury luxurious simple plain fancy bright dark light sunny warm cool cold airy open
    spacious cramped clean tidy messy neat pretty nice lovely beautiful cute stylish chic sleek soft hard
    comfortable adjustable foldable portable extendable stackable convertible wooden wood metal metallic
    steel glass leather fabric velvet marble stone ceramic plastic white black grey gray red blue green
    yellow orange pink purple brown beige cream golden gold silver navy teal colorful colourful pastel
    matching master main guest kids childrens quiet calm relaxing cheerful rich sparse basic typical
    standard regular traditional japanese italian french american english rectangular square round oval
    circular upholstered padded cushioned tufted flat shiny glossy roomy homey trendy funky quirky classy
    fluffy silky dusty rusty
""".split()
)
_ADJECTIVE_SUFFIXES = ("ful", "ous", "ish", "ive", "less", "ible", "ed", "ly")
_MIN_SUFFIX_WORD = 5  # shorter words ending in -ed / -ly are too often nouns ("bed", "fly")
_IRREGULAR_PLURALS = {"mouse": "mice", "shelf": "shelves", "bookshelf": "bookshelves"}


def _tokens(text: str) -> list[str]:
    """Lower-case word tokens; hyphens, slashes and '&' separate words, apostrophes vanish."""
    text = text.lower().replace("&", " and ").replace("'", "").replace("\u2019", "")
    return re.findall(r"[a-z]+|\d+", text)


def _plural(word: str) -> str:
    if word in _IRREGULAR_PLURALS:
        return _IRREGULAR_PLURALS[word]
    if word.endswith(("s", "x", "z", "ch", "sh")):
        return word + "es"
    if word.endswith("y") and len(word) > 1 and word[-2] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


@dataclass(frozen=True)
class _Meaning:
    kind: str  # "object" (value: catalogue label) or "room" (value: room type)
    value: str
    plural: bool


@dataclass(frozen=True)
class _Vocabulary:
    phrases: dict[tuple[str, ...], _Meaning]  # token tuple -> meaning
    rooms: dict[str, frozenset[str]]  # label -> room types its entries are typical for
    longest: int  # words in the longest phrase


@lru_cache(maxsize=8)
def _vocabulary(library: AssetLibrary) -> _Vocabulary:
    """Room nouns, then labels and synonyms of the library's non-structural entries;
    the first meaning of a phrase wins, so a room noun beats an equal object phrase."""
    phrases: dict[tuple[str, ...], _Meaning] = {}
    rooms: dict[str, set[str]] = {}

    def add(phrase: str, kind: str, value: str) -> None:
        words = tuple(_tokens(phrase))
        if not words:
            return
        plural = words[:-1] + (_plural(words[-1]),)
        phrases.setdefault(words, _Meaning(kind, value, plural=False))
        phrases.setdefault(plural, _Meaning(kind, value, plural=True))

    for room_type, nouns in ROOM_NOUNS.items():
        for noun in nouns:
            add(noun, "room", room_type)
    for asset_id in library.ids():
        entry = library.entry(asset_id)
        if entry.category == "structure":
            continue
        for phrase in (entry.label, *entry.synonyms):
            add(phrase, "object", entry.label)
        rooms.setdefault(entry.label, set()).update(entry.rooms)
    return _Vocabulary(phrases, {label: frozenset(r) for label, r in rooms.items()}, max(map(len, phrases)))


def _longest_match(words: list[str], i: int, vocabulary: _Vocabulary) -> tuple[_Meaning | None, int]:
    """The meaning of the longest phrase starting at words[i], and its length in words."""
    for n in range(min(vocabulary.longest, len(words) - i), 0, -1):
        meaning = vocabulary.phrases.get(tuple(words[i : i + n]))
        if meaning is not None:
            return meaning, n
    return None, 1


def _is_adjective(word: str) -> bool:
    return word in _ADJECTIVES or (len(word) >= _MIN_SUFFIX_WORD and word.endswith(_ADJECTIVE_SUFFIXES))


def _infer_room(objects: dict[str, int], rooms: dict[str, frozenset[str]]) -> str:
    """The room type the objects point to; an object typical for fewer rooms weighs more."""
    score = dict.fromkeys(ROOM_TYPES, 0.0)
    for label in objects:
        typical = [r for r in rooms.get(label, ()) if r in score]
        for r in typical:
            score[r] += 1.0 / len(typical)
    if not any(score.values()):
        return "living room"  # no evidence at all: the most general room
    # max() keeps the first of equal scores, so ties go to the earlier ROOM_TYPES entry
    return max(ROOM_TYPES, key=lambda r: score[r])


def layout_from_text(prompt: str, library: AssetLibrary | None = None) -> TextLayout:
    """Room type and objects of an English prompt (see the module docstring).

    library: whose catalogue labels the objects use (default: the shipped library).
    Raises Pano3DError for an empty prompt or one that names neither a room type nor
    any object of the library.
    """
    if not prompt or not prompt.strip():
        raise Pano3DError(
            "the prompt is empty; describe a room, e.g. 'a bedroom with a double bed and two nightstands'"
        )
    vocabulary = _vocabulary(library or AssetLibrary.default())
    words = _tokens(prompt)

    counts: dict[str, int] = {}
    room_type: str | None = None
    unknown: list[str] = []
    pending: int | None = None  # count set by a number word, waiting for its noun
    i = 0
    while i < len(words):
        meaning, n = _longest_match(words, i, vocabulary)
        if meaning is not None:
            if meaning.kind == "room":
                room_type = room_type or meaning.value
            else:
                count = pending if pending is not None else (2 if meaning.plural else 1)
                if count > 0:
                    counts[meaning.value] = counts.get(meaning.value, 0) + count
            pending = None
            i += n
            continue
        word = words[i]
        if word.isdigit():
            pending = int(word)
        elif word in _NUMBERS:
            # "a pair of": the later, more specific number wins
            pending = _NUMBERS[word]
        elif word not in _STOP_WORDS and not _is_adjective(word):
            if word not in unknown:
                unknown.append(word)
            pending = None  # the count belonged to this unmapped noun
        i += 1

    if room_type is None and not counts:
        raise Pano3DError(
            f"nothing in the prompt {prompt.strip()!r} names a room type or a known object"
            + (f" (not understood: {', '.join(unknown)})" if unknown else "")
            + f"; name a room ({', '.join(ROOM_TYPES)}) or objects such as bed, sofa, desk, dining table, chair"
        )
    return TextLayout(
        room_type=room_type or _infer_room(counts, vocabulary.rooms),
        objects=list(counts.items()),
        unknown_words=unknown,
    )
