"""CPU accounting of the evaluation's processes (real child processes, read from the OS)."""

from __future__ import annotations

import os
import subprocess
import sys

from services.eval.iin import StageCpu
from services.eval.pipeline import process_cpu_seconds

BURN = "import sys, time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\nprint('burnt', flush=True)\nsys.stdin.read()"


def test_stage_cpu_counts_a_burning_process_from_its_start_and_leaves_out_an_exited_one():
    busy = subprocess.Popen([sys.executable, "-c", BURN], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    idle = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        pids = {"busy": busy.pid, "idle": idle.pid, "eval": os.getpid()}
        cpu = StageCpu(lambda: process_cpu_seconds(pids))
        assert busy.stdout.readline().strip() == "burnt"
        cpu.mark("burn")
        cpu.mark("nothing")  # nothing was spent: no stage
        first = cpu.stages["burn"]
        assert first["busy"] >= 0.25  # counted from the process's start, not from the first reading
        assert first["busy"] > first["idle"]
        assert set(cpu.stages) == {"burn"} or max(cpu.stages["nothing"].values()) < 0.1
        idle.communicate(b"", timeout=10)
        assert "idle" not in process_cpu_seconds(pids)
    finally:
        for p in (busy, idle):
            if p.poll() is None:
                p.kill()
                p.wait()
