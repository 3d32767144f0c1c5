"""Readers and writers for the X-Humans subject layout (SPEC §3) and our open-body-model variant.

```
<subject>/
  gender.txt  mean_shape_smplx.npy          SMPL-X subjects
  body_model.json                           open-body-model subjects (docs/data-format.md)
  train|test/<Take>/
    meshes_pkl/mesh-fXXXXX.pkl               {vertices, normals, uvs, faces}
    meshes_pkl/atlas-fXXXXX.pkl              (H, W, 3) uint8 texture atlas
    SMPLX/mesh-fXXXXX_smplx.pkl (+ .ply)     SMPL-X registration
    ANNY/mesh-fXXXXX_anny.pkl (+ .ply)       Anny registration (ours)
    render/image/color_XXXXXX.png  render/depth/depth_XXXXXX.tiff  render/cameras.npz
    meshes_ply/mesh-fXXXXX.ply               optional: scan with baked colours, if shipped
```

Every reader validates what it reads and raises :class:`DataError` with one line naming the
file and the problem.  Pickles are read with :func:`xavatar.safeload.load_pickle`, which refuses
any file that would run code.

Derived data (scans with per-vertex colours baked from the atlas, coloured point clouds from
RGB-D) is cached in the xavatar cache folder (``$XAVATAR_CACHE_DIR`` or ``~/.cache/xavatar``),
never in the dataset: ``colored_scans/<key>.ply`` and ``rgbd_pcl/<key>.ply``, where ``<key>``
is the SHA-1 of the source files' bytes and the cache format version.  A moved or renamed
dataset therefore reuses its cache, and a changed source file gets a fresh entry.  A
``meshes_ply/mesh-fXXXXX.ply`` that ships with the dataset (or a ``pcl/pcl-fXXXXX.ply`` an older
xavatar wrote there) is read when it is newer than its sources.  ``XAVATAR_CACHE_IN_DATASET=1``
restores the old placement: the caches are then written to exactly those dataset paths.
"""

import hashlib
import json
import logging
import os
import pickle
import re
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xavatar.errors import DataError
from xavatar.io import cache_dir
from xavatar.safeload import load_pickle

log = logging.getLogger(__name__)

SPLITS = ("train", "test")
SUBJECT_FORMAT = "xavatar-subject"
SUBJECT_FORMAT_VERSION = 1
_MESH_RE = re.compile(r"^mesh-f(\d+)\.pkl$")
_ATLAS_RE = re.compile(r"^atlas-f(\d+)\.pkl$")

#: SMPL-X registration keys and their sizes in the X-Humans pkl files.
SMPLX_KEYS = {
    "global_orient": 3, "transl": 3, "body_pose": 63, "left_hand_pose": 45,
    "right_hand_pose": 45, "jaw_pose": 3, "leye_pose": 3, "reye_pose": 3,
    "expression": 10, "betas": 10,
}  # fmt: skip


