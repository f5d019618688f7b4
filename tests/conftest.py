"""Test-session settings. ``OMP_WAIT_POLICY=PASSIVE`` (as the ``beverse`` CLI sets it): on these 2 shared cores
spin-waiting OpenMP threads make small torch ops 3-10x slower when other processes run (bench/README.md); it must
be set before torch (libgomp) is loaded, which is why it is here and not in a test module."""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
