"""The 2D detection layer of registration: landmark set, detections, the hand filter, and (marked
``mediapipe``) the real MediaPipe detector on a rendered Anny body."""

import builtins
import subprocess
import sys
import time

import numpy as np
import pytest

from xavatar.errors import MissingDependencyError, RegistrationError
from xavatar.register.detect import (
    BODY_LANDMARKS,
    FACE_LANDMARKS,
    FACE_MESH_INDICES,
    HAND_LANDMARKS,
    LANDMARK_GROUPS,
    LANDMARK_INDEX,
    LANDMARKS,
    POSE_INDICES,
    Detection2D,
    MediapipeDetector,
    box_iou,
    check_image,
    detection_from_landmarks,
    filter_hands,
)

# ---- helpers -----------------------------------------------------------------------------


def put_hand(det: Detection2D, side: str, centre, size: float) -> None:
    """21 hand points over a size × size square centred at ``centre``: the first four rows of a
    5 × 5 grid (y = −s/2 … +s/4) and the (+s/2, +s/2) corner, so that the min / max box is
    exactly the square."""
    g = np.linspace(-size / 2, size / 2, 5)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)[:21]
    grid[-1] = (size / 2, size / 2)
    idx = LANDMARK_GROUPS[f"{side}_hand"]
    det.points[idx] = np.asarray(centre, float) + grid
    det.confidence[idx] = 1.0


def put_arm(det: Detection2D, side: str, shoulder, elbow, wrist, conf: float = 0.9) -> None:
    for name, xy in (("shoulder", shoulder), ("elbow", elbow), ("wrist", wrist)):
        i = LANDMARK_INDEX[f"{side}_{name}"]
        det.points[i] = xy
        det.confidence[i] = conf


def two_hands(left_centre, right_centre, size: float = 40.0) -> Detection2D:
    det = Detection2D.empty()
    put_hand(det, "left", left_centre, size)
    put_hand(det, "right", right_centre, size)
    return det


# ---- the landmark set --------------------------------------------------------------------


def test_landmark_groups_partition_the_landmark_set():
    n = len(LANDMARKS)
    assert n == 23 + 21 + 21 + len(FACE_LANDMARKS) and 18 <= len(FACE_LANDMARKS) <= 30
    assert len(set(LANDMARKS)) == n
    assert list(LANDMARK_GROUPS) == ["body", "left_hand", "right_hand", "face"]
    joined = np.concatenate(list(LANDMARK_GROUPS.values()))
    np.testing.assert_array_equal(joined, np.arange(n))  # disjoint, complete, in order
    assert [len(LANDMARK_GROUPS[g]) for g in ("left_hand", "right_hand")] == [21, 21]
    for g, names in (("body", BODY_LANDMARKS), ("face", FACE_LANDMARKS)):
        assert [LANDMARKS[i] for i in LANDMARK_GROUPS[g]] == list(names)
    for side in ("left", "right"):
        names = [LANDMARKS[i] for i in LANDMARK_GROUPS[f"{side}_hand"]]
        assert names == list(HAND_LANDMARKS[side])
        assert names[0] == f"{side}_hand_wrist" and names[4] == f"{side}_hand_thumb_tip"
        assert names[8] == f"{side}_hand_index_tip" and names[20] == f"{side}_hand_pinky_tip"
    assert all(n.startswith("face_") for n in FACE_LANDMARKS)
    assert {LANDMARK_INDEX[n] for n in LANDMARKS} == set(range(n))


def test_body_and_face_indices():
    np.testing.assert_array_equal(
        POSE_INDICES, [0, 2, 5, 7, 8, 9, 10, *range(11, 17), *range(23, 33)]
    )
    assert BODY_LANDMARKS[POSE_INDICES.tolist().index(15)] == "left_wrist"
    assert BODY_LANDMARKS[POSE_INDICES.tolist().index(32)] == "right_foot_index"
    assert len(set(FACE_MESH_INDICES.tolist())) == len(FACE_MESH_INDICES)
    assert FACE_MESH_INDICES.max() < 478
    face = dict(zip(FACE_LANDMARKS, FACE_MESH_INDICES.tolist(), strict=True))
    assert face["face_right_iris"] == 468 and face["face_left_iris"] == 473
    assert (face["face_right_eye_outer"], face["face_left_eye_outer"]) == (33, 263)
    assert (face["face_mouth_right"], face["face_mouth_left"], face["face_chin"]) == (61, 291, 152)


