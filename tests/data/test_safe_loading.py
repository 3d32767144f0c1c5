"""Data and model files cannot run code (xavatar.safeload), and derived caches stay out of the
dataset folder (xavatar.data.xhumans colored_scan / rgbd_point_cloud)."""

import collections
import os
import pathlib
import pickle
import shlex
import shutil

import numpy as np
import pytest
import scipy.sparse as sp

from xavatar.body import create_body_model
from xavatar.body.smplx_synthetic import synthetic_smplx_arrays
from xavatar.data.xhumans import (
    SMPLX_KEYS,
    ScanMesh,
    Subject,
    Take,
    colored_scan,
    colored_scan_cache,
    point_cloud_cache,
    read_atlas_pkl,
    read_color,
    read_params_pkl,
    read_scan_pkl,
    rgbd_point_cloud,
    write_atlas_pkl,
    write_params_pkl,
    write_scan_pkl,
)
from xavatar.errors import BodyModelError, DataError
from xavatar.safeload import check_npz_pickles, load_pickle

# ---- safe loading --------------------------------------------------------------------------


class WriteFile:
    """Unpickling this would create ``target`` (a stand-in for any code a file could run)."""

    def __init__(self, target: pathlib.Path):
        self.target = target

    def __reduce__(self):
        return pathlib.Path.write_text, (self.target, "pwned")


class Shell:
    """Unpickling this would run a shell command that creates ``target``."""

    def __init__(self, target: pathlib.Path):
        self.target = target

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.target))}",)


PAYLOADS = [WriteFile, Shell]
READERS = {
    "scan": lambda p: read_scan_pkl(p),
    "params": lambda p: read_params_pkl(p, SMPLX_KEYS),
    "atlas": lambda p: read_atlas_pkl(p),
}


def _assert_one_line(exc_info):
    message = str(exc_info.value)
    assert "\n" not in message and message, message


@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("kind", list(READERS))
def test_malicious_data_pickles_are_refused_and_run_nothing(tmp_path, kind, payload):
    target = tmp_path / "pwned"
    path = tmp_path / f"{kind}.pkl"
    # hidden inside otherwise valid content, as an attacker would
    content = {"vertices": np.zeros((3, 3), np.float32), "faces": payload(target)}
    path.write_bytes(pickle.dumps(content, protocol=4))
    with pytest.raises(DataError, match="refused for safety") as exc_info:
        READERS[kind](path)
    _assert_one_line(exc_info)
    assert str(path) in str(exc_info.value)
    assert "system" in str(exc_info.value) or "write_text" in str(exc_info.value)
    assert not target.exists()


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_refusal_holds_for_every_pickle_protocol(tmp_path, protocol):
    target = tmp_path / "pwned"
    path = tmp_path / "scan.pkl"
    path.write_bytes(pickle.dumps([1, WriteFile(target)], protocol=protocol))
    # protocols < 4 name builtins.getattr (to fetch Path.write_text), which is refused as well
    with pytest.raises(DataError, match=r"names the global '(pathlib|builtins|__builtin__)\."):
        load_pickle(path)
    assert not target.exists()


@pytest.mark.parametrize("payload", PAYLOADS)
def test_malicious_smplx_model_files_are_refused(tmp_path, payload):
    target = tmp_path / "pwned"
    arrays = synthetic_smplx_arrays()
    arrays["J_regressor"] = payload(target)
    (tmp_path / "SMPLX_NEUTRAL.pkl").write_bytes(pickle.dumps(arrays, protocol=4))
    with pytest.raises(BodyModelError, match="refused for safety") as exc_info:
        create_body_model("smplx", tmp_path)
    _assert_one_line(exc_info)
    assert not target.exists()

    # an .npz: smplx re-reads it with allow_pickle=True, so its object arrays are vetted too
    (tmp_path / "SMPLX_NEUTRAL.pkl").unlink()
    arrays = synthetic_smplx_arrays()
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **arrays, joint2num=np.array([payload(target)]))
    with pytest.raises(BodyModelError, match=r"\(joint2num\) names the global") as exc_info:
        create_body_model("smplx", tmp_path)
    _assert_one_line(exc_info)
    assert not target.exists()


def test_malicious_label_file_is_refused(tmp_path):
    target = tmp_path / "pwned"
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **synthetic_smplx_arrays())
    labels = {"face": [1], "left_hand": [2], "right_hand": [3], "eyes_mouth": WriteFile(target)}
    (tmp_path / "non_watertight_neutral_vertex_labels.pkl").write_bytes(pickle.dumps(labels))
    with pytest.raises(BodyModelError, match="refused for safety"):
        create_body_model("smplx", tmp_path)
    assert not target.exists()


def test_chumpy_model_files_get_a_hint(tmp_path):
    # GLOBAL chumpy.ch Ch, EMPTY_TUPLE, REDUCE, STOP: what a chumpy-era SMPL pkl names
    (tmp_path / "SMPLX_NEUTRAL.pkl").write_bytes(b"cchumpy.ch\nCh\n)R.")
    with pytest.raises(BodyModelError, match=r"chumpy objects.*use the \.npz"):
        create_body_model("smplx", tmp_path)


