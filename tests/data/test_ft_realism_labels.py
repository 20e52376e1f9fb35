"""experiments/ft_realism.py's raw vs tared label statistics on hand-built F/T traces."""

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "ft_realism.py"


def _script():
    spec = importlib.util.spec_from_file_location("foarjax_ft_realism", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _episode(rest_force, press_from, steps=60):
    """10 F/T samples per 0.1 s control step; a resting load of ``rest_force`` N along z, and from step
    ``press_from`` on a 15 N press against it (phase 1 = contact work)."""
    ft = np.zeros((steps * 10, 6))
    ft[:, 2] = rest_force
    ft[press_from * 10:, 2] -= 15.0
    phase = np.where(np.arange(steps) >= press_from, 1, 0)
    return ft, np.arange(steps * 10) * 0.01, phase


def test_raw_labels_call_a_biased_episode_contact_throughout_tared_do_not():
    ft_realism = _script()
    episodes = [_episode(10.0, 40), _episode(3.0, 40)]  # resting |F| above / below the 8 N threshold
    stats = ft_realism.label_statistics(episodes, tare_s=0.5, thresholds=dict(force_threshold=8.0,
                                                                              torque_threshold=5.0))
    assert stats["episodes"] == 2
    # Raw, episode 1: |F| = 10 N at rest, so steps 0-39 are contact; pressing reads |10 - 15| = 5 N, but
    # every later step's +-2 s window still reaches back to step 39: contact at all 60 steps. Episode 2
    # reads 12 N while pressing: labelled from step 20 (2 s ahead of the press) on, 40 of 60 steps.
    assert stats["raw"] == {"label_fraction": (60 + 40) / 120, "episodes_all_contact": 1,
                            "approach_label_fraction": 0.5}  # approach = steps 0-19 of each episode
    # Tared (first 0.5 s subtracted): both read 15 N from step 40, labelled from step 20.
    assert stats["tared"] == {"label_fraction": 80 / 120, "episodes_all_contact": 0,
                              "approach_label_fraction": 0.0}