def test_face_points_come_from_the_wheels_named_sets():
    """Each named face point lies in the mediapipe connection set its name implies."""
    conn = pytest.importorskip(
        "mediapipe.python.solutions.face_mesh_connections", reason="needs mediapipe"
    )

    def members(name):
        return {i for edge in getattr(conn, name) for i in edge}

    expect = {"right_eye": "FACEMESH_RIGHT_EYE", "left_eye": "FACEMESH_LEFT_EYE",
              "right_brow": "FACEMESH_RIGHT_EYEBROW", "left_brow": "FACEMESH_LEFT_EYEBROW",
              "nose": "FACEMESH_NOSE", "mouth": "FACEMESH_LIPS", "lip": "FACEMESH_LIPS",
              "forehead": "FACEMESH_FACE_OVAL", "chin": "FACEMESH_FACE_OVAL",
              "cheek": "FACEMESH_FACE_OVAL"}  # fmt: skip
    for name, index in zip(FACE_LANDMARKS, FACE_MESH_INDICES.tolist(), strict=True):
        if name.endswith("_iris"):  # the centre is the first of the iris's 5 points
            ring = members("FACEMESH_RIGHT_IRIS" if "right" in name else "FACEMESH_LEFT_IRIS")
            assert ring == set(range(index + 1, index + 5)), name
            continue
        key = next(k for k in expect if k in name)
        assert index in members(expect[key]), (name, index, expect[key])


# ---- Detection2D -------------------------------------------------------------------------


def test_detection_checks_its_arrays():
    n = len(LANDMARKS)
    with pytest.raises(RegistrationError, match=r"points \(89, 2\)"):
        Detection2D(np.zeros((n - 1, 2)), np.zeros(n - 1))
    with pytest.raises(RegistrationError, match=r"in \[0, 1\]"):
        Detection2D(np.zeros((n, 2)), np.full(n, 1.5))
    points = np.zeros((n, 2))
    points[3] = np.nan
    with pytest.raises(RegistrationError, match="confidence 0"):
        Detection2D(points, np.ones(n))
    empty = Detection2D.empty()
    assert np.isnan(empty.points).all() and (empty.confidence == 0).all()
    assert empty.boxes() == {"body": None, "left_hand": None, "right_hand": None, "face": None}


def test_box_is_the_min_max_scaled_about_its_centre():
    det = two_hands((100, 100), (300, 100), size=40)  # left hand spans 80..120 in x and y
    np.testing.assert_allclose(det.hand_box("left"), [76, 76, 124, 124])
    np.testing.assert_allclose(det.hand_box("left", margin=1.0), [80, 80, 120, 120])
    # a point under the confidence threshold is left out: without the (+20, +20) corner the
    # highest row is y = +10 (the grid's rows are y = −20, −10, 0, +10 and that one corner)
    det.confidence[LANDMARK_GROUPS["left_hand"][-1]] = 0.01
    np.testing.assert_allclose(det.hand_box("left", margin=1.0), [80, 80, 120, 110])
    boxes = det.boxes()
    assert boxes["body"] is None and boxes["face"] is None
    np.testing.assert_allclose(boxes["right_hand"], [276, 76, 324, 124])
    # too small (longer side under 5 px) or fewer than 2 points: no box
    tiny = two_hands((100, 100), (300, 100), size=3)
    assert tiny.hand_box("left") is None
    thin = two_hands((100, 100), (300, 100), size=40)
    thin.points[LANDMARK_GROUPS["left_hand"], 1] = 100.0  # edge-on: a 48 × 0 px box
    np.testing.assert_allclose(thin.hand_box("left"), [76, 100, 124, 100])
    with pytest.raises(RegistrationError, match="'left' or 'right'"):
        det.hand_box("middle")


def test_box_iou():
    a = np.array([0.0, 0, 10, 10])
    assert box_iou(a, a) == 1.0
    assert box_iou(a, np.array([20.0, 0, 30, 10])) == 0.0
    assert box_iou(a, np.array([5.0, 0, 15, 10])) == pytest.approx(50 / 150)
    assert np.isnan(box_iou(a, None))


