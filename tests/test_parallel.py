"""dexjax.parallel on several simulated CPU devices gives the same results as one device.

XLA_FLAGS must be set before JAX starts, so each case runs in a fresh Python process."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from dexjax import parallel

    def item(key, scale):
        # a little 'training run' per item: 20 steps of noisy gradient descent on a quadratic
        def body(c, k):
            w = c - 0.1 * (2 * (c - scale)) + 0.01 * jax.random.normal(k, c.shape)
            return w, jnp.sum(w)
        w, trace = jax.lax.scan(body, jnp.zeros(3), jax.random.split(key, 20))
        return {"w": w, "trace": trace}

    keys = np.asarray(parallel.split_keys(jax.random.PRNGKey(0), 7))
    scales = np.linspace(0.0, 1.0, 7, dtype=np.float32)
    out = parallel.map_sharded(item, (keys, scales))
    shared = parallel.map_sharded(lambda w, k, x: item(k, x * w), (keys, scales),
                                  shared_args=(np.float32(2.0),))
    print(json.dumps({"devices": jax.device_count(), "w": out["w"].tolist(),
                      "trace": out["trace"].tolist(),
                      "shared_w": shared["w"].tolist()}))
    """
)


def _run(script: str, devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def one_and_four():
    return _run(SCRIPT, 1), _run(SCRIPT, 4)


def test_map_sharded_uses_every_device_and_matches_one_device(one_and_four):
    one, four = one_and_four
    assert one["devices"] == 1 and four["devices"] == 4
    # 7 items over 4 devices: padded to 8, padding removed
    assert np.asarray(four["w"]).shape == (7, 3)
    np.testing.assert_allclose(four["w"], one["w"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(four["trace"], one["trace"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(four["shared_w"], one["shared_w"], rtol=1e-6, atol=1e-6)
    # the shared argument really entered: scale 2x moves the optimum of every item but the first
    assert not np.allclose(np.asarray(one["shared_w"])[1:], np.asarray(one["w"])[1:], atol=1e-2)


def test_map_sharded_matches_a_python_loop():
    import jax
    import jax.numpy as jnp

    from dexjax import parallel

    def item(x, y):
        return jnp.tanh(x) * y

    xs = np.arange(5, dtype=np.float32)
    ys = np.arange(5, dtype=np.float32) + 1
    out = parallel.map_sharded(item, (xs, ys))
    np.testing.assert_allclose(out, [float(item(x, y)) for x, y in zip(xs, ys)], rtol=1e-6)
    with pytest.raises(ValueError, match="leading size"):
        parallel.map_sharded(item, (xs, ys[:3]))
    assert jax.device_count() >= 1


SWEEP_SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys, tempfile
    from pathlib import Path
    sys.path[:0] = [sys.argv[1], sys.argv[1] + "/../experiments"]
    import jax, numpy as np
    from test_vae import TINY, write_smooth_prior
    from dexjax.train.vae_config import TrainConfig
    from dexjax.train.vae_data import make_data
    import vae_sweep

    prior = write_smooth_prior(Path(tempfile.mkdtemp()) / "prior", num_seq=8, length=60)
    cfg = dataclasses.replace(TINY, hidden=8, mlp=(8,), latent_dim=3, chunk_len=6)
    tcfg = TrainConfig(steps=20, batch_size=16, lr=5e-3, warmup_steps=2, log_every=10,
                       eval_every=10, max_val_windows=32)
    metrics, _ = vae_sweep.train_seeds(cfg, tcfg, make_data(str(prior), 6), (0, 1, 2))
    print(json.dumps({"devices": jax.device_count(),
                      "val_recon": np.asarray(metrics["val"]["val_recon"]).tolist()}))
    """
)


def _run_file(script: str, devices: int, *argv: str) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    res = subprocess.run([sys.executable, "-c", script, *argv], env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


# slow (85 s on a 2-core CPU): the sharding itself is checked by test_map_sharded_uses_every_device_and_matches_one_device
@pytest.mark.slow
def test_sharded_vae_sweep_matches_one_device():
    """Three seeds of one sweep cell on 1 and on 2 simulated devices (padded to 4): the same
    validation errors."""
    tests_dir = str(os.path.dirname(os.path.abspath(__file__)))
    one = _run_file(SWEEP_SCRIPT, 1, tests_dir)
    two = _run_file(SWEEP_SCRIPT, 2, tests_dir)
    assert (one["devices"], two["devices"]) == (1, 2)
    np.testing.assert_allclose(two["val_recon"], one["val_recon"], rtol=1e-5, atol=1e-6)


EVAL_SCRIPT = textwrap.dedent(
    """
    import json, sys
    sys.path.insert(0, sys.argv[1] + "/../benchmarks")
    import jax, numpy as np
    from bench_evaluate import build_policy
    from dexjax.evaluate.backends import EvalConfig, evaluate_mjx
    from dexjax.sim.task import EnvConfig

    rows = evaluate_mjx(build_policy("latent", False), EnvConfig(),
                        EvalConfig(episodes=5, noise=1.0, backend="mjx", num_steps=6, batch=8))
    print(json.dumps({"devices": jax.device_count(),
                      "dist": [r["final_dist_m"] for r in rows]}))
    """
)


@pytest.mark.slow
def test_sharded_mjx_evaluation_matches_one_device():
    """Five noisy MJX episodes with a random policy on 1 and on 4 simulated devices: the same
    final distances (float32 rounding aside)."""
    tests_dir = str(os.path.dirname(os.path.abspath(__file__)))
    one = _run_file(EVAL_SCRIPT, 1, tests_dir)
    four = _run_file(EVAL_SCRIPT, 4, tests_dir)
    assert (one["devices"], four["devices"]) == (1, 4)
    np.testing.assert_allclose(four["dist"], one["dist"], atol=1e-5)
