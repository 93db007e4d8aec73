import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402

from nbp.config import sim_preset  # noqa: E402
from nbp.scenes.builtin import rooms_mesh  # noqa: E402
from nbp.scenes.scene import build_scene  # noqa: E402


@pytest.fixture(scope="session")
def tiny_sim():
    return sim_preset("tiny")


@pytest.fixture(scope="session")
def small_scene(tiny_sim):
    mesh, meta = rooms_mesh("small")
    return build_scene(mesh, tiny_sim.agent, tiny_sim.coverage, meta=meta, name="small")


@pytest.fixture()
def small_scene_dir(tmp_path):
    """A scene folder on disk: mesh.obj + meta.json of the small built-in scene."""
    import json

    mesh, meta = rooms_mesh("small")
    d = tmp_path / "scenes" / "small"
    d.mkdir(parents=True)
    mesh.export(d / "mesh.obj")
    (d / "meta.json").write_text(json.dumps(meta))
    return d
