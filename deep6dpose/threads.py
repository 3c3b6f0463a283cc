"""How many CPU threads torch runs inference with, and how OpenMP threads wait: a policy that degrades gracefully.

Why: a forward pass is hundreds of parallel operators, and the OpenMP threads of each one meet at a barrier
when it ends. While another process (a training job, the Streamlit or viser server, a browser) holds one of
the cores, the thread sharing that core only runs in the scheduler's time slices and every barrier waits for
it, so two threads on two cores beside one busy process can be several times slower than one thread. The
policy therefore runs one thread per core that is *free*, and lets waiting threads sleep instead of spin.

The ``adaptive`` policy (the default):

1. **Wait policy.** Importing :mod:`deep6dpose` puts ``OMP_WAIT_POLICY=PASSIVE`` into ``os.environ`` before
   torch is imported (libgomp reads it once, when torch loads it), unless the user set ``OMP_WAIT_POLICY``
   already: then it is left alone. Set ``DEEP6DPOSE_OMP_WAIT_POLICY`` to ``ACTIVE`` or ``default`` (OpenMP's
   own: spin a little, then sleep) to choose another. Importing torch before deep6dpose makes this a no-op
   (:attr:`ThreadPolicy.wait_policy_effective` is then False).
2. **Maximum thread count**, the first that is set of: ``DEEP6DPOSE_THREADS``; the ``num_threads`` argument;
   ``OMP_NUM_THREADS``; the cores this process may run on (``os.sched_getaffinity``, capped by a cgroup v2
   CPU quota when there is one).
3. **Per call** (:meth:`ThreadPolicy.call`, which :class:`~deep6dpose.inference.predictor.Predictor` wraps around each
   network pass; it restores the thread's previous count afterwards): the maximum minus the cores other
   processes kept busy since the previous call, never below 1, applied with ``torch.set_num_threads``.
   "Busy" comes from the per-CPU counters of ``/proc/stat`` (the CPUs of the affinity set only) minus this
   process's own CPU time (``os.times``); processes with a positive nice value are not counted unless this
   process is niced too (they yield to it). After a pause longer than :data:`MAX_WINDOW_S` the counters
   describe the past, so the number of runnable tasks of ``/proc/loadavg`` minus this process's own running
   threads is used instead. ``os.getloadavg`` is not used: it is a one-minute average that includes this
   process's own threads, so it lags and counts the model against itself. Without ``/proc`` (not Linux) the
   count stays at the maximum.
4. **Inter-op threads**: 1 (eager inference never uses torch's inter-op pool), set once per process when torch
   still allows it.

Other policies: ``fixed`` (the maximum on every call, no load probe) and ``off`` (touch nothing: torch's and
OpenMP's defaults, as before this module existed; ``OMP_WAIT_POLICY`` is not set at import either).

Overrides, all environment variables; the environment is the user's, so it wins over arguments code passes:

================================  ==========================================================================
``DEEP6DPOSE_THREADS=N``          maximum thread count (N >= 1)
``DEEP6DPOSE_THREAD_POLICY=P``    ``adaptive`` (default), ``fixed`` or ``off``
``DEEP6DPOSE_OMP_WAIT_POLICY=W``  ``PASSIVE`` (default), ``ACTIVE`` or ``default`` (leave it to OpenMP)
``OMP_WAIT_POLICY``               when set by the user, used as is
================================  ==========================================================================

Use: :func:`ensure_configured` (the CLIs, the app and the Predictor call it; configures once per process) or
:func:`configure_threads` (always applies). Measured in ``benchmarks/bench_inference.py --busy N`` and
``docs/performance.md``.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deep6dpose.errors import InputError

__all__ = ["ThreadPolicy", "LoadProbe", "configure_threads", "ensure_configured", "current_policy",
           "apply_wait_policy", "usable_cores", "ENV_THREADS", "ENV_POLICY", "ENV_WAIT"]

ENV_THREADS = "DEEP6DPOSE_THREADS"
ENV_POLICY = "DEEP6DPOSE_THREAD_POLICY"
ENV_WAIT = "DEEP6DPOSE_OMP_WAIT_POLICY"
POLICIES = ("adaptive", "fixed", "off")
WAIT_POLICIES = ("PASSIVE", "ACTIVE", "default")
DEFAULT_POLICY = "adaptive"
DEFAULT_WAIT = "PASSIVE"

MIN_WINDOW_S = 0.05
"""Calls closer together than this (s) reuse the previous estimate: the counters tick at 100 Hz."""
MAX_WINDOW_S = 5.0
"""After a longer pause (s) the counters describe the past; the runnable-task snapshot is used instead."""
BUSY_CORE_THRESHOLD = 0.5
"""Another process's load counts as one core taken from the pool from this many cores' worth on (rounding)."""


# whether torch was loaded before apply_wait_policy ran at import, and OMP_WAIT_POLICY as it was then
_wait_at_import: dict[str, Any] = {"torch_loaded_first": None, "value": None}


class ThreadPolicyError(InputError):
    """An environment variable or argument of the thread policy is malformed; the message names it."""


# ----------------------------------------------------------------------------------------------- wait policy
def apply_wait_policy(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Put the wait policy into the environment unless the user chose one; called when deep6dpose is imported.

    Must run before torch is imported (libgomp reads ``OMP_WAIT_POLICY`` when it is loaded). Imports nothing.

    Args:
        environ: the environment to read and change (default ``os.environ``).
    Returns:
        the ``OMP_WAIT_POLICY`` value now in ``environ`` (None: unset, OpenMP's default applies).
    """
    env = os.environ if environ is None else environ
    if environ is None and _wait_at_import["torch_loaded_first"] is None:
        _wait_at_import.update(torch_loaded_first="torch" in sys.modules, value=env.get("OMP_WAIT_POLICY"))
    if "OMP_WAIT_POLICY" in env:
        return env["OMP_WAIT_POLICY"]
    if env.get(ENV_POLICY, "").strip().lower() == "off":
        return None
    try:
        wait = _wait_from_env(env)
    except ThreadPolicyError as e:  # an import must not fail on a typo; configure_threads raises it
        warnings.warn(f"{e}; leaving OMP_WAIT_POLICY unset", stacklevel=2)
        return None
    if wait != "default":
        env["OMP_WAIT_POLICY"] = wait
        return wait
    return None


