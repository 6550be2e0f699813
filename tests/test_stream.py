"""Streaming from poses (`jsoft.stream_init` / `jsoft.stream_step`) against the offline path.

The causal descriptor cannot see the next frame, so its derivative terms are backward differences where
`jsoft.descriptor` takes central ones: `causal_step`'s docstring says which terms and frames differ.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsoft
from jsoft.bench.model import TINY, build_model, synthetic_walk
from jsoft.body.toy import toy_body
from jsoft.models import descriptor, pose_ae

T = 12


@pytest.fixture(scope="module")
def setup():
    body = toy_body()
    params = build_model(body, TINY)
    walks = [synthetic_walk(body.num_joints, T, seed=s) for s in range(2)]
    theta = jnp.asarray(np.stack([w[0] for w in walks]))
    trans = jnp.asarray(np.stack([w[1] for w in walks]))
    beta = jnp.asarray(np.random.default_rng(0).normal(size=(2, body.num_betas)), jnp.float32)
    return params, theta, trans, beta


def _causal(pose_params, theta, trans, raw_theta=False):
    """gamma (N, T, D) of `causal_step` run frame by frame over theta (N, T, K, 3)."""
    size = 9 * (theta.shape[-2] - 1) if raw_theta else pose_ae.latent_size(pose_params)
    carry, out = descriptor.causal_init(size, theta.shape[:1]), []
    for t in range(theta.shape[1]):
        carry, g = descriptor.causal_step(pose_params, carry, theta[:, t], trans[:, t], 60.0, raw_theta=raw_theta)
        out.append(g)
    return np.stack(out, 1)


@pytest.mark.parametrize("raw_theta", [False, True])
def test_causal_descriptor_is_the_offline_one_of_the_frames_so_far(setup, raw_theta):
    params, theta, trans, _ = setup
    pose = params["pose_ae"]
    causal = _causal(pose, theta, trans, raw_theta)
    offline = np.asarray(descriptor.descriptor(pose, theta, trans, 60.0, raw_theta=raw_theta))
    n = descriptor.pose_size(offline.shape[-1])
    acc = slice(2 * n, 3 * n)
    # theta_bar and the up vector need no neighbouring frame: the same at every frame.
    np.testing.assert_allclose(causal[..., :n], offline[..., :n], atol=1e-5)
    np.testing.assert_allclose(causal[..., -3:], offline[..., -3:], atol=1e-5)
    # From t = 2 on: the last frame of the offline descriptor on frames 0..t, but the pose acceleration is
    # the second backward difference (twice the offline last frame's).
    for t in range(2, T):
        last = np.asarray(descriptor.descriptor(pose, theta[:, :t + 1], trans[:, :t + 1], 60.0,
                                                raw_theta=raw_theta))[:, -1]
        np.testing.assert_allclose(np.delete(causal[:, t], np.r_[acc], -1), np.delete(last, np.r_[acc], -1),
                                   rtol=1e-4, atol=1e-3)
        second = (causal[:, t, n:2 * n] - causal[:, t - 1, n:2 * n]) * 60.0
        np.testing.assert_allclose(causal[:, t, acc], second, rtol=1e-4, atol=1e-2)
    # The frames before the first repeat it: no derivative at t = 0, no acceleration at t = 1.
    assert np.all(causal[:, 0, n:-3] == 0)
    assert np.all(causal[:, 1, acc] == 0) and np.all(causal[:, 1, -9:-6] == 0)
    last = np.asarray(descriptor.descriptor(pose, theta[:, :2], trans[:, :2], 60.0, raw_theta=raw_theta))[:, -1]
    np.testing.assert_allclose(causal[:, 1, n:2 * n], last[:, n:2 * n], rtol=1e-4, atol=1e-3)
    # ... which is what the offline descriptor of one frame says.
    first = np.asarray(descriptor.descriptor(pose, theta[:, :1], trans[:, :1], 60.0, raw_theta=raw_theta))[:, 0]
    np.testing.assert_allclose(causal[:, 0], first, atol=1e-5)


def test_stream_step_is_step_on_the_causal_descriptor(setup):
    params, theta, trans, beta = setup
    frame = jax.jit(jsoft.stream_step)
    carry, out = jsoft.stream_init(params, (2,)), []
    for t in range(T):
        carry, off = frame(params, carry, theta[:, t], trans[:, t], beta)
        out.append(off)
    gamma = _causal(params["pose_ae"], theta, trans)
    ref = np.asarray(jsoft.apply(params, jnp.asarray(gamma), beta))
    np.testing.assert_allclose(np.stack(out, 1), ref, atol=1e-5)
    # Not the offline path (central differences): the causal difference reaches the offsets.
    offline = np.asarray(jsoft.apply(params, jsoft.descriptor(params, theta, trans), beta))
    assert np.abs(ref - offline).max() > 1e-4


def test_compiled_stream_gives_the_same_numbers(setup):
    params, theta, trans, beta = setup
    fast = jsoft.for_inference(params)
    frame, plain = jsoft.compile_stream(fast, donate_carry=True), jax.jit(jsoft.stream_step)
    a, b = jsoft.stream_init(fast, (2,)), jsoft.stream_init(fast, (2,))
    for t in range(5):
        a, off_a = frame(a, theta[:, t], trans[:, t], beta)
        b, off_b = plain(fast, b, theta[:, t], trans[:, t], beta)
        np.testing.assert_allclose(off_a, off_b, atol=1e-6)


def test_stream_batch_equals_single(setup):
    params, theta, trans, beta = setup
    fast = jsoft.for_inference(params)
    frame = jax.jit(jsoft.stream_step)
    both, one = jsoft.stream_init(fast, (2,)), jsoft.stream_init(fast)
    for t in range(4):
        both, off_both = frame(fast, both, theta[:, t], trans[:, t], beta)
        one, off_one = frame(fast, one, theta[1, t], trans[1, t], beta[1])
    np.testing.assert_allclose(off_both[1], off_one, atol=1e-5)
    assert jax.tree_util.tree_map(jnp.shape, one) == jax.tree_util.tree_map(lambda x: x.shape[1:], both)


def test_sizes_come_from_the_params(setup):
    params, theta, _, beta = setup
    assert jsoft.num_betas(params) == beta.shape[-1] and jsoft.num_vertices(params) == toy_body().num_vertices
    carry = jsoft.stream_init(params, (3,))
    assert carry["state"].shape == jsoft.init_state(params, (3,)).shape
    assert carry["motion"]["pose"].shape == (3, pose_ae.latent_size(params["pose_ae"]))
