"""models.attention's splash path (Pallas splash attention, TPU) in interpret mode on the CPU against the einsum
attention: key padding mask, both lengths padded to the kernel's block, grouped key/value heads, and gradients.
That the kernel also compiles for a real TPU target is in docs/benchmarks.md (the v5p plans), not tested here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvlad_jax.models.attention import attention, splash_attention


@pytest.mark.slow  # the Pallas interpreter: ~40 s of CPU for forward + backward at these tiny shapes
def test_splash_matches_the_einsum_attention_and_its_gradients():
  b, lq, lk, h, kv_h, d = 2, 100, 120, 2, 1, 64
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=(b, n, heads, d)), jnp.float32)
             for n, heads in ((lq, h), (lk, kv_h), (lk, kv_h)))
  mask = jnp.asarray(np.arange(lk)[None] < np.array([[lk], [lk - 37]]))  # the second example: 37 keys masked
  cotangent = jnp.asarray(rng.normal(size=(b, lq, h, d)), jnp.float32)

  def run(fn):
    out, vjp = jax.vjp(fn, q, k, v)
    return (out, *vjp(cotangent))

  ours = run(lambda q, k, v: splash_attention(q, k, v, mask, interpret=True))
  ref = run(lambda q, k, v: attention(q, k, v, mask, kind="xla", query_chunk=0))
  for name, got, want in zip(("output", "dq", "dk", "dv"), ours, ref):
    assert got.shape == want.shape and got.dtype == want.dtype, name
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4, rtol=1e-4, err_msg=name)
