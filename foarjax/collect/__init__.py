"""Expert demonstrations: ``generate_demos(DemoRequest(...))`` and the dataset previews (uses sim and data)."""

from foarjax.collect.generate import TASKS, DemoRequest, generate_demos

__all__ = ["TASKS", "DemoRequest", "generate_demos"]
