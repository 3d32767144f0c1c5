"""Bad inputs across the commands: each is exit code 2, one line on stderr that names the file or
option and the problem, and nothing written or changed outside ``--out`` (issue 18).

Every case copies the session's minimal subject into its own folder before corrupting it; the
animate / evaluate cases use one SMPLX+D run (seconds to fit) and its animated test take.
"""

import os
import pickle
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

from xavatar.cli import main


@dataclass
class Ctx:
    """Paths of one case: ``subject`` is this case's own copy; ``out`` is where it may write."""

    tmp: Path
    subject: Path
    run: Path
    pred: Path
    smplx_dir: Path
    out: Path


@pytest.fixture(scope="module")
def fitted(minimal_subject, tmp_path_factory):
    """An SMPLX+D run on the minimal subject and its meshes of the test take (PRED/Take1)."""
    root = tmp_path_factory.mktemp("bad_inputs")
    run, pred = root / "run", root / "pred"
    assert main(["baseline", "smplx-d", "--data", str(minimal_subject), "--out", str(run)]) == 0
    take = minimal_subject / "test" / "Take1"
    assert main(["animate", "--run", str(run), "--motion", str(take), "--out",
                 str(pred / "Take1")]) == 0  # fmt: skip
    return run, pred


@pytest.fixture
def ctx(tmp_path, minimal_subject, fitted, smplx_dir):
    subject = tmp_path / "subject"
    shutil.copytree(minimal_subject, subject)
    return Ctx(tmp_path, subject, *fitted, smplx_dir, tmp_path / "out")


def snapshot(roots, exclude: Path) -> dict:
    """Every file under ``roots`` (outside ``exclude``) with its size and mtime, and every
    folder."""
    state = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if p == exclude or exclude in p.parents:
                continue
            st = p.stat()
            state[p] = None if p.is_dir() else (st.st_size, st.st_mtime_ns)
    return state


# ---- helpers that break a copy ----------------------------------------------------------------

TRAIN = Path("train/Take1")
TEST = Path("test/Take1")


def _frame(ctx, take, kind, frame=1) -> Path:
    names = {"scan": f"meshes_pkl/mesh-f{frame:05d}.pkl",
             "atlas": f"meshes_pkl/atlas-f{frame:05d}.pkl",
             "params": f"ANNY/mesh-f{frame:05d}_anny.pkl"}  # fmt: skip
    return ctx.subject / take / names[kind]


def _edit_pickle(path: Path, edit: Callable[[dict], None]) -> None:
    data = pickle.loads(path.read_bytes())
    edit(data)
    path.write_bytes(pickle.dumps(data))


def _set(key, index, value):
    def edit(d):
        d[key] = np.asarray(d[key], np.float64)
        d[key][index] = value

    return edit


def _params(take, key, index, value, frame=1):
    return lambda c: _edit_pickle(_frame(c, take, "params", frame), _set(key, index, value))


def _faces(take, faces_of):
    return lambda c: _edit_pickle(
        _frame(c, take, "scan"), lambda d: d.__setitem__("faces", faces_of(d))
    )


def _remove_atlases(take, frames):
    return lambda c: [_frame(c, take, "atlas", f).unlink() for f in frames]


def _remove_all_atlases(c):
    for p in c.subject.rglob("atlas-f*.pkl"):
        p.unlink()


def _write(relative: str, data: bytes = b"user data"):
    def setup(c):
        path = c.tmp / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    return setup


def _nan_prediction(c):
    pred = c.out / "pred" / "Take1"
    shutil.copytree(c.pred / "Take1", pred)
    mesh = trimesh.load(pred / "0001_def.ply", process=False)
    v = np.asarray(mesh.vertices).copy()
    v[7] = np.nan
    trimesh.Trimesh(v, mesh.faces, process=False).export(pred / "0001_def.ply")


def _garbage_prediction(c):
    pred = c.out / "pred" / "Take1"
    shutil.copytree(c.pred / "Take1", pred)
    (pred / "0000_def.ply").write_bytes(b"ply\nnonsense")


def _unwritable() -> Path:
    """A folder no file can be created in, for root too (sysfs); the case is skipped where
    one can."""
    path = Path("/sys/xavatar-unwritable")
    try:
        path.mkdir()
    except OSError:
        return path / "out"
    path.rmdir()
    pytest.skip("/sys is writable here")


def _nothing(c):
    pass


SUBJ, RUN, PRED, OUT, SMPLX = "{subject}", "{run}", "{pred}", "{out}", "{smplx}"
UNWRITABLE = "{unwritable}"

