"""Convolution formulations for XLA's CPU backend (``model.conv_path``).

Profiled on the quick config's landmark train step (jax.profiler, XLA CPU): the gradients
of 1x1 convolutions with respect to their kernels run as generic convolutions behind
layout transposes, 0.7-4 GFLOP/s (one bottleneck 1x1 kernel gradient alone took ~100 ms of
the ~2 s step under load). A 1x1, stride-1 convolution is a matmul over the channels; as
``einsum`` its kernel gradient is a dot contracting batch and pixels, 1.7-17x faster in
isolation. The maths is the same; only XLA's formulation differs. Other convolutions keep
XLA's own (3x3 kernel gradients as sums of shifted matmuls were 1.2-14x slower). In whole
train steps the gain depends on the CPU (see ModelConfig.conv_path): the quick config takes
it on the CPU backend.

The head's stride-2 transposed convs (``model.up2_path``): XLA's CPU backend computes the
kernel gradient of an input-dilated convolution as one generic dilated convolution (12% of
the quick landmark step in the profile). The same layer is a stride-1 3x3 convolution to the
four output phases (each output pixel (2a + r, 2b + s) sums the input pixels a - 1 .. a + 1,
b - 1 .. b + 1 through the kernel taps of parity (r, s)), then a depth-to-space; its value and
gradients are a few times faster there (head shape, value and both gradients: 45 -> 7 ms).
The parameters stay the transposed conv's kernel and bias, so checkpoints load either way.

Block outputs (``model.block_outputs``): each residual block ends in relu(x + y), and XLA's
CPU fusion duplicates such elementwise producers into every fusible consumer instead of
reading them from memory. Along a branch of residual blocks that nests: the layout copies
that feed the kernel gradients recompute the whole chain of batch norms, adds and ReLUs from
the stored conv outputs of every earlier block (in the W32 step, copies reading ~90 conv
outputs each took 22 of 40 thread-seconds over two steps). ``stored`` ends each block in a
while loop whose trip count XLA cannot know (it runs no iteration), so the output is one
buffer that its consumers read; the value and the gradients are the block's own. XLA's
``optimization_barrier`` does not do this on the CPU: it is removed before fusion.
"""

from __future__ import annotations

from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.dtypes import promote_dtype
from jax import lax
from jaxtyping import Array, Float

ConvPath = Literal["auto", "xla", "cpu"]
CONV_PATHS = ("auto", "xla", "cpu")
Up2Path = Literal["auto", "xla", "subpixel"]
UP2_PATHS = ("auto", "xla", "subpixel")
BlockOutputs = Literal["auto", "stored", "fused"]
BLOCK_OUTPUTS = ("auto", "stored", "fused")


def _cpu_choice(field: str, value: str, choices: tuple[str, ...], cpu_value: str) -> bool:
    """Whether ``value`` of the setting ``field`` selects the CPU formulation: ``cpu_value``
    does, ``auto`` does on the CPU backend; a value not in ``choices`` is a ValueError."""
    if value not in choices:
        raise ValueError(f"{field} {value!r}: expected one of {list(choices)}")
    return value == cpu_value or (value == "auto" and jax.default_backend() == "cpu")


def use_cpu_path(path: str) -> bool:
    """``cpu``: yes; ``xla``: no; ``auto``: when the default backend is the CPU."""
    return _cpu_choice("conv_path", path, CONV_PATHS, "cpu")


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


def use_stored(mode: str) -> bool:
    """``stored``: yes; ``fused``: no; ``auto``: when the default backend is the CPU."""
    return _cpu_choice("block_outputs", mode, BLOCK_OUTPUTS, "stored")


@jax.custom_vjp
def stored(x: Array) -> Array:
    """``x``, written to memory once: the identity, which XLA cannot fuse into its consumers.

    The loop's trip count is 1 if x's first element is NaN, else 0; XLA cannot know it, and
    its body (multiplying by the iteration count + 1, i.e. by 1) is not loop-invariant, so the
    loop survives simplification. The result is x either way; the gradient is the identity.
    """
    first = x.reshape(-1)[0]
    trips = (first != first).astype(jnp.int32)

    def body(carry):
        i, y = carry
        return i + 1, y * (i + 1).astype(y.dtype)

    _, out = lax.while_loop(lambda carry: carry[0] < trips, body, (jnp.int32(0), x))
    return out


