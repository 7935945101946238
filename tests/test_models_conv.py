"""The CPU convolution paths (model.conv_path, model.up2_path, model.block_outputs): the same
maths as XLA's convolutions and fusion, in the values and in every gradient."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxpose.config import load_config
from jaxpose.errors import JaxposeInputError
from jaxpose.models import build_hrnet, hrnet_small, init_variables
from jaxpose.models.conv import (
    ConvTranspose,
    conv_function,
    conv_transpose_up2,
    cpu_conv_general_dilated,
    stored,
    use_cpu_path,
    use_stored,
    use_subpixel,
)
from jaxpose.models.hrnet import BasicBlock, Bottleneck

DN = ("NHWC", "HWIO", "NHWC")


@pytest.mark.parametrize(
    "kernel, stride, padding",
    [(1, 1, ((0, 0), (0, 0))), (3, 1, ((1, 1), (1, 1))), (3, 2, ((1, 1), (1, 1))), (1, 2, ((0, 0), (0, 0))), (1, 1, ((1, 1), (1, 1)))],
)
def test_cpu_conv_and_its_gradients_equal_xla_conv(kernel, stride, padding):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 8, 8, 3)))
    w = jnp.asarray(rng.normal(size=(kernel, kernel, 3, 5)))
    dn = lax.conv_dimension_numbers(x.shape, w.shape, DN)

    def loss(conv, x, w):
        y = conv(x, w, (stride, stride), padding, None, (1, 1), dn)
        return jnp.sum(jnp.sin(y))

    ref = jax.value_and_grad(lambda x, w: loss(lax.conv_general_dilated, x, w), argnums=(0, 1))(x, w)
    got = jax.value_and_grad(lambda x, w: loss(cpu_conv_general_dilated, x, w), argnums=(0, 1))(x, w)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_only_pointwise_convs_become_matmuls():
    x, w = jnp.ones((1, 4, 4, 2)), jnp.ones((1, 1, 2, 3))
    dn = lax.conv_dimension_numbers(x.shape, w.shape, DN)
    pointwise = jax.make_jaxpr(lambda x, w: cpu_conv_general_dilated(x, w, (1, 1), ((0, 0), (0, 0)), None, None, dn))(x, w)
    strided = jax.make_jaxpr(lambda x, w: cpu_conv_general_dilated(x, w, (2, 2), ((0, 0), (0, 0)), None, None, dn))(x, w)
    assert "dot_general" in str(pointwise) and "conv_general_dilated" not in str(pointwise)
    assert "conv_general_dilated" in str(strided)


@pytest.mark.parametrize("path, cpu", [("cpu", True), ("xla", False), ("auto", jax.default_backend() == "cpu")])
def test_conv_path_setting(path, cpu):
    assert use_cpu_path(path) is cpu
    assert conv_function(path) is (cpu_conv_general_dilated if cpu else lax.conv_general_dilated)


def test_bad_conv_path_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="conv_path 'gpu'"):
        use_cpu_path("gpu")
    with pytest.raises(JaxposeInputError, match="conv_path"):
        load_config(None, ["model.conv_path=gpu"])
    assert build_hrnet(load_config(None, ["model.conv_path=xla"]).model, 3).conv_path == "xla"


# A whole train step on both paths (a minute of compiles): -m slow. The default run checks the
# cpu path layer by layer above (values and gradients against XLA's convs).
@pytest.mark.slow
@pytest.mark.parametrize("head", ["quarter", "concat"])
def test_hrnet_train_gradients_equal_on_both_paths(head):
    """Loss, parameter gradients and BN statistics of a train-mode step, float64."""
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 64, 64, 1)))
    models = {p: hrnet_small(n_out=3, width=8, head=head, dtype=jnp.float64, conv_path=p) for p in ("xla", "cpu")}
    variables = jax.tree.map(lambda v: v.astype(jnp.float64), init_variables(models["xla"], x.shape, seed=0, scheme="he"))

    def step(model):
        def loss(params):
            out, upd = model.apply({**variables, "params": params}, x, train=True, mutable=["batch_stats"])
            return jnp.mean(jnp.tanh(out) ** 2), upd["batch_stats"]

        return jax.value_and_grad(loss, has_aux=True)(variables["params"])

    (l_xla, bs_xla), g_xla = step(models["xla"])
    (l_cpu, bs_cpu), g_cpu = step(models["cpu"])
    np.testing.assert_allclose(l_cpu, l_xla, rtol=1e-12)
    for a, b in zip(jax.tree.leaves((g_cpu, bs_cpu)), jax.tree.leaves((g_xla, bs_xla))):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kernel", [3, 4])
@pytest.mark.parametrize("shape", [(2, 5, 7, 3), (1, 8, 8, 4)])
def test_subpixel_up2_and_its_gradients_equal_the_transposed_conv(kernel, shape):
    rng = np.random.default_rng(kernel)
    x = jnp.asarray(rng.normal(size=shape))
    w = jnp.asarray(rng.normal(size=(kernel, kernel, shape[-1], 5)))
    target = jnp.asarray(rng.normal(size=(shape[0], 2 * shape[1], 2 * shape[2], 5)))

    def loss(subpixel, x, w):
        return jnp.sum(jnp.sin(conv_transpose_up2(x, w, subpixel)) * target)

    # Jitted: op by op, the two gradients were ~140 compilations of single operations.
    ref = jax.jit(jax.value_and_grad(lambda x, w: loss(False, x, w), argnums=(0, 1)))(x, w)
    got = jax.jit(jax.value_and_grad(lambda x, w: loss(True, x, w), argnums=(0, 1)))(x, w)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert "lhs_dilation=(1, 1)" in str(jax.make_jaxpr(lambda x: conv_transpose_up2(x, w, True))(x))


def test_up2_layer_has_flax_conv_transposes_parameters():
    """Checkpoints of either path load in the other: the parameters (and their initial
    values) are flax nn.ConvTranspose's."""
    x = jnp.ones((1, 4, 4, 3))
    ours = ConvTranspose(5, 4, path="subpixel").init(jax.random.key(0), x)
    flax_own = nn.ConvTranspose(5, (4, 4), (2, 2), padding=((2, 2), (2, 2))).init(jax.random.key(0), x)
    assert jax.tree.map(jnp.shape, ours) == jax.tree.map(jnp.shape, flax_own)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(flax_own)):
        np.testing.assert_array_equal(a, b)
    # The xla path is flax's own computation (HRNet passes its dtype to both).
    np.testing.assert_array_equal(ConvTranspose(5, 4, path="xla").apply(flax_own, x), nn.ConvTranspose(
        5, (4, 4), (2, 2), padding=((2, 2), (2, 2)), dtype=jnp.float32).apply(flax_own, x))


