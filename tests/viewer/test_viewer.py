"""The browser viewer (xavatar view): served page, pose controls changing the served mesh, the
command line, and (marked ``browser``) a real headless Chromium screenshot."""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("viser", reason="the viewer extra (pip install xavatar[viewer])")

from xavatar.viewer.controls import build_controls  # noqa: E402

DOCS_IMAGE = Path(__file__).resolve().parents[2] / "docs" / "images" / "viewer.png"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def smplx_d_run(minimal_subject, tmp_path_factory):
    from xavatar.methods import get_method

    out = tmp_path_factory.mktemp("viewer_run") / "smplx-d"
    method = get_method("smplx-d")
    method.fit(minimal_subject, out, method.config())
    return out


@pytest.fixture(scope="module")
def take(minimal_subject):
    return sorted((minimal_subject / "test").iterdir())[0]


@pytest.fixture(scope="module")
def viewer(smplx_d_run, take):
    from xavatar.viewer import Viewer

    v = Viewer([smplx_d_run], motion=take, port=free_port(), settle=0.1)
    yield v
    v.close()


def test_importing_xavatar_does_not_import_viser():
    code = ("import sys, xavatar, xavatar.cli, xavatar.viewer, xavatar.viewer.controls; "
            "assert 'viser' not in sys.modules, 'viser imported'")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("which", ["anny_body", "smplx_body"])
def test_every_control_moves_the_body(which, request):
    body = request.getfixturevalue(which)
    controls = build_controls(body)
    groups = controls.groups()
    for g in ("body", "left arm", "right leg", "left hand", "right hand", "face", "expression"):
        assert groups.get(g), f"no {g} controls for {body.name}"
    from xavatar.body.base import BodyParams

    base = body.zero_params(1)
    posed = []
    for c in controls.controls:
        controls.reset()
        controls.values[c.key] = 0.5 if c.high >= 0.5 else c.high
        posed.append(controls.apply(base))
    with torch.no_grad():
        rest = body(base).vertices[0]
        moved = body(BodyParams.cat(posed)).vertices
    for c, v in zip(controls.controls, moved, strict=True):
        assert (v - rest).abs().max() > 1e-4, f"{c.key} does not move {body.name}"
    controls.reset()
    assert torch.equal(controls.apply(base).body_pose, base.body_pose)


def test_hand_curl_closes_the_fist(anny_body):
    controls = build_controls(anny_body)
    names = anny_body.bone_names
    tip, wrist = names.index("finger3-3.L"), names.index("wrist.L")
    base = anny_body.zero_params(1)

    def reach(curl: float) -> float:
        controls.values["left hand/curl"] = curl
        j = anny_body(controls.apply(base)).joints[0]
        return float((j[tip] - j[wrist]).norm())

    assert reach(1.4) < 0.85 * reach(0.0)


def test_page_loads_and_a_pose_change_changes_the_served_mesh(viewer):
    with urllib.request.urlopen(viewer.url, timeout=10) as r:
        assert r.status == 200
        page = r.read().decode("utf-8", "replace")
    assert "<html" in page.lower() and "https://" not in page.split("<script", 1)[0]
    assert viewer.server.get_host() == "127.0.0.1"
    before = viewer.served_mesh(0).vertices.copy()
    viewer.set(values={"left arm/elbow bend": 1.2, "right hand/curl": 1.0})
    after = viewer.served_mesh(0).vertices
    assert after.shape == before.shape and np.abs(after - before).max() > 0.05
    viewer.set(frame=1)
    assert not np.allclose(viewer.served_mesh(0).vertices, after)
    viewer.set(canonical=True)
    cano = viewer.served_mesh(0).vertices
    viewer.set(canonical=False, values={"left arm/elbow bend": 0.0, "right hand/curl": 0.0})
    assert not np.allclose(cano, viewer.served_mesh(0).vertices)


def test_gui_slider_updates_the_mesh_in_the_background(viewer):
    before = viewer.served_mesh(0).vertices.copy()
    viewer._handles["slider:left leg/knee bend"].value = 1.5  # as a browser drag would
    deadline = time.time() + 20
    while time.time() < deadline:
        time.sleep(0.1)
        now = viewer.served_mesh(0).vertices
        if now.shape != before.shape or np.abs(now - before).max() > 0.05:
            break
    else:
        pytest.fail("the mesh did not change after a slider change")
    viewer.set(values={"left leg/knee bend": 0.0})
    start = viewer.frame
    viewer.playing = True  # the "play" checkbox
    deadline = time.time() + 20
    while viewer.frame == start and time.time() < deadline:
        time.sleep(0.05)
    viewer.playing = False
    assert viewer.frame != start, "play did not advance the timeline"
    time.sleep(0.5)  # let the last frame's update finish


