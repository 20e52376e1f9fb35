"""MJX simulation: robot, sensors, tasks and experts. ``make(name, **overrides)`` builds a task."""

from foarjax.sim._quiet_mjx import mjx  # noqa: F401  (first: imports MJX without its warp notices)
from foarjax.sim.tasks import TASK_NAMES, check_task_name, make, register_task, task_names
from foarjax.sim.tasks.base import State, Task

__all__ = ["TASK_NAMES", "State", "Task", "check_task_name", "make", "register_task", "task_names"]
