"""SA-LMPE over several devices (jaxpose.pose.sharded, refine --devices) gives the one-device poses.

The device count is fixed when JAX starts, so the runs are in a subprocess with four host
devices: the refine CLI on one device and on four (6 images: padded to 8), then
`salmpe_sharded` on four.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from experiments.bench_refine import make_fold
from jaxpose.errors import JaxposeInputError
from jaxpose.pose.sharded import refine_mesh

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    from experiments import refine
    corr, out = sys.argv[1], sys.argv[2]
    for n in (1, 4):
        assert refine.main(["--input", corr, "--output", f"{out}/d{n}.npz", "--devices", str(n)]) == 0
    # The API on four devices, from the CLI's initial poses, float64 then float32 landmarks.
    import numpy as np
    from jaxpose.geometry import Camera
    from jaxpose.pose import Correspondences, RefineConfig, salmpe
    from jaxpose.pose.sharded import refine_mesh, salmpe_sharded, sharded_salmpe_jit
    d, r = np.load(corr), np.load(f"{out}/d1.npz")
    make = lambda dtype: Correspondences.create(*(np.asarray(a, dtype) for a in (d["points2d"], d["points3d"])), Camera.speed(),
                                                *(np.asarray(a, dtype) for a in (r["q_init"], r["t_init"], d["confidence"])))
    sharded = {str(dt): salmpe_sharded(make(dt), devices=4) for dt in ("float64", "float32")}
    one = salmpe(make("float64"))
    np.savez(f"{out}/api.npz", signatures=sharded_salmpe_jit(RefineConfig(), refine_mesh(4))._cache_size(), q1=one.q, t1=one.t,
             **{f"{k}_{dt}": np.asarray(getattr(res, k)) for dt, res in sharded.items() for k in ("q", "t")})
    print(json.dumps({"devices": len(jax.devices())}))
    """
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sharded")
    fold = make_fold(6, seed=3)
    np.savez(tmp / "corr.npz", **{k: fold[k] for k in ("points2d", "points3d", "K", "confidence")})
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp / "corr.npz"), str(tmp)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["devices"] == 4
    return {n: dict(np.load(tmp / f"d{n}.npz")) for n in (1, 4)} | {"api": dict(np.load(tmp / "api.npz"))}


@pytest.mark.parametrize("devices", [4])  # 6 images: padded to 8 on four devices
def test_sharded_equals_one_device(runs, devices):
    one, many = runs[1], runs[devices]
    assert {k: v.shape for k, v in many.items()} == {k: v.shape for k, v in one.items()}
    np.testing.assert_array_equal(many["inliers"], one["inliers"])
    np.testing.assert_array_equal(many["lm_converged"], one["lm_converged"])
    np.testing.assert_array_equal(many["valid"], one["valid"])
    # Not bit-equal: XLA's code for another batch shape rounds differently (on one device, a
    # batch's first images refined alone differ by ~1e-10 as well).
    for key in ("q", "t", "pose_std"):
        np.testing.assert_allclose(many[key], one[key], rtol=1e-7, atol=1e-9)
    assert not np.array_equal(one["q"], one["q_init"])  # the refinement moved the poses


def test_salmpe_sharded_refines_float32_landmarks_with_the_float64_compilation(runs):
    """`salmpe_sharded` casts to pose.dtype before its jit: one traced signature for both
    dtypes, float64 results, and the one-device poses."""
    api = runs["api"]
    assert int(api["signatures"]) == 1
    for dtype in ("float64", "float32"):
        assert api[f"q_{dtype}"].dtype == api[f"t_{dtype}"].dtype == np.float64
        assert api[f"q_{dtype}"].shape == api["q1"].shape  # without the padding
    np.testing.assert_allclose(api["q_float64"], api["q1"], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(api["t_float64"], api["t1"], rtol=1e-7, atol=1e-9)
    # Inputs rounded to float32 (~1e-4 px at these coordinates): the same poses to ~1e-5.
    np.testing.assert_allclose(api["q_float32"], api["q_float64"], atol=1e-5)
    np.testing.assert_allclose(api["t_float32"], api["t_float64"], rtol=1e-5)


def test_more_devices_than_present_is_an_error():
    with pytest.raises(JaxposeInputError, match="--devices 9: this process has"):
        refine_mesh(9)
