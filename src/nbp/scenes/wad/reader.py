"""Reading Doom maps out of WAD files into plain numpy arrays.

The WAD directory (header, lump table, which lumps make up which map) is read here, so that a
damaged lump only fails the maps that use it; the lumps of one map are then parsed by omgifol
(``omg.MapEditor`` for the classic binary format, ``omg.UMapEditor`` for UDMF ``TEXTMAP``).

Every problem is an :class:`nbp.errors.NbpError` with a one-line message. Coordinates stay in Doom
units (x east, y north, z up) here; conversion to metres happens in :mod:`.geometry`.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbp.errors import NbpError

#: Lumps that may follow a classic map's marker, in any order.
CLASSIC_LUMPS = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SEGS", "SSECTORS", "NODES", "SECTORS",
                 "REJECT", "BLOCKMAP", "BEHAVIOR", "SCRIPTS")
REQUIRED_LUMPS = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SECTORS")
#: Record sizes of the lumps we parse (Doom format; Hexen format in the second slot).
RECORD_SIZE = {"VERTEXES": (4, 4), "LINEDEFS": (14, 16), "SIDEDEFS": (30, 30), "SECTORS": (26, 26),
               "THINGS": (10, 20)}
NONE_SIDE = 0xFFFF  # omgifol 0.5: an absent sidedef is Linedef.NONE, not -1
MAX_LUMPS = 1_000_000


@dataclass
class Lump:
    name: str
    offset: int
    size: int
    ok: bool  # lies wholly inside the file


@dataclass
class MapEntry:
    """One map's lumps as found in the directory (not parsed yet)."""

    name: str
    fmt: str  # "doom", "hexen" or "udmf"
    lumps: dict[str, Lump]


@dataclass
class WadFile:
    """The directory of a WAD file plus its bytes."""

    path: Path
    data: bytes
    kind: str  # "IWAD" or "PWAD"
    lumps: list[Lump]
    maps: list[MapEntry]
    sha256: str

    def read(self, lump: Lump) -> bytes:
        if lump.size < 0 or lump.offset < 0:
            raise NbpError(f"lump {lump.name} has a negative {'size' if lump.size < 0 else 'offset'} "
                           f"(offset {lump.offset}, {lump.size} bytes): the WAD's directory is damaged")
        if not lump.ok:
            raise NbpError(f"lump {lump.name} (offset {lump.offset}, {lump.size} bytes) lies past the end of "
                           f"the file ({len(self.data)} bytes)")
        return self.data[lump.offset:lump.offset + lump.size]

    def lump_named(self, name: str) -> list[Lump]:
        return [lump for lump in self.lumps if lump.name == name]


@dataclass
class MapData:
    """A parsed map in Doom units.

    vertices ``(V, 2)`` float64; lines ``(L,)`` arrays ``v1, v2, front, back`` (sidedef indices,
    -1 = absent), ``special``, ``tag`` (the sector tag a special acts on; 0 = none), ``flags``;
    sides ``(S,)`` ``side_sector`` and texture names; sectors ``(N,)`` ``floor``, ``ceil``,
    ``sector_tag``, ``sector_special``, texture names; things ``(T, 4)`` float64 (x, y, angle in
    degrees, type).
    """

    name: str
    fmt: str
    specials: str  # "doom" (vanilla/Boom line specials) or "hexen" (Hexen/ZDoom specials)
    vertices: np.ndarray
    v1: np.ndarray
    v2: np.ndarray
    front: np.ndarray
    back: np.ndarray
    special: np.ndarray
    tag: np.ndarray
    lower_unpegged: np.ndarray
    blocking: np.ndarray
    side_sector: np.ndarray
    side_offset_y: np.ndarray
    tex_upper: list[str]
    tex_lower: list[str]
    tex_mid: list[str]
    floor: np.ndarray
    ceil: np.ndarray
    sector_tag: np.ndarray
    sector_special: np.ndarray
    tex_floor: list[str]
    tex_ceil: list[str]
    things: np.ndarray
    warnings: list[str] = field(default_factory=list)


