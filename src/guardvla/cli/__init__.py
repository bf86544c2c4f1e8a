"""The one ``guardvla`` command; each subcommand is a thin function over the library.

The two settings below are made here, before any subcommand module imports a simulator or a hub library: nothing
is downloaded at run time, and rendering is offscreen."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