@dataclass
class ScanMesh:
    """One scan: vertices (V, 3) float32 m, faces (F, 3) int64, normals (V, 3), uvs (V, 2)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None


def _load_pickle(path: Path):
    # data files may hold only arrays and plain containers: anything else could run code
    return load_pickle(path, error=DataError)


def _array(path: Path, data: dict, key: str, cols: int | None, dtype, rows: int | None = None):
    if key not in data:
        raise DataError(f"{path}: missing key {key!r}")
    try:
        a = np.asarray(data[key], dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: {key} is not numeric ({exc})") from exc
    if cols is not None and (a.ndim != 2 or a.shape[1] != cols):
        raise DataError(f"{path}: {key} must have shape (N, {cols}), got {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise DataError(f"{path}: {key} has {a.shape[0]} rows, expected {rows}")
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise DataError(f"{path}: {key} contains NaN/inf")
    return a


def _face_indices(path: Path, data: dict) -> np.ndarray:
    """``faces`` as (F, 3) int64, refusing values that are not whole numbers (a float array of
    whole numbers, as some exporters write, is accepted)."""
    raw = _array(path, data, "faces", 3, None)
    if raw.dtype.kind in "iu":
        return raw.astype(np.int64)
    if raw.dtype.kind != "f":
        raise DataError(f"{path}: faces must be integer vertex indices, got dtype {raw.dtype}")
    fractional = raw != np.round(raw)
    if fractional.any():
        raise DataError(f"{path}: faces must be integer vertex indices, got {raw[fractional][0]:g}")
    if raw.size and np.abs(raw).max() >= 2**53:
        raise DataError(f"{path}: face indices too large (e.g. {np.abs(raw).max():g})")
    return raw.astype(np.int64)


def read_scan_pkl(path: str | Path) -> ScanMesh:
    path = Path(path)
    data = _load_pickle(path)
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a dict with vertices/normals/uvs/faces")
    v = _array(path, data, "vertices", 3, np.float32)
    f = _face_indices(path, data)
    if len(v) == 0 or len(f) == 0:
        raise DataError(f"{path}: empty mesh")
    if f.min() < 0 or f.max() >= len(v):
        bad = f[(f < 0) | (f >= len(v))][0]
        raise DataError(f"{path}: face indices outside 0..{len(v) - 1} (e.g. {bad})")
    n = _array(path, data, "normals", 3, np.float32, len(v)) if "normals" in data else None
    uv = _array(path, data, "uvs", 2, np.float32, len(v)) if "uvs" in data else None
    return ScanMesh(v, f, n, uv)


def write_scan_pkl(path: str | Path, mesh: ScanMesh) -> None:
    data = {"vertices": mesh.vertices.astype(np.float32), "faces": mesh.faces.astype(np.int64)}
    if mesh.normals is not None:
        data["normals"] = mesh.normals.astype(np.float32)
    if mesh.uvs is not None:
        data["uvs"] = mesh.uvs.astype(np.float32)
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=4)


def read_atlas_pkl(path: str | Path) -> np.ndarray:
    path = Path(path)
    atlas = np.asarray(_load_pickle(path))
    if atlas.ndim != 3 or atlas.shape[2] not in (3, 4) or atlas.dtype != np.uint8:
        raise DataError(
            f"{path}: atlas must be an (H, W, 3) uint8 image, got {atlas.shape} {atlas.dtype}"
        )
    return atlas[..., :3]


def write_atlas_pkl(path: str | Path, atlas: np.ndarray) -> None:
    with open(path, "wb") as f:
        pickle.dump(np.ascontiguousarray(atlas[..., :3], dtype=np.uint8), f, protocol=4)


def bake_vertex_colors(uvs: np.ndarray, atlas: np.ndarray) -> np.ndarray:
    """Per-vertex colours (V, 3) uint8 from uvs (V, 2) and the atlas (row 0 = v = 1, so the image
    is flipped top-bottom before indexing, as the official preprocessing does)."""
    from xavatar.render.raycast import sample_atlas

    return np.clip(sample_atlas(atlas, uvs) + 0.5, 0, 255).astype(np.uint8)


def read_params_pkl(path: str | Path, sizes: dict[str, int]) -> dict[str, np.ndarray]:
    """A registration pkl (X-Humans SMPL-X or our Anny files) → {key: (size,) float32}."""
    path = Path(path)
    data = _load_pickle(path)
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a dict of parameters")
    out = {}
    for key, size in sizes.items():
        if key not in data:
            raise DataError(f"{path}: missing parameter {key!r}")
        try:
            a = np.asarray(data[key], dtype=np.float32).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{path}: {key} is not numeric ({exc})") from exc
        if a.size != size:
            raise DataError(f"{path}: {key} has {a.size} values, expected {size}")
        if not np.isfinite(a).all():
            raise DataError(f"{path}: {key} contains NaN/inf")
        out[key] = a
    return out


def write_params_pkl(path: str | Path, params: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        pickle.dump({k: np.asarray(v, np.float32) for k, v in params.items()}, f, protocol=4)


def read_cameras(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``render/cameras.npz`` → intrinsic (3, 3), extrinsic (N, 4, 4) world → camera (OpenCV)."""
    path = Path(path)
    try:
        data = np.load(path)
        k, e = np.asarray(data["intrinsic"], float), np.asarray(data["extrinsic"], float)
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except KeyError as exc:
        raise DataError(f"{path}: missing {exc}") from None
    except Exception as exc:
        raise DataError(f"{path} is not a readable cameras.npz ({exc})") from exc
    if k.shape != (3, 3) or e.ndim != 3 or e.shape[1:] != (4, 4):
        raise DataError(
            f"{path}: expected intrinsic (3, 3) and extrinsic (N, 4, 4), got {k.shape}, {e.shape}"
        )
    if not (np.isfinite(k).all() and np.isfinite(e).all()):
        raise DataError(f"{path}: cameras contain NaN/inf")
    return k, e