#: (id, setup(ctx), argv with {placeholders}, words the error line must contain)
# fmt: off
CASES = [
    # ---- body
    ("body-smplx-no-dir", _nothing, ["body", "--model", "smplx", "--out", OUT],
     ["--body-model-dir"]),
    ("body-smplx-missing-dir", _nothing,
     ["body", "--model", "smplx", "--body-model-dir", "{tmp}/nowhere", "--out", OUT],
     ["nowhere", "does not exist"]),
    ("body-smplx-empty-dir", _write("models/readme.txt"),
     ["body", "--model", "smplx", "--body-model-dir", "{tmp}/models", "--out", OUT],
     ["SMPLX_NEUTRAL.npz"]),
    ("body-smplx-corrupt-model", _write("models/SMPLX_NEUTRAL.npz", b"not a zip"),
     ["body", "--model", "smplx", "--body-model-dir", "{tmp}/models", "--out", OUT],
     ["SMPLX_NEUTRAL.npz"]),
    ("body-smplx-missing-gender", _nothing,
     ["body", "--model", "smplx", "--body-model-dir", SMPLX, "--gender", "female", "--out", OUT],
     ["FEMALE"]),
    ("body-out-below-a-file", _write("blocker"), ["body", "--out", "{tmp}/blocker/out"],
     ["blocker", "not a folder"]),
    ("body-out-unwritable", _nothing, ["body", "--out", UNWRITABLE], ["--out", "not writable"]),
    ("body-no-overwrite", _write("out/body.json", b"mine"), ["body", "--out", OUT],
     ["body.json", "--force"]),
    # ---- synth
    ("synth-frames-1", _nothing, ["synth", "--out", OUT, "--frames", "1"], ["--frames"]),
    ("synth-test-frames-0", _nothing, ["synth", "--out", OUT, "--test-frames", "0"],
     ["--test-frames"]),
    ("synth-train-takes-0", _nothing, ["synth", "--out", OUT, "--train-takes", "0"],
     ["--train-takes"]),
    ("synth-test-takes-9", _nothing, ["synth", "--out", OUT, "--test-takes", "9"],
     ["--test-takes"]),
    ("synth-atlas-size", _nothing, ["synth", "--out", OUT, "--atlas-size", "8"],
     ["--atlas-size"]),
    ("synth-image-scale", _nothing, ["synth", "--out", OUT, "--image-scale", "5"],
     ["--image-scale"]),
    ("synth-negative-noise", _nothing, ["synth", "--out", OUT, "--noise-mm", "-1"],
     ["--noise-mm"]),
    ("synth-negative-holes", _nothing, ["synth", "--out", OUT, "--holes", "-2"], ["--holes"]),
    ("synth-phenotype", _nothing,
     ["synth", "--out", OUT, "--phenotype", "2", "0", "0", "0", "0", "0"], ["--phenotype"]),
    ("synth-out-not-empty", _write("out/notes.txt"), ["synth", "--out", OUT],
     ["not empty", "--force"]),
    ("synth-out-is-a-file", _write("out"), ["synth", "--out", OUT], ["out", "not a folder"]),
    ("synth-out-unwritable", _nothing, ["synth", "--out", UNWRITABLE],
     ["--out", "not writable"]),
    ("synth-force-foreign-take", _write("out/train/Session7/notes.txt"),
     ["synth", "--out", OUT, "--force"], ["Session7", "not written by xavatar synth"]),
    ("synth-force-real-take", _write("out/train/Take1/SMPLX/mesh-f00001_smplx.pkl"),
     ["synth", "--out", OUT, "--force"], ["Take1", "SMPLX"]),
    # ---- animate (the SMPLX+D run)
    ("animate-every-0", _nothing,
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT, "--every", "0"],
     ["--every"]),
    ("animate-every-negative", _nothing,
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT, "--every", "-3"],
     ["--every"]),
    ("animate-resolution", _nothing,
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT,
      "--resolution", "8"], ["--resolution"]),
    ("animate-device", _nothing,
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT,
      "--device", "tpu"], ["--device", "tpu"]),
    ("animate-run-missing", _nothing,
     ["animate", "--run", "{tmp}/norun", "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["norun", "not a run folder"]),
    ("animate-run-is-a-subject", _nothing,
     ["animate", "--run", SUBJ, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["subject", "not a run folder"]),
    ("animate-motion-missing", _nothing,
     ["animate", "--run", RUN, "--motion", "{tmp}/nomotion", "--out", OUT],
     ["nomotion", "does not exist"]),
    ("animate-motion-empty", _write("motion/readme.txt"),
     ["animate", "--run", RUN, "--motion", "{tmp}/motion", "--out", OUT],
     ["motion", "no motion files"]),
    ("animate-motion-garbage-pkl",
     lambda c: _frame(c, TEST, "params").write_bytes(b"\x80\x04garbage"),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00001_anny.pkl", "pickle"]),
    ("animate-motion-missing-key",
     lambda c: _edit_pickle(_frame(c, TEST, "params"), lambda d: d.pop("jaw_pose")),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00001_anny.pkl", "jaw_pose"]),
    ("animate-motion-nan", _params(TEST, "left_hand_pose", 4, np.nan),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00001_anny.pkl", "left_hand_pose", "NaN"]),
    ("animate-motion-expression-100", _params(TEST, "expression", 5, 100.0, frame=2),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00002_anny.pkl", "expression", "100", "[-1, 2]"]),
    ("animate-motion-pose-1e4", _params(TEST, "body_pose", 10, 1e4),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00001_anny.pkl", "body_pose", "1e+04 rad", "12.57"]),
    ("animate-motion-transl-mm", _params(TEST, "transl", 1, 1500.0),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["mesh-f00001_anny.pkl", "transl", "1500", "[-100, 100]"]),
    ("animate-corrupt-npz", _write("motion.npz", b"x"),
     ["animate", "--run", RUN, "--motion", "{tmp}/motion.npz", "--out", OUT],
     ["motion.npz", "not a readable .npz"]),
    ("animate-keeps-pngs", _write("out/0001.png", b"png"),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT, "--render"],
     ["0001.png", "--force"]),
    ("animate-keeps-video", _write("out/animation.mp4", b"mp4"),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT, "--video"],
     ["animation.mp4", "--force"]),
    ("animate-keeps-meshes", _write("out/0000_def.ply", b"ply"),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", OUT],
     ["0000_def.ply", "--force"]),
    ("animate-out-unwritable", _nothing,
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", UNWRITABLE],
     ["--out", "not writable"]),
    ("animate-out-below-a-file", _write("blocker"),
     ["animate", "--run", RUN, "--motion", f"{SUBJ}/test/Take1", "--out", "{tmp}/blocker/a"],
     ["blocker", "not a folder"]),
    # ---- evaluate (PRED/Take1: the run's meshes of the test take)
    ("evaluate-samples-0", _nothing,
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--samples", "0"], ["--samples"]),
    ("evaluate-samples-negative", _nothing,
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--samples", "-10"], ["--samples"]),
    ("evaluate-json-is-npz", _nothing,
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--json", f"{OUT}/m.npz"],
     ["m.npz", "must end in .json"]),
    ("evaluate-json-exists", _write("out/m.json", b"{}"),
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--json", f"{OUT}/m.json"],
     ["m.json", "--force"]),
    ("evaluate-npz-beside-exists", _write("out/m.npz", b"npz"),
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--json", f"{OUT}/m.json"],
     ["m.npz", "--force"]),
    ("evaluate-json-below-a-file", _write("blocker"),
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--json", "{tmp}/blocker/m.json"],
     ["--json", "blocker/m.json", "not a folder"]),
    ("evaluate-json-unwritable", _nothing,
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--json", f"{UNWRITABLE}/m.json"],
     ["--json", "m.json", "not writable"]),
    ("evaluate-pred-missing", _nothing, ["evaluate", "--pred", "{tmp}/nopred", "--gt", SUBJ],
     ["--pred", "nopred"]),
    ("evaluate-gt-missing", _nothing, ["evaluate", "--pred", PRED, "--gt", "{tmp}/nogt"],
     ["nogt", "does not exist"]),
    ("evaluate-wrong-split", _nothing,
     ["evaluate", "--pred", PRED, "--gt", SUBJ, "--split", "train"],
     ["Take1", "frame lists must match"]),
    ("evaluate-nan-vertices", _nan_prediction,
     ["evaluate", "--pred", f"{OUT}/pred", "--gt", SUBJ], ["0001_def.ply", "NaN"]),
    ("evaluate-garbage-mesh", _garbage_prediction,
     ["evaluate", "--pred", f"{OUT}/pred", "--gt", SUBJ], ["0000_def.ply"]),
    # ---- baseline smplx-d: subjects broken in every reader
    ("smplx-d-data-missing", _nothing,
     ["baseline", "smplx-d", "--data", "{tmp}/nosubject", "--out", OUT],
     ["nosubject", "does not exist"]),
    ("smplx-d-data-not-a-subject", _write("empty/readme.txt"),
     ["baseline", "smplx-d", "--data", "{tmp}/empty", "--out", OUT],
     ["empty", "neither train/ nor test/"]),
    ("smplx-d-one-atlas-deleted", _remove_atlases(TRAIN, [2]),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["atlas-f00002.pkl", "missing"]),
    ("smplx-d-all-atlases-deleted", _remove_all_atlases,
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["atlas-f00001.pkl", "uvs"]),
    ("smplx-d-test-atlases-deleted", _remove_atlases(TEST, [1, 2]),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["test/Take1", "atlas-f00001.pkl"]),
    ("smplx-d-fractional-faces", _faces(TRAIN, lambda d: np.asarray(d["faces"]) + 0.5),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT],
     ["mesh-f00001.pkl", "faces must be integer"]),
    ("smplx-d-faces-out-of-range", _faces(TRAIN, lambda d: np.asarray(d["faces"]) * 1000),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT],
     ["mesh-f00001.pkl", "face indices outside"]),
    ("smplx-d-string-faces", _faces(TRAIN, lambda d: np.asarray(d["faces"]).astype(str)),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["mesh-f00001.pkl", "faces"]),
    ("smplx-d-expression-100", _params(TRAIN, "expression", 0, 100.0, frame=3),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT],
     ["mesh-f00003_anny.pkl", "expression", "[-1, 2]"]),
    ("smplx-d-pose-1e4", _params(TRAIN, "global_orient", 0, 1e4),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT],
     ["mesh-f00001_anny.pkl", "global_orient", "rad"]),
    ("smplx-d-garbage-scan", lambda c: _frame(c, TRAIN, "scan").write_bytes(b"\x80\x04garbage"),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["mesh-f00001.pkl", "pickle"]),
    ("smplx-d-out-not-empty", _write("out/notes.txt"),
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT], ["not empty"]),
    ("smplx-d-wrong-body-model", _nothing,
     ["baseline", "smplx-d", "--data", SUBJ, "--out", OUT, "--body", "smplx"],
     ["registered with anny, not smplx"]),
    # ---- demo (refusals only: a demo that starts runs for minutes)
    ("demo-out-not-empty", _write("out/notes.txt"), ["demo", "--out", OUT],
     ["not empty", "--force"]),
    ("demo-out-is-a-file", _write("out"), ["demo", "--out", OUT], ["out", "is a file"]),
    # ---- train: argument and layout errors found before any training
    ("train-data-missing", _nothing, ["train", "--data", "{tmp}/nosubject", "--out", OUT],
     ["nosubject", "does not exist"]),
    ("train-data-wrong-layout", _write("flat/mesh-f00001.pkl"),
     ["train", "--data", "{tmp}/flat", "--out", OUT], ["flat", "neither train/ nor test/"]),
    ("train-unknown-preset", _nothing,
     ["train", "--data", SUBJ, "--out", OUT, "--preset", "huge"], ["unknown preset 'huge'"]),
    ("train-atlas-deleted", _remove_atlases(TRAIN, [3]),
     ["train", "--data", SUBJ, "--out", OUT], ["atlas-f00003.pkl"]),
]
# fmt: on


@pytest.mark.parametrize("setup, argv, words", [pytest.param(*c[1:], id=c[0]) for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing_outside_out(ctx, capsys, setup, argv, words):
    unwritable = _unwritable() if any(UNWRITABLE in a for a in argv) else None
    setup(ctx)
    names = {"subject": ctx.subject, "run": ctx.run, "pred": ctx.pred, "out": ctx.out,
             "smplx": ctx.smplx_dir, "tmp": ctx.tmp, "unwritable": unwritable}  # fmt: skip
    args = [a.format(**names) for a in argv]
    roots = [ctx.tmp, ctx.run, ctx.pred, ctx.smplx_dir]
    before = snapshot(roots, exclude=ctx.out)
    capsys.readouterr()
    code = main(args)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("xavatar: error: "), err
    missing = [w for w in words if w not in lines[0]]
    assert not missing, f"{lines[0]!r} lacks {missing}"
    assert snapshot(roots, exclude=ctx.out) == before
    if unwritable is not None:
        assert not unwritable.exists()


def test_the_matrix_covers_every_command():
    commands = {c[2][0] if c[2][0] != "baseline" else c[2][1] for c in CASES}
    assert commands >= {"body", "synth", "animate", "evaluate", "demo", "smplx-d", "train"}
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)


def test_no_stray_probe_files(ctx):
    """The writability probe leaves nothing behind."""
    from xavatar.io import check_writable_dir

    check_writable_dir(ctx.out)
    assert ctx.out.is_dir() and os.listdir(ctx.out) == []
