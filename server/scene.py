"""The 3D view (Viser): the arm from its URDF, task-wrench and collision arrows, the hit link.

Viser runs its own server thread and port; the page embeds it in an iframe. A display thread
redraws at `display_hz` (default `detector.settings.SCENE_HZ`) from the newest joint positions
(`RobotFeed.last_position`: the 1 kHz `state` where it is taken, else the detector's 40 Hz
`summary`), `truth` and alert of the selected robot (`ViserUrdf.update_cfg` costs 4–7 ms, so
never per sample). Meshes come from pybullet_data;
`package://` URIs resolve against the URDF's folder. Arrows point INTO the robot: they end at
the point of application, since F_e and F_c are forces the world applies on the robot.
Viser is wxyz; nothing here converts quaternions (only rotation matrices and positions).
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import threading
import time
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from detector import wire
from detector.errors import ModelError
from detector.resolve import description_path, mesh_file
from detector.robots import PRESETS, robot_spec
from detector.settings import SCENE_FACES, SCENE_HZ

from .hub import Unheard, ZenohHub

log = logging.getLogger(__name__)

#: arrow length per newton [m/N] (50 N -> 0.2 m)
ARROW_M_PER_N = 0.004
#: pushes injected by clicking a link
CLICK_FORCE_N = 60.0
CLICK_DURATION_S = 0.2
COLOR_FE = (40, 120, 255)
COLOR_FC = (255, 150, 0)
COLOR_HIT = (235, 40, 40)
COLOR_DET = (60, 200, 120)
#: detectability arrows: base length + length at the best link's gain [m]
DET_ARROW_M = (0.04, 0.22)
DET_PERIOD_S = 0.5
ARM_COLOR = (0.86, 0.87, 0.9)  # pybullet_data's iiwa meshes carry no material
#: no mesh is decimated below this many triangles: a small part loses its shape first (the
#: panda's hand lost 2 cm at 70; at 200 and the default budget every part of the iiwa and
#: the panda stays within 3 % of its size: tests/test_scene_meshes.py)
MIN_MESH_FACES = 200


def _filename_handler(urdf: Path, fname: str) -> str:
    """A mesh as the simulator finds it (`detector.resolve.mesh_file`: package:// in the
    URDF's folders and $ROS_PACKAGE_PATH), else where yourdfpy's own search puts it."""
    found = mesh_file(urdf, fname)
    return str(found) if found is not None else yourdfpy.filename_handler_magic(
        fname, dir=str(urdf.parent))


def load_urdf(path: Path) -> yourdfpy.URDF:
    if not path.is_file():
        raise ModelError(f"URDF not found: {path}")
    return yourdfpy.URDF.load(path, build_scene_graph=True, load_meshes=True,
                              filename_handler=partial(_filename_handler, path))


def decimate(scene: Any, max_faces: int) -> tuple[int, int]:
    """Simplify the meshes of a trimesh `scene` in place towards `max_faces` triangles in all
    (quadric decimation, each mesh to its share of the budget but never below
    `MIN_MESH_FACES`, so an arm of many small parts stays above it; 0: keep every triangle).
    Returns (faces before, faces after). Materials and UVs are dropped: the view colours the
    arm itself (`ARM_COLOR`)."""
    meshes = scene.geometry
    before = sum(len(m.faces) for m in meshes.values())
    if max_faces <= 0 or before <= max_faces:
        return before, before
    keep = max_faces / before
    for name, mesh in list(meshes.items()):
        target = max(MIN_MESH_FACES, int(len(mesh.faces) * keep))
        if target < len(mesh.faces):
            # a triangle soup (an OBJ's vertices written once per face) has no edges to
            # collapse: share the vertices first
            welded = mesh.copy()
            welded.merge_vertices(merge_tex=True, merge_norm=True)
            simple = welded.simplify_quadric_decimation(face_count=target)
            simple.update_faces(simple.nondegenerate_faces())  # collapsed to a line or a point
            meshes[name] = simple
    return before, sum(len(m.faces) for m in meshes.values())


#: what the dashboard's /3d/ page runs before Viser's client: the frame cap (web/viser-fps.js)
FRAME_CAP_SCRIPT = "/viser-fps.js"


@functools.cache
def client_page() -> str:
    """Viser's own client page with the 3D view's frame cap in front of it. The dashboard
    serves it at /3d/; it connects to the Viser server through Viser's `?websocket=`."""
    html = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_text()
    head = html.find("<head>")
    if head < 0:
        raise RuntimeError("Viser's client page has no <head>: cannot add the frame cap")
    head += len("<head>")
    return f'{html[:head]}\n<script src="{FRAME_CAP_SCRIPT}"></script>{html[head:]}'


def urdf_path_from_info(robot_id: str, info: dict[str, Any] | None) -> tuple[Path, str | None]:
    """The URDF and end-effector frame a robot's `info` names (or its preset's)."""
    info = info or {}
    if info.get("urdf"):
        return description_path(info), info.get("ee_frame")
    name = info.get("robot") or robot_id
    if name not in PRESETS:
        raise ModelError(f"robot {robot_id!r} gives no URDF and is not a preset")
    spec = robot_spec(name)
    return spec.urdf_path(), spec.ee_frame


class _Arm:
    """One loaded arm in the scene: URDF meshes plus a hidden red copy of every link."""

    def __init__(self, server: viser.ViserServer, robot_id: str, path: Path,
                 ee_frame: str | None, max_faces: int = SCENE_FACES) -> None:
        self.robot_id = robot_id
        self.urdf = load_urdf(path)
        self.faces = decimate(self.urdf.scene, max_faces)
        self.viser_urdf = ViserUrdf(server, self.urdf, root_node_name="/arm",
                                    mesh_color_override=ARM_COLOR)
        self.ee_frame = ee_frame if ee_frame in self.urdf.link_map else None
        self.joint_names = list(self.viser_urdf.get_actuated_joint_names())
        self.cfg = np.zeros(len(self.joint_names))
        self.highlights: dict[str, list[Any]] = {}
        self.mesh_links: list[tuple[Any, str]] = []
        scene = self.urdf.scene
        handles = list(self.viser_urdf._meshes)  # same order as scene.geometry (viser 1.1)
        for handle, (geom, mesh) in zip(handles, scene.geometry.items(), strict=False):
            link = scene.graph.transforms.parents[geom]
            T = self.urdf.get_transform(geom, link)
            m = mesh.copy()
            m.apply_transform(T)
            hl = server.scene.add_mesh_simple(
                f"{handle.name}_hit", m.vertices, m.faces, color=COLOR_HIT, opacity=0.85,
                visible=False)
            self.highlights.setdefault(link, []).append(hl)
            self.mesh_links.append((handle, link))

    def set_q(self, names: list[str], q: list[float]) -> None:
        index = {n: i for i, n in enumerate(names)}
        for j, name in enumerate(self.joint_names):
            if name in index and index[name] < len(q):
                self.cfg[j] = q[index[name]]
        self.viser_urdf.update_cfg(self.cfg)

    def ee_position(self) -> np.ndarray | None:
        if self.ee_frame is None:
            return None
        return np.asarray(self.urdf.get_transform(self.ee_frame, self.urdf.base_link))[:3, 3]

    def highlight(self, link: str | None) -> None:
        for name, handles in self.highlights.items():
            for h in handles:
                visible = name == link
                if h.visible != visible:
                    h.visible = visible

    def remove(self) -> None:
        for handles in self.highlights.values():
            for h in handles:
                h.remove()
        with warnings.catch_warnings():  # ViserUrdf.remove() removes children twice
            warnings.simplefilter("ignore", UserWarning)
            self.viser_urdf.remove()


class ArmScene:
    """Viser server plus the display thread; thread-safe `select` / `offer`."""

    def __init__(self, hub: ZenohHub, host: str = "127.0.0.1", port: int = 8081,
                 click_to_push: bool = True, detectability: Any = None,
                 display_hz: float = SCENE_HZ, max_faces: int = SCENE_FACES) -> None:
        self.hub = hub
        self.display_hz = display_hz
        self.max_faces = max_faces
        self.detectability = detectability  # a LiveDetectability, or None
        self._next_detect = 0.0
        self.host = host
        self.port = port
        self.click_to_push = click_to_push
        self.server: viser.ViserServer | None = None
        self.robot_id: str | None = None
        self._arm: _Arm | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq: Any = None
        self._hit_link: str | None = None
        self._viewers = 0  # Viser clients connected: while any, the robot shown is viewed
        self.frames = 0
        self.update_seconds = 0.0

    def start(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner with its URL
            server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self.port = server.get_port()  # Viser moves to the next port when its own is taken
        server.gui.configure_theme(show_logo=False, dark_mode=True, brand_color=(40, 90, 200))
        server.gui.main_panel.minimize()  # the page holds the controls
        server.scene.set_up_direction("+z")
        server.scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1,
                              section_size=0.5, plane="xy")
        server.initial_camera.position = (1.25, -1.0, 0.95)
        server.initial_camera.look_at = (0.0, 0.0, 0.45)
        server.scene.add_light_directional("/light", intensity=1.5, position=(1.5, -1.0, 2.5))
        # No image-based lighting: Viser's default environment map (an HDRI the browser
        # prefilters on the GPU) took a software-GL browser (no GPU: this machine, headless
        # Chromium) 10-20 s of one WebGL frame, some 20 s after the page opened, and the
        # browser's compositor showed no frame of the whole page meanwhile (traced with
        # Chromium's tracing: FramebufferVk::readPixels waiting on SwiftShader). The default
        # lights and the one above light the arm well enough.
        server.scene.configure_environment_map(hdri=None)
        # No shadows: Viser's default lights cast them (a shadow-map pass in every frame; its
        # docs: "disabling can improve performance"), and each pose update keeps its client
        # drawing for 250 ms, so at 15 updates a second the browser draws at its frame rate.
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self._fe = server.scene.add_arrows("/forces/F_e", np.zeros((1, 2, 3)), COLOR_FE,
                                           shaft_radius=0.008, head_radius=0.02,
                                           head_length=0.04, visible=False)
        self._fc = server.scene.add_arrows("/forces/F_c", np.zeros((1, 2, 3)), COLOR_FC,
                                           shaft_radius=0.01, head_radius=0.025,
                                           head_length=0.05, visible=False)
        self._det = server.scene.add_arrows("/detectability", np.zeros((1, 2, 3)), COLOR_DET,
                                            shaft_radius=0.005, head_radius=0.013,
                                            head_length=0.025, visible=False)
        server.on_client_connect(lambda _client: self._viewers_changed(+1))
        server.on_client_disconnect(lambda _client: self._viewers_changed(-1))
        self.server = server
        self._thread = threading.Thread(target=self._run, name="viser-display", daemon=True)
        self._thread.start()
        log.debug("3D view on http://%s:%d", self.host, self.port)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.server is not None:
            self.server.stop()

    # -- robot choice ------------------------------------------------------------------------
    def _viewers_changed(self, delta: int) -> None:
        """A Viser client came or went: the arm shown is viewed while anybody looks (the
        hub takes its state and index at full rate, see `ZenohHub.view`)."""
        with self._lock:
            before, self._viewers = self._viewers, max(self._viewers + delta, 0)
            robot = self.robot_id
            if robot is not None and (before == 0) != (self._viewers == 0):
                (self.hub.view if self._viewers else self.hub.unview)(robot)

    def offer(self, robot_id: str, info: dict[str, Any] | None) -> None:
        """Show this robot if nothing is shown yet."""
        if self.robot_id is None:
            self.select(robot_id, info)

    def select(self, robot_id: str, info: dict[str, Any] | None = None) -> None:
        if robot_id == self.robot_id or self.server is None:
            return
        feed = self.hub.feed(robot_id)
        if info is None and feed is not None:
            info = feed.info
        path, ee = urdf_path_from_info(robot_id, info)
        t0 = time.perf_counter()
        with self._lock:
            if self._arm is not None:
                self._arm.remove()
                self._arm = None
            arm = _Arm(self.server, robot_id, path, ee, self.max_faces)
            if self.click_to_push:
                for handle, link in arm.mesh_links:
                    handle.on_click(partial(self._on_click, robot_id, link))
            self._arm = arm
            if self._viewers and self.robot_id is not None:
                self.hub.unview(self.robot_id)
            if self._viewers:
                self.hub.view(robot_id)
            self.robot_id = robot_id
        log.info("3D view shows %s (%s, %d of its %d triangles), loaded in %.2f s", robot_id,
                 path.name, arm.faces[1], arm.faces[0], time.perf_counter() - t0)

    def _on_click(self, robot_id: str, link: str, event: Any) -> None:
        direction = np.asarray(event.ray_direction, dtype=float)
        direction /= max(np.linalg.norm(direction), 1e-9)
        force = (CLICK_FORCE_N * direction).tolist()
        try:
            key = self.hub.publish_command(robot_id, wire.Inject(
                link=link, force=force, duration=CLICK_DURATION_S))
        except Unheard as exc:
            event.client.add_notification("Push not sent", str(exc), auto_close_seconds=4.0)
            return
        event.client.add_notification("Push injected", f"{CLICK_FORCE_N:.0f} N on {link} "
                                      f"({key})", auto_close_seconds=2.0)

    # -- display thread ----------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.display_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            try:
                self._draw()
            except Exception:
                log.exception("3D view update failed")
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            self._stop.wait(max(delay, 0.0))

    def _draw(self) -> None:
        if self.server is None or not self.server.get_clients():
            return  # nobody is looking: skip the 4-7 ms of update_cfg
        robot_id = self.robot_id
        feed = self.hub.feed(robot_id) if robot_id else None
        if feed is None:
            return
        with feed.lock:
            pose = feed.last_position()
            truth = feed.last_truth
            alert = feed.active_alert
        t0 = time.perf_counter()
        with self._lock:
            arm = self._arm
            if arm is None or arm.robot_id != robot_id:
                return
            if pose is not None and pose[2] != self._last_seq:
                self._last_seq = pose[2]
                arm.set_q(pose[0], pose[1])
            self._draw_forces(arm, truth)
            # the detector may not know the link (alert.link null): in simulation the truth
            # names it; remember it for as long as the (possibly latched) alert lasts
            if alert is None:
                self._hit_link = None
            else:
                truth_link = ((truth or {}).get("collision") or {}).get("link")
                self._hit_link = alert.get("link") or truth_link or self._hit_link
            arm.highlight(self._hit_link)
        if self.detectability is not None and time.monotonic() >= self._next_detect:
            self._next_detect = time.monotonic() + DET_PERIOD_S
            self._draw_detectability(robot_id)
        self.frames += 1
        self.update_seconds += time.perf_counter() - t0

    def _draw_detectability(self, robot_id: str) -> None:
        """Green arrows at each moving link's origin along its most visible force direction,
        longer where a newton there moves the null-space signal more."""
        dmap = self.detectability.current(robot_id)
        if not dmap:
            self._det.visible = False
            return
        gains = np.asarray(dmap["best_gains_nm_per_n"], dtype=float)
        rel = gains / max(float(gains.max()), 1e-9)
        shown = rel >= 0.05  # links a collision barely reaches get no arrow
        if not shown.any():
            self._det.visible = False
            return
        rel = rel[shown]
        starts = np.asarray(dmap["link_origins_world"], dtype=float)[shown]
        dirs = np.asarray(dmap["best_directions"], dtype=float)[shown]
        ends = starts + dirs * (DET_ARROW_M[0] + DET_ARROW_M[1] * rel)[:, None]
        colors = np.stack([60 + 0 * rel, 90 + 130 * rel, 90 + 30 * rel], axis=1).astype(np.uint8)
        self._det.points = np.stack([starts, ends], axis=1).astype(np.float32)
        self._det.colors = colors
        self._det.visible = True

    def _draw_forces(self, arm: _Arm, truth: dict[str, Any] | None) -> None:
        truth = truth or {}
        fe = truth.get("F_e")
        ee = arm.ee_position()
        if fe and ee is not None and np.linalg.norm(fe[:3]) > 0.5:
            f = np.asarray(fe[:3], dtype=float)
            self._fe.points = np.array([[ee - ARROW_M_PER_N * f, ee]], dtype=np.float32)
            self._fe.visible = True
        elif self._fe.visible:
            self._fe.visible = False
        col = truth.get("collision")
        if col and col.get("point_world") and col.get("force_world"):
            p = np.asarray(col["point_world"], dtype=float)
            f = np.asarray(col["force_world"], dtype=float)
            self._fc.points = np.array([[p - ARROW_M_PER_N * f, p]], dtype=np.float32)
            self._fc.visible = True
        elif self._fc.visible:
            self._fc.visible = False
