"""Environments with image observations, registered in :data:`lgssm_ppl.plugins.TASKS`.

Installed as ``lgssm_ppl.tasks``. MuJoCo renders headless through EGL unless the user chose
another backend before importing.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
