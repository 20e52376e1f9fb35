"""PolicyConfig: one frozen dataclass for FoAR and every baseline, with presets paper / small / tiny.

    cfg = policy_preset("paper", name="rise")      # the authors' sizes for RISE
    cfg = apply_overrides(cfg, ["alpha=10"])       # the code's BCE weight instead of the paper's 0.1
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple, Optional

from foarjax.common.config import lookup_preset
from foarjax.policy.diffusion import DiffusionConfig
from foarjax.nn.resnet18 import ResNet18Config
from foarjax.nn.sparse import SparseEncoderConfig, sparse_encoder_preset
from foarjax.nn.posenc import sparse_axis_steps
from foarjax.nn.transformer import TransformerConfig
from foarjax.nn.unet1d import UNet1DConfig

POLICY_NAMES = ("foar", "rise", "force_token", "force_concat", "foar_3dcls", "foar_mlp", "foar_detect", "dp")
OBS_MODES = ("pointcloud", "state")
FORCE_ENCODERS = ("none", "token", "transformer", "mlp")
CONTACT_GATES = ("none", "predicted", "detected")
PREDICTOR_INPUTS = ("none", "observation", "scene_feature")


class Variant(NamedTuple):
    """What a policy name means: its family (the module that builds it) and the defaults of the variant
    fields of ``PolicyConfig`` (``force_encoder``, ``contact_gate``, ``predictor_input``)."""

    family: str
    force_encoder: str
    contact_gate: str = "none"
    predictor_input: str = "none"


VARIANTS = {
    "foar": Variant("foar", "transformer", "predicted", "observation"),
    "foar_mlp": Variant("foar", "mlp", "predicted", "observation"),
    "foar_3dcls": Variant("foar", "transformer", "predicted", "scene_feature"),
    "foar_detect": Variant("foar", "transformer", "detected"),
    "force_concat": Variant("foar", "transformer"),
    "rise": Variant("rise", "none"),
    "force_token": Variant("rise", "token"),
    "dp": Variant("dp", "none"),
}
# The force encoders each family's module builds: foar = a separate force branch fused beside h_s;
# rise = one transformer over the scene tokens (and the F/T tokens with "token"); dp = the image alone.
FAMILY_FORCE_ENCODERS = {"foar": ("transformer", "mlp"), "rise": ("none", "token"), "dp": ("none",)}
FT_RATES_HZ = (2, 10, 100)
FT_SENSOR_RATE_HZ = 100


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Static sizes and loss weights of a policy.

    name: one of POLICY_NAMES, the policy's identity (checkpoints, reports) and family (``VARIANTS``). How F/T
    enters is chosen by three fields whose default (None) is the name's (``VARIANTS``), so that a config saved
    before they existed means what it meant: ``force_encoder`` "none" (no F/T input), "token" (per-sample F/T
    MLP tokens join the scene tokens in one transformer), "transformer" (those tokens read out by a force
    transformer of their own -> h_f) or "mlp" (h_f from an MLP, see ``force_mlp_pool``); ``contact_gate``
    (with a separate force branch) "none" (h = [h_s ; h_f]), "predicted" (h = [h_s ; phi h_f + (1 - phi) h*],
    phi = sigmoid of a learned logit trained with the BCE) or "detected" (phi = 1[|F| or |tau| above its
    threshold] on the newest F/T sample, nothing learned); ``predictor_input`` (with "predicted") "observation"
    (ResNet18 on the RGB frame, or an MLP on the state with state observations, beside an MLP on the flattened
    F/T) or "scene_feature" (a linear layer on h_s). ``point_encoder``: the sparse ResNet14 (its out_channels must equal
    ``transformer.d_model``). ``transformer``: shared shape of the point and force transformers.
    ``force_mlp_widths``: hidden widths of the per-sample F/T MLP (6 -> 64 -> 128 -> d_model).
    ``ft_history``: F/T samples T_o at the sensor's 100 Hz; ``ft_rate_hz`` 2/10/100 keeps every
    (100 / rate)-th of them, ending at the newest. ``predictor_force_widths``: MLP on the flattened F/T
    in the contact predictor (paper (128, 512); the authors' code (128, 256)). ``alpha``: BCE weight
    (paper 0.1, code 10). ``force_mlp_pool`` (force_encoder "mlp" only): "mean" = per-sample MLP then mean over
    time, "flatten" = MLP on the flattened history. ``contact_force_threshold``/``contact_torque_threshold``
    (contact_gate "detected" only, N and N·m). ``ft_force_scale``/``ft_torque_scale`` (N, N·m): the F/T
    normalization, every policy input sample divided by them (the trainer writes them into the run's norm
    stats; 80 N / 10 N·m by default, so a 10 N contact reads 0.125). ``compute_dtype``: dtype of the
    forward pass (params are stored in float32).

    ``obs``: "pointcloud" (the paper: sparse encoder + point transformer -> h_s; the contact predictor and
    ``dp`` see the RGB frame) or "state" (an MLP over the task's privileged state observation of
    ``state_dim`` entries -> h_s, hidden widths ``state_encoder_widths``, LayerNorm + ReLU; the contact
    predictor and ``dp`` see the state through an MLP of the same widths). ``state_dim`` is the task's
    ``Task.state_dim`` (the trainer fills it in from the task; 0 = not yet known).
    """

    name: str = "foar"
    point_encoder: SparseEncoderConfig = SparseEncoderConfig()
    transformer: TransformerConfig = TransformerConfig()
    force_mlp_widths: tuple[int, ...] = (64, 128)
    ft_history: int = 200
    ft_rate_hz: int = 100
    image_size: int = 224
    image_encoder: ResNet18Config = ResNet18Config()
    predictor_force_widths: tuple[int, ...] = (128, 512)
    alpha: float = 0.1
    force_mlp_pool: Literal["mean", "flatten"] = "mean"
    contact_force_threshold: float = 8.0
    contact_torque_threshold: float = 5.0
    ft_force_scale: float = 80.0
    ft_torque_scale: float = 10.0
    action_horizon: int = 20
    action_dim: int = 10
    head_step_embed_dim: int = 256
    head_down_dims: tuple[int, ...] = (256, 512)
    head_kernel_size: int = 5
    head_groups: int = 8
    diffusion: DiffusionConfig = DiffusionConfig()
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    obs: Literal["pointcloud", "state"] = "pointcloud"
    state_dim: int = 0
    state_encoder_widths: tuple[int, ...] = (256, 256)
    force_encoder: Optional[Literal["none", "token", "transformer", "mlp"]] = None
    contact_gate: Optional[Literal["none", "predicted", "detected"]] = None
    predictor_input: Optional[Literal["none", "observation", "scene_feature"]] = None

    def __post_init__(self):
        self._resolve_variant()
        if self.obs not in OBS_MODES:
            raise ValueError(f"obs must be one of {list(OBS_MODES)}, got {self.obs!r}")
        if self.state_dim < 0 or not self.state_encoder_widths:
            raise ValueError(f"state_dim must be >= 0 and state_encoder_widths non-empty, got {self.state_dim}, "
                             f"{self.state_encoder_widths}")
        if self.ft_rate_hz not in FT_RATES_HZ:
            raise ValueError(f"ft_rate_hz must be one of {FT_RATES_HZ}, got {self.ft_rate_hz}")
        if not (self.ft_force_scale > 0 and self.ft_torque_scale > 0):
            raise ValueError(f"ft_force_scale and ft_torque_scale must be > 0 (N, N·m), got {self.ft_force_scale}, "
                             f"{self.ft_torque_scale}")
        if self.ft_history < 1:
            raise ValueError(f"ft_history must be >= 1, got {self.ft_history}")
        if self.point_encoder.out_channels != self.transformer.d_model:
            raise ValueError(f"point_encoder.out_channels={self.point_encoder.out_channels} must equal "
                             f"transformer.d_model={self.transformer.d_model}")
        if self.point_encoder.in_channels != 6:
            raise ValueError("point_encoder.in_channels must be 6 (xyz + normalized rgb)")
        sparse_axis_steps(self.transformer.d_model)  # the 3-D positional encoding must split evenly
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.force_mlp_pool not in ("mean", "flatten"):
            raise ValueError(f"force_mlp_pool must be 'mean' or 'flatten', got {self.force_mlp_pool!r}")
        if self.alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        if not self.predictor_force_widths or not self.force_mlp_widths:
            raise ValueError("predictor_force_widths and force_mlp_widths must be non-empty")
        self.head_config(1)  # validates the head sizes and the horizon

    def _resolve_variant(self) -> None:
        """Fill the variant fields left None from ``VARIANTS[name]`` and check that they fit together."""
        if self.name not in POLICY_NAMES:
            raise ValueError(f"unknown policy {self.name!r}; known: {list(POLICY_NAMES)}")
        variant = VARIANTS[self.name]
        for field, known in (("force_encoder", FORCE_ENCODERS), ("contact_gate", CONTACT_GATES),
                             ("predictor_input", PREDICTOR_INPUTS)):
            if getattr(self, field) is None:
                object.__setattr__(self, field, getattr(variant, field))  # frozen: set once, while building
            elif getattr(self, field) not in known:
                raise ValueError(f"{field} must be one of {list(known)}, got {getattr(self, field)!r}")
        if self.force_encoder not in FAMILY_FORCE_ENCODERS[variant.family]:
            raise ValueError(f"policy {self.name!r} cannot use force_encoder={self.force_encoder!r} (its family "
                             f"builds {list(FAMILY_FORCE_ENCODERS[variant.family])}); choose the policy with "
                             "that layout by name")
        if self.contact_gate != "none" and self.force_encoder not in ("transformer", "mlp"):
            raise ValueError(f"contact_gate={self.contact_gate!r} gates a separate force branch: it needs "
                             f"force_encoder 'transformer' or 'mlp', not {self.force_encoder!r}")
        if (self.contact_gate == "predicted") != (self.predictor_input != "none"):
            raise ValueError(f"predictor_input={self.predictor_input!r} does not fit contact_gate="
                             f"{self.contact_gate!r}: a predicted gate needs 'observation' or 'scene_feature', "
                             "the other gates 'none'")

    @property
    def family(self) -> str:
        """The module that builds this policy: "foar" (separate force branch), "rise" or "dp"."""
        return VARIANTS[self.name].family

    @property
    def has_learned_predictor(self) -> bool:
        """True when phi comes from a contact predictor with parameters, trained with the BCE term."""
        return self.contact_gate == "predicted"

    @property
    def ft_stride(self) -> int:
        """Keep every ft_stride-th sensor sample."""
        return FT_SENSOR_RATE_HZ // self.ft_rate_hz

    @property
    def ft_tokens(self) -> int:
        """Number of F/T samples the networks see after subsampling."""
        return len(range((self.ft_history - 1) % self.ft_stride, self.ft_history, self.ft_stride))

    def head_config(self, global_cond_dim: int) -> UNet1DConfig:
        """The UNet1D for a given observation-feature width."""
        cfg = UNet1DConfig(input_dim=self.action_dim, global_cond_dim=global_cond_dim,
                           step_embed_dim=self.head_step_embed_dim, down_dims=self.head_down_dims,
                           kernel_size=self.head_kernel_size, n_groups=self.head_groups)
        if self.action_horizon < 1 or self.action_horizon % cfg.length_multiple:
            raise ValueError(f"action_horizon={self.action_horizon} must be a positive multiple of "
                             f"{cfg.length_multiple} for head_down_dims={self.head_down_dims}")
        return cfg


