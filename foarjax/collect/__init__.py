"""Expert demonstrations: ``generate_demos(DemoRequest(...))`` and the dataset previews (uses sim and data)."""

from foarjax.collect.generate import DISTURBANCES, TASKS, DemoRequest, generate_demos

__all__ = ["DISTURBANCES", "TASKS", "DemoRequest", "generate_demos"]
