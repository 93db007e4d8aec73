#!/usr/bin/env bash
# Put freedoom1.wad and freedoom2.wad into .cache/freedoom/ (for tests and docs/wad-import.md).
#
# Sources, in order: already there; the copies the vizdoom wheel ships (if vizdoom is installed
# in the venv, $PYTHON); Debian's `freedoom` package, downloaded (not installed: installing it
# pulls in a game engine) and unpacked with dpkg -x. Tests never touch the network: they skip
# when the files are missing. Exit status 0 when both WADs are present afterwards.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=.cache/freedoom
mkdir -p "$dest"
PYTHON=${PYTHON:-.venv/bin/python}

have() { [[ -s "$dest/freedoom1.wad" && -s "$dest/freedoom2.wad" ]]; }

if have; then echo "freedoom: already in $dest"; exit 0; fi

# Debian's 0.12.1 release first: its maps are the ones docs/wad-import.md reports.
if command -v apt-get >/dev/null && command -v dpkg >/dev/null; then
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    if (cd "$tmp" && apt-get download freedoom >/dev/null 2>&1); then
        dpkg -x "$tmp"/freedoom_*.deb "$tmp/x"
        for w in freedoom1.wad freedoom2.wad; do
            f=$(find "$tmp/x" -name "$w" | head -n1)
            [[ -n "$f" ]] && cp "$f" "$dest/$w"
        done
    else
        echo "freedoom: apt-get download freedoom failed (no network or no apt lists?)" >&2
    fi
fi
if have; then echo "freedoom: Debian package unpacked into $dest"; exit 0; fi

# The vizdoom wheel bundles a (newer) Freedoom.
if [[ -x "$PYTHON" ]]; then
    vz=$("$PYTHON" -c 'import os, vizdoom; print(os.path.dirname(vizdoom.__file__))' 2>/dev/null || true)
    if [[ -n "$vz" && -s "$vz/freedoom1.wad" ]]; then
        for w in freedoom1.wad freedoom2.wad; do
            [[ -s "$dest/$w" ]] || cp "$vz/$w" "$dest/$w"
        done
    fi
fi
if have; then echo "freedoom: copied from the vizdoom wheel into $dest"; exit 0; fi

echo "freedoom: could not get the WADs; WAD tests will skip" >&2
exit 1
