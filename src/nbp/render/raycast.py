"""Ray casting against a triangle mesh on the CPU, behind one small interface.

Backends (measured comparison in docs/rendering.md):

- ``mitsuba``: Mitsuba 3 (``llvm_ad_rgb`` variant, Dr.Jit). Rays are generated inside Dr.Jit from
  the pose, so only the result crosses into numpy. Needs a system libLLVM (Debian ``libllvm15``);
  found automatically or through ``DRJIT_LIBLLVM_PATH``.
- ``embree``: embreex (Embree 4 wheels, no system package), the fallback.

``auto`` takes Mitsuba when it loads and Embree otherwise.
"""

from __future__ import annotations

import glob
import os
from functools import lru_cache

import numpy as np

from nbp.config import CameraConfig
from nbp.errors import NbpError
from nbp.render.camera import pixel_rays

_LLVM_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
               "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib64/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*")


@lru_cache(maxsize=1)
def _mitsuba():
    """Import Mitsuba with the LLVM variant, or return None (with the reason) if impossible."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        found = sorted(p for g in _LLVM_GLOBS for p in glob.glob(g))
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found[-1]
    try:
        import drjit as dr
        import mitsuba as mi

        mi.set_variant("llvm_ad_rgb")
        return mi, dr
    except Exception as exc:  # missing wheel, missing libLLVM, unsupported CPU
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def available_backends() -> list[str]:
    out = []
    if not isinstance(_mitsuba(), str):
        out.append("mitsuba")
    try:
        import embreex  # noqa: F401

        out.append("embree")
    except ImportError:
        pass
    return out


class RayCaster:
    """Closest-hit queries against one static mesh.

    ``vertices``: ``(V, 3)`` float world metres; ``faces``: ``(F, 3)`` int.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto"):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if backend == "auto":
            backend = "mitsuba" if not isinstance(_mitsuba(), str) else "embree"
        if backend == "mitsuba":
            self._impl = _MitsubaBackend(self.vertices, self.faces)
        elif backend == "embree":
            self._impl = _EmbreeBackend(self.vertices, self.faces)
        else:
            raise NbpError(f"unknown ray-casting backend {backend!r} (auto, mitsuba, embree)")
        self.backend = backend

    # The backends hold native scenes that cannot be pickled: a copy (pickle, deepcopy, a worker
    # process) carries the mesh and builds its own.
    def __getstate__(self) -> dict:
        return {"vertices": self.vertices, "faces": self.faces, "backend": self.backend}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["vertices"], state["faces"], state["backend"])

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest hits of rays ``(N, 3)`` with unit ``directions``.

        Returns ``t`` ``(N,)`` float32 range in metres (``inf`` on a miss) and ``face`` ``(N,)``
        int64 (``-1`` on a miss).
        """
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        if len(o) != len(d):
            raise ValueError("origins and directions differ in length")
        if len(o) == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        return self._impl.intersect(o, d)

    def render(self, cam_to_world: np.ndarray, camera: CameraConfig) -> np.ndarray:
        """z-depth image ``(H, W)`` float32 metres of a pinhole camera, NaN where nothing is hit
        (or beyond ``camera.max_range``)."""
        return self.render_async(cam_to_world, camera).result()

    def render_async(self, cam_to_world: np.ndarray, camera: CameraConfig,
                     face_ids: bool = False) -> "PendingDepth":
        """Start rendering like :meth:`render` and return at once; ``.result()`` waits for the
        image (and ``.face_ids()`` for the triangle ids, when asked for). With Mitsuba the frame
        is traced on Dr.Jit's thread pool meanwhile, so the caller can process the previous frame
        (the simulator overlaps the two); Embree renders here, before returning."""
        depth, faces = self._impl.render(np.asarray(cam_to_world, dtype=np.float64), camera, face_ids)
        return PendingDepth(depth, faces, camera)


class PendingDepth:
    """A depth image being rendered. :meth:`result`: ``(H, W)`` float32 z-depth metres, NaN = no
    depth; :meth:`face_ids`: ``(H, W)`` int32 index of the triangle hit, -1 where the depth is NaN
    (None when not asked for)."""

    def __init__(self, depth, faces, camera: CameraConfig):
        self._raw, self._raw_faces, self._camera = depth, faces, camera
        self._depth: np.ndarray | None = None
        self._faces: np.ndarray | None = None

    def result(self) -> np.ndarray:
        if self._depth is None:
            cam = self._camera
            depth = np.array(self._raw, dtype=np.float32)  # waits for the Dr.Jit kernel, if any
            far = ~(depth <= cam.max_range)
            depth[far] = np.nan
            self._depth = depth.reshape(cam.height, cam.width)
            if self._raw_faces is not None:
                faces = np.array(self._raw_faces, dtype=np.int32)
                faces[far] = -1
                self._faces = faces.reshape(cam.height, cam.width)
            self._raw = self._raw_faces = None
        return self._depth

    def face_ids(self) -> np.ndarray | None:
        self.result()
        return self._faces


@lru_cache(maxsize=8)
def _unit_rays(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit directions in the camera frame ``(H*W, 3)`` float32, and the factor
    ``(H*W,)`` float32 turning range along them into z-depth."""
    rays = pixel_rays(camera)
    norm = np.linalg.norm(rays, axis=1)
    return (rays / norm[:, None]).astype(np.float32), (1.0 / norm).astype(np.float32)


