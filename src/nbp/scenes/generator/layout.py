"""Layout stage: spaces grown on a grid of seeds, joined by connections, with heights.

The map is a square grid of ``grid x grid`` seeds (``seed_size`` metres each, Obsidian's 128 map
units). A first room is placed near the centre; then, until ``fill`` of the grid is used or
``rooms_max`` spaces exist, a new space sprouts from an existing one (the newest with chance
``chain``, which makes long branches, otherwise any): a room whose footprint comes from a small
grammar of seed patterns (rectangle, L, T, cross, octagon, pillared hall, yard) or a corridor that
walks straight or turns. Each sprout is joined to its parent by a connection on a shared seed
edge (a door, or a wide opening). Touching spaces that are not joined then get, by chance, an
extra door (loops) or a window. Floor heights flood out from the start room along the tree of
sprouts; ceilings follow floors. Everything is drawn from one ``numpy.random.Generator`` in a
fixed order, so a seed gives one layout.

Heights are relative to the start floor (0). The agent flies at +1.65 m with its body spanning
[+1.05, +1.95], so walkable floors stay at or below +0.875 m and ceilings, lintels and window tops
at or above +2.125 m; lower floors (pits, sunken rooms) may be of any depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Room shapes as seed offsets (dz, dx) inside a bounding box, for a box of h x w seeds.
KINDS = ("rect", "l", "t", "cross", "octagon", "hall", "yard")
DIRS = ((0, 1), (1, 0), (0, -1), (-1, 0))  # (dz, dx): +x, +z, -x, -z

FLOOR_MAX = 0.875  # highest walkable floor (agent body bottom at 1.05)
CLEAR_MIN = 2.125  # lowest ceiling / lintel / window top over walkable space (body top at 1.95)


def q(v: float, step: float = 0.125) -> float:
    """Quantise a height to a multiple of ``step`` (exact in binary, so OBJ text is exact)."""
    return float(np.round(v / step) * step)


@dataclass
class Room:
    id: int
    kind: str  # one of KINDS or "corridor"
    seeds: list[tuple[int, int]]  # (sz, sx); a corridor's in walking order
    parent: int
    floor: float = 0.0
    ceil: float = 3.0
    width: float = 0.0  # corridors: open width in metres
    depth: int = 0  # sprouts from the start room


@dataclass
class Link:
    a: int
    b: int
    seed_a: tuple[int, int]
    seed_b: tuple[int, int]
    kind: str  # "door", "open", "window"
    width: float  # metres along the edge
    offset: float  # centre of the opening along the edge, metres from the edge's low end
    bottom: float = 0.0  # floor of the passage (door) or sill (window)
    top: float = 2.25  # lintel (door), window top, or the lower ceiling (open)
    tree: bool = False  # a parent-child link


@dataclass
class Layout:
    grid: int
    seed_size: float
    owner: np.ndarray  # (grid, grid) int room id per seed, -1 unused
    rooms: list[Room] = field(default_factory=list)
    links: list[Link] = field(default_factory=list)


def _shape(kind: str, rng: np.random.Generator, p: dict) -> list[tuple[int, int]]:
    lo, hi = p["room_min"], max(p["room_min"], p["room_max"])
    if kind in ("octagon", "hall", "yard"):
        lo = max(lo, 2)
        hi = max(hi, lo)
    if kind == "yard":
        lo, hi = max(lo, 3), max(hi, 3) + 1
    h = int(rng.integers(lo, hi + 1))
    w = int(rng.integers(lo, hi + 1))
    box = [(z, x) for z in range(h) for x in range(w)]
    if kind == "l" and h >= 2 and w >= 2:
        ch, cw = int(rng.integers(1, h)), int(rng.integers(1, w))
        corner = int(rng.integers(4))
        z0 = 0 if corner < 2 else h - ch
        x0 = 0 if corner % 2 == 0 else w - cw
        return [(z, x) for z, x in box if not (z0 <= z < z0 + ch and x0 <= x < x0 + cw)]
    if kind == "t" and w >= 3 and h >= 2:
        stem = max(1, w // 3)
        s0 = (w - stem) // 2
        return [(z, x) for z, x in box if z == 0 or s0 <= x < s0 + stem]
    if kind == "cross" and w >= 3 and h >= 3:
        return [(z, x) for z, x in box if (z in (h // 2,) or (h % 2 == 0 and z == h // 2 - 1))
                or x == w // 2 or (w % 2 == 0 and x == w // 2 - 1)]
    return box


def _neighbours_free(owner: np.ndarray, cells) -> bool:
    n = owner.shape[0]
    return all(0 <= z < n and 0 <= x < n and owner[z, x] < 0 for z, x in cells)


def grow_layout(p: dict, rng: np.random.Generator) -> Layout:
    """Rooms and corridors on the seed grid with their tree links (no heights yet)."""
    n = p["grid"]
    lay = Layout(grid=n, seed_size=p["seed_size"], owner=-np.ones((n, n), dtype=np.int64))
    weights = np.array([p["w_" + k] for k in KINDS], dtype=np.float64)
    if weights.sum() <= 0:
        weights = np.ones(len(KINDS))
    weights /= weights.sum()
    # First room: a rectangle or a hall at the centre.
    kind = "hall" if rng.random() < 0.3 else "rect"
    cells = _shape(kind, rng, p)
    h = max(z for z, _ in cells) + 1
    w = max(x for _, x in cells) + 1
    oz, ox = max(0, (n - h) // 2), max(0, (n - w) // 2)
    first = [(z + oz, x + ox) for z, x in cells if z + oz < n and x + ox < n]
    _add_room(lay, Room(0, kind, first, -1))
    target = int(p["fill"] * n * n)
    used = len(first)
    tries = 0
    while used < target and len(lay.rooms) < p["rooms_max"] and tries < 40 * p["rooms_max"] + 200:
        tries += 1
        if rng.random() < p["chain"]:
            parent = lay.rooms[-1 - int(rng.integers(min(2, len(lay.rooms))))]
        else:
            parent = lay.rooms[int(rng.integers(len(lay.rooms)))]
        cand = [(s, d) for s in parent.seeds for d in DIRS
                if _neighbours_free(lay.owner, [(s[0] + d[0], s[1] + d[1])])]
        if not cand:
            continue
        seed, d = cand[int(rng.integers(len(cand)))]
        nb = (seed[0] + d[0], seed[1] + d[1])
        if rng.random() < p["corridor_prob"] and parent.kind != "corridor" or rng.random() < 0.5 * p["corridor_prob"]:
            room = _corridor(lay, nb, d, rng, p)
        else:
            room = _room(lay, nb, rng, p, weights)
        if room is None:
            continue
        room.parent = parent.id
        room.depth = parent.depth + 1
        _add_room(lay, room)
        used += len(room.seeds)
        lay.links.append(Link(parent.id, room.id, seed, nb, "door", 0.0, 0.0, tree=True))
    return lay


def _add_room(lay: Layout, room: Room) -> None:
    room.id = len(lay.rooms)
    lay.rooms.append(room)
    for z, x in room.seeds:
        lay.owner[z, x] = room.id


def _corridor(lay: Layout, start, d, rng, p) -> Room | None:
    length = int(rng.integers(1, p["corridor_len_max"] + 1))
    path = [start]
    cur = start
    occupied = {start}
    for _ in range(length - 1):
        if rng.random() < p["corridor_bend"]:
            d = DIRS[(DIRS.index(d) + (1 if rng.random() < 0.5 else 3)) % 4]
        nxt = (cur[0] + d[0], cur[1] + d[1])
        if nxt in occupied or not _neighbours_free(lay.owner, [nxt]):
            break
        path.append(nxt)
        occupied.add(nxt)
        cur = nxt
    wmax = min(p["corridor_w_max"], lay.seed_size - 1.0)
    wmin = min(p["corridor_w_min"], wmax)
    # Widths in steps of two tiles keep the band centred on the seed's middle lattice line.
    width = q(rng.uniform(wmin, wmax), 2 * p["tile"])
    if rng.random() < 0.25:  # narrow corridors, barely wider than the agent
        width = q(wmin, 2 * p["tile"])
    return Room(0, "corridor", path, -1, width=max(1.0, width))


def _room(lay: Layout, at, rng, p, weights) -> Room | None:
    kind = KINDS[int(rng.choice(len(KINDS), p=weights))]
    cells = _shape(kind, rng, p)
    order = rng.permutation(len(cells))
    for i in order[:6]:
        cz, cx = cells[int(i)]
        placed = [(z - cz + at[0], x - cx + at[1]) for z, x in cells]
        if _neighbours_free(lay.owner, placed):
            return Room(0, kind, placed, -1)
    # Fall back to a single seed, so that growth goes on in tight spots.
    return Room(0, "rect", [at], -1)


def touching_pairs(lay: Layout) -> dict[tuple[int, int], list[tuple[tuple[int, int], tuple[int, int]]]]:
    """(room a < room b) -> list of (seed in a, seed in b) sharing an edge, in scan order."""
    out: dict = {}
    n = lay.grid
    for z in range(n):
        for x in range(n):
            a = lay.owner[z, x]
            if a < 0:
                continue
            for dz, dx in ((0, 1), (1, 0)):
                z2, x2 = z + dz, x + dx
                if z2 < n and x2 < n:
                    b = lay.owner[z2, x2]
                    if b >= 0 and b != a:
                        key = (a, b) if a < b else (b, a)
                        pair = ((z, x), (z2, x2)) if a < b else ((z2, x2), (z, x))
                        out.setdefault(key, []).append(pair)
    return out


def add_extra_links(lay: Layout, rng: np.random.Generator, p: dict) -> None:
    """Loops (extra doors) and windows between touching spaces not joined by the tree."""
    joined = {(min(l.a, l.b), max(l.a, l.b)) for l in lay.links}
    pairs = touching_pairs(lay)
    for key in sorted(pairs):
        if key in joined:
            continue
        r = rng.random()
        edges = pairs[key]
        sa, sb = edges[int(rng.integers(len(edges)))]
        if r < p["loop_prob"]:
            lay.links.append(Link(key[0], key[1], sa, sb, "door", 0.0, 0.0))
        elif r < p["loop_prob"] + p["window_prob"]:
            lay.links.append(Link(key[0], key[1], sa, sb, "window", 0.0, 0.0))


def assign_heights(lay: Layout, rng: np.random.Generator, p: dict) -> None:
    """Floors flood from the start room along the tree; ceilings and openings follow."""
    for room in lay.rooms:  # parents come before children
        if room.parent < 0:
            room.floor = 0.0
        else:
            f = lay.rooms[room.parent].floor
            if rng.random() < p["height_prob"]:
                if rng.random() < 0.4:
                    f = min(FLOOR_MAX, f + q(rng.uniform(0.25, 0.75)))
                else:
                    f = max(-p["drop_max"], f - q(rng.uniform(0.5, max(0.5, min(2.5, p["drop_max"])))))
            room.floor = q(f)
        base = max(room.floor, 0.0)
        cmin, cmax = p["ceil_min"], max(p["ceil_min"], p["ceil_max"])
        if room.kind == "corridor":
            ceil = base + rng.uniform(max(2.5, cmin - 0.25), max(2.5, cmin + 0.5))
        elif room.kind == "yard":
            ceil = base + rng.uniform(7.0, 11.0)
        elif room.kind == "hall":
            ceil = base + rng.uniform(cmin + 1.0, cmax + 2.0)
        else:
            ceil = base + rng.uniform(cmin, cmax)
        room.ceil = max(q(ceil), CLEAR_MIN + 0.25)
    s = lay.seed_size
    for link in lay.links:
        ra, rb = lay.rooms[link.a], lay.rooms[link.b]
        low_ceil = min(ra.ceil, rb.ceil)
        corridor = ra.kind == "corridor" or rb.kind == "corridor"
        cw = min([r.width for r in (ra, rb) if r.kind == "corridor"], default=s)
        if link.kind == "door" and not corridor and rng.random() < p["open_prob"]:
            link.kind = "open"
        # Openings are centred on a lattice line (the agent moves along those lines): the seed's
        # middle one, or for openings up to 1 m wide any of them.
        w2 = 2 * p["tile"]
        if link.kind == "open":
            link.width = q(rng.uniform(2.0, s - 1.0), w2)
        elif link.kind == "window":
            link.width = q(rng.uniform(1.0, min(3.0, s - 1.0)), w2)
        else:
            link.width = q(rng.uniform(p["door_w_min"], max(p["door_w_min"], p["door_w_max"])), w2)
        link.width = max(1.0, min(link.width, s - 2 * p["tile"]))
        lines = [p["lattice"] * (i + 0.5) for i in range(int(round(s / p["lattice"])))]
        if corridor:
            link.width = min(link.width, cw)
            link.offset = s / 2
        else:
            fits = [o for o in lines if o - link.width / 2 >= p["tile"] - 1e-9 and o + link.width / 2 <= s - p["tile"] + 1e-9]
            link.offset = fits[int(rng.integers(len(fits)))] if fits else s / 2
        df = max(ra.floor, rb.floor)
        if link.kind == "window":
            link.bottom = min(FLOOR_MAX, q(df + rng.uniform(0.5, 1.0)))
            link.top = min(low_ceil - 0.25, max(CLEAR_MIN, q(link.bottom + rng.uniform(1.25, 1.75))))
        elif link.kind == "open":
            link.bottom = df
            link.top = low_ceil
        else:
            link.bottom = df
            link.top = min(low_ceil - 0.125, max(CLEAR_MIN, q(max(df, 0.0) + rng.uniform(2.125, 2.5))))
        link.top = max(link.top, CLEAR_MIN)
