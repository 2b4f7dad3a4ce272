"""Joint-angle normalisation between robot units and the model's range.

Joints are mapped affinely from the dataset's per-joint bounds ``[low, high]`` (meta
``joint_low`` / ``joint_high``) to ``[-0.9, 0.9]``. Why that range: the model's predicted
means go through ``tanh`` (bounded closed-loop predictions), and a 0.1 margin keeps targets
off its saturated tails; symmetric about 0 it matches the image features (``tanh`` in
``[-1, 1]``). eipl uses ``[0.1, 0.9]`` with sigmoid outputs; the idea is the same.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp


@dataclass(frozen=True)
class JointNormalizer:
    """Per-joint affine map ``low..high -> lo..hi``. Tuples so the config is hashable/JSON-able."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    lo: float = -0.9
    hi: float = 0.9

    def __post_init__(self):
        if len(self.low) != len(self.high):
            raise ValueError(f"joint_low has {len(self.low)} entries, joint_high {len(self.high)}")
        if any(hi <= lo for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError("every joint needs joint_high > joint_low")

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def from_bounds(cls, low, high) -> JointNormalizer:
        """From per-joint bounds (arrays or sequences), e.g. ``env.joint_low, env.joint_high``."""
        return cls(tuple(float(v) for v in low), tuple(float(v) for v in high))

    @classmethod
    def from_meta(cls, meta: dict) -> JointNormalizer:
        return cls.from_bounds(meta["joint_low"], meta["joint_high"])

    def normalize(self, q):
        """Robot joints ``[..., J]`` -> model units ``[..., J]``."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return self.lo + (self.hi - self.lo) * (q - low) / (high - low)

    def denormalize(self, y):
        """Model units ``[..., J]`` -> robot joints ``[..., J]`` (position targets)."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return low + (high - low) * (y - self.lo) / (self.hi - self.lo)

    def denormalize_var(self, v):
        """Variance in model units ``[..., J]`` -> variance in robot units (scale squared)."""
        low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return v * ((high - low) / (self.hi - self.lo)) ** 2
