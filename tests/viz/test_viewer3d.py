"""The viser 3D viewer: poses converted correctly, meshes or 3D-box fallbacks, toggles, ports, per-session
servers stopped when their session ends."""

from __future__ import annotations

import gc
import socket
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from conftest import random_rotation

from deep6dpose.app.viewers import ViewerRegistry
from deep6dpose.data.bop import Mesh
from deep6dpose.errors import InputError
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.viz import viewer3d
from deep6dpose.viz.viewer3d import (
    ViewerServer,
    rotation_to_wxyz,
    vertical_fov,
)

K = np.array([[500.0, 0.0, 160.0], [0.0, 520.0, 120.0], [0.0, 0.0, 1.0]])
CUBE = {"min_x": -20.0, "min_y": -30.0, "min_z": -10.0, "size_x": 40.0, "size_y": 60.0, "size_z": 20.0,
        "diameter": 74.8}
TETRA = Mesh(vertices=np.array([[0, 0, 0], [30, 0, 0], [0, 30, 0], [0, 0, 30]], np.float32),
             faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32))




def test_rotation_to_wxyz_round_trips_through_viser():
    import viser.transforms as tf

    rng = np.random.default_rng(0)
    for _ in range(20):
        R = random_rotation(rng)
        q = rotation_to_wxyz(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
        assert np.allclose(tf.SO3(q).as_matrix(), R, atol=1e-9)


def test_vertical_fov_uses_fy_and_height():
    assert np.isclose(vertical_fov(K, 240), 2 * np.arctan(120 / 520))


def _get(url: str, timeout: float = 5.0) -> int:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        r.read(100)
        return r.status


@pytest.fixture
def viewer():
    v = ViewerServer(host="127.0.0.1", port=0)
    yield v
    v.stop()


def test_server_shows_meshes_boxes_and_gt(viewer):
    assert viewer.port > 0 and viewer.base_url == f"http://127.0.0.1:{viewer.port}"
    assert _get(viewer.url) == 200  # the bundled client is served offline
    img = np.zeros((240, 320, 3), np.uint8)
    dets = [Detection(1, "tetra", 0.9, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 500.0])),
            Detection(2, "box", 0.8, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([50, 0, 600.0])),
            Detection(3, "unknown", 0.7, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 700.0]))]
    gts = [GTInstance(1, np.eye(3), np.array([0, 0, 510.0]), np.zeros(4), gt_id=0)]
    viewer.show(img, K, dets, gts=gts, meshes={1: TETRA}, models_info={2: CUBE}, title="t")
    pred, gt = viewer.objects["pred"], viewer.objects["gt"]
    assert list(pred.values()) == ["mesh", "box3d", "frame"]  # mesh, else models_info box, else only the frame
    assert list(gt.values()) == ["mesh"]
    assert all(n.startswith("/camera/pred/") for n in pred) and all(n.startswith("/camera/gt/") for n in gt)
    assert viewer._show_gt.visible is True  # the "Ground truth" toggle, with ground truth to toggle
    # A second image replaces the first scene; without ground truth there is no "Ground truth" toggle.
    viewer.show(img, K, dets[:1], meshes={1: TETRA})
    assert len(viewer.objects["pred"]) == 1 and not viewer.objects["gt"]
    assert viewer._show_gt.visible is False


def test_ground_truth_drawn_with_its_own_object_set(viewer, tmp_path):
    """The ground truth's objects may be another set sharing the checkpoint's ids: each is drawn with its own."""
    from deep6dpose.data.bop import save_ply

    img = np.zeros((240, 320, 3), np.uint8)
    det = Detection(1, "ape", 0.9, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 500.0]))
    gt = GTInstance(1, np.eye(3), np.array([0, 0, 510.0]), np.zeros(4), gt_id=0)
    viewer.show(img, K, [det], gts=[gt], meshes={1: TETRA}, models_info={1: CUBE}, gt_meshes={}, gt_models_info={})
    assert list(viewer.objects["pred"].values()) == ["mesh"] and list(viewer.objects["gt"].values()) == ["frame"]
    viewer.show(img, K, [det], gts=[gt], meshes={}, models_info={1: CUBE}, gt_meshes={1: TETRA})
    assert list(viewer.objects["pred"].values()) == ["box3d"] and list(viewer.objects["gt"].values()) == ["mesh"]
    # Folders: the detections' meshes from one, the ground truth's from the other.
    mine, theirs = tmp_path / "mine", tmp_path / "theirs"
    mine.mkdir()
    theirs.mkdir()
    save_ply(theirs / "obj_000001.ply", TETRA.vertices, TETRA.faces)
    viewer.show(img, K, [det], gts=[gt], meshes=mine, models_info={1: CUBE}, gt_meshes=theirs)
    assert list(viewer.objects["pred"].values()) == ["box3d"] and list(viewer.objects["gt"].values()) == ["mesh"]


