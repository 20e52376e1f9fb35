"""Tasks: the framework (``base``), the registry and the task modules (wipe, peel, chop)."""

from foarjax.sim.tasks.registry import TASK_NAMES, check_task_name, make, register_task, task_names

__all__ = ["TASK_NAMES", "check_task_name", "make", "register_task", "task_names"]