def read_depth(path: str | Path) -> np.ndarray:
    """A depth TIFF → (H, W) float32 camera-z in metres.

    Float images are metres (our synth, X-Humans); uint16 images are millimetres (the usual
    format of RGB-D cameras: Kinect, RealSense) and are divided by 1000.  0, NaN, inf and values
    over 10 m mark invalid pixels (kept as they are; :func:`rgbd_point_cloud` drops them).
    """
    import tifffile

    try:
        raw = np.asarray(tifffile.imread(path))
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except Exception as exc:
        raise DataError(f"{path} is not a readable depth TIFF ({exc})") from exc
    if raw.ndim != 2:
        raise DataError(f"{path}: depth must be a single-channel image, got shape {raw.shape}")
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) / 1000
    if raw.dtype.kind != "f":
        raise DataError(
            f"{path}: depth must be float metres or uint16 millimetres, got dtype {raw.dtype}"
        )
    return raw.astype(np.float32)


def write_depth(path: str | Path, depth: np.ndarray) -> None:
    import tifffile

    tifffile.imwrite(path, depth.astype(np.float32), compression="zlib")


def read_color(path: str | Path) -> np.ndarray:
    import imageio.v3 as iio

    try:
        img = np.asarray(iio.imread(path))
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    except Exception as exc:
        raise DataError(f"{path} is not a readable image ({exc})") from exc
    if img.ndim != 3 or img.shape[2] < 3:
        raise DataError(f"{path}: expected an RGB image, got shape {img.shape}")
    return img[..., :3].astype(np.uint8)


# ---- subjects ------------------------------------------------------------------------------


@dataclass
class Take:
    """One sequence folder (``train/Take1``): its frame ids and where each file lives."""

    path: Path
    split: str
    frames: list[int]
    params_dir: str  # "SMPLX" or "ANNY"

    @property
    def name(self) -> str:
        return self.path.name

    def mesh_file(self, frame: int) -> Path:
        return self.path / "meshes_pkl" / f"mesh-f{frame:05d}.pkl"

    def atlas_file(self, frame: int) -> Path:
        return self.path / "meshes_pkl" / f"atlas-f{frame:05d}.pkl"

    def scan_colors(self, frame: int, scan: ScanMesh) -> np.ndarray | None:
        """(Vs, 3) uint8 vertex colours of ``scan`` (this frame's mesh) baked from the frame's
        texture atlas, or None when the scan has no UVs or the atlas is missing."""
        if scan.uvs is None or not self.atlas_file(frame).exists():
            return None
        return bake_vertex_colors(scan.uvs, read_atlas_pkl(self.atlas_file(frame)))

    def params_file(self, frame: int) -> Path:
        suffix = self.params_dir.lower()
        return self.path / self.params_dir / f"mesh-f{frame:05d}_{suffix}.pkl"

    def registration_ply(self, frame: int) -> Path:
        return self.params_file(frame).with_suffix(".ply")

    def colored_ply(self, frame: int) -> Path:
        """The in-dataset coloured scan: read if shipped, written only with
        ``XAVATAR_CACHE_IN_DATASET=1`` (see :func:`colored_scan_cache`)."""
        return self.path / "meshes_ply" / f"mesh-f{frame:05d}.ply"

    def point_cloud_ply(self, frame: int) -> Path:
        """The in-dataset RGB-D point cloud, read if present, written only with
        ``XAVATAR_CACHE_IN_DATASET=1`` (see :func:`point_cloud_cache`)."""
        return self.path / "pcl" / f"pcl-f{frame:05d}.ply"

    def color_image(self, frame: int) -> Path:
        return self.path / "render" / "image" / f"color_{frame:06d}.png"

    def depth_image(self, frame: int) -> Path:
        return self.path / "render" / "depth" / f"depth_{frame:06d}.tiff"

    @property
    def cameras_file(self) -> Path:
        return self.path / "render" / "cameras.npz"


