"""Small neural-network primitives shared by the actor and the critic."""

from rff_core.nn.activations import Mish, mish, mish_bias_into, mish_into
from rff_core.nn.batched_linear import BatchedLinear

__all__ = ["BatchedLinear", "Mish", "mish", "mish_bias_into", "mish_into"]
