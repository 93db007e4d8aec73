"""Putting a map in its explorable state: doors open, lifts and lowering floors down.

The paper explored its maps with "all doors and windows open". We move sector planes the way the
engine would once every trigger had fired: a door's ceiling goes to the lowest neighbouring
ceiling minus 4 units; a lift's floor to the lowest neighbouring floor (or its own, if lower);
"lower floor" specials to their destination; a pit whose floor a "raise to next higher floor"
special lifts is raised to its lowest neighbour. Other raising floors, crushers and stairs are
left alone (they close space rather than open it).

Manual doors (the "D" types) act on the sector behind the line; every other trigger acts on the
sectors whose tag equals the line's tag.
"""

from __future__ import annotations

import numpy as np

from nbp.scenes.wad.reader import MapData

# Vanilla Doom line specials.
MANUAL_DOORS = {1, 26, 27, 28, 31, 32, 33, 34, 117, 118}
TAGGED_DOORS = {2, 4, 29, 46, 61, 63, 86, 90, 99, 103, 105, 106, 108, 109, 111, 112, 114, 115,
                133, 134, 135, 136, 137}
LIFTS = {10, 21, 62, 88, 120, 121, 122, 123}
FLOOR_TO_LOWEST = {23, 37, 38, 60, 82, 84}
FLOOR_TO_HIGHEST = {19, 45, 83, 102}
FLOOR_TO_HIGHEST_PLUS_8 = {36, 70, 71, 98}
# Raise floor to the next higher neighbouring floor (plain, with texture change, turbo).
FLOOR_TO_NEXT_HIGHER = {18, 20, 22, 47, 68, 69, 95, 119, 128, 129, 130, 131, 132}
# Hexen / ZDoom specials (arg0 = tag, 0 = the sector behind the line for doors).
HEXEN_DOORS = {11, 12, 13, 14, 202}
HEXEN_LIFTS = {62, 206}
HEXEN_FLOOR_TO_LOWEST = {21}
# Sector types: 14 = door opens after 5 minutes.
SECTOR_DOOR_SPECIALS = {14}


def _kind(special: int, dialect: str) -> tuple[str | None, bool]:
    """(what the special does, whether it acts on the back sector) for one line special."""
    if dialect == "hexen":
        if special in HEXEN_DOORS:
            return "door", False
        if special in HEXEN_LIFTS:
            return "lift", False
        if special in HEXEN_FLOOR_TO_LOWEST:
            return "lowest", False
        return None, False
    if special in MANUAL_DOORS:
        return "door", True
    if special in TAGGED_DOORS:
        return "door", False
    if special in LIFTS:
        return "lift", False
    if special in FLOOR_TO_LOWEST:
        return "lowest", False
    if special in FLOOR_TO_HIGHEST:
        return "highest", False
    if special in FLOOR_TO_HIGHEST_PLUS_8:
        return "highest8", False
    if special in FLOOR_TO_NEXT_HIGHER:
        return "next_higher", False
    # Boom generalized types: trigger in bits 0-2 (6, 7 = manual), kind in bits 5-6 for doors.
    if 0x3C00 <= special < 0x4000:  # generalized door
        kind = (special >> 5) & 3
        return ("door" if kind in (0, 1) else None), (special & 7) in (6, 7)
    if 0x3800 <= special < 0x3C00:  # generalized locked door
        return "door", (special & 7) in (6, 7)
    if 0x3400 <= special < 0x3800:  # generalized lift
        return "lift", (special & 7) in (6, 7)
    return None, False


def open_map(md: MapData) -> dict:
    """Move the sector planes of ``md`` in place; returns counts for the metadata
    (``doors``, ``lifts``, ``floors`` lowered)."""
    nsec = len(md.floor)
    has_front = md.front >= 0
    has_back = md.back >= 0
    two = has_front & has_back
    fs = np.where(has_front, md.side_sector[np.maximum(md.front, 0)], -1)
    bs = np.where(has_back, md.side_sector[np.maximum(md.back, 0)], -1)
    neighbours: list[set[int]] = [set() for _ in range(nsec)]
    for a, b in zip(fs[two], bs[two]):
        if a != b:
            neighbours[a].add(int(b))
            neighbours[b].add(int(a))
    by_tag: dict[int, list[int]] = {}
    for s, t in enumerate(md.sector_tag):
        if t > 0:
            by_tag.setdefault(int(t), []).append(s)

    actions: dict[int, str] = {}
    groups: dict[int, set[int]] = {}  # the sectors one line moves together
    for i, sp in enumerate(md.special):
        if sp <= 0:
            continue
        kind, manual = _kind(int(sp), md.specials)
        if kind is None:
            continue
        if manual or (md.specials == "hexen" and kind == "door" and md.tag[i] == 0):
            targets = [int(bs[i])] if bs[i] >= 0 else []
        else:
            targets = by_tag.get(int(md.tag[i]), []) if md.tag[i] > 0 else []
        for s in targets:
            # A door beats a floor move on the same sector: the door is what seals the way.
            if actions.get(s) != "door":
                actions[s] = kind
                groups[s] = set(targets)
    for s, sp in enumerate(md.sector_special):
        if md.specials == "doom" and int(sp) in SECTOR_DOOR_SPECIALS:
            actions[s] = "door"

    floor0 = md.floor.copy()
    ceil0 = md.ceil.copy()
    counts = {"doors": 0, "lifts": 0, "floors": 0}
    for s, kind in sorted(actions.items()):
        nb = neighbours[s]
        if not nb:
            continue
        if kind == "door":
            top = min(ceil0[n] for n in nb) - 4
            if top > md.ceil[s]:
                md.ceil[s] = top
                counts["doors"] += 1
        elif kind == "next_higher":
            # Only a pit (below every neighbour) is raised: it then lies level with its lowest
            # neighbour, which opens the way (start pits, rising bridges) and blocks nothing.
            # (A pit made of several sectors that rise together counts as one.)
            up = [floor0[n] for n in nb - groups.get(s, set())]
            if up and min(up) > floor0[s]:
                md.floor[s] = min(up)
                counts["floors"] += 1
        elif kind in ("lift", "lowest"):
            low = min(min(floor0[n] for n in nb), floor0[s])
            if low < md.floor[s]:
                md.floor[s] = low
                counts["lifts" if kind == "lift" else "floors"] += 1
        else:
            dest = max(floor0[n] for n in nb) + (8 if kind == "highest8" else 0)
            # Only lowering: a floor that would rise (the engine snaps it up) is left as it is.
            if dest < md.floor[s]:
                md.floor[s] = dest
                counts["floors"] += 1
    return counts
