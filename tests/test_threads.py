"""The thread policy (deep6dpose.threads): its choices under overrides, affinity and load, never its speed.

Load is made up: the probe reads counter files and clocks the tests write, so no test depends on what else runs
on the machine. The wait policy is checked in fresh interpreters, since OpenMP reads it once, when torch loads.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from deep6dpose import threads
from deep6dpose.cli.common import run_cli

ROOT = Path(__file__).resolve().parents[1]
CLEAN = {k: v for k, v in os.environ.items()
         if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", threads.ENV_THREADS, threads.ENV_POLICY, threads.ENV_WAIT)}


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    n = torch.get_num_threads()
    threads._reset_for_tests()
    yield
    threads._reset_for_tests()
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------------------------- wait policy
@pytest.mark.parametrize("env, expected", [
    ({}, "PASSIVE"),
    ({threads.ENV_WAIT: "active"}, "ACTIVE"),
    ({threads.ENV_WAIT: "default"}, None),
    ({threads.ENV_POLICY: "off"}, None),
    ({"OMP_WAIT_POLICY": "ACTIVE"}, "ACTIVE"),  # the user's choice is kept
    ({"OMP_WAIT_POLICY": "ACTIVE", threads.ENV_WAIT: "PASSIVE"}, "ACTIVE"),
])
def test_wait_policy_choice(env, expected):
    env = dict(env)
    assert threads.apply_wait_policy(env) == expected
    assert env.get("OMP_WAIT_POLICY") == expected


def test_malformed_wait_policy_warns_at_import_and_raises_when_configuring():
    env = {threads.ENV_WAIT: "SLEEPY"}
    with pytest.warns(UserWarning, match="DEEP6DPOSE_OMP_WAIT_POLICY='SLEEPY'"):
        assert threads.apply_wait_policy(env) is None
    assert "OMP_WAIT_POLICY" not in env
    with pytest.raises(threads.ThreadPolicyError, match="DEEP6DPOSE_OMP_WAIT_POLICY='SLEEPY'.*PASSIVE, ACTIVE, default"):
        threads.configure_threads(environ=env)


def _python(code: str, **env: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], env={**CLEAN, "PYTHONPATH": str(ROOT), **env}, cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip()


def test_import_sets_passive_before_torch_unless_the_user_chose():
    code = ("import os, deep6dpose, torch; from deep6dpose import threads; p = threads.ensure_configured(); "
            "print(os.environ.get('OMP_WAIT_POLICY'), p.wait_policy_effective)")
    assert _python(code) == "PASSIVE True"
    assert _python(code, OMP_WAIT_POLICY="ACTIVE") == "ACTIVE True"
    assert _python(code, DEEP6DPOSE_OMP_WAIT_POLICY="default") == "None True"
    # torch (and its OpenMP runtime) loaded first: the variable is set but known not to be in effect
    late = ("import os, torch, deep6dpose; from deep6dpose import threads; p = threads.ensure_configured(); "
            "print(os.environ.get('OMP_WAIT_POLICY'), p.wait_policy_effective)")
    assert _python(late) == "PASSIVE False"
    assert _python(late, OMP_WAIT_POLICY="PASSIVE") == "PASSIVE True"


# ----------------------------------------------------------------------------------------------- thread count
@pytest.fixture
def three_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 2, 5}, raising=False)
    monkeypatch.setattr(threads, "_cgroup_cpu_limit", lambda *a: None)


@pytest.mark.parametrize("env, arg, expected", [
    ({}, None, (3, "cores")),
    ({"OMP_NUM_THREADS": "2"}, None, (2, "OMP_NUM_THREADS")),
    ({"OMP_NUM_THREADS": "2"}, 1, (1, "argument")),
    ({threads.ENV_THREADS: "2"}, 1, (2, threads.ENV_THREADS)),
    ({threads.ENV_THREADS: " 1 ", "OMP_NUM_THREADS": "3"}, None, (1, threads.ENV_THREADS)),
])
def test_maximum_threads_from_overrides_and_affinity(three_cores, env, arg, expected):
    pol = threads.configure_threads(arg, environ=env)
    assert (pol.max_threads, pol.max_source) == expected
    assert pol.policy == "adaptive" and pol.last_threads == expected[0]
    assert torch.get_num_threads() == expected[0]
    assert threads.current_policy() is pol and threads.ensure_configured() is pol


def test_cgroup_quota_caps_the_cores(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    f = tmp_path / "cpu.max"
    for text, cores in [("150000 100000\n", 2), ("max 100000\n", 8), ("100000 100000", 1), ("garbage", 8)]:
        f.write_text(text)
        assert threads.usable_cores(f) == cores, text


@pytest.mark.parametrize("env, arg, match", [
    ({threads.ENV_THREADS: "two"}, None, "DEEP6DPOSE_THREADS='two'"),
    ({threads.ENV_THREADS: "0"}, None, "DEEP6DPOSE_THREADS='0'.*>= 1"),
    ({}, 0, "num_threads=0"),
    ({threads.ENV_POLICY: "turbo"}, None, "DEEP6DPOSE_THREAD_POLICY='turbo'.*adaptive, fixed, off"),
])
def test_malformed_overrides_name_the_variable(env, arg, match):
    with pytest.raises(threads.ThreadPolicyError, match=match):
        threads.configure_threads(arg, environ=env)


def test_policy_from_environment_wins_over_the_argument(three_cores):
    torch.set_num_threads(1)
    pol = threads.configure_threads(3, policy="adaptive", environ={threads.ENV_POLICY: "off"})
    assert pol.policy == "off" and pol.probe is None and torch.get_num_threads() == 1
    with pol.call() as n:  # off touches nothing
        assert n == 1 and torch.get_num_threads() == 1
    fixed = threads.configure_threads(policy="fixed", environ={})
    assert fixed.policy == "fixed" and fixed.probe is None and fixed.max_threads == 3


def test_malformed_override_is_a_cli_user_error(monkeypatch, capsys):
    monkeypatch.setenv(threads.ENV_THREADS, "lots")
    assert run_cli(lambda: "not reached") == 2
    err = capsys.readouterr().err
    assert err.startswith("error: DEEP6DPOSE_THREADS='lots'") and "not reached" not in err


# ----------------------------------------------------------------------------------------------- per call
class FakeProbe:
    def __init__(self, values):
        self.values = list(values)

    def busy_cores(self):
        return self.values.pop(0)


def test_adaptive_threads_follow_the_load(three_cores):
    pol = threads.configure_threads(environ={}, probe=FakeProbe([0.0, 0.4, 0.6, 1.2, 2.0, 7.0, None]))
    assert [pol.adapt() for _ in range(7)] == [3, 3, 2, 2, 1, 1, 3]
    assert pol.last_busy_cores is None


def test_call_sets_the_count_for_the_block_and_restores_it(three_cores):
    pol = threads.configure_threads(environ={}, probe=FakeProbe([1.0, 0.0]))
    torch.set_num_threads(3)
    with pol.call() as n:
        assert n == 2 and torch.get_num_threads() == 2
    assert torch.get_num_threads() == 3
    torch.set_num_threads(1)  # e.g. a training loop's own count is kept around the call
    with pol.call() as n:
        assert n == 3 and torch.get_num_threads() == 3
    assert torch.get_num_threads() == 1


# ----------------------------------------------------------------------------------------------- load probe
class Counters:
    """Made-up ``/proc`` files, clock and process times for a :class:`threads.LoadProbe`."""

    def __init__(self, tmp: Path, ncpu: int = 3):
        self.stat, self.loadavg, self.tasks = tmp / "stat", tmp / "loadavg", tmp / "task"
        self.ticks = {i: [0] * 8 for i in range(ncpu)}  # user nice system idle iowait irq softirq steal
        self.t, self.own = 100.0, SimpleNamespace(user=0.0, system=0.0)
        self.tasks.mkdir()
        self.write()

    def write(self):
        tot = [sum(v[k] for v in self.ticks.values()) for k in range(8)]
        lines = ["cpu  " + " ".join(map(str, tot + [0, 0]))]
        lines += [f"cpu{i} " + " ".join(map(str, v + [0, 0])) for i, v in self.ticks.items()]
        self.stat.write_text("\n".join(lines + ["intr 1 2 3", "ctxt 4"]) + "\n")

    def advance(self, dt: float, **cpu_user: float):
        """``dt`` s pass; ``cpu1=0.5`` means 0.5 s of user time on CPU 1 (``nice1=`` niced user time)."""
        self.t += dt
        for key, sec in cpu_user.items():
            col = 1 if key.startswith("nice") else 0
            self.ticks[int(key.lstrip("cpunie"))][col] += round(sec * 100)
        self.write()

    def probe(self, cpus={0, 1}, niced=False):
        return threads.LoadProbe(cpus=cpus, stat_path=self.stat, loadavg_path=self.loadavg, task_dir=self.tasks,
                                 clock=lambda: self.t, own_times=lambda: self.own, niced=niced, clk_tck=100)


def test_probe_counts_other_processes_on_our_cpus_only(tmp_path):
    c = Counters(tmp_path)
    p = c.probe()
    c.advance(1.0, cpu0=1.0, cpu2=1.0)  # one busy process on CPU 0 and one on CPU 2 (not ours)
    assert p.busy_cores() == pytest.approx(1.0) and p.last_source == "stat"
    c.advance(0.5, cpu0=0.5, cpu1=0.5)  # our own two threads, accounted in os.times
    c.own = SimpleNamespace(user=0.9, system=0.1)
    assert p.busy_cores() == pytest.approx(0.0)
    c.advance(0.01, cpu0=0.01)  # too short a window: the last estimate stays
    assert p.busy_cores() == pytest.approx(0.0)


def test_probe_ignores_niced_processes_unless_we_are_niced(tmp_path):
    c = Counters(tmp_path)
    normal, niced = c.probe(niced=False), c.probe(niced=True)
    c.advance(1.0, nice1=1.0)
    assert normal.busy_cores() == pytest.approx(0.0)
    assert niced.busy_cores() == pytest.approx(1.0)


def test_probe_falls_back_to_runnable_tasks_after_a_long_pause(tmp_path):
    c = Counters(tmp_path)
    p = c.probe()
    c.loadavg.write_text("1.50 1.20 0.90 4/200 12345\n")
    for tid, state in [(10, "R"), (11, "S"), (12, "R")]:
        (c.tasks / str(tid)).mkdir()
        (c.tasks / str(tid) / "stat").write_text(f"{tid} (py (thread) x) {state} 1 2 3\n")
    c.advance(threads.MAX_WINDOW_S + 1, cpu0=threads.MAX_WINDOW_S + 1)
    assert p.busy_cores() == pytest.approx(2.0) and p.last_source == "loadavg"  # 4 runnable, 2 of them ours


def test_probe_without_proc_gives_no_estimate(tmp_path):
    p = threads.LoadProbe(cpus={0}, stat_path=tmp_path / "none", loadavg_path=tmp_path / "none",
                          task_dir=tmp_path / "none", niced=False)
    assert p.busy_cores() is None
    pol = threads.ThreadPolicy("adaptive", 2, "argument", None, True, probe=p)
    assert pol.threads_for(p.busy_cores()) == 2


def test_real_probe_reads_this_machine():
    p = threads.LoadProbe()
    est = p.runnable_others()
    if not Path("/proc/stat").is_file():
        pytest.skip("no /proc on this OS")
    assert est is not None and est >= 0
    b = p.busy_cores()
    assert b is not None and b >= 0
