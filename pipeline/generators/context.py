"""Room context: what the other objects of the panorama say about each object's assets.

A glass coffee table and a bathtub, a desk and a TV cabinet, a shower and a tall fridge
have nearly the same outline and colours; the room they stand in tells them apart.
The catalogue lists the room types each asset is typical for (`AssetEntry.rooms`), so
every object's best match is a vote for those room types, weighted by its score and
split evenly among them. An object's belief over room types is the normalised votes of
the *other* objects plus ROOM_PRIOR pseudo-votes per room type (so that one confident
neighbour does not decide alone, and an empty room gives a uniform belief); leaving
its own vote out keeps an object's first guess from confirming itself.

An asset's context factor is CONTEXT_FLOOR + (1 - CONTEXT_FLOOR) * b / b_max, with b
the belief in its most likely room type and b_max that of the most likely room type
overall: 1 for assets typical of the room the others point to, the floor for assets of
none of the likely rooms, and 1 for assets that list no room type. It multiplies the
appearance score only to order the candidates; the score itself stays the appearance
score (`generate.lift_below` compares with it). When the room type is known
(`generate.room`) the belief is certain.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

from pipeline.errors import Pano3DError
from pipeline.generators.retrieval import Match

#: Pseudo-votes per room type (a vote is a match score, in [0, 1]).
ROOM_PRIOR = 0.5
CONTEXT_FLOOR = 0.3


@dataclass(frozen=True)
class RoomBelief:
    """Probabilities (summing to 1) of the room types, by name."""

    probabilities: Mapping[str, float]

    def factor(self, rooms: Sequence[str]) -> float:
        """The context factor (module docstring) of an asset typical for `rooms`."""
        if not rooms or not self.probabilities:
            return 1.0
        top = max(self.probabilities.values())
        best = max((self.probabilities.get(r, 0.0) for r in rooms), default=0.0)
        return CONTEXT_FLOOR + (1.0 - CONTEXT_FLOOR) * (best / top if top > 0 else 1.0)


def room_votes(rooms: Sequence[str], score: float) -> dict[str, float]:
    """One object's vote: `score` split evenly among the room types of its best match."""
    return {r: score / len(rooms) for r in rooms}


def belief_from_votes(room_types: Iterable[str], votes: Iterable[Mapping[str, float]]) -> RoomBelief:
    """The belief over `room_types` from the other objects' votes (module docstring)."""
    totals = {r: ROOM_PRIOR for r in room_types}
    for vote in votes:
        for r, v in vote.items():
            if r in totals:
                totals[r] += v
    norm = sum(totals.values())
    return RoomBelief({r: v / norm for r, v in totals.items()} if norm > 0 else {})


def room_key(room: str) -> str:
    """A room type as catalogues write it: lower case, single spaces ("Dining_room" -> "dining room")."""
    return " ".join(room.lower().replace("_", " ").replace("-", " ").split())


def known_room(room_types: Sequence[str], room: str) -> RoomBelief:
    """A certain belief in `room` (any spelling `room_key` reads); a clear error when the
    library knows no such room type."""
    key = room_key(room)
    if not room_types:
        raise Pano3DError(
            f"generate.room={room!r} needs room types in the asset library's catalogue, and its "
            "entries list none (`rooms`, docs/assets.md); add them or leave generate.room unset"
        )
    if key not in room_types:
        raise Pano3DError(
            f"generate.room={room!r} is not a room type of the asset library; use one of "
            f"{', '.join(sorted(room_types))}, or leave it unset to infer it from the objects"
        )
    return RoomBelief({r: float(r == key) for r in room_types})


def leave_one_out(votes: Mapping[str, Mapping[str, float]], room_types: Sequence[str]) -> dict[str, RoomBelief]:
    """Each object's belief from the votes of every other object (votes by object name)."""
    return {name: belief_from_votes(room_types, (v for other, v in votes.items() if other != name)) for name in votes}


def rerank(
    matches: Sequence[Match], rooms_of: Callable[[str], Sequence[str]], belief: RoomBelief | None, head: int
) -> list[Match]:
    """The first `head` matches (the verified ones) ordered by score times context
    factor, then the rest unchanged; scores are kept as they are."""
    if belief is None:
        return list(matches)
    first = sorted(matches[:head], key=lambda m: -m.score * belief.factor(rooms_of(m.asset_id)))
    return first + list(matches[head:])
