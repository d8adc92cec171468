"""The loop's latency split: the rig records, per play, how much of the frame-to-note time its thread waited for a
CPU while other processes ran (Linux's schedstat), so that the loop's own time can be told from a busy machine's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_rig_support import write_rig

from chladni_models.rig import open_rig, read_rig_config
from chladni_models.rig.rigs import runqueue_wait_ms
from chladni_models.simulation.env import PlateEnv

linux_schedstat = pytest.mark.skipif(not Path("/proc/thread-self/schedstat").exists(),
                                     reason="needs Linux's /proc/thread-self/schedstat")


@linux_schedstat
def test_runqueue_wait_counts_the_time_another_process_holds_the_cpu():
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs sched_setaffinity")
    cpu = min(os.sched_getaffinity(0))
    before_affinity = os.sched_getaffinity(0)
    # Two busy processes on the one CPU this thread is then allowed: while the three want it, this thread runs a
    # third of the time (or less, with the machine's other work) and waits the rest.
    code = (f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
            "t = time.perf_counter()\nwhile time.perf_counter() - t < 3: pass\n")
    hogs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    try:
        time.sleep(0.5)  # the hogs are running
        os.sched_setaffinity(0, {cpu})
        wait0, cpu0, t0 = runqueue_wait_ms(), time.thread_time(), time.perf_counter()
        while time.perf_counter() - t0 < 0.6:
            pass
        waited, ran = runqueue_wait_ms() - wait0, (time.thread_time() - cpu0) * 1000.0
        wall = (time.perf_counter() - t0) * 1000.0
    finally:
        os.sched_setaffinity(0, before_affinity)
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert waited > 1.3 * ran, (waited, ran)
    # Running and waiting for the CPU are the whole wall time of a thread that never sleeps (less the host's
    # steal of a virtual machine's CPU, a few ms).
    assert abs(ran + waited - wall) < 0.1 * wall + 5.0, (ran, waited, wall)


@linux_schedstat
def test_runqueue_wait_is_zero_for_a_thread_that_sleeps():
    wait0 = runqueue_wait_ms()
    time.sleep(0.05)
    # Sleeping is not waiting for a CPU (at most the wake-up's scheduling delay).
    assert 0.0 <= runqueue_wait_ms() - wait0 < 20.0


@linux_schedstat
def test_the_rig_records_the_wait_of_every_control_play(tmp_path):
    config = read_rig_config(write_rig(tmp_path))
    with open_rig(config) as rig:
        env = PlateEnv(rig=rig, start=[[20.0, 20.0]], target=[[30.0, 20.0]], tolerance_mm=1.5)
        env.reset(seed=0)
        for note in (3, 9, 27):
            env.step(note)
        wall, wait = np.asarray(rig.latencies_ms), np.asarray(rig.wait_latencies_ms)
        cpu = np.asarray(rig.cpu_latencies_ms)
    assert wall.shape == wait.shape == cpu.shape == (3,)
    assert np.isfinite(wait).all() and (wait >= 0).all()
    # The wait is part of the wall time, as the thread's CPU time is, and the two do not overlap.
    assert (wait <= wall + 1e-6).all() and (cpu + wait <= wall + 0.5).all()
