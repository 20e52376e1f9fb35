"""Checkpoint round trip (bit-exact) and every error path."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.runs import checkpoint

from foarjax.training import optim
from foarjax.runs.checkpoint import CheckpointError


def _tree(seed=0):
    rng = np.random.default_rng(seed)
    params = {"point_encoder": {"conv1": {"w": jnp.asarray(rng.normal(size=(27, 6, 4)), jnp.float32)}},
              "head": [jnp.asarray(rng.normal(size=(3,)), jnp.bfloat16), jnp.arange(4, dtype=jnp.int32)]}
    state = {"bn": {"mean": jnp.asarray(rng.normal(size=(4,)), jnp.float32)}, "flag": None}
    opt_state = optim.adamw_init(params)
    return params, state, opt_state


def _save(tmp_path, step=7, **kw):
    params, state, opt_state = _tree()
    return checkpoint.save_checkpoint(str(tmp_path), params=params, state=state, opt_state=opt_state, step=step,
                                      rng=jax.random.key(3), config={"policy": {"name": "foar"}},
                                      extra={"action_min": jnp.zeros(3)}, **kw)


def _assert_trees_equal(a, b):
    la, da = jax.tree_util.tree_flatten(a)
    lb, db = jax.tree_util.tree_flatten(b)
    assert da == db
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x).reshape(-1).view(np.uint8), np.asarray(y).reshape(-1).view(np.uint8))


def test_round_trip_is_bit_exact(tmp_path):
    path = _save(tmp_path)
    assert os.path.basename(path) == "ckpt_7"
    params, state, opt_state = _tree()
    with np.load(os.path.join(path, "arrays.npz")) as npz:
        assert "params/point_encoder/conv1/w" in npz.files and "opt_state/mu/head/0" in npz.files
    ck = checkpoint.load_checkpoint(str(tmp_path), like={"params": params, "opt_state": opt_state})
    _assert_trees_equal(ck.params, params)
    _assert_trees_equal(ck.opt_state, opt_state)
    assert isinstance(ck.opt_state, optim.AdamWState)
    assert ck.state["flag"] is None
    np.testing.assert_array_equal(np.asarray(ck.state["bn"]["mean"]), np.asarray(state["bn"]["mean"]))
    assert ck.step == 7 and ck.config == {"policy": {"name": "foar"}}
    np.testing.assert_array_equal(jax.random.key_data(ck.rng), jax.random.key_data(jax.random.key(3)))
    np.testing.assert_array_equal(np.asarray(jax.random.normal(ck.rng, (2,))),
                                  np.asarray(jax.random.normal(jax.random.key(3), (2,))))
    assert ck.params["head"][1].dtype == jnp.int32 and ck.params["head"][0].dtype == jnp.bfloat16


def test_keeps_last_k_and_loads_newest(tmp_path):
    for s in (1, 5, 10, 20):
        _save(tmp_path, step=s, keep=2)
    assert [s for s, _ in checkpoint.list_checkpoints(str(tmp_path))] == [10, 20]
    assert checkpoint.load_checkpoint(str(tmp_path)).step == 20
    assert checkpoint.load_checkpoint(str(tmp_path), step=10).step == 10
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp")]
    with pytest.raises(CheckpointError, match="step 3 not in"):
        checkpoint.load_checkpoint(str(tmp_path), step=3)


def test_missing(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        checkpoint.load_checkpoint(str(tmp_path / "nope"))
    with pytest.raises(CheckpointError, match="no ckpt_"):
        checkpoint.load_checkpoint(str(tmp_path))
    path = _save(tmp_path)
    os.remove(os.path.join(path, "config.json"))
    with pytest.raises(CheckpointError, match="config.json is missing"):
        checkpoint.load_checkpoint(path)


def test_truncated_npz(tmp_path):
    path = _save(tmp_path)
    npz = os.path.join(path, "arrays.npz")
    data = open(npz, "rb").read()
    open(npz, "wb").write(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        checkpoint.load_checkpoint(path)
    # Corrupt zip with a matching checksum still gets a clear error.
    meta = json.load(open(os.path.join(path, "tree.json")))
    meta["arrays_files"][0]["sha256"] = checkpoint._sha256(npz)
    json.dump(meta, open(os.path.join(path, "tree.json"), "w"))
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        checkpoint.load_checkpoint(path)


def test_missing_array_key(tmp_path):
    path = _save(tmp_path)
    npz = os.path.join(path, "arrays.npz")
    with np.load(npz) as f:
        arrays = {k: f[k] for k in f.files if k != "params/point_encoder/conv1/w"}
    np.savez(npz, **arrays)
    meta = json.load(open(os.path.join(path, "tree.json")))
    meta["arrays_files"][0]["sha256"] = checkpoint._sha256(npz)
    json.dump(meta, open(os.path.join(path, "tree.json"), "w"))
    with pytest.raises(CheckpointError, match="lacks 1 array"):
        checkpoint.load_checkpoint(path)


def test_mismatched_structure_and_shape(tmp_path):
    path = _save(tmp_path)
    params, _, _ = _tree()
    wrong_structure = {**params, "extra_layer": {"w": jnp.zeros(2)}}
    with pytest.raises(CheckpointError, match="structure of 'params'"):
        checkpoint.load_checkpoint(path, like={"params": wrong_structure})
    wrong_shape = jax.tree_util.tree_map(lambda x: x, params)
    wrong_shape["point_encoder"]["conv1"]["w"] = jnp.zeros((27, 6, 5))
    with pytest.raises(CheckpointError, match="shape"):
        checkpoint.load_checkpoint(path, like={"params": wrong_shape})
    with pytest.raises(CheckpointError, match="unknown key"):
        checkpoint.load_checkpoint(path, like={"weights": params})


def test_wrong_format_version(tmp_path):
    path = _save(tmp_path)
    meta = json.load(open(os.path.join(path, "tree.json")))
    meta["format_version"] = 99
    json.dump(meta, open(os.path.join(path, "tree.json"), "w"))
    with pytest.raises(CheckpointError, match="format version 99"):
        checkpoint.load_checkpoint(path)


def test_bad_inputs_on_save(tmp_path):
    with pytest.raises(CheckpointError, match="without '/'"):
        checkpoint.save_checkpoint(str(tmp_path), params={"a/b": jnp.zeros(1)}, state=None, opt_state=None,
                                   step=0, rng=None, config={})
    with pytest.raises(CheckpointError, match="JSON"):
        checkpoint.save_checkpoint(str(tmp_path), params={}, state=None, opt_state=None, step=0, rng=None,
                                   config={"x": object()})
    assert checkpoint.list_checkpoints(str(tmp_path)) == []


def test_sharded_files_stay_under_the_limit_and_round_trip(tmp_path):
    limit = 1500  # bytes: the 27x6x4 float32 weight (2.6 kB) gets a file of its own, the rest pack together
    path = _save(tmp_path, max_file_bytes=limit)
    files = sorted(f for f in os.listdir(path) if f.endswith(".npz"))
    assert len(files) >= 3 and files[0] == "arrays.1.npz" and "arrays.npz" in files
    meta = json.load(open(os.path.join(path, "tree.json")))
    assert [e["file"] for e in meta["arrays_files"]] == ["arrays.npz"] + [f"arrays.{i}.npz" for i in range(1, len(files))]
    weight_bytes = 27 * 6 * 4 * 4
    for name in files:
        size = os.path.getsize(os.path.join(path, name))
        with np.load(os.path.join(path, name)) as npz:
            alone = len(npz.files) == 1
        assert size <= limit or (alone and size < weight_bytes + 1000), (name, size)
    loaded = checkpoint.load_checkpoint(path)
    params, state, opt_state = _tree()
    _assert_trees_equal((loaded.params, loaded.opt_state), (params, opt_state))
    os.remove(os.path.join(path, files[-1]))
    with pytest.raises(CheckpointError, match=f"incomplete: {files[-1]} is missing"):
        checkpoint.load_checkpoint(path)


def test_shard_names_pack_greedily():
    arrays = {"a": np.zeros(100, np.uint8), "b": np.zeros(100, np.uint8), "c": np.zeros(5000, np.uint8),
              "d": np.zeros(10, np.uint8)}
    # 512 bytes of headers are counted per array: a+b = 1224 fit 1300, c is alone, d follows it into a new file
    assert checkpoint.shard_names(arrays, 1300) == [["a", "b"], ["c"], ["d"]]
    assert checkpoint.shard_names(arrays, 10**6) == [["a", "b", "c", "d"]]


def test_a_checkpoint_of_the_single_file_format_still_loads(tmp_path):
    path = _save(tmp_path)
    meta = json.load(open(os.path.join(path, "tree.json")))
    meta["arrays_sha256"] = meta.pop("arrays_files")[0]["sha256"]  # as written before shards existed
    json.dump(meta, open(os.path.join(path, "tree.json"), "w"))
    params, _, _ = _tree()
    _assert_trees_equal(checkpoint.load_checkpoint(path).params, params)


def _run_with_config_of(tmp_path, weights_cfg, config_cfg):
    """A run folder holding untrained ``weights_cfg`` weights whose config.json files (the run's and the
    checkpoint's) describe ``config_cfg``: a checkpoint's arrays copied under another run's config."""
    from foarjax import sim
    from foarjax.common.config import to_dict
    from foarjax.data.pipeline import PipelineConfig
    from untrained_run import write_untrained_run

    pipeline = PipelineConfig(image_size=weights_cfg.image_size, ft_history=weights_cfg.ft_history,
                              horizon=weights_cfg.action_horizon)
    run = write_untrained_run(str(tmp_path), weights_cfg, pipeline, "wipe", sim.make("wipe").cfg, step=3)
    for path in (os.path.join(run, "config.json"), os.path.join(run, "checkpoints", "ckpt_3", "config.json")):
        with open(path) as f:
            config = json.load(f)
        config["policy"] = to_dict(config_cfg)
        with open(path, "w") as f:
            json.dump(config, f)
    return run


def test_weights_of_another_policy_say_config_says_x_weights_are_y(tmp_path, capsys):
    from foarjax import rollout
    from foarjax.policy import policy_preset
    from foarjax.runs.artifacts import load_trained_policy

    run = _run_with_config_of(tmp_path, policy_preset("tiny", "foar"), policy_preset("tiny", "rise"))
    with pytest.raises(ValueError) as info:
        load_trained_policy(run)
    message = str(info.value)
    assert "config says 'rise', weights are 'foar'" in message and os.path.join(run, "checkpoints") in message
    assert "load the run folder the weights were trained in" in message
    assert "\n" not in message and len(message) < 400  # one line, no pytree dump
    assert rollout.main(["--ckpt", run, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config says 'rise', weights are 'foar'" in err[0]


def test_weights_of_other_sizes_name_their_preset(tmp_path):
    from foarjax.policy import policy_preset
    from foarjax.runs.artifacts import load_trained_policy

    run = _run_with_config_of(tmp_path, policy_preset("tiny", "foar"), policy_preset("small", "foar"))
    with pytest.raises(ValueError, match="config says 'foar', weights are 'foar' of preset 'tiny'"):
        load_trained_policy(run)


def test_resuming_weights_of_another_policy_says_config_says_x_weights_are_y(tmp_path):
    import jax

    from foarjax import policy as policy_lib
    from foarjax.training.loop import restore_train_state
    from foarjax.training.step import TrainConfig, init_train_state

    rise = policy_lib.policy_preset("tiny", "rise")
    run = _run_with_config_of(tmp_path, policy_lib.policy_preset("tiny", "foar"), rise)
    like = jax.eval_shape(lambda: init_train_state(policy_lib.get("rise"), rise, TrainConfig()))
    with pytest.raises(ValueError) as info:
        restore_train_state(run, like, rise)
    message = str(info.value)
    assert "config says 'rise', weights are 'foar'" in message
    assert "\n" not in message and len(message) < 400


def test_a_run_of_a_registered_task_loads_for_evaluation(tmp_path, monkeypatch):
    """A task added with ``sim.register_task`` loads like a built-in one; before it is registered the message
    says how to make it known."""
    from foarjax import sim
    from foarjax.data.pipeline import PipelineConfig
    from foarjax.policy import policy_preset
    from foarjax.runs.artifacts import load_trained_policy
    from foarjax.sim.tasks import registry
    from untrained_run import write_untrained_run

    monkeypatch.setattr(registry, "_FACTORIES", dict(registry._FACTORIES))  # the registration ends with the test
    cfg = policy_preset("tiny", "rise")
    pipeline = PipelineConfig(image_size=cfg.image_size, ft_history=cfg.ft_history, horizon=cfg.action_horizon)
    run = write_untrained_run(str(tmp_path), cfg, pipeline, "wipe_toy", sim.make("wipe").cfg, step=2)
    with pytest.raises(ValueError, match="unknown task 'wipe_toy'.*sim.register_task it before loading"):
        load_trained_policy(run)
    sim.register_task("wipe_toy", "foarjax.sim.tasks.wipe:make_wipe")
    trained = load_trained_policy(run)
    assert trained.task == "wipe_toy" and trained.step == 2 and trained.task_overrides == {}