def test_object_poses_are_set_in_metres_under_the_camera(viewer):
    R = random_rotation(np.random.default_rng(3))
    t = np.array([12.0, -34.0, 560.0])
    img = np.zeros((240, 320, 3), np.uint8)
    viewer.show(img, K, [Detection(1, "a", 1.0, np.zeros(4), np.zeros((240, 320), bool), R, t)], meshes={1: TETRA})
    (name,) = viewer.objects["pred"]
    handle = viewer._server.scene._handle_from_node_name[name]
    assert np.allclose(handle.position, t / 1000.0)
    import viser.transforms as tf

    assert np.allclose(tf.SO3(np.asarray(handle.wxyz)).as_matrix(), R, atol=1e-6)


def test_toggles_hide_groups(viewer):
    img = np.zeros((240, 320, 3), np.uint8)
    viewer.show(img, K, [], gts=[GTInstance(1, np.eye(3), np.array([0, 0, 500.0]), np.zeros(4))],
                meshes={1: TETRA})
    viewer._show_gt.value = False
    viewer._apply_visibility()
    assert viewer._groups["gt"].visible is False and viewer._groups["pred"].visible is True
    viewer._show_pred.value = False
    viewer._show_image.value = False
    viewer._apply_visibility()
    assert viewer._groups["pred"].visible is False and viewer._groups["image"].visible is False


def test_bad_input_and_models_folder(viewer, tmp_path):
    with pytest.raises(InputError):
        viewer.show(np.zeros((10, 10, 3), np.float32), K, [])
    with pytest.raises(InputError, match="not found"):
        viewer.show(np.zeros((240, 320, 3), np.uint8), K, [], meshes=tmp_path / "missing")
    from deep6dpose.data.bop import save_ply

    save_ply(tmp_path / "obj_000007.ply", TETRA.vertices, TETRA.faces)
    d = Detection(7, "t", 1.0, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 400.0]))
    viewer.show(np.zeros((240, 320, 3), np.uint8), K, [d], meshes=tmp_path)
    assert list(viewer.objects["pred"].values()) == ["mesh"]


def test_busy_port_is_read_back_and_stop_frees_it():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        v = ViewerServer(host="127.0.0.1", port=busy)
        try:
            assert v.port != busy and _get(v.url) == 200
        finally:
            v.stop()
    with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
        _get(v.url, timeout=2)
    v.stop()  # idempotent
    with pytest.raises(RuntimeError, match="stopped"):
        v.show(np.zeros((240, 320, 3), np.uint8), K, [])


def test_host_from_environment(monkeypatch):
    monkeypatch.setenv(viewer3d.HOST_ENV, "10.1.2.3")
    assert viewer3d.default_host() == "10.1.2.3"
    monkeypatch.delenv(viewer3d.HOST_ENV)
    assert viewer3d.default_host() == "127.0.0.1"


class _FakeServer:
    def __init__(self):
        self.stopped = False

    def stop(self):
        self.stopped = True


def test_registry_one_server_per_session_and_reaper_grace():
    active = {"a": True, "b": True}
    reg = ViewerRegistry(factory=_FakeServer, is_active=lambda sid: active.get(sid), interval_s=3600, grace_checks=2)
    try:
        a, b = reg.get("a"), reg.get("b")
        assert a is not b and reg.get("a") is a
        active["a"] = False
        assert reg.reap() == [] and not a.stopped  # first inactive check: grace
        active["a"] = True
        assert reg.reap() == []  # active again: the count starts over
        active["a"] = False
        reg.reap()
        assert reg.reap() == ["a"] and a.stopped and not b.stopped
        assert reg.sessions() == ["b"]
        assert reg.get("a") is not a  # a new session with that id gets a fresh server
    finally:
        reg.stop_all()
    assert b.stopped and reg.sessions() == []


def test_registry_unknown_state_keeps_servers():
    reg = ViewerRegistry(factory=_FakeServer, is_active=lambda sid: None, interval_s=3600, grace_checks=1)
    s = reg.get("x")
    assert reg.reap() == [] and not s.stopped
    reg.stop_all()


def test_registry_reaper_thread_stops_ended_sessions():
    ended = set()
    reg = ViewerRegistry(factory=_FakeServer, is_active=lambda sid: sid not in ended, interval_s=0.02,
                         grace_checks=1)
    s = reg.get("s1")
    ended.add("s1")
    deadline = time.time() + 5
    while not s.stopped and time.time() < deadline:
        time.sleep(0.02)
    assert s.stopped and reg.sessions() == []
    reg.stop_all()


def test_registry_finalizer_stops_server_when_session_state_is_collected():
    class Token:
        pass

    reg = ViewerRegistry(factory=_FakeServer, is_active=lambda sid: None, interval_s=3600)
    token = Token()
    s = reg.get("sess", owner=token)
    assert not s.stopped
    del token
    gc.collect()
    assert s.stopped and reg.sessions() == []
    reg.stop_all()


def test_registry_with_real_servers_isolates_sessions():
    reg = ViewerRegistry(is_active=lambda sid: None, interval_s=3600)
    try:
        a, b = reg.get("a"), reg.get("b")
        assert a.port != b.port and _get(a.url) == 200 and _get(b.url) == 200
    finally:
        reg.stop_all()
    assert a.stopped and b.stopped


