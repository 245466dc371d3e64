"""Simulator layer shared by demo generation, feature extraction and evaluation (LIBERO on MuJoCo)."""
from .gl import configure_gl

configure_gl()  # before anything imports mujoco / robosuite

from .conventions import CAMERA_NAMES, VIEW_ORDER, upright  # noqa: E402
from .suites import SUITES, Task, get_suite, get_task, list_tasks, parse_tasks  # noqa: E402
from .views import View, get_view, resolve_views  # noqa: E402
