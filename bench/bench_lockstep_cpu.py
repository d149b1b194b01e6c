"""bench_lockstep.py with its clock switched to CPU time, so the per-component table is CPU too.

    python bench/bench_lockstep_cpu.py [--agents 4] [--warmup 25] [--measure 20]

On a shared machine the wall-clock split of bench_lockstep.py mostly measures who else is running;
process_time counts only this process. Both "wall" and "CPU" columns then show CPU figures.
"""

from __future__ import annotations

import runpy
import time
from pathlib import Path

time.perf_counter = time.process_time  # this process only: every timer bench_lockstep reads
runpy.run_path(str(Path(__file__).with_name("bench_lockstep.py")), run_name="__main__")
