"""``xavatar view``: a browser viewer (viser) to pose, play and compare avatars.

One :class:`Viewer` serves one or more runs side by side on ``host:port`` (127.0.0.1 by default;
viser ships its web client, nothing is fetched from the network).  Sliders (body per joint group,
each hand's curl / spread / thumb, face: jaw, eyes, expression coefficients) add to the base pose
— the rest pose, or the current frame of the motion timeline.  While a slider moves the meshes are
re-extracted at ``drag_resolution``; once it rests for ``settle`` seconds, at ``resolution``.

The Python API drives the same state synchronously (tests, benchmarks)::

    viewer = Viewer(["runs/xavatar"], port=8080)   # serving in background threads
    viewer.set(values={"left arm/elbow bend": 1.2}, frame=3)
    viewer.served_mesh(0)                           # the trimesh the browser shows
    viewer.close()
"""

import io
import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from xavatar.body.export import PART_COLORS
from xavatar.body.parts import PartLabel
from xavatar.errors import XAvatarError
from xavatar.methods import PosedMesh
from xavatar.viewer.controls import ControlSet, build_controls
from xavatar.viewer.sources import Entry, GroundTruth, frame_params, load_entries

log = logging.getLogger(__name__)
#: Distance between avatars shown side by side (m).
SPACING = 1.1
COLOR_MODES = ("texture", "part labels", "skinning weights")
_PALETTE = np.array([PART_COLORS[PartLabel(i)] for i in range(len(PartLabel))], np.uint8)
INSTALL_HINT = "the viewer needs viser: pip install xavatar[viewer]  (or pip install viser)"


def require_viser():
    try:
        import viser
    except ImportError as exc:
        raise XAvatarError(INSTALL_HINT) from exc
    return viser


def _weight_colors(w: np.ndarray) -> np.ndarray:
    """Weights in [0, 1] → blue (0) … red (1)."""
    w = np.clip(w, 0, 1)[:, None]
    return (np.array([40, 60, 230]) * (1 - w) + np.array([240, 40, 30]) * w).astype(np.uint8)