def _wait_from_env(env: Mapping[str, str]) -> str:
    raw = env.get(ENV_WAIT, "").strip()
    if not raw:
        return DEFAULT_WAIT
    for w in WAIT_POLICIES:
        if raw.lower() == w.lower():
            return w
    raise ThreadPolicyError(f"{ENV_WAIT}={raw!r}: expected one of {', '.join(WAIT_POLICIES)}")


# ----------------------------------------------------------------------------------------------- cores
def _cgroup_cpu_limit(path: str | os.PathLike = "/sys/fs/cgroup/cpu.max") -> int | None:
    """Cores allowed by a cgroup v2 CPU quota (``"max 100000"``: none), rounded up; None without one."""
    try:
        quota, period = Path(path).read_text().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    try:
        return max(1, math.ceil(int(quota) / int(period)))
    except (ValueError, ZeroDivisionError):
        return None


def affinity_cpus() -> set[int] | None:
    """The CPUs this process may run on (``os.sched_getaffinity``); None where the OS does not say."""
    if hasattr(os, "sched_getaffinity"):
        try:
            return set(os.sched_getaffinity(0))
        except OSError:
            return None
    return None


def usable_cores(cgroup_cpu_max: str | os.PathLike = "/sys/fs/cgroup/cpu.max") -> int:
    """Cores this process may use: its affinity set, capped by a cgroup v2 quota (``os.cpu_count()`` elsewhere)."""
    cpus = affinity_cpus()
    n = len(cpus) if cpus else (os.cpu_count() or 1)
    limit = _cgroup_cpu_limit(cgroup_cpu_max)
    return max(1, min(n, limit) if limit else n)


def _positive_int(raw: Any, what: str) -> int:
    try:
        n = int(str(raw).strip())
    except ValueError:
        raise ThreadPolicyError(f"{what}={raw!r}: expected a whole number of threads >= 1") from None
    if n < 1:
        raise ThreadPolicyError(f"{what}={raw!r}: expected a whole number of threads >= 1")
    return n