def test_detection_from_normalised_landmarks():
    w, h = 640, 480
    pose = np.stack([np.arange(33) / 100, np.arange(33) / 200, np.linspace(-0.2, 1.2, 33)], 1)
    hand = np.stack([np.linspace(0.1, 0.3, 21), np.full(21, 0.5), np.zeros(21)], 1)
    face468 = np.stack([np.arange(468) / 1000, np.full(468, 0.25)], 1)
    det = detection_from_landmarks(w, h, pose=pose, left_hand=hand, face=face468)
    xy, conf = det.point("left_wrist")  # pose index 15
    np.testing.assert_allclose(xy, [0.15 * w, 0.075 * h])
    assert conf == pytest.approx(np.linspace(-0.2, 1.2, 33)[15])
    assert det.point("nose")[1] == 0.0  # visibility −0.2 clipped to 0
    assert det.point("right_foot_index")[1] == 1.0  # visibility 1.2 clipped to 1
    np.testing.assert_allclose(det.points[LANDMARK_GROUPS["left_hand"]], hand[:, :2] * [w, h])
    assert (det.confidence[LANDMARK_GROUPS["left_hand"]] == 1).all()
    assert det.found("right_hand") == 0
    assert np.isnan(det.points[LANDMARK_GROUPS["right_hand"]]).all()
    # 468-point mesh: every named face point but the two iris centres
    assert det.found("face") == len(FACE_LANDMARKS) - 2
    assert det.point("face_left_iris")[1] == 0 and np.isnan(det.point("face_left_iris")[0]).all()
    np.testing.assert_allclose(det.point("face_chin")[0], [0.152 * w, 0.25 * h])
    face478 = np.stack([np.arange(478) / 1000, np.full(478, 0.25)], 1)
    det = detection_from_landmarks(w, h, face=face478)
    assert det.found("face") == len(FACE_LANDMARKS) and det.found("body") == 0
    np.testing.assert_allclose(det.point("face_left_iris")[0], [0.473 * w, 0.25 * h])
    with pytest.raises(RegistrationError, match=r"\(33, 3\)"):
        detection_from_landmarks(w, h, pose=pose[:20])


def test_check_image():
    ok = np.zeros((4, 5, 3), np.uint8)
    assert check_image(ok[:, ::-1]).flags.c_contiguous
    with pytest.raises(RegistrationError, match="uint8"):
        check_image(ok.astype(np.float32))
    with pytest.raises(RegistrationError, match=r"\(H, W, 3\)"):
        check_image(np.zeros((4, 5, 4), np.uint8))


# ---- the hand filter ---------------------------------------------------------------------


def test_filter_drops_an_overlapping_pair():
    det = two_hands((100, 100), (105, 100), size=40)  # 48 px boxes 5 px apart
    put_arm(det, "left", (100, 300), (100, 200), (100, 130))
    put_arm(det, "right", (105, 300), (105, 200), (105, 130))
    before = det.copy()
    out, report = filter_hands(det)
    assert report["iou"] == pytest.approx(43 / 53)  # (48 − 5)·48 / (2·48² − 43·48)
    assert report["dropped"] == {"left_hand": "overlap", "right_hand": "overlap"}
    for g in ("left_hand", "right_hand"):
        assert out.found(g) == 0 and np.isnan(out.points[LANDMARK_GROUPS[g]]).all()
    body = LANDMARK_GROUPS["body"]
    np.testing.assert_array_equal(out.confidence[body], det.confidence[body])
    np.testing.assert_array_equal(det.points, before.points)  # the input is left alone


def test_filter_keeps_a_separated_pair():
    det = two_hands((300, 100), (100, 100), size=40)
    put_arm(det, "left", (260, 300), (290, 200), (300, 125))
    put_arm(det, "right", (140, 300), (110, 200), (100, 125))
    out, report = filter_hands(det)
    assert report["iou"] == 0.0 and report["dropped"] == {}
    # box centre 25 px from the wrist; reference length = upper arm √(30² + 100²) ≈ 104.4 px
    assert report["wrist_distance"]["left_hand"] == pytest.approx(25 / np.hypot(30, 100))
    np.testing.assert_array_equal(out.points, det.points)
    np.testing.assert_array_equal(out.confidence, det.confidence)


@pytest.mark.parametrize("threshold, dropped", [(0.3, False), (0.2, True)])
def test_filter_iou_threshold(threshold, dropped):
    det = two_hands((100, 100), (100 + 28.8, 100), size=40)  # 48 px boxes, IoU = 0.25
    _, report = filter_hands(det, iou_threshold=threshold)
    assert report["iou"] == pytest.approx(0.25)
    assert (report["dropped"] == {"left_hand": "overlap", "right_hand": "overlap"}) == dropped


