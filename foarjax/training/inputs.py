"""The training loop's compiled pieces: the device-side batch sampler and the sharded train step.

    sample_batch, sampler_data, train_step, schedule = make_loop_functions(cfgs, policy, dataset, norm_stats, mesh)
    state, metrics = train_step(state, sample_batch(sampler_data, state.step), schedule)   # one step

Per step there are two dispatches and no host round trip. ``cfgs`` is a ``train_loop.RunConfigs``.
"""

from __future__ import annotations

import jax

from foarjax.training import parallel
from foarjax.training.step import make_train_step, schedule_array

DATA_KEY_SALT = 0x5EED  # the batch sampler's key stream is independent of the model's
LOOP_FIELDS = ("rgb", "depth", "action", "ft", "ft_time", "ft_sensor_quat", "intrinsics", "cam_to_world")
STATE_LOOP_FIELDS = ("state", "action", "ft", "ft_time", "ft_sensor_quat", "cam_to_world")


def loop_fields(obs: str, available) -> list[str]:
    """The fields of a dataset (``available``, in its order) that the loop reads for observation mode ``obs``."""
    wanted = STATE_LOOP_FIELDS if obs == "state" else LOOP_FIELDS
    return [f for f in available if f in wanted]


def make_sampler_step(sampler, mesh, batch_size: int, data_key: jax.Array):
    """-> (jitted ``(data, step) -> batch`` with the batch split over the mesh, ``data`` replicated on it).

    The dataset stays an argument of the compiled program (not a constant baked into it).
    """
    sample = sampler.sample_from  # the pipeline's jitted ``(data, key, batch_size) -> (batch, metrics)``

    def sample_batch(data, step):
        batch, _ = sample(data, jax.random.fold_in(data_key, step), batch_size)
        return batch

    step_fn = jax.jit(sample_batch, in_shardings=(parallel.replicated(mesh), parallel.replicated(mesh)),
                      out_shardings=parallel.batch_sharded(mesh))
    return step_fn, parallel.put_replicated(sampler.data, mesh)


def schedule_on_mesh(train_cfg, mesh) -> jax.Array:
    """The train step's schedule argument (``train_step.schedule_array``), replicated on ``mesh``."""
    return parallel.put_replicated(schedule_array(train_cfg), mesh)


def make_loop_functions(cfgs, policy, dataset, norm_stats: dict, mesh, *, phase=lambda name: None):
    """The loop's compiled pieces: ``(sample_batch, sampler_data, train_step, schedule)``; ``train_step(state,
    sample_batch(sampler_data, state.step), schedule)`` is one step. ``phase`` is told "upload_s" (dataset on the
    device) and "tables_s" (the sampler's per-dataset tables: F/T in the camera frame, labels)."""
    from foarjax.data import load_to_device
    from foarjax.data.pipeline import make_batch_sampler

    device_data = load_to_device(dataset, loop_fields(cfgs.pipeline.obs, dataset.fields))
    phase("upload_s")
    layout = None
    if cfgs.pipeline.obs == "state" and cfgs.pipeline.augment.state_motion:
        from foarjax.training.configs import dataset_task

        layout = dataset_task(cfgs.run, dataset.meta).state_layout()  # the task that made the dataset
    sampler = make_batch_sampler(device_data, cfgs.pipeline, norm_stats, state_layout=layout)
    sample_batch, sampler_data = make_sampler_step(
        sampler, mesh, cfgs.train.batch_size, jax.random.fold_in(jax.random.PRNGKey(cfgs.train.seed), DATA_KEY_SALT))
    # The schedule's length is an argument, so that fitting it (train_fit) needs no second compilation.
    train_step = parallel.shard_train_step(make_train_step(policy, cfgs.policy, cfgs.train), mesh, replicated_args=1)
    phase("tables_s")
    return sample_batch, sampler_data, train_step, schedule_on_mesh(cfgs.train, mesh)
