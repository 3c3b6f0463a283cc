"""The interactive 3D scene of one image, served by viser: the camera frustum showing the image, each detected
object's mesh at its predicted pose and, when known, the ground-truth meshes semi-transparent.

The scene's world frame is the camera frame (OpenCV: x right, y down, z forward), so BOP's ``cam_R_m2c`` and
``cam_t_m2c`` place a model directly under the camera node; viser works in metres, BOP in millimetres, and the
conversion happens here only. Where no mesh is available for an object, its 3D box from ``models_info`` is shown.

Isolation: the app gives every Streamlit session its own :class:`ViewerServer` (own port) from
:class:`deep6dpose.app.viewers.ViewerRegistry`, which also stops it when the session ends, so one user's images
and poses are never sent to another's browser. Each server also has a secret: its URL
(:attr:`ViewerServer.url`) tells the viser client to open its websocket on ``/<secret>``, and a client that
connects on any other path is closed before the first scene message is sent and before any of its own messages is
read, so another local process that finds the port sees nothing and steers nothing (the threat model is in
``docs/reliability.md``). This module knows nothing of sessions.
"""

from __future__ import annotations

import hmac
import logging
import math
import os
import secrets
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.geometry import Camera, as_camera
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.viz.overlay import GT_COLOR, as_rgb_uint8, model_info, object_color

log = logging.getLogger(__name__)

HOST_ENV = "DEEP6DPOSE_VIEWER_HOST"  # interface the viewers bind to; default loopback only
URL_HOST_ENV = "DEEP6DPOSE_VIEWER_URL_HOST"  # host name the browser should use in links (e.g. behind a proxy)
DEFAULT_HOST = "127.0.0.1"
_MM = 1e-3  # BOP millimetres -> viser metres
_MAX_IMAGE_SIDE = 960  # the frustum's image is downscaled to this longest side to keep the websocket light
_GT_OPACITY = 0.35


class ViewerStopped(RuntimeError):
    """The server was stopped (its session ended, or the registry was shut down) before or while showing."""


def default_host() -> str:
    """The viewer host: ``$DEEP6DPOSE_VIEWER_HOST`` or ``127.0.0.1``."""
    return os.environ.get(HOST_ENV, "").strip() or DEFAULT_HOST


