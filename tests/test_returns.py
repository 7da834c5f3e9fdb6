"""discounted_returns and gae against naive loops and closed forms."""

import numpy as np
import pytest
import torch

from ascent.returns import discounted_returns, gae


def naive_returns(r, d, gamma):
    T, N = r.shape
    out = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            g, k = 0.0, 0
            while t + k < T:
                g += gamma**k * r[t + k, n]
                if d[t + k, n]:
                    break
                k += 1
            out[t, n] = g
    return out


def naive_gae(r, v, nv, term, done, gamma, lam):
    T, N = r.shape
    out = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            a, k = 0.0, 0
            while t + k < T:
                s = t + k
                delta = r[s, n] + gamma * (0.0 if term[s, n] else nv[s, n]) - v[s, n]
                a += (gamma * lam) ** k * delta
                if done[s, n]:
                    break
                k += 1
            out[t, n] = a
    return out


@pytest.fixture
def data():
    g = torch.Generator().manual_seed(0)
    T, N = 60, 5
    r = torch.randn(T, N, generator=g)
    term = torch.rand(T, N, generator=g) < 0.08
    trunc = (torch.rand(T, N, generator=g) < 0.05) & ~term
    v = torch.randn(T, N, generator=g)
    nv = torch.randn(T, N, generator=g)
    return r, v, nv, term, term | trunc


def test_discounted_returns_matches_naive_loop(data):
    r, _, _, _, done = data
    assert done.sum() > 5  # many episode ends
    got = discounted_returns(r, done, 0.97)
    np.testing.assert_allclose(got.numpy(), naive_returns(r.numpy(), done.numpy(), 0.97), rtol=1e-5, atol=1e-5)


def test_discounted_returns_closed_form_constant_reward():
    T, gamma = 50, 0.9
    got = discounted_returns(torch.ones(T), torch.zeros(T, dtype=torch.bool), gamma)
    expected = (1 - gamma ** (T - np.arange(T))) / (1 - gamma)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)


def test_discounted_returns_stop_at_done():
    r = torch.tensor([1.0, 1.0, 1.0, 1.0])
    d = torch.tensor([False, True, False, False])
    np.testing.assert_allclose(discounted_returns(r, d, 0.5).numpy(), [1.5, 1.0, 1.5, 1.0])


def test_gae_matches_naive_loop(data):
    r, v, nv, term, done = data
    got = gae(r, v, nv, term, done, 0.99, 0.95)
    expected = naive_gae(*(x.numpy() for x in (r, v, nv, term, done)), 0.99, 0.95)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_gae_constant_value_closed_form():
    # r = 1, V = c everywhere, no episode end: delta = 1 + (gamma - 1) c, A_t = delta * sum (gamma lam)^k.
    T, gamma, lam, c = 40, 0.9, 0.8, 3.0
    z = torch.zeros(T, dtype=torch.bool)
    got = gae(torch.ones(T), torch.full((T,), c), torch.full((T,), c), z, z, gamma, lam)
    delta = 1 + (gamma - 1) * c
    expected = delta * (1 - (gamma * lam) ** (T - np.arange(T))) / (1 - gamma * lam)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)


def test_gae_of_concatenated_episodes_is_concatenation(data):
    r, v, nv, term, _ = data
    r, v, nv = r[:, 0], v[:, 0], nv[:, 0]
    ends = [14, 30, 59]
    term = torch.zeros(60, dtype=torch.bool)
    done = torch.zeros(60, dtype=torch.bool)
    term[14] = True
    done[[14, 30]] = True  # step 30 is a truncation: bootstraps, but cuts the trace
    whole = gae(r, v, nv, term, done, 0.99, 0.9)
    start = 0
    for end in ends:
        part = gae(r[start:end + 1], v[start:end + 1], nv[start:end + 1], term[start:end + 1],
                   done[start:end + 1], 0.99, 0.9)
        torch.testing.assert_close(whole[start:end + 1], part)
        start = end + 1


def test_gae_lambda_one_is_bootstrapped_return_minus_value(data):
    r, v, nv, term, done = data
    gamma = 0.95
    nv = nv.clone()
    nv[:-1][~done[:-1]] = v[1:][~done[:-1]]  # a consistent critic: V(s_{t+1}) is the next row's V
    # With lambda = 1 the values telescope: A = (return bootstrapped at truncations/end) - V.
    last = torch.zeros_like(done)
    last[-1] = True
    boot = r + gamma * nv * ((done & ~term) | (last & ~done))
    expected = discounted_returns(boot, done | last, gamma) - v
    torch.testing.assert_close(gae(r, v, nv, term, done, gamma, 1.0), expected, rtol=1e-4, atol=1e-4)


def test_gae_lambda_zero_is_td_error(data):
    r, v, nv, term, done = data
    expected = r + 0.9 * nv * (~term) - v
    torch.testing.assert_close(gae(r, v, nv, term, done, 0.9, 0.0), expected, rtol=1e-5, atol=1e-5)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        discounted_returns(torch.zeros(3, 2), torch.zeros(3, dtype=torch.bool), 0.9)
    with pytest.raises(ValueError):
        gae(torch.zeros(3), torch.zeros(3), torch.zeros(4), torch.zeros(3, dtype=torch.bool),
            torch.zeros(3, dtype=torch.bool), 0.9, 0.9)