def test_same_scene_is_not_resent(viewer):
    img = np.zeros((240, 320, 3), np.uint8)
    d = Detection(1, "a", 1.0, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 500.0]))
    viewer.show(img, K, [d], meshes={1: TETRA})
    first = viewer._groups["pred"]
    viewer.show(img.copy(), K, [d], meshes={1: TETRA})  # a Streamlit rerun with the same content
    assert viewer._groups["pred"] is first
    d2 = Detection(1, "a", 1.0, np.zeros(4), np.zeros((240, 320), bool), np.eye(3), np.array([0, 0, 501.0]))
    viewer.show(img, K, [d2], meshes={1: TETRA})
    assert viewer._groups["pred"] is not first


def _ws_session(url: str, send: list[bytes] | None = None, listen_s: float = 3.0) -> tuple[bytes, bool]:
    """Connect to a viewer's websocket as the viser client does (its version subprotocol), send ``send``,
    collect what arrives for ``listen_s``; returns (all bytes received, whether the server closed the socket)."""
    import asyncio

    import viser
    import websockets

    async def run() -> tuple[bytes, bool]:
        got = bytearray()
        closed = False
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                      open_timeout=10) as ws:
            for m in send or []:
                try:
                    await ws.send(m)
                except websockets.exceptions.ConnectionClosed:
                    closed = True
            end = asyncio.get_running_loop().time() + listen_s
            while (left := end - asyncio.get_running_loop().time()) > 0:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=left)
                except asyncio.TimeoutError:
                    break
                except websockets.exceptions.ConnectionClosed:
                    closed = True
                    break
                got += msg if isinstance(msg, bytes) else msg.encode()
        return bytes(got), closed

    return asyncio.run(run())


def _toggle_message(handle, value: bool) -> bytes:
    import msgspec

    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})


def test_foreign_websocket_clients_get_no_scene_and_cannot_steer(viewer):
    """A local process that finds a session's viewer port, without the secret in the session's URL, is closed
    before it receives the uploaded image or sends a GUI change; the owner's URL gets the scene."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (240, 320, 3), np.uint8)
    viewer.show(img, K, [Detection(1, "tetra", 0.9, np.zeros(4), np.zeros((240, 320), bool), np.eye(3),
                                   np.array([0, 0, 500.0]))], meshes={1: TETRA}, title="secret scene")
    toggle_off = _toggle_message(viewer._show_pred, False)
    base_ws = "ws" + viewer.base_url[len("http"):]
    for foreign in (base_ws, base_ws + "/", base_ws + "/wrong-secret", base_ws + "/?websocket=" + viewer._secret):
        got, closed = _ws_session(foreign, send=[toggle_off], listen_s=2.0)
        assert got == b"" and closed, foreign
    assert viewer.refused == 4
    time.sleep(0.5)
    assert viewer._show_pred.value is True  # the foreign GUI change was never read
    assert viewer._groups["pred"].visible is True

    # The owner (the URL the page embeds) gets the scene, image included, and its GUI changes do apply.
    assert viewer.url.startswith(viewer.base_url + "/?websocket=")
    got, _ = _ws_session(viewer.websocket_url, send=[toggle_off], listen_s=3.0)
    assert b"secret scene" in got and len(got) > 5_000
    assert b"\xff\xd8\xff" in got  # the frustum's image (JPEG) is part of the scene sent
    deadline = time.time() + 5
    while viewer._show_pred.value is not False and time.time() < deadline:
        time.sleep(0.1)
    assert viewer._show_pred.value is False  # the same message from the owner does change the toggle
    assert viewer.refused == 4


def test_registry_show_replaces_a_server_stopped_under_the_session(monkeypatch):
    """The reaper (or a shutdown) may stop a session's server between ``get`` and ``show``; the page then gets
    a fresh server showing the scene instead of ``the viewer server was stopped``."""
    reg = ViewerRegistry(is_active=lambda sid: True, interval_s=3600)
    img = np.zeros((240, 320, 3), np.uint8)
    try:
        first = reg.get("s1")
        first.stop()  # stopped before the show
        with pytest.raises(viewer3d.ViewerStopped):
            first.show(img, K, [])
        shown = reg.show("s1", None, img, K, [], title="after a stop")
        assert shown is not first and not shown.stopped and shown.port > 0
        assert "after a stop" in shown._gui_info.content

        # Stopped while showing: the first attempt meets the stop, the second a fresh server.
        real_show = ViewerServer.show
        calls = []

        def stop_then_show(self, *a, **k):
            calls.append(self)
            if len(calls) == 1:
                self.stop()
            return real_show(self, *a, **k)

        monkeypatch.setattr(ViewerServer, "show", stop_then_show)
        again = reg.show("s1", None, img, K, [], title="raced")
        assert calls[0] is shown and again is calls[1] and again is not shown and not again.stopped
        assert reg.sessions() == ["s1"]
    finally:
        reg.stop_all()
