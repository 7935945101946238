"""HRNet (pose-hrnet, Sun et al. 2019) in flax.linen, with the official topology.

Stem of two stride-2 3x3 convs; stage 1 of bottlenecks; stages 2-4 with 2/3/4 parallel
branches (channels width * 2**i) of basic blocks, joined by transition and fuse layers; the
last module returns only the highest-resolution branch; a 1x1 conv (with bias) gives one
heatmap per landmark at 1/4 of the input resolution. ``head="full"`` is the authors'
full-resolution head: 1x1 conv (to ``head_channels``, 32) + ReLU, a 3x3 stride-2 transposed
conv (to ``head_channels // 2``, 16) + ReLU, a 3x3 stride-2 transposed conv to the maps, all
with bias, each transposed conv PyTorch's padding 1, output_padding 1; ``head="concat"``
is HRNetV2's representation at 1/4 resolution (every branch upsampled and concatenated, then
1x1 conv + BN + ReLU to ``head_channels``), so a narrow top branch is not the only input.
``upsample=n`` ends a quarter or concat head with n stride-2 transposed convs instead of
the 1x1 output conv (heatmaps at 1/2 of the input for n = 1).

Where flax defaults differ from PyTorch the PyTorch choice is made explicitly: symmetric
padding (k // 2 each side, so stride-2 convs sample the same pixels as PyTorch's, unlike
"SAME"), no bias on convs followed by BN, BN momentum 0.9 (PyTorch's 0.1 in its convention)
and epsilon 1e-5. Images are NHWC.
"""

from __future__ import annotations

from typing import Literal, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.models.conv import BlockOutputs, ConvPath, ConvTranspose, Up2Path, block_output, conv_function

BN_MOMENTUM = 0.9
BN_EPSILON = 1e-5
BOTTLENECK_EXPANSION = 4
# Input sides must divide by this: the lowest branch is at 1/32 and upsampling is exact.
INPUT_MULTIPLE = 32


def _pad(kernel: int) -> tuple[tuple[int, int], tuple[int, int]]:
    p = kernel // 2
    return ((p, p), (p, p))


class ConvBN(nn.Module):
    """Conv (no bias) + BatchNorm (+ ReLU)."""

    features: int
    kernel: int = 3
    stride: int = 1
    relu: bool = True
    dtype: jnp.dtype = jnp.float32
    conv_path: ConvPath = "xla"  # see jaxpose.models.conv

    @nn.compact
    def __call__(self, x: Float[Array, "b h w c"], train: bool) -> Float[Array, "b h2 w2 f"]:
        x = nn.Conv(
            self.features,
            (self.kernel, self.kernel),
            (self.stride, self.stride),
            padding=_pad(self.kernel),
            use_bias=False,
            dtype=self.dtype,
            conv_general_dilated=conv_function(self.conv_path),
        )(x)
        x = nn.BatchNorm(
            use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, dtype=self.dtype
        )(x)
        return nn.relu(x) if self.relu else x


