"""The tests' expert rollout: one task episode driven by its scripted expert, as a pure function of a key."""

import jax


def phase_and_progress(phase, state, action):
    """A ``record`` for ``expert_episode_fn``: the expert's phase and the task's progress after each step."""
    return phase, state.metrics["progress"]


def expert_episode_fn(task, expert, cfg, steps: int, record=lambda phase, state, action: ()):
    """-> ``episode(key) -> (final state, final expert state, trace)`` over ``steps`` control steps (vmap and
    jit it); ``trace`` stacks ``record(phase, state after the step, action)`` over the steps."""
    def episode(key):
        reset_key, expert_key = jax.random.split(key)
        state = task.reset(reset_key)
        expert_state = expert.init_expert(expert_key, task, state, cfg)

        def body(carry, _):
            state, expert_state = carry
            action, expert_state, phase = expert.expert_action(task, expert_state, state, cfg)
            state = task.step(state, action)
            return (state, expert_state), record(phase, state, action)

        (state, expert_state), trace = jax.lax.scan(body, (state, expert_state), None, length=steps)
        return state, expert_state, trace

    return episode