def test_official_style_smplx_files_still_load(tmp_path):
    """The official .npz holds object arrays we never use; the official .pkl a sparse
    J_regressor.  Both load."""
    arrays = synthetic_smplx_arrays()
    extra = {
        "joint2num": np.array({"pelvis": 0, "head": 15}, dtype=object),
        "part2num": np.array({"body": np.int64(0)}, dtype=object),
    }
    npz_dir, pkl_dir = tmp_path / "npz", tmp_path / "pkl"
    npz_dir.mkdir()
    pkl_dir.mkdir()
    np.savez(npz_dir / "SMPLX_NEUTRAL.npz", **arrays, **extra)
    assert sorted(check_npz_pickles(npz_dir / "SMPLX_NEUTRAL.npz")) == ["joint2num", "part2num"]
    with_pkl = dict(arrays, J_regressor=sp.csc_matrix(arrays["J_regressor"]))
    (pkl_dir / "SMPLX_NEUTRAL.pkl").write_bytes(pickle.dumps(with_pkl, protocol=4))
    a = create_body_model("smplx", npz_dir)
    b = create_body_model("smplx", pkl_dir)
    assert b.model_file.suffix == ".pkl"
    assert np.allclose(a.canonical_vertices.numpy(), b.canonical_vertices.numpy(), atol=1e-6)


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_sparse_matrices_only_where_admitted(tmp_path, protocol):
    from xavatar.body.smplx_backend import _sparse_globals

    path = tmp_path / "J.pkl"
    matrix = sp.csc_matrix(np.eye(4)[:3])
    path.write_bytes(pickle.dumps({"J_regressor": matrix}, protocol=protocol))
    with pytest.raises(DataError, match="refused for safety"):  # not admitted by default
        load_pickle(path)
    back = load_pickle(path, extra_allowed=_sparse_globals())["J_regressor"]
    assert np.array_equal(back.toarray(), matrix.toarray())


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_legitimate_pickles_round_trip(tmp_path, protocol):
    rng = np.random.default_rng(0)
    data = {
        "f32": rng.normal(size=(5, 3)).astype(np.float32),
        "f64_fortran": np.asfortranarray(rng.normal(size=(4, 2))),
        "i64": np.arange(6, dtype=np.int64).reshape(2, 3),
        "u8": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8),
        "bool": np.array([True, False]),
        "strided": np.arange(20.0)[::3],
        "structured": np.zeros(2, [("a", "<f4"), ("b", "u1")]),
        "strings": np.array(["left", "right"]),
        "scalars": [np.float32(1.5), np.int64(-2), np.bool_(True), 3, 2.5, 1j, None, "s", b"b"],
        "nested": {"deeper": {"tuple": (1, 2), "set": {3}, "frozen": frozenset({4})}},
        "ordered": collections.OrderedDict(b=1, a=2),
        "dtype": np.dtype("<f8"),
    }
    path = tmp_path / "data.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    back = load_pickle(path)
    assert back.keys() == data.keys()
    for key, value in data.items():
        if isinstance(value, np.ndarray):
            assert back[key].dtype == value.dtype and (back[key] == value).all(), key
        else:
            assert back[key] == value and type(back[key]) is type(value), key


def test_writers_round_trip_through_the_safe_readers(tmp_path):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(20, 3)).astype(np.float32)
    scan = ScanMesh(v, rng.integers(0, 20, (30, 3)), v / np.linalg.norm(v, axis=1, keepdims=True),
                    rng.random((20, 2)).astype(np.float32))  # fmt: skip
    write_scan_pkl(tmp_path / "mesh.pkl", scan)
    back = read_scan_pkl(tmp_path / "mesh.pkl")
    for key in ("vertices", "faces", "normals", "uvs"):
        assert np.array_equal(getattr(back, key), getattr(scan, key)), key
    params = {k: rng.normal(size=n).astype(np.float32) for k, n in SMPLX_KEYS.items()}
    write_params_pkl(tmp_path / "p.pkl", params)
    got = read_params_pkl(tmp_path / "p.pkl", SMPLX_KEYS)
    assert all(np.array_equal(got[k], params[k]) for k in SMPLX_KEYS)
    atlas = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    write_atlas_pkl(tmp_path / "a.pkl", atlas)
    assert np.array_equal(read_atlas_pkl(tmp_path / "a.pkl"), atlas)


def test_truncated_and_corrupt_pickles_give_one_line(tmp_path):
    path = tmp_path / "mesh.pkl"
    write_scan_pkl(path, ScanMesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]])))
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(DataError, match="is not a readable pickle") as exc_info:
        read_scan_pkl(path)
    _assert_one_line(exc_info)
    path.write_bytes(os.urandom(64))
    with pytest.raises(DataError, match="is not a readable pickle") as exc_info:
        read_scan_pkl(path)
    _assert_one_line(exc_info)
    with pytest.raises(DataError, match="missing file"):
        read_scan_pkl(tmp_path / "nope.pkl")


# ---- derived caches ------------------------------------------------------------------------


def _snapshot(folder: pathlib.Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob("*")}  # fmt: skip