# ----------------------------------------------------------------------------------------------- load probe
class LoadProbe:
    """Cores that *other* processes kept busy, on the CPUs this process may use, since the previous reading.

    Readers are injectable so the arithmetic can be tested with made-up counters.

    Args:
        cpus: the CPU numbers to count (default: the affinity set; None counts the aggregate ``cpu`` line).
        stat_path, loadavg_path, task_dir: ``/proc/stat``, ``/proc/loadavg``, ``/proc/self/task``.
        clock: monotonic seconds. own_times: ``os.times``-like (``.user``, ``.system`` s of this process).
        niced: whether this process runs with a positive nice value (default: ``os.nice(0) > 0``).
        clk_tck: counter ticks per second of ``/proc/stat`` (default ``SC_CLK_TCK``).
    """

    def __init__(self, cpus: set[int] | None = None, stat_path: str | os.PathLike = "/proc/stat",
                 loadavg_path: str | os.PathLike = "/proc/loadavg", task_dir: str | os.PathLike = "/proc/self/task",
                 clock: Callable[[], float] = time.monotonic, own_times: Callable[[], Any] = os.times,
                 niced: bool | None = None, clk_tck: int | None = None) -> None:
        self.cpus = affinity_cpus() if cpus is None else cpus
        self.stat_path, self.loadavg_path, self.task_dir = Path(stat_path), Path(loadavg_path), Path(task_dir)
        self.clock, self.own_times = clock, own_times
        self.niced = (os.nice(0) > 0 if hasattr(os, "nice") else False) if niced is None else niced
        self.hz = float(clk_tck or (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100))
        self._prev: tuple[float, tuple[float, float], tuple[float, float]] | None = None
        self.last: float | None = None
        self.last_source = "none"
        self._prime()

    def _read_stat(self) -> tuple[float, float] | None:
        """(busy seconds at normal priority, busy seconds of niced user code) summed over ``self.cpus``."""
        try:
            normal = nice = 0.0
            found = False
            with open(self.stat_path) as f:
                for line in f:
                    if not line.startswith("cpu"):
                        break
                    name, *vals = line.split()
                    if self.cpus is None:
                        if name != "cpu":
                            continue
                    elif name == "cpu" or int(name[3:]) not in self.cpus:
                        continue
                    v = [int(x) for x in vals[:8]] + [0] * max(0, 8 - len(vals))
                    user, nic, system, _idle, _iowait, irq, softirq, steal = v[:8]
                    normal += user + system + irq + softirq + steal  # guest time is inside user already
                    nice += nic
                    found = True
            return (normal / self.hz, nice / self.hz) if found else None
        except (OSError, ValueError):
            return None

    def _own(self) -> tuple[float, float]:
        t = self.own_times()
        return float(t.user), float(t.system)

    def _prime(self) -> None:
        stat = self._read_stat()
        self._prev = None if stat is None else (self.clock(), stat, self._own())

    def runnable_others(self) -> float | None:
        """Runnable tasks on the machine now (``/proc/loadavg``) minus this process's running threads."""
        try:
            running = int(self.loadavg_path.read_text().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        own = 0
        try:
            for task in self.task_dir.iterdir():
                try:
                    state = (task / "stat").read_text().rsplit(")", 1)[1].split()[0]
                except (OSError, IndexError):
                    continue
                own += state == "R"
        except OSError:
            own = 1  # at least the thread reading this
        return float(max(0, running - max(own, 1)))

    def busy_cores(self) -> float | None:
        """Estimated cores other processes use (>= 0), or None when the machine does not say (no ``/proc``)."""
        now, stat = self.clock(), self._read_stat()
        if stat is None:
            self.last, self.last_source = self.runnable_others(), "loadavg"
            return self.last
        own = self._own()
        if self._prev is None:
            est, src = self.runnable_others(), "loadavg"
        else:
            t0, (n0, c0), (u0, s0) = self._prev
            dt = now - t0
            if dt < MIN_WINDOW_S:  # too short to measure: keep the window open
                if self.last is not None:
                    return self.last
                self.last, self.last_source = self.runnable_others(), "loadavg"
                return self.last
            if dt > MAX_WINDOW_S:
                est, src = self.runnable_others(), "loadavg"
            else:
                d_normal, d_nice = stat[0] - n0, stat[1] - c0
                d_own = (own[0] - u0) + (own[1] - s0)
                # our own user time is in the nice column when we are niced, in the user column otherwise
                others = d_normal + d_nice - d_own if self.niced else d_normal - d_own
                est, src = max(0.0, others / dt), "stat"
        self._prev = (now, stat, own)
        self.last, self.last_source = est, src
        return est


# ----------------------------------------------------------------------------------------------- the policy
@dataclass
class ThreadPolicy:
    """The thread policy in force in this process (see the module docstring).

    Attributes:
        policy: ``adaptive``, ``fixed`` or ``off``.
        max_threads: the most intra-op threads a call gets (``off``: torch's count when configured).
        max_source: where ``max_threads`` came from (``DEEP6DPOSE_THREADS``, ``argument``, ``OMP_NUM_THREADS``,
            ``cores``, or ``torch`` for ``off``).
        wait_policy: ``OMP_WAIT_POLICY`` as the environment has it (None: unset, OpenMP's default).
        wait_policy_effective: False when torch was imported before deep6dpose set it, so OpenMP never saw it.
        interop_threads: torch's inter-op thread count after configuring.
        last_threads: the thread count of the last :meth:`adapt` (or of configuring).
        last_busy_cores: the load estimate behind it (None: not measured).
    """

    policy: str
    max_threads: int
    max_source: str
    wait_policy: str | None
    wait_policy_effective: bool
    interop_threads: int | None = None
    last_threads: int = 0
    last_busy_cores: float | None = None
    probe: LoadProbe | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def threads_for(self, busy_cores: float | None) -> int:
        """The thread count for a call, given the cores other processes use (None: unknown -> the maximum)."""
        if self.policy != "adaptive" or busy_cores is None:
            return self.max_threads
        taken = int(math.floor(busy_cores + (1.0 - BUSY_CORE_THRESHOLD)))
        return max(1, min(self.max_threads, self.max_threads - taken))

    def adapt(self) -> int:
        """Set torch's intra-op thread count of the calling thread for its next network pass; return it.

        ``adaptive``: the maximum less the cores other processes use; ``fixed``: the maximum; ``off``: leaves
        torch's count alone. OpenMP keeps the count per thread, so this belongs in the thread that runs the model.
        """
        import torch

        if self.policy == "off":
            return torch.get_num_threads()
        with self._lock:
            busy = self.probe.busy_cores() if self.probe is not None else None
            n = self.threads_for(busy)
            if torch.get_num_threads() != n:
                torch.set_num_threads(n)
            self.last_threads, self.last_busy_cores = n, busy
        return n

    @contextlib.contextmanager
    def call(self) -> Iterator[int]:
        """``with policy.call() as n:`` runs the block with :meth:`adapt`'s thread count, then restores the count
        the thread had (so code around it, a training loop for instance, keeps its own)."""
        import torch

        before = torch.get_num_threads()
        n = self.adapt()
        try:
            yield n
        finally:
            if self.policy != "off" and torch.get_num_threads() != before:
                torch.set_num_threads(before)

    def describe(self) -> str:
        """One line for logs and benchmark records."""
        wait = self.wait_policy or "OpenMP default"
        if not self.wait_policy_effective:
            wait += " (set after torch was loaded: not in effect)"
        return (f"thread policy {self.policy}: up to {self.max_threads} threads ({self.max_source}), "
                f"OMP_WAIT_POLICY {wait}, inter-op threads {self.interop_threads}")

    def as_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, "max_threads": self.max_threads, "max_source": self.max_source,
                "wait_policy": self.wait_policy, "wait_policy_effective": self.wait_policy_effective,
                "interop_threads": self.interop_threads}


