"""Convolution formulations for XLA's CPU backend (``model.conv_path``).

Profiled on the quick config's landmark train step (jax.profiler, XLA CPU): the gradients
of 1x1 convolutions with respect to their kernels run as generic convolutions behind
layout transposes, 0.7-4 GFLOP/s (one bottleneck 1x1 kernel gradient alone took ~100 ms of
the ~2 s step under load). A 1x1, stride-1 convolution is a matmul over the channels; as
``einsum`` its kernel gradient is a dot contracting batch and pixels, 1.7-17x faster in
isolation. The maths is the same; only XLA's formulation differs. Other convolutions keep
XLA's own (3x3 kernel gradients as sums of shifted matmuls were 1.2-14x slower). In whole
train steps the gain did not show (0.82x / 0.88x, see ModelConfig.conv_path), so XLA's own
convolutions stay the default.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jax import lax

ConvPath = Literal["auto", "xla", "cpu"]
CONV_PATHS = ("auto", "xla", "cpu")


def use_cpu_path(path: str) -> bool:
    """``cpu``: yes; ``xla``: no; ``auto``: when the default backend is the CPU."""
    if path not in CONV_PATHS:
        raise ValueError(f"conv_path {path!r}: expected one of {list(CONV_PATHS)}")
    return path == "cpu" or (path == "auto" and jax.default_backend() == "cpu")


def _trivial(values) -> bool:
    return values is None or all(v == 1 for v in values)


def _is_pointwise(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers, groups) -> bool:
    nhwc = lax.conv_dimension_numbers(lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC"))
    return (
        lhs.ndim == 4 and rhs.shape[:2] == (1, 1) and groups == 1
        and _trivial(window_strides) and _trivial(lhs_dilation) and _trivial(rhs_dilation)
        and not isinstance(padding, str) and all(tuple(p) == (0, 0) for p in padding)
        and lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) == nhwc
    )


def cpu_conv_general_dilated(
    lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None, dimension_numbers=None,
    feature_group_count=1, batch_group_count=1, precision=None, preferred_element_type=None,
):
    """``lax.conv_general_dilated``, with NHWC 1x1 stride-1 unpadded convolutions as a
    matmul over channels (flax ``nn.Conv``'s ``conv_general_dilated`` hook)."""
    if batch_group_count == 1 and _is_pointwise(
        lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count
    ):
        return jnp.einsum("bhwc,co->bhwo", lhs, rhs[0, 0], precision=precision, preferred_element_type=preferred_element_type)
    return lax.conv_general_dilated(
        lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
        feature_group_count, batch_group_count, precision, preferred_element_type,
    )


def conv_function(path: str):
    """The ``conv_general_dilated`` that ``nn.Conv`` should use on ``path``."""
    return cpu_conv_general_dilated if use_cpu_path(path) else lax.conv_general_dilated