def paper(name: str = "foar") -> PolicyConfig:
    """The authors' sizes (FoAR about 82.4 M parameters); for one GPU: `python -m foarjax.train --preset paper`."""
    return PolicyConfig(name=name)


def small(name: str = "foar") -> PolicyConfig:
    """Half-width networks for the default CPU-sized training run (minutes per thousand steps on a GPU)."""
    # d_model 192 (not 256): the sparse 3-D PE needs even per-axis widths (64/64/64; 256 gives 85/85/86).
    return PolicyConfig(name=name,
                        point_encoder=dataclasses.replace(sparse_encoder_preset("small"), out_channels=192),
                        transformer=TransformerConfig(d_model=192, num_heads=6, num_encoder_layers=2,
                                                      num_decoder_layers=1, dim_feedforward=768, dropout=0.1),
                        force_mlp_widths=(64, 128), image_size=96, predictor_force_widths=(128, 256),
                        head_step_embed_dim=128, head_down_dims=(128, 256))


def tiny(name: str = "foar") -> PolicyConfig:
    """Few channels, short F/T history and 32x32 images for tests: init + loss + sample in seconds on a CPU.

    Every network is narrow, the ResNet18 included (16 channels in every stage, GroupNorm of one group):
    FoAR has 0.16 M parameters, ``dp`` 0.09 M (``python -m foarjax.train --preset tiny --dry-run``)."""
    # d_model 24: the sparse positional encoding needs per-axis widths that are even (8/8/8).
    return PolicyConfig(name=name, point_encoder=dataclasses.replace(sparse_encoder_preset("tiny"), out_channels=24),
                        transformer=TransformerConfig(d_model=24, num_heads=2, num_encoder_layers=1,
                                                      num_decoder_layers=1, dim_feedforward=32, dropout=0.0),
                        force_mlp_widths=(8, 16), ft_history=20, image_size=32,
                        image_encoder=ResNet18Config(widths=(16, 16, 16, 16)), predictor_force_widths=(16, 16),
                        head_step_embed_dim=16, head_down_dims=(16, 32), head_kernel_size=3)