def test_filter_drops_a_hand_far_from_its_wrist():
    det = two_hands((300, 100), (100, 100), size=40)
    # left: forearm 100 px (upper arm 50), hand centre 50 px beyond the wrist → ratio 0.5
    put_arm(det, "left", (300, -100), (300, -50), (300, 50))
    # right: forearm 100 px (upper arm 80), hand centre 200 px from the wrist → ratio 2
    put_arm(det, "right", (100, 480), (100, 400), (100, 300))
    out, report = filter_hands(det, max_wrist_distance=1.0)
    assert report["wrist_distance"]["left_hand"] == pytest.approx(0.5)
    assert report["wrist_distance"]["right_hand"] == pytest.approx(2.0)
    assert report["dropped"] == {"right_hand": "far_from_wrist"}
    assert out.found("right_hand") == 0 and out.found("left_hand") == 21
    _, report = filter_hands(det, max_wrist_distance=2.5)
    assert report["dropped"] == {}


def test_wrist_rule_uses_the_longer_arm_segment_and_needs_a_wrist():
    det = two_hands((300, 100), (100, 100), size=40)
    # forearm pointing at the camera: 10 px in the image; the upper arm (100 px) sets the scale
    put_arm(det, "left", (300, -60), (300, 40), (300, 50))
    _, report = filter_hands(det)
    assert report["wrist_distance"]["left_hand"] == pytest.approx(50 / 100)
    assert "left_hand" not in report["dropped"]
    # without a shoulder, the short forearm alone gives ratio 5 → dropped
    det.confidence[LANDMARK_INDEX["left_shoulder"]] = 0.0
    _, report = filter_hands(det)
    assert report["wrist_distance"]["left_hand"] == pytest.approx(5.0)
    assert report["dropped"] == {"left_hand": "far_from_wrist"}
    # no body wrist (the right side has no arm at all): not measured, kept
    assert np.isnan(report["wrist_distance"]["right_hand"])


def test_filter_reports_hands_without_a_box():
    det = Detection2D.empty()
    put_hand(det, "left", (100, 100), 40)
    i = LANDMARK_GROUPS["right_hand"][0]
    det.points[i], det.confidence[i] = (300, 100), 1.0  # one lone right-hand point
    out, report = filter_hands(det)
    assert report["dropped"] == {"right_hand": "no_box"} and np.isnan(report["iou"])
    assert out.found("right_hand") == 0 and out.found("left_hand") == 21
    _, report = filter_hands(Detection2D.empty())  # nothing detected: nothing dropped
    assert report["dropped"] == {}


# ---- the MediaPipe detector --------------------------------------------------------------


def _block_mediapipe(monkeypatch, error):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "mediapipe" or name.startswith("mediapipe."):
            raise error
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_missing_mediapipe_gives_a_one_line_install_hint(monkeypatch):
    _block_mediapipe(monkeypatch, ModuleNotFoundError("No module named 'mediapipe'",
                                                      name="mediapipe"))  # fmt: skip
    with pytest.raises(MissingDependencyError) as info:
        MediapipeDetector()
    assert str(info.value) == "mediapipe is not installed: pip install 'xavatar[register]'"
    assert isinstance(info.value, ValueError)  # an XAvatarError: the CLI prints one line


def test_broken_mediapipe_says_why(monkeypatch):
    _block_mediapipe(monkeypatch, ImportError("numpy.core.multiarray failed to import\nmore"))
    with pytest.raises(MissingDependencyError) as info:
        MediapipeDetector()
    message = str(info.value)
    assert "\n" not in message
    assert message == ("mediapipe cannot be imported (numpy.core.multiarray failed to import): "
                       "pip install 'xavatar[register]'")  # fmt: skip