def _name(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace").upper()


def open_wad(path: str | Path) -> WadFile:
    """Read a WAD's header and directory. Raises NbpError for a missing file, a file that is not
    a WAD, or a directory that does not fit in the file. Lumps past the end are flagged, not fatal."""
    path = Path(path)
    if not path.is_file():
        raise NbpError(f"WAD file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise NbpError(f"cannot read {path}: {exc.strerror or exc}") from None
    return parse_wad_bytes(data, path)


def parse_wad_bytes(data: bytes, path: Path | str = "<bytes>") -> WadFile:
    path = Path(path)
    if len(data) < 12:
        raise NbpError(f"{path.name} is not a WAD file (only {len(data)} bytes)")
    magic = data[:4]
    if magic not in (b"IWAD", b"PWAD"):
        raise NbpError(f"{path.name} is not a WAD file (starts with {magic!r}, expected IWAD or PWAD)")
    # signed, as Doom reads them: a damaged field shows as the negative number it is, not as 4294967291
    count, dir_ofs = struct.unpack_from("<ii", data, 4)
    if not 0 <= count <= MAX_LUMPS:
        raise NbpError(f"{path.name}: the header claims {count} lumps, which is not plausible")
    if dir_ofs < 0 or dir_ofs + 16 * count > len(data):
        raise NbpError(f"{path.name} is truncated or damaged: its lump directory ({count} entries at offset "
                       f"{dir_ofs}) runs past the end of the file ({len(data)} bytes)")
    lumps = []
    for i in range(count):
        ofs, size, raw = struct.unpack_from("<ii8s", data, dir_ofs + 16 * i)
        lumps.append(Lump(_name(raw), ofs, size, ofs >= 0 and size >= 0 and ofs + size <= len(data)))
    return WadFile(path=path, data=data, kind=magic.decode(), lumps=lumps, maps=find_maps(lumps),
                   sha256=hashlib.sha256(data).hexdigest())


def _is_marker(lump: Lump) -> bool:
    """A map marker: not a map lump itself, and empty or named like a map (E1M1, MAP01)."""
    if lump.name in CLASSIC_LUMPS or lump.name in ("TEXTMAP", "ENDMAP", "ZNODES", "DIALOGUE"):
        return False
    return lump.size == 0 or re.fullmatch(r"E\dM\d+|MAP\d\d+", lump.name) is not None


def find_maps(lumps: list[Lump]) -> list[MapEntry]:
    """Maps in directory order: a marker followed by classic map lumps, or by TEXTMAP ... ENDMAP."""
    maps = []
    i = 0
    while i < len(lumps) - 1:
        nxt = lumps[i + 1].name
        if not _is_marker(lumps[i]):
            i += 1
        elif nxt == "TEXTMAP":
            group = {}
            j = i + 1
            while j < len(lumps) and lumps[j].name != "ENDMAP":
                group.setdefault(lumps[j].name, lumps[j])
                j += 1
            if j == len(lumps):
                group["__NO_ENDMAP__"] = lumps[i]
            maps.append(MapEntry(lumps[i].name, "udmf", group))
            i = j + 1
        elif nxt in CLASSIC_LUMPS:
            group = {}
            j = i + 1
            while j < len(lumps) and lumps[j].name in CLASSIC_LUMPS and lumps[j].name not in group:
                group[lumps[j].name] = lumps[j]
                j += 1
            maps.append(MapEntry(lumps[i].name, "hexen" if "BEHAVIOR" in group else "doom", group))
            i = j
        else:
            i += 1
    return maps


def read_map(wad: WadFile, entry: MapEntry) -> MapData:
    """Parse one map's lumps with omgifol and check every cross-reference."""
    if entry.fmt == "udmf":
        return _read_udmf(wad, entry)
    return _read_classic(wad, entry)


def _omg_group(wad: WadFile, entry: MapEntry, names) -> "object":
    import omg

    group = omg.NameGroup()
    group["_HEADER_"] = omg.Lump(b"")
    for n in names:
        if n in entry.lumps:
            group[n] = omg.Lump(wad.read(entry.lumps[n]))
    return group


def _read_classic(wad: WadFile, entry: MapEntry) -> MapData:
    import omg

    missing = [n for n in REQUIRED_LUMPS if n not in entry.lumps]
    if missing:
        raise NbpError(f"the map lacks the {', '.join(missing)} lump{'s' if len(missing) > 1 else ''}")
    hexen = entry.fmt == "hexen"
    for n, sizes in RECORD_SIZE.items():
        size = entry.lumps[n].size
        rec = sizes[1 if hexen else 0]
        if size % rec:
            raise NbpError(f"{n} lump of {size} bytes is not a whole number of {rec}-byte records")
    names = list(REQUIRED_LUMPS) + (["BEHAVIOR"] if hexen else [])
    group = _omg_group(wad, entry, names)
    try:
        m = omg.MapEditor(group)
    except Exception as exc:  # omgifol raises ValueError/struct errors for damaged lumps
        raise NbpError(f"omgifol cannot parse the map: {exc}") from None
    verts = np.array([(v.x, v.y) for v in m.vertexes], dtype=np.float64).reshape(-1, 2)
    lines = m.linedefs
    v1 = np.array([ln.vx_a for ln in lines], dtype=np.int64)
    v2 = np.array([ln.vx_b for ln in lines], dtype=np.int64)
    front = np.array([ln.front for ln in lines], dtype=np.int64)
    back = np.array([ln.back for ln in lines], dtype=np.int64)
    front[front == NONE_SIDE] = -1
    back[back == NONE_SIDE] = -1
    special = np.array([ln.action for ln in lines], dtype=np.int64)
    if hexen:
        tag = np.array([ln.arg0 for ln in lines], dtype=np.int64)  # Hexen specials carry the tag in arg0
    else:
        tag = np.array([ln.tag for ln in lines], dtype=np.int64)
    lower_unpegged = np.array([bool(ln.lower_unpeg) for ln in lines], dtype=bool)
    blocking = np.array([bool(ln.impassable) for ln in lines], dtype=bool)
    sides = m.sidedefs
    sectors = m.sectors
    things = np.array([(t.x, t.y, t.angle, t.type) for t in m.things], dtype=np.float64).reshape(-1, 4)
    md = MapData(
        name=entry.name, fmt=entry.fmt, specials="hexen" if hexen else "doom", vertices=verts,
        v1=v1, v2=v2, front=front, back=back, special=special, tag=tag, lower_unpegged=lower_unpegged, blocking=blocking,
        side_sector=np.array([s.sector for s in sides], dtype=np.int64),
        side_offset_y=np.array([s.off_y for s in sides], dtype=np.float64),
        tex_upper=[_txt(s.tx_up) for s in sides], tex_lower=[_txt(s.tx_low) for s in sides],
        tex_mid=[_txt(s.tx_mid) for s in sides],
        floor=np.array([s.z_floor for s in sectors], dtype=np.float64),
        ceil=np.array([s.z_ceil for s in sectors], dtype=np.float64),
        sector_tag=np.array([s.tag for s in sectors], dtype=np.int64),
        sector_special=np.array([s.type for s in sectors], dtype=np.int64),
        tex_floor=[_txt(s.tx_floor) for s in sectors], tex_ceil=[_txt(s.tx_ceil) for s in sectors],
        things=things,
    )
    _check(md)
    return md


def _txt(v) -> str:
    if isinstance(v, bytes):
        v = v.split(b"\0", 1)[0].decode("ascii", errors="replace")
    return str(v).upper() if v is not None else "-"


def _read_udmf(wad: WadFile, entry: MapEntry) -> MapData:
    import omg

    if "__NO_ENDMAP__" in entry.lumps:
        raise NbpError("the UDMF map has no ENDMAP lump")
    group = _omg_group(wad, entry, ["TEXTMAP"])
    try:
        m = omg.UMapEditor(group)
    except Exception as exc:  # omgifol's UDMF parser raises plain Exception with a line number
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise NbpError(f"cannot parse TEXTMAP: {msg[:200]}") from None
    ns = str(m.namespace or "doom").lower()
    specials = "doom" if ns in ("doom", "heretic", "strife") else "hexen"

    def num(v, default=0.0):
        try:
            return float(v) if v is not None else default
        except (TypeError, ValueError):
            raise NbpError(f"TEXTMAP holds a non-numeric value {v!r}") from None

    def idx(v):
        if v is None:
            return -1
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
            raise NbpError(f"TEXTMAP holds an invalid index {v!r}")
        return int(v)

    verts = np.array([(num(v.x), num(v.y)) for v in m.vertexes], dtype=np.float64).reshape(-1, 2)
    lines = m.linedefs
    for i, ln in enumerate(lines):
        if ln.v1 is None or ln.v2 is None or ln.sidefront is None:
            raise NbpError(f"TEXTMAP linedef {i} lacks v1, v2 or sidefront")
    tags = []
    for ln in lines:
        if specials == "hexen":
            tags.append(idx(ln.arg0 or 0))
        else:
            t = ln.arg0 if ln.arg0 else (ln.id if ln.id is not None and ln.id >= 0 else 0)
            tags.append(idx(t))
    md = MapData(
        name=entry.name, fmt="udmf", specials=specials, vertices=verts,
        v1=np.array([idx(ln.v1) for ln in lines], dtype=np.int64),
        v2=np.array([idx(ln.v2) for ln in lines], dtype=np.int64),
        front=np.array([idx(ln.sidefront) for ln in lines], dtype=np.int64),
        back=np.array([idx(ln.sideback) for ln in lines], dtype=np.int64),
        special=np.array([idx(ln.special or 0) for ln in lines], dtype=np.int64),
        tag=np.array(tags, dtype=np.int64),
        lower_unpegged=np.array([bool(ln.dontpegbottom) for ln in lines], dtype=bool),
        blocking=np.array([bool(ln.blocking) for ln in lines], dtype=bool),
        side_sector=np.array([idx(s.sector) for s in m.sidedefs], dtype=np.int64),
        side_offset_y=np.array([num(s.offsety) for s in m.sidedefs], dtype=np.float64),
        tex_upper=[_txt(s.texturetop) for s in m.sidedefs], tex_lower=[_txt(s.texturebottom) for s in m.sidedefs],
        tex_mid=[_txt(s.texturemiddle) for s in m.sidedefs],
        floor=np.array([num(s.heightfloor) for s in m.sectors], dtype=np.float64),
        ceil=np.array([num(s.heightceiling) for s in m.sectors], dtype=np.float64),
        sector_tag=np.array([idx(s.id or 0) for s in m.sectors], dtype=np.int64),
        sector_special=np.array([idx(s.special or 0) for s in m.sectors], dtype=np.int64),
        tex_floor=[_txt(s.texturefloor) for s in m.sectors], tex_ceil=[_txt(s.textureceiling) for s in m.sectors],
        things=np.array([(num(t.x), num(t.y), num(t.angle), num(t.type)) for t in m.things],
                        dtype=np.float64).reshape(-1, 4),
    )
    _check(md)
    return md


def _check(md: MapData) -> None:
    """Every index in range; absent front sides flipped or dropped (noted in ``warnings``)."""
    nv, ns, nsec = len(md.vertices), len(md.side_sector), len(md.floor)
    if len(md.v1) == 0:
        raise NbpError("the map has no linedefs")
    if nsec == 0:
        raise NbpError("the map has no sectors")
    if not np.all(np.isfinite(md.vertices)) or not np.all(np.isfinite(md.floor)) or not np.all(np.isfinite(md.ceil)):
        raise NbpError("the map holds non-finite coordinates or heights")
    for arr, what in ((md.v1, "v1"), (md.v2, "v2")):
        bad = np.flatnonzero((arr < 0) | (arr >= nv))
        if len(bad):
            raise NbpError(f"linedef {bad[0]} references vertex {arr[bad[0]]} ({what}), but the map has {nv} "
                           f"vertices" + (f" ({len(bad)} such linedefs)" if len(bad) > 1 else ""))
    for arr, what in ((md.front, "front"), (md.back, "back")):
        bad = np.flatnonzero((arr < -1) | (arr >= ns))
        if len(bad):
            raise NbpError(f"linedef {bad[0]} references sidedef {arr[bad[0]]} ({what}), but the map has {ns} "
                           f"sidedefs")
    bad = np.flatnonzero((md.side_sector < 0) | (md.side_sector >= nsec))
    if len(bad):
        raise NbpError(f"sidedef {bad[0]} references sector {md.side_sector[bad[0]]}, but the map has {nsec} sectors")
    flip = (md.front < 0) & (md.back >= 0)
    if np.any(flip):
        md.warnings.append(f"{int(flip.sum())} linedefs had only a back side (flipped)")
        md.v1[flip], md.v2[flip] = md.v2[flip].copy(), md.v1[flip].copy()
        md.front[flip], md.back[flip] = md.back[flip].copy(), -1
    if np.any(md.front < 0):
        md.warnings.append(f"{int((md.front < 0).sum())} linedefs have no sidedef (ignored)")


def texture_heights(wad_files: list[WadFile]) -> dict[str, int]:
    """Heights in Doom units of the wall textures defined in TEXTURE1/TEXTURE2 lumps (later files
    override earlier ones). Damaged lumps are skipped: heights only place two-sided mid textures."""
    out: dict[str, int] = {}
    for wad in wad_files:
        for lump in wad.lump_named("TEXTURE1") + wad.lump_named("TEXTURE2"):
            try:
                data = wad.read(lump)
                (n,) = struct.unpack_from("<i", data, 0)
                if not 0 <= n <= 65536:
                    continue
                offsets = struct.unpack_from(f"<{n}i", data, 4)
                for o in offsets:
                    name, _masked, _w, h = struct.unpack_from("<8sihh", data, o)
                    out[_name(name)] = int(h)
            except (struct.error, NbpError):
                continue
    return out
