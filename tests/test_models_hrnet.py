"""HRNet topology against the official parameter counts, shapes, gradients, PyTorch parity."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.models import hrnet_small, init_variables
from jaxpose.models.conv import ConvTranspose
from jaxpose.models.hrnet import ConvBN, HRNet


def _n_params(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


@pytest.mark.parametrize("width, millions", [(32, 28.5), (48, 63.6)])
def test_parameter_count_matches_official(width, millions):
    # Official pose_hrnet (RGB input, 17 COCO joints); BN running statistics are not parameters.
    model = HRNet(n_out=17, width=width, head="quarter")
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 256, 192, 3), jnp.float32)))
    assert set(shapes) == {"params", "batch_stats"}
    assert round(_n_params(shapes["params"]) / 1e6, 1) == millions



def test_full_head_is_the_authors():
    # The paper's W32 for 11 landmarks: 1x1 conv 32->32, transposed convs 3x3 32->16 and 16->11,
    # all with bias: 28,542,827 parameters with RGB input, whose first conv has 2 x 9 x 64 more
    # weights than jaxpose's grayscale one.
    model = HRNet(n_out=11, width=32, head="full")
    params = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 64, 64, 1))))["params"]
    assert _n_params(params) == 28_541_675
    assert params["ConvBN_0"]["Conv_0"]["kernel"].shape == (3, 3, 1, 64)
    assert _n_params(params) + 2 * 9 * 64 == 28_542_827
    head = {k: {n: v.shape for n, v in params[k].items()} for k in params if k.startswith(("Conv_", "ConvTranspose_"))}
    assert head == {
        "Conv_0": {"kernel": (1, 1, 32, 32), "bias": (32,)},
        "ConvTranspose_0": {"kernel": (3, 3, 32, 16), "bias": (16,)},
        "ConvTranspose_1": {"kernel": (3, 3, 16, 11), "bias": (11,)},
    }


def _pytorch_conv_transpose(x, weight, output_padding):
    """PyTorch's ConvTranspose2d(stride 2, padding 1) by its definition: input pixel i adds
    weight[..., k] to output pixel 2i - 1 + k. x (h, w, cin), weight (cin, cout, k, k)."""
    h, w, _ = x.shape
    k = weight.shape[-1]
    side = lambda n: (n - 1) * 2 - 2 + k + output_padding
    out = np.zeros((side(h), side(w), weight.shape[1]))
    for i, j, ky, kx in np.ndindex(h, w, k, k):
        oy, ox = 2 * i - 1 + ky, 2 * j - 1 + kx
        if 0 <= oy < out.shape[0] and 0 <= ox < out.shape[1]:
            out[oy, ox] += x[i, j] @ weight[:, :, ky, kx]
    return out


@pytest.mark.parametrize("path", ["xla", "subpixel"])
@pytest.mark.parametrize("kernel", [3, 4])  # the full head's, the upsample option's
def test_up2_is_pytorch_conv_transpose(kernel, path):
    layer = ConvTranspose(3, kernel, path=path)
    x = jax.random.normal(jax.random.key(0), (1, 5, 6, 2))
    v = layer.init(jax.random.key(1), x)
    y = np.asarray(layer.apply(v, x))[0] - np.asarray(v["params"]["bias"])
    weight = np.asarray(v["params"]["kernel"])[::-1, ::-1].transpose(2, 3, 0, 1)  # PyTorch's layout
    expected = _pytorch_conv_transpose(np.asarray(x[0]), weight, output_padding=4 - kernel)
    assert y.shape == expected.shape == (10, 12, 3)  # exactly twice the input side
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("path", ["xla", "subpixel"])
@pytest.mark.parametrize("i", [0, 3, 7])
def test_full_head_upsampling_keeps_a_point_at_twice_its_index(i, path):
    # Input pixel i spreads over output pixels 2i - 1 .. 2i + 1 (clipped at the border), its
    # centre tap on 2i: the alignment of the stride-2 convs (output j reads input 2j), so the
    # two transposed convs map 1/4-resolution pixel j back to input pixel 4j.
    layer = ConvTranspose(1, 3, path=path)
    x = jnp.zeros((1, 8, 8, 1)).at[0, i, i, 0].set(1.0)
    apply = lambda kernel: layer.apply({"params": {"kernel": kernel, "bias": jnp.zeros(1)}}, x)[0, :, :, 0]
    ones = apply(jnp.ones((3, 3, 1, 1)))
    centre = apply(jnp.zeros((3, 3, 1, 1)).at[1, 1].set(1.0))
    assert ones.shape == (16, 16)
    rows = np.flatnonzero(np.asarray(ones).any(axis=1))
    assert list(rows) == [r for r in (2 * i - 1, 2 * i, 2 * i + 1) if r >= 0]
    assert np.argwhere(np.asarray(centre)).tolist() == [[2 * i, 2 * i]]


@pytest.mark.parametrize("stem", [16, 32])
def test_stem_channels_change_only_the_stem_and_stage1_inputs(stem):
    # Stem conv 3x3x1xc + BN, conv 3x3xcxc + BN, then the first bottleneck reads c channels:
    # its 1x1 reduce to planes, and a 1x1 downsample + BN to 4 planes unless c is already that.
    def count(c):
        model = hrnet_small(n_out=5, width=8, stem_channels=c)
        return _n_params(jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 64, 64, 1))))["params"])

    planes = 16  # hrnet_small's stage1_planes

    def stem_params(c):
        downsample = 0 if c == 4 * planes else c * 4 * planes + 2 * 4 * planes
        return 9 * c + 2 * c + 9 * c * c + 2 * c + c * planes + downsample

    assert count(64) - count(stem) == stem_params(64) - stem_params(stem)


@pytest.mark.parametrize("extra", [1, 3])
def test_lowest_branch_blocks_add_blocks_to_the_last_stage_lowest_branch_only(extra):
    # Each extra block is two 3x3 convs + BN at the lowest branch's channels (width * 2**3 in
    # the four-branch net); every parameter of the plain net keeps its name and shape, so
    # lowest_branch_blocks 0 loads the checkpoints of before.
    def params(n):
        model = hrnet_small(n_out=5, width=8, lowest_branch_blocks=n)
        return jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 64, 64, 1))))["params"]

    plain, more = params(0), params(extra)
    c = 8 * 2**3
    assert _n_params(more) - _n_params(plain) == extra * 2 * (9 * c * c + 2 * c)
    flat = lambda tree: {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(tree)}
    plain_flat, more_flat = flat(plain), flat(more)
    assert all(more_flat[k] == v for k, v in plain_flat.items())
    # hrnet_small's three stage modules are HRModule_0..2: the new blocks are all in the last.
    assert {k.split("]")[0] for k in set(more_flat) - set(plain_flat)} == {"['HRModule_2'"}


def test_lowest_branch_blocks_is_checked():
    from jaxpose.errors import JaxposeInputError
    from jaxpose.train.config import ModelConfig

    with pytest.raises(JaxposeInputError, match="lowest_branch_blocks"):
        ModelConfig(lowest_branch_blocks=-1)

# The full and concat heads are tested on a two-stage net: the stages are covered by
# "quarter", and each distinct network costs a compilation.
TWO_STAGES = dict(head_channels=8, stage_modules=(1,), stage_blocks=(1,))
SMALL = {
    "quarter": dict(head="quarter"),
    "full": dict(head="full", **TWO_STAGES),
    "concat": dict(head="concat", **TWO_STAGES),
    "concat_up1": dict(head="concat", upsample=1, **TWO_STAGES),
}


@pytest.fixture(scope="module")
def small():
    """Per head: the model, its variables, and a jitted (output, gradients) of a random projection."""
    x = jax.random.uniform(jax.random.key(1), (2, 64, 64, 1), jnp.float32)
    out = {}
    for head, kwargs in SMALL.items():
        model = hrnet_small(n_out=5, width=8, **kwargs)
        variables = init_variables(model, x.shape, seed=0)

        def loss(params, model=model, variables=variables):
            y, _ = model.apply({**variables, "params": params}, x, train=True, mutable=["batch_stats"])
            w = jax.random.normal(jax.random.key(2), y.shape, y.dtype)
            return jnp.sum(y * w), y

        grads, y = jax.jit(jax.grad(loss, has_aux=True))(variables["params"])
        out[head] = (model, variables, y, grads)
    return x, out


@pytest.mark.parametrize("head, side", [("quarter", 16), ("full", 64), ("concat", 16), ("concat_up1", 32)])
def test_output_shapes(small, head, side):
    y = small[1][head][2]
    assert y.shape == (2, side, side, 5) and y.dtype == jnp.float32


def test_input_not_multiple_of_32_is_an_error(small):
    x, models = small
    model, variables = models["quarter"][:2]
    with pytest.raises(ValueError, match="multiple of 32"):
        model.apply(variables, x[:, :48])


@pytest.mark.parametrize("head, upsample", [("full", 1), ("concat", -1)])
def test_bad_upsample_is_an_error(head, upsample):
    model = hrnet_small(n_out=5, head=head, upsample=upsample)
    with pytest.raises(ValueError, match="upsample"):
        jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, 1)))


@pytest.mark.parametrize("head", list(SMALL))
def test_gradients_reach_every_parameter(small, head):
    grads = small[1][head][3]
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(p) for p, g in flat if not np.any(np.abs(np.asarray(g)) > 0)]
    assert not dead and len(flat) > 40


def test_official_initialisation(small):
    model, v = small[1]["quarter"][:2]
    again = init_variables(model, (2, 64, 64, 1), seed=0)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), v, again))
    kernels = np.concatenate([np.ravel(k) for k in jax.tree.leaves(v["params"]) if k.ndim == 4])
    assert abs(kernels.std() - 1e-3) < 1e-4
    assert all(float(jnp.abs(m).max()) == 0 for m in jax.tree.leaves(v["batch_stats"])[::2])


def test_he_initialisation_scales_kernels_by_fan_in(small):
    model = small[1]["quarter"][0]
    v = init_variables(model, (2, 64, 64, 1), seed=0, scheme="he")
    kernels = [k for k in jax.tree.leaves(v["params"]) if k.ndim == 4]
    big = [k for k in kernels if k.size >= 4096]  # enough samples for a 5% std check
    assert big and all(abs(float(k.std()) / np.sqrt(2 / np.prod(k.shape[:-1])) - 1) < 0.05 for k in big)
    with pytest.raises(ValueError, match="official"):
        init_variables(model, (2, 64, 64, 1), seed=0, scheme="xavier")


def test_stride2_conv_pads_symmetrically_like_pytorch():
    # A centre-tap kernel: with PyTorch padding (1, 1) output (1, 1) is input (2, 2); flax's
    # "SAME" pads (0, 1) on an even input and would read input (3, 3) there instead.
    layer = ConvBN(1, stride=2, relu=False)
    x = jnp.zeros((1, 8, 8, 1), jnp.float32).at[0, 2, 2, 0].set(1.0)
    v = layer.init(jax.random.key(0), x, train=False)
    kernel = jnp.zeros((3, 3, 1, 1), jnp.float32).at[1, 1].set(1.0)
    v = {**v, "params": {**v["params"], "Conv_0": {"kernel": kernel}}}
    y = layer.apply(v, x, train=False)
    assert y.shape == (1, 4, 4, 1)
    assert float(y[0, 1, 1, 0]) == pytest.approx(1 / math.sqrt(1 + 1e-5), rel=1e-6)
    assert float(jnp.abs(y).sum()) == pytest.approx(float(y[0, 1, 1, 0]))


def test_batchnorm_update_matches_pytorch_momentum_and_epsilon():
    layer = ConvBN(3, kernel=1, relu=False)
    x = jax.random.normal(jax.random.key(0), (4, 5, 5, 3), jnp.float32) * 2 + 1
    v = layer.init(jax.random.key(1), x, train=False)
    assert "bias" not in v["params"]["Conv_0"]
    y, updates = layer.apply(v, x, train=True, mutable=["batch_stats"])
    z = np.asarray(x @ v["params"]["Conv_0"]["kernel"][0, 0])
    stats = updates["batch_stats"]["BatchNorm_0"]
    # PyTorch momentum 0.1: running = 0.9 running + 0.1 batch (from mean 0, var 1).
    np.testing.assert_allclose(stats["mean"], 0.1 * z.mean(axis=(0, 1, 2)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["var"], 0.9 + 0.1 * z.var(axis=(0, 1, 2)), rtol=1e-5)
    expected = (z - z.mean(axis=(0, 1, 2))) / np.sqrt(z.var(axis=(0, 1, 2)) + 1e-5)
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4)
