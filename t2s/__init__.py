"""t2s: a workbench for multi-sensor (camera, LiDAR, 4D radar) 3D visual grounding.

Implements the Talk2Sensors paper (TSFormer with LRPS and SPMA) and its evaluation; see the
README for the two set-up commands and the module map.

OpenMP threads that wait (``OMP_WAIT_POLICY``): set to ``PASSIVE`` here unless the user set
it, before torch loads its OpenMP runtime (so only when ``t2s`` is imported before torch, as
``python -m t2s`` and ``python -m t2s.demo`` do). With the default spinning wait, a run of two
threads on two cores that other processes share spends its time in spinning threads: a lite
C+L+R5 step took 8.7 s with ``ACTIVE`` against 2.7 s with ``PASSIVE`` (two threads, load 4.9
on two cores; benchmarks/omp_wait.py). ``OMP_WAIT_POLICY=ACTIVE`` gives the spinning back.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
