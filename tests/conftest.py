"""Test-session settings that must hold before torch or MuJoCo is imported."""
import os

# Headless rendering; osmesa does not work on these machines.
os.environ.setdefault("MUJOCO_GL", "egl")
# OpenMP threads that spin while idle starve the other core on a small shared machine
# (the prior's fwd+bwd measured 3.8 s spinning vs 0.16 s passive with 2 threads).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