class BasicBlock(nn.Module):
    features: int
    dtype: jnp.dtype = jnp.float32
    conv_path: ConvPath = "xla"
    block_outputs: BlockOutputs = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        y = ConvBN(self.features, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        y = ConvBN(self.features, relu=False, dtype=self.dtype, conv_path=self.conv_path)(y, train)
        if x.shape[-1] != self.features:
            x = ConvBN(self.features, kernel=1, relu=False, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        return block_output(self.block_outputs, nn.relu(x + y))


class Bottleneck(nn.Module):
    planes: int
    dtype: jnp.dtype = jnp.float32
    conv_path: ConvPath = "xla"
    block_outputs: BlockOutputs = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        out = self.planes * BOTTLENECK_EXPANSION
        y = ConvBN(self.planes, kernel=1, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        y = ConvBN(self.planes, dtype=self.dtype, conv_path=self.conv_path)(y, train)
        y = ConvBN(out, kernel=1, relu=False, dtype=self.dtype, conv_path=self.conv_path)(y, train)
        if x.shape[-1] != out:
            x = ConvBN(out, kernel=1, relu=False, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        return block_output(self.block_outputs, nn.relu(x + y))


def upsample_nearest(x: Float[Array, "b h w c"], factor: int) -> Float[Array, "b hf wf c"]:
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


class HRModule(nn.Module):
    """Parallel branches of basic blocks, then every output branch sums all inputs."""

    channels: Sequence[int]
    blocks: int
    multi_scale_output: bool = True
    lowest_branch_blocks: int = 0  # more blocks on the lowest-resolution branch (after the others')
    dtype: jnp.dtype = jnp.float32
    conv_path: ConvPath = "xla"
    block_outputs: BlockOutputs = "auto"

    @nn.compact
    def __call__(self, xs: list, train: bool) -> list:
        xs = list(xs)
        for i, c in enumerate(self.channels):
            for _ in range(self.blocks):
                block = BasicBlock(c, dtype=self.dtype, conv_path=self.conv_path, block_outputs=self.block_outputs)
                xs[i] = block(xs[i], train)
        for _ in range(self.lowest_branch_blocks):  # created last: the other blocks keep their names
            block = BasicBlock(self.channels[-1], dtype=self.dtype, conv_path=self.conv_path,
                               block_outputs=self.block_outputs)
            xs[-1] = block(xs[-1], train)
        if len(xs) == 1:
            return xs
        n_out = len(xs) if self.multi_scale_output else 1
        return [block_output(self.block_outputs, nn.relu(sum(self._fused(xs, i, j, train) for j in range(len(xs)))))
                for i in range(n_out)]

    def _fused(self, xs: list, i: int, j: int, train: bool):
        """Branch j brought to branch i's resolution and channels."""
        x, c = xs[j], self.channels
        if j > i:  # lower resolution: 1x1 conv, then nearest upsampling
            x = ConvBN(c[i], kernel=1, relu=False, dtype=self.dtype, conv_path=self.conv_path)(x, train)
            return upsample_nearest(x, 2 ** (j - i))
        for k in range(i - j):  # higher resolution: chain of stride-2 3x3 convs
            last = k == i - j - 1
            x = ConvBN(c[i] if last else c[j], stride=2, relu=not last, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        return x


def check_upsample(head: str, upsample: int) -> None:
    """ValueError unless ``upsample`` suits ``head``: >= 0, and 0 with the full head."""
    if not upsample >= 0 or (upsample and head == "full"):
        raise ValueError(f"upsample = {upsample!r}: must be >= 0, and 0 with head 'full' (which has its own two)")


def check_head_channels(head_channels: int) -> None:
    """ValueError unless ``head_channels`` >= 2 (the full head's middle layer has half)."""
    if not head_channels >= 2:
        raise ValueError(f"head_channels = {head_channels!r}: must be >= 2 (the full head halves it)")


class HRNet(nn.Module):
    """Landmark heatmaps (b, h, w, n_out): h, w = input / 4, or the input size with the full head."""

    n_out: int
    width: int = 32
    stem_channels: int = 64
    stage1_planes: int = 64
    stage1_blocks: int = 4
    stage_modules: Sequence[int] = (1, 4, 3)  # stages 2, 3, 4
    stage_blocks: Sequence[int] = (4, 4, 4)
    # More basic blocks on the last stage's lowest-resolution branch, in each of its modules:
    # depth where the whole crop is a few pixels (4x4 at 128 px input).
    lowest_branch_blocks: int = 0
    head: Literal["quarter", "full", "concat"] = "quarter"
    head_channels: int = 32  # features of the concat head; of the full head's 1x1 conv (then half)
    # Stride-2 transposed convs ending the quarter / concat head, each doubling the heatmap
    # side (1: heatmaps at 1/2 of the input); the last emits the maps. "full" has its own two.
    upsample: int = 0
    dtype: jnp.dtype = jnp.float32
    # 1x1 convs as matmuls (jaxpose.models.conv); see ModelConfig.conv_path.
    conv_path: ConvPath = "xla"
    # The head's transposed convs as stride-1 convs (jaxpose.models.conv); see ModelConfig.up2_path.
    up2_path: Up2Path = "auto"
    # Residual blocks' outputs written to memory once (jaxpose.models.conv); see ModelConfig.block_outputs.
    block_outputs: BlockOutputs = "auto"

    @nn.compact
    def __call__(self, x: Float[Array, "b h w c"], train: bool = False) -> Float[Array, "b ho wo k"]:
        if x.shape[1] % INPUT_MULTIPLE or x.shape[2] % INPUT_MULTIPLE:
            raise ValueError(f"HRNet input {x.shape[1]}x{x.shape[2]} must be a multiple of {INPUT_MULTIPLE}")
        check_upsample(self.head, self.upsample)
        check_head_channels(self.head_channels)
        x = x.astype(self.dtype)
        x = ConvBN(self.stem_channels, stride=2, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        x = ConvBN(self.stem_channels, stride=2, dtype=self.dtype, conv_path=self.conv_path)(x, train)
        for _ in range(self.stage1_blocks):
            block = Bottleneck(self.stage1_planes, dtype=self.dtype, conv_path=self.conv_path, block_outputs=self.block_outputs)
            x = block(x, train)
        xs = [x]
        n_stages = len(self.stage_modules)
        for s, (modules, blocks) in enumerate(zip(self.stage_modules, self.stage_blocks)):
            channels = [self.width * 2**i for i in range(s + 2)]
            xs = self._transition(xs, channels, train)
            for m in range(modules):
                last = s == n_stages - 1 and m == modules - 1 and self.head != "concat"
                xs = HRModule(
                    channels, blocks, multi_scale_output=not last, dtype=self.dtype, conv_path=self.conv_path,
                    block_outputs=self.block_outputs,
                    lowest_branch_blocks=self.lowest_branch_blocks if s == n_stages - 1 else 0,
                )(xs, train)
        y = xs[0]
        if self.head == "concat":
            y = jnp.concatenate([y] + [upsample_nearest(x, 2**i) for i, x in enumerate(xs) if i], axis=-1)
            y = ConvBN(self.head_channels, kernel=1, dtype=self.dtype, conv_path=self.conv_path)(y, train)
        if self.head == "full":
            y = nn.relu(nn.Conv(self.head_channels, (1, 1), dtype=self.dtype)(y))
            y = nn.relu(self._up2(self.head_channels // 2, y, kernel=3))
            y = self._up2(self.n_out, y, kernel=3)
        elif self.upsample:
            for i in range(self.upsample - 1):
                y = nn.relu(self._up2(self.head_channels, y))
            y = self._up2(self.n_out, y)
        else:
            y = nn.Conv(self.n_out, (1, 1), dtype=self.dtype)(y)
        return y.astype(jnp.float32)

    def _transition(self, xs: list, channels: list[int], train: bool) -> list:
        """Existing branches keep (or adapt) their channels; a new branch is a stride-2 conv of the last."""
        out = []
        for i, c in enumerate(channels):
            if i < len(xs):
                same = xs[i].shape[-1] == c
                out.append(xs[i] if same else ConvBN(c, dtype=self.dtype, conv_path=self.conv_path)(xs[i], train))
            else:
                out.append(ConvBN(c, stride=2, dtype=self.dtype, conv_path=self.conv_path)(xs[-1], train))
        return out

    def _up2(self, features: int, x, kernel: int = 4):
        return ConvTranspose(features, kernel, dtype=self.dtype, path=self.up2_path)(x)


def hrnet_small(n_out: int, width: int = 8, **kwargs) -> HRNet:
    """A narrow, shallow HRNet for CPU runs and tests: one module of one block per stage."""
    defaults = dict(stage1_planes=16, stage1_blocks=1, stage_modules=(1, 1, 1), stage_blocks=(1, 1, 1))
    return HRNet(n_out=n_out, width=width, **{**defaults, **kwargs})


# Official pose-hrnet init_weights: conv and transposed-conv kernels N(0, 0.001), biases 0, BN 1/0.
KERNEL_INIT_STD = 1e-3
INIT_SCHEMES = ("official", "he")


def _kernel_std(scheme: str, shape: tuple[int, ...], output_layer: bool) -> float:
    """N(0, 0.001) (official), or He's sqrt(2 / fan_in) for kernels (kh, kw, in, out) except
    the output layer's, which stays small so the first maps are near zero, like the targets'
    background (He there started the quick config's loss ~160x above an all-zero map's)."""
    if scheme not in INIT_SCHEMES:
        raise ValueError(f"unknown init scheme {scheme!r}; valid: {list(INIT_SCHEMES)}")
    if scheme == "official" or output_layer:
        return KERNEL_INIT_STD
    return float(np.sqrt(2.0 / np.prod(shape[:-1])))


def init_variables(model: nn.Module, input_shape: tuple[int, ...], seed: int, scheme: str = "official") -> dict:
    """Variables of ``model`` drawn in NumPy from ``seed``: kernels by ``scheme``, biases and
    BN offsets 0, BN scales and variances 1.

    ``he`` trained faster from scratch on the synthetic set (quick config, 20 epochs: 8.9 px
    against 12.8 px). A likely reason: behind BatchNorm a kernel's scale does not change the
    output, so Adam's steps of about lr are large relative to kernels of std 0.001 (the
    effective learning rate of a scale-invariant weight is lr / |w|). Only the shapes are traced (``eval_shape``): compiling flax's ``init`` for HRNet
    takes tens of seconds on a CPU, drawing the values takes milliseconds.
    """
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros(input_shape, jnp.float32))
    rng = np.random.default_rng(seed)
    n_out = getattr(model, "n_out", None)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            # The model's own (top-level) layer that emits the n_out maps.
            output_layer = len(path) == 3 and leaf.shape[-1] == n_out
            value = rng.normal(0.0, _kernel_std(scheme, leaf.shape, output_layer), leaf.shape)
        elif name in ("scale", "var"):
            value = np.ones(leaf.shape)
        else:  # bias, BN offset and running mean
            value = np.zeros(leaf.shape)
        return jnp.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)
