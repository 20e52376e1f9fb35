"""The disturbances of ``wipe_general`` (``WipeConfig.disturbance``): the one list that the task, the demos and
rollout commands and the evaluation read. "both" is the command line's short name of "rewrite+move".
Kept apart from the task so that the commands can offer the choices without importing MuJoCo."""

DISTURBANCES = ("none", "rewrite", "move", "rewrite+move")
DISTURBANCE_ALIASES = {"both": "rewrite+move"}
DISTURBANCE_CHOICES = DISTURBANCES + tuple(DISTURBANCE_ALIASES)  # what a command line accepts


def disturbance_name(text: str) -> str:
    """The ``WipeConfig.disturbance`` that ``text`` names (one of ``DISTURBANCES`` or an alias such as "both");
    ValueError listing the choices otherwise."""
    name = DISTURBANCE_ALIASES.get(text, text)
    if name not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {text!r}; choose one of {', '.join(DISTURBANCE_CHOICES)}")
    return name