def _frame_ids(folder: Path, pattern: re.Pattern) -> list[int]:
    return sorted(int(m.group(1)) for p in folder.iterdir() if (m := pattern.match(p.name)))


@dataclass
class Subject:
    """A subject folder in the X-Humans layout (SMPL-X or Anny registrations).

    ``body_model``: "smplx" or "anny"; ``shape``: mean SMPL-X betas (10,) or Anny phenotype (6,);
    ``gender``: from gender.txt (SMPL-X) or body_model.json.
    """

    root: Path
    body_model: str
    shape: np.ndarray
    gender: str
    takes: dict[str, list[Take]]
    meta: dict

    @staticmethod
    def open(root: str | Path) -> "Subject":
        root = Path(root)
        if not root.is_dir():
            raise DataError(f"subject folder {root} does not exist")
        splits = [s for s in SPLITS if (root / s).is_dir()]
        if not splits:
            raise DataError(f"{root} is not a subject folder: it has neither train/ nor test/")
        meta: dict = {}
        if (root / "body_model.json").is_file():
            try:
                meta = json.loads((root / "body_model.json").read_text())
            except json.JSONDecodeError as exc:
                raise DataError(f"{root / 'body_model.json'} is not valid JSON ({exc})") from exc
            body_model, shape, gender = _check_subject_meta(root / "body_model.json", meta)
        elif (root / "mean_shape_smplx.npy").is_file():
            body_model = "smplx"
            try:
                shape = np.load(root / "mean_shape_smplx.npy").astype(np.float32).reshape(-1)
            except Exception as exc:
                raise DataError(f"{root / 'mean_shape_smplx.npy'} is not readable ({exc})") from exc
            if shape.size != 10 or not np.isfinite(shape).all():
                raise DataError(f"{root / 'mean_shape_smplx.npy'}: expected 10 finite betas")
            gender_file = root / "gender.txt"
            gender = gender_file.read_text().strip() if gender_file.is_file() else "neutral"
        else:
            raise DataError(
                f"{root}: no body model description — expected mean_shape_smplx.npy (SMPL-X "
                "subject) or body_model.json (open-body-model subject)"
            )
        params_dir = "ANNY" if body_model == "anny" else "SMPLX"
        takes = {s: _open_takes(root / s, s, params_dir) for s in splits}
        _check_atlases(root, [t for split in takes.values() for t in split])
        return Subject(root, body_model, shape, gender, takes, meta)

    def all_takes(self, split: str) -> list[Take]:
        if split not in self.takes:
            raise DataError(f"{self.root} has no {split}/ split")
        return self.takes[split]


def _check_subject_meta(path: Path, meta: dict) -> tuple[str, np.ndarray, str]:
    if meta.get("format") != SUBJECT_FORMAT:
        raise DataError(f"{path}: 'format' must be {SUBJECT_FORMAT!r}")
    version = meta.get("version")
    if version != SUBJECT_FORMAT_VERSION:
        raise DataError(
            f"{path}: unsupported version {version!r} (this xavatar reads {SUBJECT_FORMAT_VERSION})"
        )
    body_model = meta.get("body_model")
    if body_model not in ("anny", "smplx"):
        raise DataError(f"{path}: body_model must be 'anny' or 'smplx', got {body_model!r}")
    try:
        shape = np.asarray(meta["shape"], np.float32).reshape(-1)
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{path}: 'shape' must be a list of numbers") from None
    want = 6 if body_model == "anny" else 10
    if shape.size != want or not np.isfinite(shape).all():
        raise DataError(f"{path}: 'shape' must hold {want} finite values for {body_model}")
    return body_model, shape, str(meta.get("gender", "neutral"))