class _EmbreeBackend:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene(robust=False)
        TriangleMesh(self._scene, vertices[faces])

    def intersect(self, o, d):
        res = self._scene.run(o, d, output=1)
        face = np.asarray(res["geomID"]).astype(np.int64)
        prim = np.asarray(res["primID"]).astype(np.int64)
        t = np.asarray(res["tfar"], dtype=np.float32).copy()
        miss = face < 0
        t[miss] = np.inf
        prim[miss] = -1
        return t, prim

    def render(self, m, camera, face_ids=False):
        dirs, zfac = _unit_rays(camera)
        world = (dirs @ m[:3, :3].T.astype(np.float32))
        origins = np.broadcast_to(m[:3, 3].astype(np.float32), world.shape)
        t, prim = self.intersect(np.ascontiguousarray(origins), np.ascontiguousarray(world))
        return t * zfac, (prim if face_ids else None)


class _MitsubaBackend:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        loaded = _mitsuba()
        if isinstance(loaded, str):
            raise NbpError(f"Mitsuba backend unavailable ({loaded}); use --backend embree")
        mi, dr = loaded
        self.mi, self.dr = mi, dr
        mesh = mi.Mesh("scene", len(vertices), len(faces), has_vertex_normals=False, has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(vertices.ravel())
        params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
        params.update()
        self._scene = mi.load_dict({"type": "scene", "mesh": mesh})
        self._camera_key = None

    def intersect(self, o, d):
        mi, dr = self.mi, self.dr
        ray = mi.Ray3f(mi.Point3f(mi.Float(o[:, 0]), mi.Float(o[:, 1]), mi.Float(o[:, 2])),
                       mi.Vector3f(mi.Float(d[:, 0]), mi.Float(d[:, 1]), mi.Float(d[:, 2])))
        pi = self._scene.ray_intersect_preliminary(ray)
        valid = pi.is_valid()
        t = dr.select(valid, pi.t, dr.inf)
        prim = dr.select(valid, mi.Int32(pi.prim_index), -1)
        dr.eval(t, prim)
        return np.array(t, dtype=np.float32), np.array(prim).astype(np.int64)

    def _set_camera(self, camera: CameraConfig):
        if self._camera_key == camera:
            return
        mi = self.mi
        dirs, zfac = _unit_rays(camera)
        self._dirs = [mi.Float(dirs[:, i]) for i in range(3)]
        self._zfac = mi.Float(zfac)
        self._camera_key = camera

    def render(self, m, camera, face_ids=False):
        mi, dr = self.mi, self.dr
        self._set_camera(camera)
        # Opaque scalars: Python floats would be baked into the kernel and force a recompile per frame.
        r = [dr.opaque(mi.Float, float(v)) for v in m[:3, :3].ravel()]
        o = [dr.opaque(mi.Float, float(v)) for v in m[:3, 3]]
        dx, dy, dz = self._dirs
        direction = mi.Vector3f(r[0] * dx + r[1] * dy + r[2] * dz, r[3] * dx + r[4] * dy + r[5] * dz,
                                r[6] * dx + r[7] * dy + r[8] * dz)
        pi = self._scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(o[0], o[1], o[2]), direction), coherent=True)
        valid = pi.is_valid()
        depth = dr.select(valid, pi.t * self._zfac, dr.nan)
        if not face_ids:
            dr.eval(depth)  # launches the kernel; converting to numpy waits for it
            return depth, None
        prim = dr.select(valid, mi.Int32(pi.prim_index), -1)
        dr.eval(depth, prim)
        return depth, prim
