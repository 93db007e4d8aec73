"""The per-map table of docs/wad-import.md, from the ``meta.json`` files an import wrote.

    python -m nbp.scenes.wad.report .cache/wad-scenes/freedoom2
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def markdown_table(folder: str | Path) -> str:
    """One row per scene folder under ``folder``: triangles, all sector floor area, reachable floor
    space (m^2, and as a share of the sector area), navigation complexity, import seconds."""
    rows = []
    metas = sorted(Path(folder).glob("*/meta.json"))
    for p in metas:
        m = json.loads(p.read_text())
        total = m.get("sector_floor_area")
        fs = m.get("floor_space")
        share = f"{100 * fs / total:.0f}%" if total and fs is not None else "-"
        rows.append(f"| {m['map']} | {m['triangles']:,} | {total:,.0f} | {fs:,.0f} | {share} | "
                    f"{m.get('navigation_complexity', float('nan')):.2f} | {m.get('import_seconds', float('nan')):.1f} |")
    head = ("| map | triangles | sector floor area (m²) | reachable floor space (m²) | share | "
            "navigation complexity | import (s) |\n|---|---:|---:|---:|---:|---:|---:|")
    return head + "\n" + "\n".join(rows)


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(markdown_table(arg))
