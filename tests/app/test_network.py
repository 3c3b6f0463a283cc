"""Network exposure: the app and its 3D viewers listen on loopback (127.0.0.1) unless the user opts in.

* Streamlit: ``.streamlit/config.toml`` sets ``server.address = "127.0.0.1"``; a real ``streamlit run app.py``
  answers on 127.0.0.1 and not on the machine's other addresses. Opt in with
  ``streamlit run app.py --server.address 0.0.0.0`` (or ``STREAMLIT_SERVER_ADDRESS=0.0.0.0``).
* viser (the 3D viewer of each session): binds ``$DEEP6DPOSE_VIEWER_HOST``, default 127.0.0.1; opt in with
  ``DEEP6DPOSE_VIEWER_HOST=0.0.0.0`` (and ``DEEP6DPOSE_VIEWER_URL_HOST=<name>`` for the links the page shows).
"""

from __future__ import annotations

import os
import socket
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
sys.path.insert(0, str(REPO / "benchmarks"))
import common  # noqa: E402 - benchmarks/common.py: streamlit_server


def _other_address() -> str | None:
    """A non-loopback IPv4 address of this machine, or None (then 'not reachable from outside' is untestable)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks the outgoing interface
        ip = s.getsockname()[0]
    except OSError:
        return None
    finally:
        s.close()
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


def _reachable(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2):
            return True
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_streamlit_config_binds_loopback():
    cfg = tomllib.loads((REPO / ".streamlit" / "config.toml").read_text())
    assert cfg["server"]["address"] == "127.0.0.1"
    assert cfg["browser"]["gatherUsageStats"] is False  # nothing is sent out either


@pytest.mark.parametrize("how,env_extra,flags", [
    ("default", {}, []),
    ("opt-in flag", {}, ["--server.address", "0.0.0.0"]),
    ("opt-in env", {"STREAMLIT_SERVER_ADDRESS": "0.0.0.0"}, []),
])
def test_streamlit_server_binds_loopback_unless_opted_in(how, env_extra, flags):
    """A real ``streamlit run app.py``: answers on 127.0.0.1; on another address only when opted in."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("STREAMLIT_")}
    env |= {"DEEP6DPOSE_VIEWER": "0", "PYTHONPATH": str(REPO), **env_extra}
    with common.streamlit_server(port, env, flags, timeout_s=90):
        other = _other_address()
        if other is not None:
            assert _reachable(other, port) == (how != "default"), (how, other, port)


def test_viewer_binds_loopback_by_default(monkeypatch):
    from deep6dpose.viz import viewer3d

    monkeypatch.delenv(viewer3d.HOST_ENV, raising=False)
    monkeypatch.delenv(viewer3d.URL_HOST_ENV, raising=False)
    assert viewer3d.default_host() == "127.0.0.1"
    server = viewer3d.ViewerServer()
    try:
        assert server.host == "127.0.0.1" and server.base_url == f"http://127.0.0.1:{server.port}"
        assert server.url.startswith(server.base_url + "/?websocket=ws%3A%2F%2F127.0.0.1%3A")
        assert _reachable("127.0.0.1", server.port)
        other = _other_address()
        if other is not None:
            assert not _reachable(other, server.port), f"the viewer answers on {other}:{server.port}"
    finally:
        server.stop()


def test_viewer_opt_in_to_all_interfaces(monkeypatch):
    from deep6dpose.viz import viewer3d

    monkeypatch.setenv(viewer3d.HOST_ENV, "0.0.0.0")
    monkeypatch.setenv(viewer3d.URL_HOST_ENV, "pose-box.example")
    server = viewer3d.ViewerServer()
    try:
        assert server.host == "0.0.0.0"
        assert server.base_url == f"http://pose-box.example:{server.port}"
        assert server.websocket_url.startswith(f"ws://pose-box.example:{server.port}/")  # the link the page shows
        assert _reachable("127.0.0.1", server.port)
        other = _other_address()
        if other is None:
            pytest.skip("no non-loopback interface to check the opt-in against")
        assert _reachable(other, server.port)
    finally:
        server.stop()