def _stored_fwd(x):
    return stored(x), None


def _stored_bwd(_, g):
    # The cotangents' chains are short: storing them too measured no faster (W32 step).
    return (g,)


stored.defvjp(_stored_fwd, _stored_bwd)


def block_output(mode: str, x: Array) -> Array:
    """A residual block's output, ``stored`` where ``mode`` says so (see the module docstring)."""
    return stored(x) if use_stored(mode) else x


def use_subpixel(path: str) -> bool:
    """``subpixel``: yes; ``xla``: no; ``auto``: when the default backend is the CPU."""
    return _cpu_choice("up2_path", path, UP2_PATHS, "subpixel")


def up2_padding(kernel: int) -> tuple[int, int]:
    """lax padding of the dilated input for PyTorch's ConvTranspose2d(kernel, stride 2,
    padding 1, output_padding 4 - kernel), kernel 3 or 4: (k - 1 - p, k - 1 - p + output_padding).
    The output side is exactly twice the input's; input pixel i reaches output pixels
    2i - 1 .. 2i + kernel - 2 (with kernel 3 centred on 2i, as the stride-2 convs read input
    pixel 2j for output j). The flax kernel is PyTorch's weight flipped in h and w."""
    if kernel not in (3, 4):
        raise ValueError(f"transposed-conv kernel {kernel!r}: 3 (output_padding 1) or 4 (output_padding 0)")
    return kernel - 2, 2


def subpixel_kernel(kernel: Float[Array, "k k i o"]) -> Float[Array, "3 3 i o4"]:
    """The 3x3 kernel of the stride-1 conv equal to the stride-2 transposed conv of ``kernel``
    (`up2_padding`), its output channels ordered (row phase, column phase, channel). Output
    pixel 2a + r of the transposed conv reads input pixel a + d through tap 2d + low - r."""
    k, low = kernel.shape[0], up2_padding(kernel.shape[0])[0]
    zero = jnp.zeros_like(kernel[0, 0])

    def tap(d: int, r: int) -> int | None:
        i = 2 * d + low - r
        return i if 0 <= i < k else None

    rows = []
    for dy in (-1, 0, 1):
        cols = []
        for dx in (-1, 0, 1):
            phases = [
                zero if tap(dy, ry) is None or tap(dx, rx) is None else kernel[tap(dy, ry), tap(dx, rx)]
                for ry in (0, 1) for rx in (0, 1)
            ]
            cols.append(jnp.stack(phases, axis=1))  # (i, 4, o)
        rows.append(jnp.stack(cols))
    w = jnp.stack(rows)  # (3, 3, i, 4, o)
    return w.reshape(3, 3, kernel.shape[2], 4 * kernel.shape[3])


def conv_transpose_up2(x: Float[Array, "b h w i"], kernel: Float[Array, "k k i o"], subpixel: bool) -> Float[Array, "b h2 w2 o"]:
    """The stride-2 transposed conv (flax ``nn.ConvTranspose`` with `up2_padding`) of x: XLA's
    input-dilated convolution, or the same map as a stride-1 conv and a depth-to-space."""
    if not subpixel:
        pad = up2_padding(kernel.shape[0])
        return lax.conv_transpose(x, kernel, (2, 2), (pad, pad), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = lax.conv_general_dilated(x, subpixel_kernel(kernel), (1, 1), ((1, 1), (1, 1)),
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    b, h, w, _ = y.shape
    o = kernel.shape[-1]
    return y.reshape(b, h, w, 2, 2, o).transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, o)


class ConvTranspose(nn.Module):
    """The head's stride-2 transposed conv with bias (flax ``nn.ConvTranspose(features,
    (kernel, kernel), 2, padding=up2_padding(kernel))``: the same parameters, names and
    initialisers, hence the class name, so parameter paths stay ``ConvTranspose_i``), computed
    by `conv_transpose_up2` on ``path``."""

    features: int
    kernel: int = 4
    dtype: jnp.dtype = jnp.float32
    path: Up2Path = "auto"

    @nn.compact
    def __call__(self, x: Float[Array, "b h w i"]) -> Float[Array, "b h2 w2 o"]:
        shape = (self.kernel, self.kernel, x.shape[-1], self.features)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), shape, jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        x, kernel, bias = promote_dtype(x, kernel, bias, dtype=self.dtype)
        return conv_transpose_up2(x, kernel, use_subpixel(self.path)) + bias
