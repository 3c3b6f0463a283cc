"""The app's 3D viewers: one :class:`~deep6dpose.viz.viewer3d.ViewerServer` per Streamlit session, stopped when
the session ends.

A reaper thread asks the Streamlit runtime which sessions are still active, and a weakref finalizer on the
session's state object catches sessions that are garbage-collected in between. The viewer itself
(:mod:`deep6dpose.viz.viewer3d`) knows nothing of sessions.
"""

from __future__ import annotations

import logging
import threading
import weakref
from collections.abc import Callable
from typing import Any

from deep6dpose.viz.viewer3d import ViewerServer, ViewerStopped

log = logging.getLogger(__name__)


def streamlit_session_is_active(session_id: str) -> bool | None:
    """Whether a Streamlit session is still active: True / False from the running Streamlit runtime, None when no
    runtime is running (scripts, ``AppTest``) and so nothing can be said."""
    try:
        from streamlit.runtime import Runtime

        if not Runtime.exists():
            return None
        return bool(Runtime.instance().is_active_session(session_id))
    except Exception:  # noqa: BLE001 - a changed runtime API must not kill the reaper (the finalizer remains)
        return None


class ViewerRegistry:
    """One :class:`ViewerServer` per session id, stopped when the session ends.

    Args:
        factory: makes a server (default :class:`ViewerServer` on :func:`default_host`).
        is_active: session id -> True / False / None (unknown); default asks the Streamlit runtime.
        interval_s: how often the reaper thread checks.
        grace_checks: consecutive inactive checks before a server is stopped (a browser reconnecting after a
            network blip keeps its viewer).
    """

    def __init__(self, factory: Callable[[], ViewerServer] | None = None,
                 is_active: Callable[[str], bool | None] = streamlit_session_is_active,
                 interval_s: float = 10.0, grace_checks: int = 2) -> None:
        self._factory = factory or (lambda: ViewerServer())
        self._is_active = is_active
        self._interval = interval_s
        self._grace = grace_checks
        self._servers: dict[str, ViewerServer] = {}
        self._inactive: dict[str, int] = {}
        self._finalizers: dict[str, weakref.finalize] = {}
        # Re-entrant: a weakref finalizer may run (garbage collection) while this thread holds the lock.
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    def get(self, session_id: str, owner: Any | None = None) -> ViewerServer:
        """The session's server, started on first use.

        Args:
            session_id: the Streamlit session id. owner: an object living exactly as long as the session (its
                session-state object); when it is garbage-collected the server is stopped.
        """
        with self._lock:
            srv = self._servers.get(session_id)
            if srv is not None and not srv.stopped:
                return srv
            srv = self._factory()
            self._servers[session_id] = srv
            self._inactive.pop(session_id, None)
            if owner is not None:
                try:
                    self._finalizers[session_id] = weakref.finalize(owner, _release_ref, weakref.ref(self), session_id)
                except TypeError:  # owner does not support weak references; the reaper still applies
                    pass
        self._ensure_reaper()
        return srv

    def show(self, session_id: str, owner: Any | None, *args: Any, **kwargs: Any) -> ViewerServer:
        """Show a scene in the session's server (:meth:`ViewerServer.show`'s arguments) and return the server.

        The reaper may stop a server between :meth:`get` and the show (a session that looked ended and came
        back); then a fresh server is started and shown instead, so the page never meets a stopped viewer.
        """
        for attempt in range(3):
            srv = self.get(session_id, owner=owner)
            try:
                srv.show(*args, **kwargs)
                return srv
            except ViewerStopped:
                log.info("viewer of session %s stopped while showing (attempt %d); starting another",
                         session_id, attempt + 1)
        raise ViewerStopped(f"the viewer of session {session_id} kept being stopped")

    def sessions(self) -> list[str]:
        """Session ids with a running server."""
        with self._lock:
            return [k for k, v in self._servers.items() if not v.stopped]

    def release(self, session_id: str) -> bool:
        """Stop and forget the session's server; True when there was one."""
        with self._lock:
            srv = self._servers.pop(session_id, None)
            self._inactive.pop(session_id, None)
            fin = self._finalizers.pop(session_id, None)
        if fin is not None:
            fin.detach()
        if srv is None:
            return False
        srv.stop()
        return True

    def reap(self) -> list[str]:
        """One reaper pass: stop the servers of sessions that are no longer active; returns their ids."""
        stopped = []
        for sid in self.sessions():
            state = self._is_active(sid)
            if state is False:
                with self._lock:
                    self._inactive[sid] = self._inactive.get(sid, 0) + 1
                    due = self._inactive[sid] >= self._grace
                if due and self.release(sid):
                    stopped.append(sid)
            else:
                with self._lock:
                    self._inactive.pop(sid, None)
        return stopped

    def stop_all(self) -> None:
        """Stop every server and the reaper thread (tests, interpreter exit)."""
        for sid in list(self._servers):
            self.release(sid)
        self._wake.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=5)
        self._thread = None
        self._wake.clear()

    def _ensure_reaper(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._thread = threading.Thread(target=self._reaper_loop, name="deep6dpose-viewer-reaper", daemon=True)
            self._thread.start()

    def _reaper_loop(self) -> None:
        while not self._wake.wait(self._interval):
            try:
                self.reap()
            except Exception:  # keep reaping whatever one pass ran into
                log.exception("viewer reaper pass failed")


def _release_ref(ref: weakref.ref[ViewerRegistry], session_id: str) -> None:
    reg = ref()
    if reg is not None:
        reg.release(session_id)


_registry: ViewerRegistry | None = None
_registry_lock = threading.Lock()


def registry() -> ViewerRegistry:
    """The process-wide registry used by the app."""
    global _registry
    with _registry_lock:
        if _registry is None:
            _registry = ViewerRegistry()
            import atexit

            atexit.register(_registry.stop_all)
        return _registry
