"""A BVH over a triangle mesh whose vertices move: Embree 4 through ``ctypes``.

embreex's Python mesh constructor copies vertices and faces element by element (≈ 0.1 s for
a 110k-face avatar frame) and rebuilds the BVH on every new scene.  This binds the Embree
library that the embreex wheel ships directly: the vertex and index buffers are shared with
numpy (no copy), and when the vertices of the same triangulation move — the tracked avatar,
frame after frame — the BVH is refitted instead of rebuilt (``RTC_BUILD_QUALITY_REFIT``).
Rays are cast in packets of 16 (``rtcIntersect16``).  Only closest-hit queries along rays
are exposed: what :func:`xavatar.model.meshing.embree_winding_numbers` counts with.
"""

import ctypes
from pathlib import Path

import numpy as np

#: Embree 4 enums used here (rtcore_common.h, rtcore_buffer.h, rtcore_geometry.h,
#: rtcore_scene.h).
_BUFFER_INDEX, _BUFFER_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_GEOMETRY_TRIANGLE = 0
_QUALITY_MEDIUM, _QUALITY_REFIT = 1, 3
_SCENE_DYNAMIC, _SCENE_ROBUST = 1 << 0, 1 << 2
_INVALID_ID = 0xFFFFFFFF
#: One RTCRayHit16 packet in 4-byte words: 12 ray fields and 7 hit fields of 16 lanes each,
#: then the instance-ID arrays (their count is a build option: room for 8 levels of both
#: instID and instPrimID is left, so any build's packet fits).
_PACKET = 16
_RAY_FIELDS, _HIT_FIELDS, _SPARE_FIELDS = 12, 7, 16
_WORDS = (_RAY_FIELDS + _HIT_FIELDS + _SPARE_FIELDS) * _PACKET
_ORG_X, _TNEAR, _DIR_X, _TFAR, _MASK = 0, 3, 4, 8, 9
_PRIM_ID, _GEOM_ID = _RAY_FIELDS + 5, _RAY_FIELDS + 6

_library = None
_device = None


def _embree() -> ctypes.CDLL:
    """The Embree 4 shared library of the installed embreex wheel (ImportError without it)."""
    global _library
    if _library is not None:
        return _library
    import embreex  # noqa: F401  (ImportError where it is not installed)

    root = Path(embreex.__file__).parent
    found = sorted([*root.parent.glob("embreex.libs/libembree4*"),
                    *root.glob(".dylibs/libembree4*"), *root.glob("libembree4*")])  # fmt: skip
    if not found:
        raise ImportError(f"no Embree 4 library beside embreex in {root}")
    lib = ctypes.CDLL(str(found[0]))
    vp, u, sz = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t
    signatures = {
        "rtcNewDevice": ([ctypes.c_char_p], vp),
        "rtcReleaseDevice": ([vp], None),
        "rtcGetDeviceError": ([vp], ctypes.c_int),
        "rtcNewScene": ([vp], vp),
        "rtcSetSceneFlags": ([vp, ctypes.c_int], None),
        "rtcSetSceneBuildQuality": ([vp, ctypes.c_int], None),
        "rtcCommitScene": ([vp], None),
        "rtcReleaseScene": ([vp], None),
        "rtcNewGeometry": ([vp, ctypes.c_int], vp),
        "rtcSetSharedGeometryBuffer": ([vp, ctypes.c_int, u, ctypes.c_int, vp, sz, sz, sz], None),
        "rtcSetGeometryBuildQuality": ([vp, ctypes.c_int], None),
        "rtcUpdateGeometryBuffer": ([vp, ctypes.c_int, u], None),
        "rtcCommitGeometry": ([vp], None),
        "rtcAttachGeometry": ([vp, vp], u),
        "rtcReleaseGeometry": ([vp], None),
        "rtcIntersect16": ([vp, vp, vp, vp], None),
    }
    for name, (args, res) in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    _library = lib
    return lib


def _shared_device() -> int:
    """One Embree device per process (its thread pool is shared by every BVH)."""
    global _device
    if _device is None:
        _device = _embree().rtcNewDevice(None)
        if not _device:
            raise OSError("Embree could not create a device")
    return _device


def available() -> bool:
    """Whether the Embree library can be loaded (embreex installed, a known layout)."""
    try:
        _embree()
    except (ImportError, OSError, AttributeError):
        return False
    return True


