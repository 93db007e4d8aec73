"""Doom maps from WAD files (classic binary and UDMF) as nbp scenes. See docs/wad-import.md."""

from nbp.scenes.wad.importer import (DEFAULT_UNITS_PER_METRE, ImportedMap, MapResult, analyse, convert_map,
                                     import_wad, write_scene)
from nbp.scenes.wad.reader import open_wad, parse_wad_bytes, read_map

__all__ = ["DEFAULT_UNITS_PER_METRE", "ImportedMap", "MapResult", "analyse", "convert_map", "import_wad",
           "open_wad", "parse_wad_bytes", "read_map", "write_scene"]