def rotation_to_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a (4,) unit quaternion ``w, x, y, z`` (viser's convention), w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64).reshape(3, 3)
    # Project onto SO(3) first: stored rotations are rounded and scipy rejects non-orthonormal input loosely.
    u, _, vt = np.linalg.svd(R)
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def vertical_fov(K: np.ndarray, image_height: int) -> float:
    """Vertical field of view in radians, ``2 atan(H / 2 / fy)``, as ``add_camera_frustum`` expects."""
    return 2.0 * math.atan(image_height / 2.0 / float(K[1, 1]))


def load_meshes(models_dir: str | os.PathLike, obj_ids: Sequence[int] | None = None) -> dict[int, Any]:
    """Load the ``obj_{obj_id:06d}.ply`` meshes of a BOP models folder (vertices in mm).

    Args:
        models_dir: the folder. obj_ids: which objects to load (all ``obj_*.ply`` when None); missing files are
            skipped, so the viewer falls back to the object's 3D box.
    Returns:
        {obj_id: :class:`deep6dpose.data.bop.Mesh`}.
    Raises:
        InputError: ``models_dir`` is not a folder.
    """

    d = Path(models_dir).expanduser()
    if not d.is_dir():
        raise InputError(f"{d}: models folder not found (expected a BOP models folder with obj_000001.ply, ...)")
    if obj_ids is None:
        obj_ids = sorted(int(p.stem.split("_")[-1]) for p in d.glob("obj_*.ply") if p.stem.split("_")[-1].isdigit())
    out: dict[int, Any] = {}
    for oid in obj_ids:
        p = d / f"obj_{int(oid):06d}.ply"
        if p.is_file():
            out[int(oid)] = _load_ply_cached(str(p), p.stat().st_mtime_ns)
    return out


_mesh_cache: dict[tuple[str, int], Any] = {}
_mesh_cache_lock = threading.Lock()


def _load_ply_cached(path: str, mtime_ns: int) -> Any:
    """Meshes are read once per file version: every rerun of the app re-shows the scene."""
    from deep6dpose.data.bop import load_ply

    key = (path, mtime_ns)
    with _mesh_cache_lock:
        if key not in _mesh_cache:
            if len(_mesh_cache) > 64:
                _mesh_cache.clear()
            _mesh_cache[key] = load_ply(path)
        return _mesh_cache[key]


class ViewerServer:
    """One viser server showing one image's scene at a time.

    Args:
        host: interface to bind; None reads ``$DEEP6DPOSE_VIEWER_HOST`` (default ``127.0.0.1``, never all
            interfaces unless asked).
        port: 0 picks a free port. viser silently moves to the next port when the asked one is busy, so the real
            port is always read back (:attr:`port`).
        label: the page title.
    """

    def __init__(self, host: str | None = None, port: int = 0, label: str = "deep6dpose 3D viewer") -> None:
        import viser

        self.host = host or default_host()
        self._secret = secrets.token_urlsafe(24)
        self._server = viser.ViserServer(host=self.host, port=int(port), label=label, verbose=False)
        self.port: int = int(self._server.get_port())
        self._lock = threading.Lock()
        self._stopped = False
        self.refused = 0  # websocket clients closed because they did not present the secret
        self._guard_connections()
        self._groups: dict[str, Any] = {}
        self._signature: str | None = None  # of the scene shown, so a Streamlit rerun does not resend it
        # What the scene shows: {"pred" | "gt": {node name: "mesh" | "box3d" | "frame"}}, for callers and tests.
        self.objects: dict[str, dict[str, str]] = {"pred": {}, "gt": {}}
        self._server.scene.set_up_direction("-y")  # camera frame: y points down
        gui = self._server.gui
        self._gui_info = gui.add_markdown("No image yet.")
        self._show_pred = gui.add_checkbox("Predicted poses", True)
        self._show_gt = gui.add_checkbox("Ground truth", True)
        self._show_image = gui.add_checkbox("Camera image", True)
        self._show_gt.visible = False  # shown with a scene that has ground truth
        self._show_pred.on_update(lambda _: self._apply_visibility())
        self._show_gt.on_update(lambda _: self._apply_visibility())
        self._show_image.on_update(lambda _: self._apply_visibility())

    def _guard_connections(self) -> None:
        """Admit only websocket clients that open ``/<secret>``.

        The check runs in viser's own connection handler, which awaits it before it starts sending the scene to
        the client or reading the client's messages; a refused client is closed (code 1008). It reaches into
        viser's websocket server (the pinned viser version; ``tests/viz/test_viewer3d.py`` checks that foreign
        clients get nothing), and refuses to serve at all when that server is not there to guard.
        """
        ws = getattr(self._server, "_websock_server", None)
        live = getattr(ws, "_live_connections", None)
        if ws is None or not isinstance(live, dict) or not hasattr(ws, "on_client_connect"):
            self._server.stop()
            raise RuntimeError(f"viser {getattr(__import__('viser'), '__version__', '?')}: its websocket server "
                               "cannot be guarded by a per-session secret; install the pinned viser version")
        expected = f"/{self._secret}".encode()

        async def admit(conn: Any) -> None:
            connection = live.get(getattr(conn, "client_id", None))
            request = getattr(connection, "request", None)
            path = str(getattr(request, "path", "") or "").partition("?")[0].encode()
            if hmac.compare_digest(path, expected):
                return
            self.refused += 1
            log.warning("viewer on port %s: closed a websocket client without this session's secret", self.port)
            if connection is None:
                return  # unreachable with the pinned viser; the test of foreign clients guards it
            await connection.close(1008, "not this session's viewer")

            async def closed_recv(*_: Any, **__: Any) -> Any:
                # websockets still hands out messages that arrived before the close; viser's reader must not
                # see them (a foreign GUI change), so it meets the closed connection at once.
                raise connection.protocol.close_exc

            connection.recv = closed_recv

        ws.on_client_connect(admit)

    @property
    def base_url(self) -> str:
        """``http://host:port`` of the server (``$DEEP6DPOSE_VIEWER_URL_HOST`` overrides the host name): it serves
        the viewer's page, which shows nothing without the secret of :attr:`url`."""
        host = os.environ.get(URL_HOST_ENV, "").strip() or self.host
        if host in ("0.0.0.0", "::", ""):
            host = "localhost"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    @property
    def websocket_url(self) -> str:
        """The websocket address with this session's secret, ``ws://host:port/<secret>``."""
        return "ws" + self.base_url[len("http"):] + f"/{self._secret}"

    @property
    def url(self) -> str:
        """The address a browser opens: the viewer's page told to connect on :attr:`websocket_url`. Whoever has
        this URL sees the session's scene, so it is shown only to the session."""
        from urllib.parse import quote

        return f"{self.base_url}/?websocket={quote(self.websocket_url, safe='')}"

    @property
    def stopped(self) -> bool:
        return self._stopped

    def _apply_visibility(self) -> None:
        for key, box in (("pred", self._show_pred), ("gt", self._show_gt), ("image", self._show_image)):
            h = self._groups.get(key)
            if h is not None:
                h.visible = bool(box.value)

    def show(self, image: np.ndarray, K: Camera | np.ndarray, detections: Sequence[Detection],
             gts: Sequence[GTInstance] | None = None,
             meshes: Mapping[int, Any] | str | os.PathLike | None = None,
             models_info: Mapping[Any, Mapping[str, float]] | None = None,
             names: Mapping[int, str] | None = None, title: str = "",
             gt_meshes: Mapping[int, Any] | str | os.PathLike | None = None,
             gt_models_info: Mapping[Any, Mapping[str, float]] | None = None) -> None:
        """Replace the scene by one image's: camera frustum with the image, predicted and GT objects.

        Args:
            image: (H, W, 3) uint8 RGB. K: its camera, a :class:`~deep6dpose.geometry.Camera` (checked when made)
                or (3, 3) intrinsics in pixels (checked here).
            detections: predicted instances (R model-to-camera, t mm). gts: ground truth, shown semi-transparent.
            meshes: the detections' object models: {obj_id: Mesh with vertices in mm} or a BOP models folder;
                objects without a mesh get the wireframe 3D box of their ``models_info`` entry (nothing when that
                is missing too).
            models_info: obj_id -> BOP ``models_info`` entry (mm) of the detections' objects.
            names: obj_id -> name for GT labels. title: a line shown in the viewer's panel (e.g. the file name).
            gt_meshes, gt_models_info: the same for the ground truth, whose objects are its dataset's (another set
                than the checkpoint's may share its ids); default ``meshes`` and ``models_info``.
        Raises:
            InputError: malformed image or K. ViewerStopped: the server was stopped.
        """
        img = as_rgb_uint8(image)
        h, w = img.shape[:2]
        K = as_camera(K, (h, w)).K
        gts = list(gts or [])
        same_gt_set = gt_meshes is None and gt_models_info is None
        if gt_meshes is None:
            gt_meshes = meshes
        if gt_models_info is None:
            gt_models_info = models_info
        if meshes is not None and not isinstance(meshes, Mapping):
            folder = meshes
            ids = sorted({d.obj_id for d in detections} | ({g.obj_id for g in gts} if same_gt_set else set()))
            meshes = load_meshes(folder, ids)
            if gt_meshes is folder:
                gt_meshes = meshes
        if gt_meshes is not None and not isinstance(gt_meshes, Mapping):
            gt_meshes = load_meshes(gt_meshes, sorted({g.obj_id for g in gts}))
        meshes = meshes or {}
        gt_meshes = gt_meshes or {}
        signature = _scene_signature(img, K, detections, gts, meshes, models_info, names, title, gt_meshes,
                                     gt_models_info)
        if signature == self._signature and not self._stopped:
            return
        depths = [float(d.t[2]) for d in detections] + [float(g.t[2]) for g in gts]
        depths = [z for z in depths if np.isfinite(z) and z > 0]
        scene_depth_m = (float(np.median(depths)) if depths else 1000.0) * _MM

        with self._lock:
            if self._stopped:
                raise ViewerStopped("the viewer server was stopped")
            scene = self._server.scene
            scene.reset()
            self._groups = {}
            self.objects = {"pred": {}, "gt": {}}
            s = min(1.0, _MAX_IMAGE_SIDE / max(h, w))
            thumb = img if s >= 1.0 else _resize(img, s)
            cam = scene.add_frame("/camera", show_axes=True, axes_length=0.05 * scene_depth_m,
                                  axes_radius=0.002 * scene_depth_m)
            self._groups["camera"] = cam
            self._groups["image"] = scene.add_camera_frustum(
                "/camera/frustum", fov=vertical_fov(K, h), aspect=w / h, scale=0.15 * scene_depth_m,
                image=thumb, color=(60, 60, 60), thickness=0.003 * scene_depth_m)
            self._groups["pred"] = scene.add_frame("/camera/pred", show_axes=False)
            self._groups["gt"] = scene.add_frame("/camera/gt", show_axes=False)
            for i, d in enumerate(detections):
                name = f"/camera/pred/{i:02d}_{_safe(d.name)}"
                self.objects["pred"][name] = self._add_object(
                    name, d.obj_id, d.R, d.t, meshes, models_info, object_color(d.obj_id), None, f"{d.name} {d.score:.2f}")
            for g in gts:
                label = (names or {}).get(g.obj_id, f"obj {g.obj_id}")
                name = f"/camera/gt/{g.gt_id:02d}_{_safe(label)}"
                self.objects["gt"][name] = self._add_object(
                    name, g.obj_id, g.R, g.t, gt_meshes, gt_models_info, GT_COLOR, _GT_OPACITY, None)
            # Look at the objects from the side and above, so the frustum's image does not hide them.
            cam0 = self._server.initial_camera
            cam0.up = (0.0, -1.0, 0.0)
            cam0.look_at = (0.0, 0.0, 0.8 * scene_depth_m)
            cam0.position = (0.6 * scene_depth_m, -0.45 * scene_depth_m, 0.2 * scene_depth_m)
            self._gui_info.content = (
                f"**{title or 'image'}** ({w}x{h} px)  \n{len(detections)} predicted"
                + (f", {len(gts)} ground truth (green)" if gts else "")
            )
            self._show_gt.visible = bool(gts)  # no "Ground truth" toggle for a scene without ground truth
            self._apply_visibility()
            self._signature = signature

    def _add_object(self, name: str, obj_id: int, R: np.ndarray, t: np.ndarray, meshes: Mapping[int, Any],
                    models_info: Mapping[Any, Mapping[str, float]] | None, color: tuple[int, int, int],
                    opacity: float | None, label: str | None) -> str:
        """Add one object node at pose (R, t mm) with its mesh, else its 3D box; returns what was drawn."""
        scene = self._server.scene
        t = np.asarray(t, np.float64).reshape(3)
        scene.add_frame(name, show_axes=True, axes_length=0.03, axes_radius=0.0015,
                               wxyz=rotation_to_wxyz(R), position=t * _MM)
        mesh = meshes.get(obj_id)
        info = model_info(models_info, obj_id)
        kind = "frame"
        if mesh is not None:
            kind = "mesh"
            scene.add_mesh_simple(f"{name}/mesh", np.asarray(mesh.vertices, np.float32) * _MM,
                                  np.asarray(mesh.faces, np.int32), color=color, opacity=opacity,
                                  flat_shading=False, side="double" if opacity else "front")
        elif info is not None:
            kind = "box3d"
            lo = np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64)
            size = np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64)
            scene.add_box(f"{name}/box3d", color=color, dimensions=tuple(size * _MM), wireframe=True,
                          opacity=opacity, position=tuple((lo + size / 2) * _MM))
        if label:
            scene.add_label(f"{name}/label", label, font_screen_scale=0.8)
        return kind

    def clients(self) -> int:
        """Number of browsers connected now."""
        return len(self._server.get_clients())

    def stop(self) -> None:
        """Stop the server and free its port (idempotent)."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            try:
                self._server.stop()
            except Exception:  # a server whose loop already died must not break the caller's cleanup
                log.exception("stopping viser server on port %s", self.port)


def _scene_signature(img: np.ndarray, K: np.ndarray, detections: Sequence[Detection], gts: Sequence[GTInstance],
                     meshes: Mapping[int, Any], models_info: Any, names: Any, title: str,
                     gt_meshes: Mapping[int, Any] | None = None, gt_models_info: Any = None) -> str:
    """Digest of everything a scene shows (image, K, poses, which meshes, labels)."""
    import hashlib

    h = hashlib.sha1()
    h.update(np.ascontiguousarray(img).tobytes())
    h.update(np.asarray(K, np.float64).tobytes())
    for d in detections:
        h.update(f"{d.obj_id}|{d.name}|{d.score:.4f}".encode())
        h.update(np.asarray(d.R, np.float64).tobytes() + np.asarray(d.t, np.float64).tobytes())
    for g in gts:
        h.update(f"gt{g.obj_id}|{g.gt_id}".encode())
        h.update(np.asarray(g.R, np.float64).tobytes() + np.asarray(g.t, np.float64).tobytes())
    h.update(repr(sorted((k, id(v)) for k, v in meshes.items())).encode())
    h.update(repr(sorted((k, id(v)) for k, v in (gt_meshes or {}).items())).encode())
    for info in (models_info, gt_models_info):
        entries = sorted((str(k), sorted((kk, repr(vv)) for kk, vv in v.items())) for k, v in (info or {}).items())
        h.update(repr(entries).encode())
    h.update(repr((names, title)).encode())
    return h.hexdigest()


def _resize(img: np.ndarray, s: float) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(s))[:40] or "obj"