def _aligned(shape: tuple[int, ...], dtype, alignment: int = 64) -> np.ndarray:
    """A zeroed array whose data starts on an ``alignment``-byte boundary."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.zeros(nbytes + alignment, np.uint8)
    start = -raw.ctypes.data % alignment
    return raw[start : start + nbytes].view(dtype).reshape(shape)


class TriangleBVH:
    """Closest-hit ray queries against a triangle mesh: vertices (V, 3), faces (F, 3).

    :meth:`update` moves the vertices of the same triangulation and refits the BVH (cheap;
    the tree built for the first vertices is kept, so queries slow down a little as the mesh
    moves far from them — build a new one after a re-extraction).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._lib = lib = _embree()
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"TriangleBVH needs (F, 3) faces with F ≥ 1, got {faces.shape}")
        self.vertex_count, self.face_count = len(vertices), len(faces)
        # Embree reads the last vertex with a 16-byte load: one padding row
        self._vertices = _aligned((self.vertex_count + 1, 3), np.float32, 16)
        self._faces = _aligned(faces.shape, np.uint32, 16)
        self._faces[:] = faces
        self._device = _shared_device()
        self._scene = lib.rtcNewScene(self._device)
        lib.rtcSetSceneFlags(self._scene, _SCENE_DYNAMIC | _SCENE_ROBUST)
        lib.rtcSetSceneBuildQuality(self._scene, _QUALITY_MEDIUM)
        self._geometry = lib.rtcNewGeometry(self._device, _GEOMETRY_TRIANGLE)
        share = lib.rtcSetSharedGeometryBuffer
        share(self._geometry, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, self._vertices.ctypes.data,
              0, 12, self.vertex_count)  # fmt: skip
        share(self._geometry, _BUFFER_INDEX, 0, _FORMAT_UINT3, self._faces.ctypes.data,
              0, 12, self.face_count)  # fmt: skip
        lib.rtcSetGeometryBuildQuality(self._geometry, _QUALITY_REFIT)
        self._vertices[: self.vertex_count] = vertices
        lib.rtcCommitGeometry(self._geometry)
        lib.rtcAttachGeometry(self._scene, self._geometry)
        lib.rtcCommitScene(self._scene)
        self._check("building the BVH")

    def _check(self, what: str) -> None:
        code = self._lib.rtcGetDeviceError(self._device)
        if code:
            raise RuntimeError(f"Embree error {code} while {what}")

    def update(self, vertices: np.ndarray) -> None:
        """Move the mesh to vertices (V, 3) (same V and faces as built) and refit the BVH."""
        if len(vertices) != self.vertex_count:
            raise ValueError(f"TriangleBVH holds {self.vertex_count} vertices, got {len(vertices)}")
        self._vertices[: self.vertex_count] = vertices
        self._lib.rtcUpdateGeometryBuffer(self._geometry, _BUFFER_VERTEX, 0)
        self._lib.rtcCommitGeometry(self._geometry)
        self._lib.rtcCommitScene(self._scene)
        self._check("refitting the BVH")

    def intersect(self, origins: np.ndarray, directions: np.ndarray,
                  tnear: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Closest hits of rays origins (N, 3) + t · directions (N, 3), t > tnear (N,) →
        t (N,) float32 (inf where the ray misses) and the hit face (N,) int64 (−1: none)."""
        n = len(origins)
        if n == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        packets = -(-n // _PACKET)
        m = packets * _PACKET
        words = _aligned((packets, _WORDS), np.float32)
        lanes = words[:, : (_RAY_FIELDS + _HIT_FIELDS) * _PACKET].reshape(packets, -1, _PACKET)
        bits = lanes.view(np.uint32)

        def put(field: int, values) -> None:
            flat = np.zeros(m, np.float32)
            flat[:n] = values
            lanes[:, field] = flat.reshape(packets, _PACKET)

        origins = np.asarray(origins, np.float32)
        directions = np.asarray(directions, np.float32)
        for c in range(3):
            put(_ORG_X + c, origins[:, c])
            put(_DIR_X + c, directions[:, c])
        put(_TNEAR, np.broadcast_to(np.asarray(tnear, np.float32), (n,)))
        put(_TFAR, np.inf)
        bits[:, _MASK] = _INVALID_ID  # every ray sees every geometry
        bits[:, _GEOM_ID] = _INVALID_ID
        bits[:, _PRIM_ID] = _INVALID_ID
        valid = _aligned((packets, _PACKET), np.int32)
        valid.reshape(-1)[:n] = -1
        intersect, scene = self._lib.rtcIntersect16, self._scene
        base, stride = words.ctypes.data, words.strides[0]
        vbase, vstride = valid.ctypes.data, valid.strides[0]
        for k in range(packets):
            intersect(vbase + k * vstride, scene, base + k * stride, None)
        t = lanes[:, _TFAR].reshape(-1)[:n].copy()
        prim = bits[:, _PRIM_ID].reshape(-1)[:n].astype(np.int64)
        missed = bits[:, _GEOM_ID].reshape(-1)[:n] == _INVALID_ID
        t[missed], prim[missed] = np.inf, -1
        return t, prim

    def close(self) -> None:
        """Release the Embree objects (also done when the BVH is garbage-collected)."""
        lib = self._lib
        if getattr(self, "_scene", None):
            lib.rtcReleaseGeometry(self._geometry)
            lib.rtcReleaseScene(self._scene)
            self._scene = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the library may be gone already
            pass