def compact(name: str = "foar") -> PolicyConfig:
    """``small``'s architecture at widths whose whole training state (params, AdamW moments, EMA) stays under
    56 MB for every policy (FoAR 3.38 M parameters, about 54 MB), so a run moves between machines as files
    of at most 15 MB: ``python -m foarjax.train --task wipe --preset compact --train.ema=True`` on one GPU."""
    # d_model 96: the sparse 3-D PE needs even per-axis widths (32/32/32); ResNet18 widths multiples of 16
    return PolicyConfig(name=name,
                        point_encoder=dataclasses.replace(sparse_encoder_preset("small"), planes=(32, 32, 64, 96),
                                                          out_channels=96),
                        transformer=TransformerConfig(d_model=96, num_heads=4, num_encoder_layers=2,
                                                      num_decoder_layers=1, dim_feedforward=384, dropout=0.1),
                        force_mlp_widths=(64, 96), image_size=96,
                        image_encoder=ResNet18Config(widths=(16, 32, 64, 96)), predictor_force_widths=(64, 64),
                        head_step_embed_dim=64, head_down_dims=(64, 128))


def state(name: str = "foar") -> PolicyConfig:
    """State observations on a 2-core CPU (the force study of docs/results.md): ``python -m foarjax.train
    --task wipe --preset state --num-demos 50 --steps 6000``. The state MLP replaces the point branch; the F/T
    transformer (d 128, 2 + 1 layers) sees the 200-sample history at 10 Hz (20 tokens); the head's widths
    are half the paper's (128, 256): with (64, 128) RISE-state scored 0.142 against 0.340 (docs/results.md)."""
    return PolicyConfig(name=name, obs="state",
                        transformer=TransformerConfig(d_model=128, num_heads=4, num_encoder_layers=2,
                                                      num_decoder_layers=1, dim_feedforward=512, dropout=0.1),
                        point_encoder=dataclasses.replace(sparse_encoder_preset("tiny"), out_channels=128),
                        force_mlp_widths=(64, 128), ft_rate_hz=10, predictor_force_widths=(128, 128),
                        state_encoder_widths=(256, 256), head_step_embed_dim=64, head_down_dims=(128, 256))


PRESETS = {"paper": paper, "small": small, "tiny": tiny, "compact": compact, "state": state}


def policy_preset(preset: str, name: str = "foar") -> PolicyConfig:
    """``PRESETS[preset]`` for policy ``name``; ValueError listing the known names otherwise."""
    if name not in POLICY_NAMES:
        raise ValueError(f"unknown policy {name!r}; known: {list(POLICY_NAMES)}")
    return lookup_preset({k: (lambda f=f: f(name)) for k, f in PRESETS.items()}, preset, "policy")
