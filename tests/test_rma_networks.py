"""RMA network shapes and the properties the phases rely on (report 4.3.5)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jax_kernels.rma.networks import NUM_OBJECT_IDS, Adapter, EnvEncoder, ProprioCNN


def test_encoder_embeds_ids_and_reads_the_continuous_part():
    enc = EnvEncoder(latent_size=8)
    priv = jnp.array([[3.0, 0.0, 1, 0, 0, 0, 1.0, 1.0, 1.0, 0.0, 0.0], [4.0, 0.0, 1, 0, 0, 0, 1.0, 1.0, 1.0, 0.0, 0.0]])
    params = enc.init(jax.random.PRNGKey(0), priv)
    z = enc.apply(params, priv)
    assert z.shape == (2, 8) and np.all(np.isfinite(np.asarray(z)))
    table = params["params"]["object_embedding"]["embedding"]
    assert table.shape == (NUM_OBJECT_IDS, 32)
    # Only the object id differs: a different embedding row makes a different z.
    assert not np.allclose(np.asarray(z[0]), np.asarray(z[1]))
    # Gradients reach the embedding row of the object seen, and no other.
    grads = jax.grad(lambda p: enc.apply(p, priv[:1]).sum())(params)
    g = np.abs(np.asarray(grads["params"]["object_embedding"]["embedding"])).sum(axis=1)
    assert g[3] > 0 and np.count_nonzero(g) == 1


def test_proprio_cnn_shrinks_50_steps_to_2():
    net = ProprioCNN()
    hist = jnp.ones((3, 50, 72))
    params = net.init(jax.random.PRNGKey(0), hist)
    out = net.apply(params, hist)
    assert out.shape == (3, 2 * 64)


def test_adapter_with_both_wrist_depth_images():
    net = Adapter(latent_size=8, use_depth=True)
    hist = jax.random.normal(jax.random.PRNGKey(1), (4, 50, 72))
    depth = jax.random.uniform(jax.random.PRNGKey(2), (4, 2, 32, 32))
    variables = net.init(jax.random.PRNGKey(0), hist, depth)
    z_hat, updates = net.apply(variables, hist, depth, train=True, mutable=["batch_stats"])
    assert z_hat.shape == (4, 8)
    assert "batch_stats" in updates
    # Evaluation mode uses running statistics and needs no mutable state.
    z_eval = net.apply(variables, hist, depth)
    assert z_eval.shape == (4, 8) and np.all(np.isfinite(np.asarray(z_eval)))
    # The depth images matter: changing them changes z_hat.
    z_other = net.apply(variables, hist, 1.0 - depth)
    assert not np.allclose(np.asarray(z_eval), np.asarray(z_other))