def test_detect_module_imports_without_mediapipe():
    code = ("import sys; sys.modules['mediapipe'] = None\n"
            "import xavatar.register.detect as d\n"
            "assert 'mediapipe' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
            "print(len(d.LANDMARKS))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(len(LANDMARKS))


@pytest.mark.mediapipe
def test_mediapipe_finds_a_rendered_anny_body(anny_body):
    """Render the canonical Anny body from the front (skin tone, Lambert shading), run the real
    detector, and compare with the projected body model."""
    pytest.importorskip("mediapipe", reason="the register extra (pip install 'xavatar[register]')")
    import trimesh

    from xavatar.render import Camera, render_mesh
    from xavatar.render.camera import look_at

    out = anny_body.canonical()
    verts = out.vertices[0].detach().double().numpy()
    joints = out.joints[0].detach().double().numpy()
    lo, hi = verts.min(0), verts.max(0)
    centre = (lo + hi) / 2
    distance, height = 3.0, 800  # camera 3 m in front of the body's front; 800 px high
    eye = np.array([centre[0], centre[1], hi[2] + distance])
    focal = height / (1.2 * (hi[1] - lo[1]) / distance)
    width = int(np.ceil(focal * 1.2 * (hi[0] - lo[0]) / distance))
    k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    camera = Camera(k, look_at(eye, centre), width, height)
    mesh = trimesh.Trimesh(verts, anny_body.faces.numpy(), process=False)
    skin = np.tile(np.array([[224, 172, 140]], np.uint8), (len(verts), 1))
    image = render_mesh(mesh, camera, vertex_colors=skin, shading="lambert").color

    detector = MediapipeDetector()
    det = detector.detect(image)
    timing = dict(detector.last_timing)
    again = detector.detect(image)  # a fresh instance per image: exactly repeatable
    print(f"\nmediapipe on {width}×{height}: init {timing['init'] * 1e3:.0f} ms, "
          f"process {timing['process'] * 1e3:.0f} ms, total {timing['total'] * 1e3:.0f} ms; "
          f"second image total {detector.last_timing['total'] * 1e3:.0f} ms")  # fmt: skip
    np.testing.assert_array_equal(again.points, det.points)

    assert det.found("body", 0.5) >= 20
    assert det.found("left_hand") == 21 and det.found("right_hand") == 21
    assert det.found("face") == len(FACE_LANDMARKS)

    bone = anny_body.bone_names.index
    head = joints[bone("head")]
    above = np.where(verts[:, 1] > head[1])[0]
    nose_tip = verts[above[np.argmax(verts[above, 2])]]  # most forward point of the head
    targets = {
        "face_nose_tip": nose_tip, "nose": nose_tip,
        "left_wrist": joints[bone("wrist.L")], "right_wrist": joints[bone("wrist.R")],
        "left_hand_wrist": joints[bone("wrist.L")], "right_hand_wrist": joints[bone("wrist.R")],
        "left_elbow": joints[bone("lowerarm01.L")], "right_elbow": joints[bone("lowerarm01.R")],
    }  # fmt: skip
    pixels, depth = camera.project(np.stack(list(targets.values())))
    mm_per_px = 1000 * np.median(depth) / focal
    error_mm = {
        name: float(np.linalg.norm(det.point(name)[0] - px)) * mm_per_px
        for name, px in zip(targets, pixels, strict=True)
    }
    print("2D error at the subject's depth (mm): "
          + ", ".join(f"{n} {e:.1f}" for n, e in error_mm.items()))  # fmt: skip
    limits = {"face_nose_tip": 15, "nose": 25, "left_wrist": 20, "right_wrist": 20,
              "left_hand_wrist": 25, "right_hand_wrist": 25, "left_elbow": 50,
              "right_elbow": 50}  # fmt: skip
    for name, limit in limits.items():
        assert error_mm[name] < limit, (name, error_mm[name])
    # the subject faces the camera: their left is on the image's right
    assert det.point("left_wrist")[0][0] > det.point("right_wrist")[0][0]
    assert det.point("face_left_eye_outer")[0][0] > det.point("face_right_eye_outer")[0][0]
    assert det.point("left_hand_wrist")[0][0] > det.point("right_hand_wrist")[0][0]

    filtered, report = filter_hands(det)
    assert report["dropped"] == {} and report["iou"] == 0.0
    assert all(r < 0.6 for r in report["wrist_distance"].values())
    np.testing.assert_array_equal(filtered.points, det.points)

    start = time.perf_counter()
    blank = detector.detect(np.zeros((height, width, 3), np.uint8))
    print(f"blank image: {1e3 * (time.perf_counter() - start):.0f} ms, nothing found")
    assert blank.found("body") == blank.found("face") == blank.found("left_hand") == 0