def _open_takes(split_dir: Path, split: str, params_dir: str) -> list[Take]:
    takes = []
    suffix = params_dir.lower()
    params_re = re.compile(rf"^mesh-f(\d+)_{suffix}\.pkl$")
    for take_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        meshes = take_dir / "meshes_pkl"
        regs = take_dir / params_dir
        if not meshes.is_dir():
            raise DataError(f"{take_dir}: missing meshes_pkl/ folder")
        if not regs.is_dir():
            raise DataError(f"{take_dir}: missing {params_dir}/ registration folder")
        mesh_ids = _frame_ids(meshes, _MESH_RE)
        reg_ids = _frame_ids(regs, params_re)
        if not mesh_ids:
            raise DataError(f"{meshes}: no mesh-fXXXXX.pkl frames")
        if mesh_ids != reg_ids:
            only_mesh = sorted(set(mesh_ids) - set(reg_ids))[:5]
            only_reg = sorted(set(reg_ids) - set(mesh_ids))[:5]
            raise DataError(
                f"{take_dir}: {len(mesh_ids)} scans but {len(reg_ids)} {params_dir} files "
                f"(frames without registration: {only_mesh}; without scan: {only_reg})"
            )
        takes.append(Take(take_dir, split, mesh_ids, params_dir))
    if not takes:
        raise DataError(f"{split_dir}: no take folders")
    return takes


def _check_atlases(root: Path, takes: list[Take]) -> None:
    """Every scan has its texture atlas, or none of the subject's scans has one.

    Some atlases missing (a frame of a take, or whole takes while others have them) is a
    :class:`DataError` naming the first missing file.  A subject without any atlas is accepted
    with a warning (its scans get a uniform grey colour) unless its scans carry texture
    coordinates, i.e. expect an atlas that was deleted.
    """
    have = {t.path: set(_frame_ids(t.path / "meshes_pkl", _ATLAS_RE)) for t in takes}
    if not any(have.values()):
        first = takes[0]
        if read_scan_pkl(first.mesh_file(first.frames[0])).uvs is not None:
            raise DataError(
                f"missing file {first.atlas_file(first.frames[0])}: the scans have texture "
                "coordinates (uvs) but the subject has no texture atlas at all — restore the "
                "atlases, or drop 'uvs' from the scans to train without colour"
            )
        log.warning("%s: no texture atlases (meshes_pkl/atlas-fXXXXX.pkl); the scans are "
                    "coloured uniform grey", root)  # fmt: skip
        return
    for take in takes:
        missing = [f for f in take.frames if f not in have[take.path]]
        if missing:
            raise DataError(
                f"missing file {take.atlas_file(missing[0])} (texture atlas): "
                f"{len(missing)} of the {len(take.frames)} scans of {take.split}/{take.name} "
                "have no atlas while other scans of the subject do"
            )


# ---- derived data, cached outside the dataset -----------------------------------------------

#: Bump when a cache file would hold something else for the same sources (colour baking,
#: back-projection, PLY layout): entries of the old format are then never looked up again.
CACHE_FORMAT_VERSION = 1
#: Part of the RGB-D point-cloud cache key: change it when the back-projection changes (the
#: clouds cached before kNN normals then get rebuilt, the scan caches stay).
_POINT_CLOUD_METHOD = "normals knn30"
#: Set to 1 to write the caches into the dataset (``meshes_ply/``, ``pcl/``) as before.
CACHE_IN_DATASET_ENV = "XAVATAR_CACHE_IN_DATASET"


