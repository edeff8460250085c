"""Room types of the synthetic generator and the English words that name them.

Catalogue entries list the room types they are typical for (``AssetEntry.rooms``) using
exactly these names.
"""

from __future__ import annotations

#: In order of preference when the evidence for two room types is equal.
ROOM_TYPES: tuple[str, ...] = ("bedroom", "living room", "office", "dining room", "kitchen", "bathroom")

#: Words and phrases naming each room type (lower case, single spaces, no hyphens).
ROOM_NOUNS: dict[str, tuple[str, ...]] = {
    "bedroom": (
        "bedroom",
        "bed room",
        "guest room",
        "guestroom",
        "kids room",
        "nursery",
        "dorm",
        "dorm room",
        "bedchamber",
        "sleeping room",
    ),
    "living room": (
        "living room",
        "livingroom",
        "lounge",
        "sitting room",
        "family room",
        "den",
        "tv room",
        "media room",
        "front room",
        "parlor",
        "parlour",
    ),
    "office": ("office", "home office", "study", "study room", "workspace", "workroom", "work room", "studio"),
    "dining room": ("dining room", "diningroom", "dining area", "dining"),
    "kitchen": ("kitchen", "kitchenette", "galley"),
    "bathroom": (
        "bathroom",
        "bath room",
        "restroom",
        "washroom",
        "shower room",
        "powder room",
        "ensuite",
        "en suite",
        "lavatory",
    ),
}