class Viewer:
    """A viser server showing ``runs`` (run or demo folders) side by side.

    Args:
        runs: run folders, or demo folders (their ``runs/<method>/`` are all shown).
        motion: a take folder, a take name of the run's subject or a motion file (BVH, AMASS
            npz, …); a demo folder's first test take by default.
        host, port: where to serve (127.0.0.1: this machine only).
        resolution: marching-cubes resolution when a slider rests (implicit surfaces only).
        drag_resolution: resolution while a slider moves (default resolution // 2, ≥ 32).
        settle: seconds a slider must rest before the full-resolution update.
    """

    def __init__(
        self,
        runs: Sequence[str | Path],
        motion: str | Path | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        resolution: int = 48,
        drag_resolution: int | None = None,
        settle: float = 0.35,
        device: str = "cpu",
        verbose: bool = False,
    ) -> None:
        viser = require_viser()
        if resolution < 16:
            raise XAvatarError("--resolution must be ≥ 16")
        self.resolution = resolution
        self.drag_resolution = drag_resolution or min(resolution, max(32, resolution // 2))
        self.settle = settle
        self.entries, self.motion_path = load_entries([Path(r) for r in runs], motion, device)
        first = self.entries[0]
        self.ground_truth = GroundTruth.of(self.motion_path, first.motion_names)
        self.controls: ControlSet = build_controls(first.model.body)
        self.frames = first.motion.batch_size if first.motion is not None else 0
        self.frame = 0
        self.canonical = False
        self.color_mode = "texture"
        self.bone = first.model.body.bone_names[0]
        self.skeleton = False
        self.show_labels = len(self.entries) > 1 or self.ground_truth is not None
        self.playing = False
        self.fps = 10.0
        self.last_update_seconds = 0.0
        self.last_resolution = 0
        self.meshes: list[PosedMesh | None] = [None] * len(self.entries)
        self.mesh_handles: list = [None] * len(self.entries)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._rendered = threading.Event()
        self._closed = threading.Event()
        self._mute = False
        self._camera_set = False
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.scene.set_up_direction("+y")
        self.server.gui.configure_theme(control_width="medium")
        self._handles: dict[str, object] = {}
        self._build_gui()
        self.update(self.resolution)
        self._worker = threading.Thread(target=self._loop, name="xavatar-viewer", daemon=True)
        self._worker.start()
        self._player = threading.Thread(target=self._play_loop, name="xavatar-play", daemon=True)
        self._player.start()

    # ---- addresses -----------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{self.port}/"

    # ---- state ---------------------------------------------------------------------------
    def set(
        self,
        values: dict[str, float] | None = None,
        frame: int | None = None,
        canonical: bool | None = None,
        color_mode: str | None = None,
        bone: str | None = None,
        skeleton: bool | None = None,
        resolution: int | None = None,
    ) -> float:
        """Change the state as the GUI would and update synchronously at ``resolution``
        (default: the full one); returns the update's seconds.  ``values``: slider name
        ("group/name", e.g. "left hand/curl") → value."""
        names = {c.key for c in self.controls.controls}
        for key in values or {}:
            if key not in names:
                raise XAvatarError(f"unknown slider {key!r}; e.g. {sorted(names)[:4]}")
        if color_mode is not None and color_mode not in COLOR_MODES:
            raise XAvatarError(f"unknown colour mode {color_mode!r}; choose from {COLOR_MODES}")
        if bone is not None and bone not in self.entries[0].model.body.bone_names:
            raise XAvatarError(f"unknown bone {bone!r}")
        with self._lock:
            self._mute = True
            try:
                for key, v in (values or {}).items():
                    self.controls.values[key] = v
                    self._set_handle(f"slider:{key}", v)
                if frame is not None:
                    self.frame = int(np.clip(frame, 0, max(self.frames - 1, 0)))
                    self._set_handle("frame", self.frame)
                for name, v in (("canonical", canonical), ("color_mode", color_mode),
                                ("bone", bone), ("skeleton", skeleton)):  # fmt: skip
                    if v is not None:
                        setattr(self, name, v)
                        self._set_handle(name, v)
            finally:
                self._mute = False
            return self.update(resolution or self.resolution)

    def _set_handle(self, key: str, value) -> None:
        h = self._handles.get(key)
        if h is not None:
            h.value = value

    def params_of(self, k: int):
        """The BodyParams (1 frame) avatar ``k`` is shown in now."""
        e = self.entries[k]
        if self.canonical:
            return e.model.body.canonical_params(1)
        return self.controls.apply(frame_params(e, self.frame))

    # ---- meshes --------------------------------------------------------------------------
    def _colors(self, e: Entry, mesh: PosedMesh, params) -> np.ndarray:
        if self.color_mode == "texture":
            return mesh.colors
        from scipy.spatial import cKDTree

        body = e.model.body
        with torch.no_grad():
            body_v = body(params).vertices[0].cpu().numpy()
        nearest = cKDTree(body_v).query(mesh.vertices)[1]
        if self.color_mode == "part labels":
            return _PALETTE[body.part_labels.cpu().numpy()[nearest]]
        bone = body.bone_names.index(self.bone)
        return _weight_colors(body.skinning_weights[:, bone].cpu().numpy()[nearest])

    def _offset(self, k: int) -> np.ndarray:
        n = len(self.entries) + (self.ground_truth is not None)
        return np.array([(k - (n - 1) / 2) * SPACING, 0.0, 0.0])

    def update(self, resolution: int | None = None) -> float:
        """Re-extract every avatar's mesh in the current state and serve it; → seconds."""
        import trimesh

        resolution = resolution or self.resolution
        with self._lock:
            t0 = time.perf_counter()
            scene = self.server.scene
            bounds = []
            for k, e in enumerate(self.entries):
                params = self.params_of(k)
                mesh = e.model.posed_meshes(params, resolution, "fast")(0)
                colors = self._colors(e, mesh, params)
                self.meshes[k] = PosedMesh(mesh.vertices, mesh.faces, colors)
                offset = self._offset(k)
                tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colors,
                                     process=False)  # fmt: skip
                self.mesh_handles[k] = scene.add_mesh_trimesh(f"/avatar{k}", tm, position=offset)
                if len(mesh.vertices):
                    bounds.append(mesh.vertices.min(0) + offset)
                    bounds.append(mesh.vertices.max(0) + offset)
                self._skeleton(k, e, params, offset)
                self._label(f"/label{k}", e.label, mesh.vertices, offset)
            if self.ground_truth is not None:
                bounds += self._gt_mesh()
            if bounds and not self._camera_set:
                self._set_camera(np.array(bounds))
            self.last_update_seconds = time.perf_counter() - t0
            self.last_resolution = resolution
            if "status" in self._handles:
                self._handles[
                    "status"
                ].content = (
                    f"updated in {self.last_update_seconds:.2f} s at resolution {resolution}"
                )
            return self.last_update_seconds

    def _skeleton(self, k: int, e: Entry, params, offset: np.ndarray) -> None:
        name = f"/skeleton{k}"
        if not self.skeleton:
            self.server.scene.remove_by_name(name)
            return
        with torch.no_grad():
            joints = e.model.body(params).joints[0].cpu().numpy()
        pairs = [(i, p) for i, p in enumerate(e.model.body.parents) if p >= 0]
        points = np.stack([np.stack([joints[p], joints[i]]) for i, p in pairs])
        self.server.scene.add_line_segments(name, points.astype(np.float32), (20, 20, 20),
                                            thickness=3, thickness_units="screen",
                                            position=offset)  # fmt: skip

    def _label(self, name: str, text: str, vertices: np.ndarray, offset: np.ndarray) -> None:
        if not self.show_labels or not len(vertices):
            return
        top = np.array([vertices[:, 0].mean(), vertices[:, 1].max() + 0.12,
                        vertices[:, 2].mean()])  # fmt: skip
        self.server.scene.add_label(name, text, position=top + offset, anchor="bottom-center")

    def _gt_mesh(self) -> list[np.ndarray]:
        """Show the current frame's scan beside the avatars; → its bounds (offset applied)."""
        import trimesh

        gt = self.ground_truth.mesh(self.frame) if not self.canonical else None
        name = "/ground_truth"
        if gt is None:
            self.server.scene.remove_by_name(name)
            self.server.scene.remove_by_name("/label_gt")
            return []
        v, f, c = gt
        offset = self._offset(len(self.entries))
        tm = trimesh.Trimesh(v, f, vertex_colors=c, process=False)
        self.server.scene.add_mesh_trimesh(name, tm, position=offset)
        self._label("/label_gt", "ground truth", v, offset)
        return [v.min(0) + offset, v.max(0) + offset]

    def _set_camera(self, bounds: np.ndarray) -> None:
        lo, hi = bounds.min(0), bounds.max(0)
        center = (lo + hi) / 2
        size = float(max(hi[0] - lo[0], hi[1] - lo[1]))
        cam = self.server.initial_camera
        cam.look_at = tuple(center)
        cam.position = tuple(center + np.array([0.0, 0.1 * size, 1.6 * size + 0.6]))
        cam.up = (0.0, 1.0, 0.0)
        self._camera_set = True

    def served_mesh(self, k: int = 0):
        """The mesh of avatar ``k`` as served to browsers (decoded from its scene node)."""
        import trimesh

        data = self.mesh_handles[k].glb_data
        scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
        return trimesh.util.concatenate(list(scene.geometry.values()))

    def export_ply(self, out: str | Path | None = None) -> dict[str, bytes]:
        """The current frame of every avatar as PLY bytes (by file name); written into the
        folder ``out`` when given (existing files are replaced)."""
        import trimesh

        files = {}
        with self._lock:
            for k, (e, mesh) in enumerate(zip(self.entries, self.meshes, strict=True)):
                if mesh is None:
                    continue
                tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=mesh.colors,
                                     process=False)  # fmt: skip
                stem = f"{k}_{e.run.name}" if len(self.entries) > 1 else "avatar"
                name = f"{stem}_frame{self.frame:04d}.ply"
                files[name] = tm.export(file_type="ply")
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            for name, data in files.items():
                (out / name).write_bytes(data)
        return files

    def export_video(
        self,
        out: str | Path | None = None,
        turntable: bool | None = None,
        fps: int = 15,
        views: int = 36,
        size: tuple[int, int] = (256, 384),
    ) -> dict[str, bytes]:
        """An MP4 of every avatar side by side: the motion's frames in the current slider
        state, or (``turntable``, the default without a motion) the current frame turning once
        about the vertical axis in ``views`` steps.  Returns {file name: bytes}; written into
        the folder ``out`` when given.  Rendered with xavatar's ray caster, as ``animate``."""
        import tempfile

        import trimesh

        from xavatar.animate.animator import front_camera, write_video
        from xavatar.render.raycast import render_mesh

        turntable = self.frames == 0 if turntable is None else turntable
        width, height = size
        with self._lock:
            saved = self.frame
            try:
                if turntable:
                    shots = [[m for m in self.meshes if m is not None]] * views
                else:
                    shots = []
                    for f in range(self.frames):
                        self.frame = f
                        shots.append([e.model.posed_meshes(self.params_of(k), self.resolution,
                                                           "fast")(0)
                                      for k, e in enumerate(self.entries)])  # fmt: skip
            finally:
                self.frame = saved
        first = [trimesh.Trimesh(m.vertices, m.faces, process=False) for m in shots[0]]
        cameras = [front_camera(m.bounds, width, height) for m in first]
        images = []
        for n, meshes in enumerate(shots):
            tiles = []
            for m, cam in zip(meshes, cameras, strict=True):
                tm = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=m.colors, process=False)
                if turntable:
                    center = first[len(tiles)].bounds.mean(0)
                    turn = trimesh.transformations.rotation_matrix(2 * np.pi * n / views,
                                                                   [0, 1, 0], center)  # fmt: skip
                    tm.apply_transform(turn)
                tiles.append(render_mesh(tm, cam, shading="lambert",
                                         background=(255, 255, 255)).color)  # fmt: skip
            images.append(np.concatenate(tiles, axis=1))
        name = "turntable.mp4" if turntable else f"motion_{self.frames}frames.mp4"
        with tempfile.TemporaryDirectory() as tmp:
            write_video(Path(tmp) / name, images, fps=fps)
            files = {name: (Path(tmp) / name).read_bytes()}
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            (out / name).write_bytes(files[name])
        return files

    # ---- background work -----------------------------------------------------------------
    def request(self) -> None:
        """Ask the worker for an update (low resolution now, full once things rest)."""
        if not self._mute:
            self._rendered.clear()
            self._wake.set()

    def _loop(self) -> None:
        while not self._closed.is_set():
            if not self._wake.wait(0.1):
                continue
            self._wake.clear()
            self._safe_update(self.drag_resolution)
            self._rendered.set()
            if self.drag_resolution == self.resolution:
                continue
            while not self._closed.is_set():
                if self._wake.wait(self.settle):
                    break  # moved again: the loop's top draws it at low resolution
                if not self.playing:
                    self._safe_update(self.resolution)
                break

    def _safe_update(self, resolution: int) -> None:
        try:
            self.update(resolution)
        except Exception as exc:  # a bad pose must not kill the server
            log.warning("viewer: update failed: %s", exc)
            if "status" in self._handles:
                self._handles["status"].content = f"update failed: {exc}"

    def _play_loop(self) -> None:
        while not self._closed.is_set():
            if not (self.playing and self.frames > 1):
                time.sleep(0.05)
                continue
            t0 = time.perf_counter()
            self.frame = (self.frame + 1) % self.frames
            self._mute = True
            try:
                self._set_handle("frame", self.frame)
            finally:
                self._mute = False
            self.request()
            self._rendered.wait(5.0)
            time.sleep(max(0.0, 1.0 / self.fps - (time.perf_counter() - t0)))

    def close(self) -> None:
        self._closed.set()
        self.playing = False
        self.server.stop()

    def serve_forever(self) -> None:
        try:
            while not self._closed.is_set():
                time.sleep(0.5)
        finally:
            self.close()

    # ---- GUI -----------------------------------------------------------------------------
    def _on(self, handle, action) -> None:
        def callback(_event) -> None:
            if self._mute:
                return
            action(handle.value)
            self.request()

        handle.on_update(callback)

    def _download_button(self, label: str, files) -> None:
        """A button that sends ``files()`` ({name: bytes}) to the clicking browser."""
        button = self.server.gui.add_button(label)

        @button.on_click
        def _(event) -> None:
            for name, data in files().items():
                target = event.client if event.client is not None else self.server
                target.send_file_download(name, data)

    def _build_gui(self) -> None:
        gui = self.server.gui
        names = ", ".join(e.label for e in self.entries)
        gui.add_markdown(f"**xavatar** — {names}")
        self._handles["status"] = gui.add_markdown("loading…")
        if self.frames:
            with gui.add_folder("Motion"):
                frame = gui.add_slider("frame", 0, max(self.frames - 1, 1), 1, 0)
                self._on(frame, lambda v: setattr(self, "frame", int(v)))
                self._handles["frame"] = frame
                play = gui.add_checkbox("play", False)
                play.on_update(lambda _: setattr(self, "playing", bool(play.value)))
                fps = gui.add_slider("fps", 1, 30, 1, int(self.fps))
                fps.on_update(lambda _: setattr(self, "fps", float(fps.value)))
        with gui.add_folder("Show"):
            skeleton = gui.add_checkbox("skeleton", False)
            self._on(skeleton, lambda v: setattr(self, "skeleton", bool(v)))
            canonical = gui.add_checkbox("canonical shape", False)
            self._on(canonical, lambda v: setattr(self, "canonical", bool(v)))
            color = gui.add_dropdown("colour", COLOR_MODES, initial_value="texture")
            self._on(color, lambda v: setattr(self, "color_mode", str(v)))
            bone = gui.add_dropdown("weights of bone", self.entries[0].model.body.bone_names,
                                    initial_value=self.bone)  # fmt: skip
            self._on(bone, lambda v: setattr(self, "bone", str(v)))
            self._handles.update(skeleton=skeleton, canonical=canonical, color_mode=color,
                                 bone=bone)  # fmt: skip
            self._download_button("export frame (PLY)", self.export_ply)
            self._download_button("export video (MP4)", self.export_video)

            reset = gui.add_button("reset pose")

            @reset.on_click
            def _(_event) -> None:
                self._mute = True
                try:
                    self.controls.reset()
                    for key, h in self._handles.items():
                        if key.startswith("slider:"):
                            h.value = 0.0
                finally:
                    self._mute = False
                self.request()

        for group, controls in self.controls.groups().items():
            with gui.add_folder(group.capitalize(), expand_by_default=group == "body"):
                for c in controls:
                    step = 0.01 if c.high - c.low <= 3.2 else 0.02
                    h = gui.add_slider(c.name, c.low, c.high, step, 0.0)
                    self._on(h, lambda v, k=c.key: self.controls.values.__setitem__(k, v))
                    self._handles[f"slider:{c.key}"] = h


def view(
    runs: Sequence[str | Path],
    motion: str | Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    resolution: int = 48,
    device: str = "cpu",
) -> None:
    """Serve the viewer until interrupted (the ``xavatar view`` command)."""
    viewer = Viewer(runs, motion, host=host, port=port, resolution=resolution, device=device)
    log.info("xavatar view: %s at %s (Ctrl+C to stop)",
             ", ".join(e.label for e in viewer.entries), viewer.url)  # fmt: skip
    viewer.serve_forever()
