import dataclasses

import pytest

from foarjax.common.config import apply_overrides, from_dict, lookup_preset, to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    lr: float = 3e-4
    dims: tuple[int, ...] = (256, 512)


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "foar"
    steps: int = 10
    train: Inner = Inner()


def test_round_trip_and_overrides():
    cfg = Outer()
    assert from_dict(Outer, to_dict(cfg)) == cfg
    new = apply_overrides(cfg, ["train.lr=1e-4", "steps=20", "train.dims=(8, 16)", "name=rise"])
    assert new.train.lr == 1e-4 and new.steps == 20 and new.train.dims == (8, 16) and new.name == "rise"
    assert cfg.train.lr == 3e-4  # original untouched


def test_bad_overrides_name_the_problem():
    with pytest.raises(ValueError, match="no field 'lrr'"):
        apply_overrides(Outer(), ["train.lrr=1"])
    with pytest.raises(ValueError, match="expected int"):
        apply_overrides(Outer(), ["steps=abc"])
    with pytest.raises(ValueError, match="unknown config field"):
        from_dict(Outer, {"nope": 1})
    with pytest.raises(ValueError, match="unknown policy preset 'huge'"):
        lookup_preset({"paper": Outer}, "huge", "policy")


def test_check_array_accepts_bfloat16_and_finds_nan():
    import jax.numpy as jnp
    import numpy as np

    from foarjax.common.checks import check_array

    check_array("x", jnp.ones((2, 3), jnp.bfloat16), (2, None), dtype_kind="f")
    with pytest.raises(ValueError, match="x: contains 1 NaN"):
        check_array("x", jnp.array([1.0, np.nan], jnp.bfloat16), (2,))
    with pytest.raises(ValueError, match=r"expected shape \(3, \*\)"):
        check_array("x", np.zeros((2, 3)), (3, None))


def test_fixed_length_tuple_fields_round_trip():
    @dataclasses.dataclass(frozen=True)
    class Box:
        lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
        name: tuple[str, int] = ("a", 1)

    cfg = apply_overrides(Box(), ["lo=(1, 2, 3)", "name=('b', 2)"])
    assert cfg.lo == (1.0, 2.0, 3.0) and all(isinstance(v, float) for v in cfg.lo)
    assert from_dict(Box, to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="expected 3 values"):
        apply_overrides(Box(), ["lo=(1, 2)"])


def test_the_kernel_map_search_variable_fills_a_new_runs_config(monkeypatch):
    """``$FOARJAX_KERNEL_MAP_SEARCH`` becomes the run's ``policy.point_encoder.kernel_map_search`` (and so its
    config.json) when the config leaves it None; an explicit field wins; a bad value is one line naming it."""
    from foarjax.training.configs import RunConfig, resolve_configs

    run = RunConfig(task="wipe", policy="rise", preset="tiny")
    monkeypatch.delenv("FOARJAX_KERNEL_MAP_SEARCH", raising=False)
    assert resolve_configs(run).policy.point_encoder.kernel_map_search is None
    monkeypatch.setenv("FOARJAX_KERNEL_MAP_SEARCH", "bisect_flat")
    assert resolve_configs(run).policy.point_encoder.kernel_map_search == "bisect_flat"
    explicit = resolve_configs(run, ["policy.point_encoder.kernel_map_search=sort"])
    assert explicit.policy.point_encoder.kernel_map_search == "sort"
    monkeypatch.setenv("FOARJAX_KERNEL_MAP_SEARCH", "bsearch")
    with pytest.raises(ValueError, match=r"^\$FOARJAX_KERNEL_MAP_SEARCH: unknown kernel-map search method 'bsearch'"):
        resolve_configs(run)
