"""Effects, one small module each; importing this package registers them all."""
from .registry import REGISTRY, Effect, effect_rng, params_schema, plan, register
from . import (  # noqa: F401  (registration)
    background, color, depth, depth_noise, depth_sparsity, exposure, lens_distortion, mask, mask_noise,
    motion_blur, pose_noise, shading, video,
)

EffectParams = params_schema()

__all__ = ["REGISTRY", "Effect", "EffectParams", "effect_rng", "plan", "register"]
