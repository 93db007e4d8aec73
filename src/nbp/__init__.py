"""nbp: active 3D mapping of unseen indoor scenes.

Scenes (meshes, generated Doom-like levels, WAD imports) -> simulator (depth camera agent)
-> reconstruction and coverage -> policies (random, FBE, next-best-path) -> benchmarks.
"""

__version__ = "0.1.0"