_state_lock = threading.Lock()
_current: ThreadPolicy | None = None


def _choose_max(num_threads: int | None, env: Mapping[str, str]) -> tuple[int, str]:
    if env.get(ENV_THREADS, "").strip():
        return _positive_int(env[ENV_THREADS], ENV_THREADS), ENV_THREADS
    if num_threads is not None:
        return _positive_int(num_threads, "num_threads"), "argument"
    if env.get("OMP_NUM_THREADS", "").strip():
        try:
            return _positive_int(env["OMP_NUM_THREADS"].split(",")[0], "OMP_NUM_THREADS"), "OMP_NUM_THREADS"
        except ThreadPolicyError:
            pass  # OpenMP ignores a malformed value too
    return usable_cores(), "cores"


def configure_threads(num_threads: int | None = None, policy: str | None = None,
                      environ: Mapping[str, str] | None = None, probe: LoadProbe | None = None) -> ThreadPolicy:
    """Apply the thread policy to this process now and make it the current one.

    Args:
        num_threads: maximum intra-op threads (``DEEP6DPOSE_THREADS`` wins; default ``OMP_NUM_THREADS``, else
            the usable cores).
        policy: ``adaptive``, ``fixed`` or ``off`` (``DEEP6DPOSE_THREAD_POLICY`` wins; default ``adaptive``).
        environ: the environment to read (default ``os.environ``; tests pass their own).
        probe: the load probe of ``adaptive`` (default: a :class:`LoadProbe` of the affinity CPUs).
    Returns:
        the :class:`ThreadPolicy` now in force.
    Raises:
        ThreadPolicyError: a malformed override, naming the variable (or argument) and what was expected.
    """
    global _current
    import torch

    env = os.environ if environ is None else environ
    raw = env.get(ENV_POLICY, "").strip().lower() or (policy or DEFAULT_POLICY).strip().lower()
    if raw not in POLICIES:
        what = f"{ENV_POLICY}={env[ENV_POLICY]!r}" if env.get(ENV_POLICY, "").strip() else f"policy={policy!r}"
        raise ThreadPolicyError(f"{what}: expected one of {', '.join(POLICIES)}")
    _wait_from_env(env)  # a malformed wait policy is an error here (import only warned)
    wait = env.get("OMP_WAIT_POLICY")
    effective = _wait_at_import["torch_loaded_first"] is not True or _wait_at_import["value"] == wait
    if raw == "off":
        pol = ThreadPolicy("off", torch.get_num_threads(), "torch", wait, effective,
                           interop_threads=torch.get_num_interop_threads(), last_threads=torch.get_num_threads())
    else:
        n, src = _choose_max(num_threads, env)
        torch.set_num_threads(n)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:
            pass  # already set, or inter-op work has started: torch allows it once, before that
        pol = ThreadPolicy(raw, n, src, wait, effective, interop_threads=torch.get_num_interop_threads(),
                           last_threads=n)
        if raw == "adaptive":
            pol.probe = probe if probe is not None else LoadProbe()
    with _state_lock:
        _current = pol
    return pol