@pytest.mark.parametrize("path, subpixel", [("subpixel", True), ("xla", False), ("auto", jax.default_backend() == "cpu")])
def test_up2_path_setting(path, subpixel):
    assert use_subpixel(path) is subpixel
    model = build_hrnet(load_config(None, ["model.head=concat", "model.upsample=1", f"model.up2_path={path}"]).model, 3)
    assert model.up2_path == path


def test_bad_up2_path_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="up2_path 'gpu'"):
        use_subpixel("gpu")
    with pytest.raises(JaxposeInputError, match="up2_path"):
        load_config(None, ["model.up2_path=gpu"])


@pytest.mark.parametrize("first", [0.5, np.nan, -np.inf])
def test_stored_is_the_identity_in_value_and_gradient(first):
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, 4, 5))).at[0, 0, 0].set(first)
    np.testing.assert_array_equal(jax.jit(stored)(x), x)  # NaN and inf pass through unchanged
    np.testing.assert_array_equal(jax.vmap(stored)(x), x)
    g = jax.grad(lambda x: jnp.sum(jnp.where(jnp.isfinite(x), jnp.sin(stored(x)), 0.0)))(x)
    np.testing.assert_array_equal(g, jax.grad(lambda x: jnp.sum(jnp.where(jnp.isfinite(x), jnp.sin(x), 0.0)))(x))


def test_stored_survives_xla_simplification():
    """The reason it exists: in the optimised program the value is a loop's result, which
    XLA's fusion cannot recompute inside its consumers (an optimization_barrier is gone)."""
    f = lambda x: jnp.sum(jnp.maximum(stored(x + 1.0), 0.0) * 2.0)  # noqa: E731
    assert " while(" in jax.jit(f).lower(jnp.ones((4, 8))).compile().as_text()
    g = lambda x: jnp.sum(jnp.maximum(lax.optimization_barrier(x + 1.0), 0.0) * 2.0)  # noqa: E731
    assert "opt-barrier" not in jax.jit(g).lower(jnp.ones((4, 8))).compile().as_text()


@pytest.mark.parametrize("block", ["basic", "bottleneck"])
def test_stored_block_outputs_train_the_same(block):
    """Three residual blocks in train mode, float64: the loss, every parameter gradient and the
    batch statistics with stored outputs equal XLA's fused ones."""
    x = jnp.asarray(np.random.default_rng(3).uniform(size=(2, 8, 8, 8)))

    class Chain(nn.Module):
        outputs: str

        @nn.compact
        def __call__(self, x, train):
            for _ in range(3):
                if block == "basic":
                    x = BasicBlock(8, dtype=jnp.float64, block_outputs=self.outputs)(x, train)
                else:
                    x = Bottleneck(2, dtype=jnp.float64, block_outputs=self.outputs)(x, train)
            return x

    variables = Chain("fused").init(jax.random.key(0), x, train=False)
    results = []
    for outputs in ("stored", "fused"):
        def loss(params, outputs=outputs):
            out, upd = Chain(outputs).apply({**variables, "params": params}, x, train=True, mutable=["batch_stats"])
            return jnp.mean(jnp.tanh(out) ** 2), upd["batch_stats"]

        results.append(jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"]))
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1])):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mode, on", [("stored", True), ("fused", False), ("auto", jax.default_backend() == "cpu")])
def test_block_outputs_setting(mode, on):
    assert use_stored(mode) is on
    model = build_hrnet(load_config(None, [f"model.block_outputs={mode}"]).model, 3)
    assert model.block_outputs == mode
    # The same parameter tree either way, so checkpoints load under both.
    shapes = {m: jax.eval_shape(lambda: init_variables(hrnet_small(3, block_outputs=m), (1, 32, 32, 1), seed=0))
              for m in ("stored", "fused")}
    assert jax.tree.structure(shapes["stored"]) == jax.tree.structure(shapes["fused"])


def test_bad_block_outputs_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="block_outputs 'gpu'"):
        use_stored("gpu")
    with pytest.raises(JaxposeInputError, match="block_outputs"):
        load_config(None, ["model.block_outputs=gpu"])
