"""The F/T wipe expert's put-down by feel (``ExpertConfig.put_down="feel"``): it finds the table with the wrist
F/T whatever the grasp height, and opens with the pad on the table, pressing gently."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import sim
from foarjax.sim.experts import wipe as wipe_expert
from expert_episode import expert_episode_fn

# keys whose expert grasps the handle at the bottom (38 mm), middle (52 mm) and top (68 mm): the put-down
# height the nominal grasp predicts is then 16 mm too high, about right, and 14 mm too low
KEYS = (1, 0, 4)
STEPS = 280


@pytest.fixture(scope="module")
def feel_run():
    task = sim.make("wipe")
    cfg = wipe_expert.ExpertConfig(grasp_knowledge="ft", put_down="feel")
    pad_half_z = task.cfg.pad_half_size[2]

    def record(phase, state, action):
        pad_bottom = state.data.geom_xpos[task.pad_geom][2] - pad_half_z
        return phase, action[9], pad_bottom, state.task["max_pad_force"]

    episode = expert_episode_fn(task, wipe_expert, cfg, STEPS, record)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in KEYS])
    reset = jax.vmap(lambda k: task.reset(jax.random.split(k)[0]))(keys)
    table_pad = reset.data.geom_xpos[:, task.pad_geom, 2] - pad_half_z  # the eraser rests on the table
    state, expert_state, trace = jax.device_get(jax.jit(jax.vmap(episode))(keys))
    return task, state, expert_state, trace, np.asarray(table_pad)


@pytest.mark.slow  # 280 control steps of the wipe expert for 3 episodes (~2 min on 2 CPU cores)
def test_the_ft_expert_feels_for_the_table_and_opens_on_it(feel_run):
    task, state, expert_state, (phase, width, pad_bottom, max_force), table_pad = feel_run
    metrics = jax.device_get(jax.vmap(task.metrics)(state))
    heights = np.asarray(jax.device_get(jax.vmap(task.episode_diagnostics)(state))["grasp_height"])
    assert heights.max() - heights.min() > 0.025, f"the keys no longer span the grasp heights: {heights}"
    assert metrics["success"].tolist() == [1.0] * len(KEYS), metrics
    assert metrics["protective_stop"].tolist() == [0.0] * len(KEYS)
    for e in range(len(KEYS)):
        put_down = np.flatnonzero(phase[e] == 2)
        opened = put_down[width[e, put_down] > 0][0]  # the first step commanding the fingers open
        # the pad sat on the table (within 1.5 mm of its resting height) when the fingers were told to open
        assert abs(pad_bottom[e, opened - 1] - table_pad[e]) < 0.0015, (e, pad_bottom[e, opened - 1], table_pad[e])
        # it found the table gently: the pad force of the whole episode stays the wiping's (about 10-20 N)
        assert max_force[e, -1] < 25.0
        # where it opened is where it felt the table: the held target, not the believed height
        np.testing.assert_allclose(expert_state["place_hold"][e], state.prev_target[e, :3] - [0, 0, 0.1], atol=1e-4)


def test_put_down_must_be_memory_or_feel():
    with pytest.raises(ValueError, match="put_down must be 'memory' or 'feel'"):
        wipe_expert.ExpertConfig(put_down="guess")