def _files(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(folder))
    monkeypatch.delenv("XAVATAR_CACHE_IN_DATASET", raising=False)
    return folder


@pytest.fixture
def take_copy(tiny_subject, tmp_path):
    """A copy of one take of the session subject, for tests that change or add files."""
    take = Subject.open(tiny_subject).takes["train"][0]
    dst = tmp_path / "data" / "Take1"
    shutil.copytree(take.path, dst)
    return Take(dst, take.split, list(take.frames), take.params_dir)


def test_reading_derived_data_writes_nothing_into_the_dataset(tiny_subject, cache):
    before = _snapshot(tiny_subject)
    take = Subject.open(tiny_subject).takes["train"][0]
    frame = take.frames[1]
    mesh = colored_scan(take, frame)
    points, colors, normals = rgbd_point_cloud(take, frame)
    assert _snapshot(tiny_subject) == before
    written = _files(cache)
    assert colored_scan_cache(take, frame) in written and point_cloud_cache(take, frame) in written
    assert len(written) == 2  # and no temp files left behind
    again = colored_scan(take, frame)  # from the cache
    assert np.array_equal(again.visual.vertex_colors, mesh.visual.vertex_colors)
    p2, c2, n2 = rgbd_point_cloud(take, frame)
    assert np.allclose(p2, points, atol=1e-6) and np.array_equal(c2, colors)
    assert np.allclose(n2, normals, atol=1e-6)
    assert _files(cache) == written and _snapshot(tiny_subject) == before


def test_cache_is_keyed_by_content_not_location(tiny_subject, take_copy, cache, tmp_path):
    frame = take_copy.frames[0]
    original = Subject.open(tiny_subject).takes["train"][0]
    assert colored_scan_cache(take_copy, frame) == colored_scan_cache(original, frame)
    first = colored_scan(take_copy, frame)
    first_colors = rgbd_point_cloud(take_copy, frame)[1]
    entries = _files(cache)
    moved = tmp_path / "elsewhere" / "Renamed"
    shutil.move(take_copy.path, moved)
    take = Take(moved, take_copy.split, take_copy.frames, take_copy.params_dir)
    colored_scan(take, frame)
    rgbd_point_cloud(take, frame)
    assert _files(cache) == entries  # the moved dataset reused its cache

    old_scan_key, old_pcl_key = colored_scan_cache(take, frame), point_cloud_cache(take, frame)
    write_atlas_pkl(take.atlas_file(frame), 255 - read_atlas_pkl(take.atlas_file(frame)))
    import imageio.v3 as iio

    iio.imwrite(take.color_image(frame), 255 - read_color(take.color_image(frame)))
    assert colored_scan_cache(take, frame) != old_scan_key
    assert point_cloud_cache(take, frame) != old_pcl_key
    changed = colored_scan(take, frame)
    _, colors, _ = rgbd_point_cloud(take, frame)
    assert len(_files(cache)) == len(entries) + 2  # fresh entries for the changed sources
    assert not np.array_equal(changed.visual.vertex_colors, first.visual.vertex_colors)
    assert not np.array_equal(colors, first_colors)


def test_shipped_colored_scan_is_read_and_never_overwritten(take_copy, cache):
    import trimesh

    frame = take_copy.frames[0]
    scan = read_scan_pkl(take_copy.mesh_file(frame))
    red = np.tile([255, 0, 0, 255], (len(scan.vertices), 1)).astype(np.uint8)
    shipped = take_copy.colored_ply(frame)
    shipped.parent.mkdir()
    trimesh.Trimesh(scan.vertices, scan.faces, vertex_colors=red, process=False).export(shipped)
    shipped_bytes = shipped.read_bytes()
    assert np.array_equal(colored_scan(take_copy, frame).visual.vertex_colors, red)
    assert _files(cache) == []
    # a source newer than the shipped file: rebuilt in the cache, the shipped file left alone
    later = shipped.stat().st_mtime + 10
    os.utime(take_copy.atlas_file(frame), (later, later))
    rebuilt = colored_scan(take_copy, frame)
    assert not np.array_equal(rebuilt.visual.vertex_colors, red)
    assert _files(cache) == [colored_scan_cache(take_copy, frame)]
    assert shipped.read_bytes() == shipped_bytes


def test_caches_in_the_dataset_on_request(take_copy, cache, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_IN_DATASET", "1")
    frame = take_copy.frames[0]
    colored_scan(take_copy, frame)
    rgbd_point_cloud(take_copy, frame)
    assert take_copy.colored_ply(frame).is_file() and take_copy.point_cloud_ply(frame).is_file()
    assert colored_scan_cache(take_copy, frame) == take_copy.colored_ply(frame)
    assert _files(cache) == []
    assert not [p for p in _files(take_copy.path) if p.name.endswith(".tmp")]


def test_failed_cache_write_leaves_no_partial_file(take_copy, cache, monkeypatch, caplog):
    frame = take_copy.frames[0]

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    mesh = colored_scan(take_copy, frame)  # still returned: a cache is only a cache
    assert len(mesh.vertices) > 0
    assert _files(cache) == []
    assert "could not write the cache file" in caplog.text