def ensure_configured() -> ThreadPolicy:
    """The current policy, configured from the environment on the first call of the process (idempotent)."""
    with _state_lock:
        pol = _current
    return pol if pol is not None else configure_threads()


def current_policy() -> ThreadPolicy | None:
    """The policy in force, or None when nothing configured one yet."""
    return _current


def _reset_for_tests() -> None:
    global _current
    with _state_lock:
        _current = None



class FairLock:
    """A lock handed over first come, first served (``threading.Lock`` is not: a thread that releases and at once
    acquires again, as a video does frame after frame, usually wins over threads already waiting). The
    :class:`~deep6dpose.inference.predictor.Predictor` holds one around each network pass, so another session's
    image runs between two frames of a long video. Not re-entrant; a context manager.

    ``waiting``: how many threads are queued for it."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._queue: list[threading.Lock] = []
        self._locked = False

    @property
    def waiting(self) -> int:
        return len(self._queue)

    def acquire(self, blocking: bool = True) -> bool:
        with self._mutex:
            if not self._locked and not self._queue:
                self._locked = True
                return True
            if not blocking:
                return False
            ticket = threading.Lock()
            ticket.acquire()
            self._queue.append(ticket)
        ticket.acquire()  # released by the holder's release(): the lock is handed over, still locked
        return True

    def release(self) -> None:
        with self._mutex:
            if not self._locked:
                raise RuntimeError("release unlocked FairLock")
            if self._queue:
                self._queue.pop(0).release()
            else:
                self._locked = False

    def __enter__(self) -> "FairLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