def test_toggles_colours_skeleton_ground_truth_and_export(viewer, tmp_path):
    import trimesh

    assert viewer.ground_truth is not None  # the motion is a take with scans
    assert viewer.server.scene._handle_from_node_name.get("/ground_truth") is not None
    viewer.set(skeleton=True)
    assert viewer.server.scene._handle_from_node_name.get("/skeleton0") is not None
    viewer.set(color_mode="part labels")
    parts = {tuple(c) for c in viewer.meshes[0].colors}
    assert len(parts) >= 4  # body, face, both hands (eyes/mouth)
    viewer.set(color_mode="skinning weights", bone="lowerarm01.L")
    w = viewer.meshes[0].colors
    assert w[:, 0].max() > 200 and w[:, 2].max() > 200  # red where weighted, blue elsewhere
    viewer.set(skeleton=False, color_mode="texture")
    assert viewer.server.scene._handle_from_node_name.get("/skeleton0") is None
    files = viewer.export_ply(tmp_path)
    (name,) = files
    # unprocessed: SMPLX+D's tongue vertices may share a closest scan point, which a merge
    # would fold into one
    mesh = trimesh.load(tmp_path / name, process=False)
    assert len(mesh.vertices) == len(viewer.meshes[0].vertices)


def test_a_demo_folder_and_compare_show_runs_side_by_side(smplx_d_run, take, tmp_path):
    from xavatar.viewer import Viewer

    demo = tmp_path / "demo"
    (demo / "runs").mkdir(parents=True)
    shutil.copytree(smplx_d_run, demo / "runs" / "smplx-d")
    v = Viewer([demo, smplx_d_run], motion=take, port=free_port())
    try:
        assert len(v.entries) == 2 and len(v.mesh_handles) == 2
        xs = [h.position[0] for h in v.mesh_handles]
        assert xs[1] - xs[0] > 0.5  # side by side
        assert v.entries[0].label != v.entries[1].label
    finally:
        v.close()


def test_cli_view_errors(monkeypatch, capsys, smplx_d_run):
    from xavatar.cli import main

    assert main(["view"]) == 2
    assert "xavatar view RUN" in capsys.readouterr().err
    assert main(["view", "/does/not/exist", "--port", str(free_port())]) == 2
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "viser", None)  # as if not installed
    assert main(["view", str(smplx_d_run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install xavatar[viewer]" in err and len(err.splitlines()) == 1


@pytest.mark.browser
def test_headless_chromium_shows_the_avatar(viewer, tmp_path):
    from xavatar.viewer.browser import find_chromium, screenshot

    if find_chromium() is None:
        pytest.fail("/usr/bin/chromium is missing: install Debian's chromium package "
                    "(apt-get install chromium; scripts/test.sh does this)")  # fmt: skip
    viewer.set(frame=0)
    png = tmp_path / "viewer.png"
    import imageio.v3 as iio

    def drawn_share(img):
        h, w = img.shape[:2]
        # The avatar (left) and its ground-truth scan (right) are drawn around the canvas
        # centre; the control panel floats at the right edge, the background is white.
        centre = img[int(0.3 * h) : int(0.7 * h), int(0.3 * w) : int(0.55 * w)].astype(int)
        return (np.abs(centre - 255).max(-1) > 30).mean()

    # captured in wall-clock time until the scene is drawn: a cold Chromium with software
    # WebGL on a loaded machine can take many seconds to get it there
    screenshot(viewer.url, png, 800, 600, until=lambda img: drawn_share(img) > 0.08, timeout=150)
    drawn = drawn_share(iio.imread(png)[..., :3])
    assert drawn > 0.08, f"only {drawn:.1%} of the centre differs from the background"
    if os.environ.get("XAVATAR_SAVE_SCREENSHOT"):
        DOCS_IMAGE.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(png, DOCS_IMAGE)


def test_video_export_of_the_motion_and_a_turntable(viewer, tmp_path):
    import imageio.v3 as iio

    motion = viewer.export_video(tmp_path, fps=5)
    (name,) = motion
    frames = iio.imread(tmp_path / name, index=None, plugin="FFMPEG")
    assert frames.shape[0] == viewer.frames and frames.shape[-1] == 3
    assert (frames < 250).any(axis=-1).mean() > 0.02  # the avatar, not only background
    turn = viewer.export_video(tmp_path, turntable=True, views=6, fps=5)
    frames = iio.imread(tmp_path / "turntable.mp4", index=None, plugin="FFMPEG")
    assert list(turn) == ["turntable.mp4"] and frames.shape[0] == 6
    assert not np.array_equal(frames[0], frames[3])  # it turned
