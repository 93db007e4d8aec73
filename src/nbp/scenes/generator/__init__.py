"""Procedural Doom-like levels at four difficulties (simple, normal, hard, insane).

``generate_map(level, seed, overrides)`` (:mod:`.level`) gives one map (mesh arrays + meta);
:mod:`.dataset` writes folders of them and reads their statistics; :mod:`.cli` adds
``nbp dataset generate | stats | show``. Presets and parameter ranges: ``levels.json``.
See docs/dataset.md.
"""