def cache_in_dataset() -> bool:
    """Whether the user opted in to caching derived files inside the dataset folder."""
    return os.environ.get(CACHE_IN_DATASET_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _content_key(kind: str, sources: Iterable[Path], extra: str = "") -> str:
    """SHA-1 of the cache format, ``kind``, ``extra`` and the bytes of every source file.

    Names and places of the sources are left out on purpose: a moved or renamed dataset keeps
    its cache, while any change to a file's content gives a new key.
    """
    h = hashlib.sha1(f"xavatar {kind} v{CACHE_FORMAT_VERSION} {extra}".encode())
    for path in sources:
        try:
            with open(path, "rb") as f:
                h.update(hashlib.file_digest(f, "sha1").digest())
        except FileNotFoundError:
            raise DataError(f"missing file {path}") from None
    return h.hexdigest()


def _is_fresh(path: Path, sources: Iterable[Path]) -> bool:
    """``path`` exists and is not older than any existing source.

    For the in-dataset files, which are named by frame rather than by content, so only their
    modification times can tell that a source changed after them.
    """
    if not path.is_file():
        return False
    mtime = path.stat().st_mtime
    return all(s.stat().st_mtime <= mtime for s in sources if s.exists())


def _write_cache(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a uniquely named temp file in the same folder, then
    ``os.replace``, so readers (or a parallel writer) never see half a file.  A cache that
    cannot be written only costs a rebuild next time, so that is a warning, not an error."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        log.warning("could not write the cache file %s (%s)", path, exc.strerror or exc)


def _colored_scan_sources(take: Take, frame: int) -> list[Path]:
    return [take.mesh_file(frame), take.atlas_file(frame)]


def colored_scan_cache(take: Take, frame: int) -> Path:
    """Where :func:`colored_scan` caches ``frame``: ``<cache>/colored_scans/<sha1>.ply`` keyed by
    the scan and atlas pkl bytes, or ``take.colored_ply(frame)`` with
    ``XAVATAR_CACHE_IN_DATASET=1``."""
    if cache_in_dataset():
        return take.colored_ply(frame)
    key = _content_key("colored-scan", _colored_scan_sources(take, frame))
    return cache_dir() / "colored_scans" / f"{key}.ply"


def _load_mesh_ply(path: Path):
    """A cached trimesh, or None when the file is unreadable (it is then rebuilt)."""
    import trimesh

    try:
        return trimesh.load(path, process=False)
    except Exception:
        return None


def colored_scan(take: Take, frame: int):
    """The scan of ``frame`` as a trimesh with per-vertex colours baked from its atlas
    (``mesh.visual.vertex_colors``: (V, 4) uint8 RGBA, alpha 255).

    Reads a shipped ``meshes_ply/mesh-fXXXXX.ply`` newer than its sources, otherwise the cache
    of :func:`colored_scan_cache`, and builds that cache when missing or unreadable.
    """
    import trimesh

    sources = _colored_scan_sources(take, frame)
    shipped = take.colored_ply(frame)
    if _is_fresh(shipped, sources) and (mesh := _load_mesh_ply(shipped)) is not None:
        return mesh
    src, atlas = sources
    if not atlas.is_file():
        raise DataError(f"missing file {atlas} (the scan's texture atlas)")
    cache = colored_scan_cache(take, frame)
    if cache != shipped and cache.is_file() and (mesh := _load_mesh_ply(cache)) is not None:
        return mesh
    scan = read_scan_pkl(src)
    if scan.uvs is None:
        raise DataError(f"{src}: no 'uvs' to bake colours from")
    colors = take.scan_colors(frame, scan)  # not None: uvs and atlas are there
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, vertex_normals=scan.normals,
                           vertex_colors=colors, process=False)  # fmt: skip
    _write_cache(cache, mesh.export(file_type="ply"))
    return mesh


def _point_cloud_sources(take: Take, frame: int) -> list[Path]:
    return [take.cameras_file, take.depth_image(frame), take.color_image(frame)]


def point_cloud_cache(take: Take, frame: int) -> Path:
    """Where :func:`rgbd_point_cloud` caches ``frame``: ``<cache>/rgbd_pcl/<sha1>.ply`` keyed by
    the cameras, depth and colour files and the frame's view index, or
    ``take.point_cloud_ply(frame)`` with ``XAVATAR_CACHE_IN_DATASET=1``."""
    if cache_in_dataset():
        return take.point_cloud_ply(frame)
    view = take.frames.index(frame)
    extra = f"view {view} {_POINT_CLOUD_METHOD}"
    key = _content_key("rgbd-pcl", _point_cloud_sources(take, frame), extra)
    return cache_dir() / "rgbd_pcl" / f"{key}.ply"


def rgbd_point_cloud(take: Take, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-projected point cloud of ``frame``'s RGB-D render: points (N, 3), colours (N, 3)
    uint8, normals (N, 3) from the local neighbourhood, facing the camera
    (:func:`xavatar.render.backproject.backproject`).

    Reads an in-dataset ``pcl/pcl-fXXXXX.ply`` newer than its sources, otherwise the cache of
    :func:`point_cloud_cache`, and builds that cache when missing or unreadable.  Missing
    files, a cameras.npz without exactly one extrinsic per frame of the take and a depth image
    without any valid pixel are a :class:`DataError`.
    """
    from xavatar.render.backproject import backproject

    sources = _point_cloud_sources(take, frame)
    shipped = take.point_cloud_ply(frame)
    if _is_fresh(shipped, sources) and (cloud := _read_point_ply(shipped)) is not None:
        return cloud
    cameras = _check_rgbd_sources(take, frame)  # before the cache: stale views are not reused
    cache = point_cloud_cache(take, frame)
    if cache != shipped and cache.is_file() and (cloud := _read_point_ply(cache)) is not None:
        return cloud
    depth, cam = rgbd_view(take, frame, cameras)
    color = read_color(take.color_image(frame))
    if color.shape[:2] != depth.shape:
        raise DataError(f"{take.color_image(frame)}: image {color.shape[:2]} ≠ depth {depth.shape}")
    points, colors, normals = backproject(depth, cam, color)
    _write_cache(cache, _point_ply_bytes(points, colors, normals))
    return points, colors, normals


def _check_rgbd_sources(take: Take, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """The cameras (intrinsic (3, 3), extrinsics (T, 4, 4)) of a take whose ``frame`` has all
    its RGB-D files and whose cameras.npz holds one extrinsic per frame (else DataError)."""
    where = f"frame {frame} of {take.split}/{take.name}"
    for path, what in zip(_point_cloud_sources(take, frame),
                          ("cameras", "depth image", "colour image"), strict=True):  # fmt: skip
        if not path.is_file():
            raise DataError(f"missing file {path} (the {what} of {where})")
    k, ext = read_cameras(take.cameras_file)
    if len(ext) != len(take.frames):
        raise DataError(
            f"{take.cameras_file}: {len(ext)} extrinsics but {take.split}/{take.name} has "
            f"{len(take.frames)} frames (one camera per frame, in frame order)"
        )
    return k, ext


def rgbd_view(take: Take, frame: int, cameras: tuple[np.ndarray, np.ndarray] | None = None):
    """``frame``'s depth image (H, W) float32 metres and its :class:`~xavatar.render.camera.Camera`;
    a DataError for missing files, a camera count that does not match the take's frames, or a
    depth image without any valid pixel.  ``cameras``: the take's (K, extrinsics) when already
    checked by the caller (:func:`_check_rgbd_sources`)."""
    from xavatar.render.backproject import MAX_DEPTH, valid_depth
    from xavatar.render.camera import Camera

    k, ext = cameras if cameras is not None else _check_rgbd_sources(take, frame)
    depth = read_depth(take.depth_image(frame))
    if not valid_depth(depth).any():
        raise DataError(
            f"{take.depth_image(frame)}: all depth values are invalid (0, NaN, inf or "
            f"> {MAX_DEPTH:g} m); depth must be float metres or uint16 millimetres"
        )
    index = take.frames.index(frame)
    return depth, Camera(k, ext[index], depth.shape[1], depth.shape[0])


def _read_point_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """points (N, 3), colours (N, 3) uint8 and normals (N, 3) of a cached point cloud, or None
    when the file is unreadable (it is then rebuilt)."""
    import trimesh

    try:
        pc = trimesh.load(path, process=False)
        normals = np.asarray(pc.metadata["_ply_raw"]["vertex"]["data"][["nx", "ny", "nz"]].tolist())
        return np.asarray(pc.vertices), np.asarray(pc.colors)[:, :3], normals
    except Exception:
        return None


def _point_ply_bytes(points, colors, normals) -> bytes:
    """Binary PLY with x y z nx ny nz red green blue."""
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
             ("nz", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]  # fmt: skip
    data = np.empty(len(points), dtype)
    for i, k in enumerate("xyz"):
        data[k] = points[:, i]
        data["n" + k] = normals[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        data[k] = colors[:, i]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in dtype]
    header += ["end_header", ""]
    return "\n".join(header).encode() + data.tobytes()
