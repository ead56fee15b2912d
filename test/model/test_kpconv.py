"""KPConv against a plain-Python evaluation of its formula; kernel-point generation."""

import math

import numpy as np
import pytest
import torch

from hd2reg_ros.model.kernel_points import kernel_points, scaled_kernel_points
from hd2reg_ros.model.kpconv import KPConv


def reference_kpconv(q, s, nbr, x, kp, W, sigma, normalize=True):
    """out[i] = sum_h sum_k max(0, 1 - |s[n]-q-kp_k|/sigma) x[n] W_k / #(neighbours with sum(x[n]) > 0)."""
    n_s, c_in = x.shape
    c_out = W.shape[2]
    s_pad = [list(p) for p in s] + [[1e6, 1e6, 1e6]]
    x_pad = [list(r) for r in x] + [[0.0] * c_in]
    out = []
    for i in range(len(q)):
        acc = [0.0] * c_out
        count = 0
        for h in range(nbr.shape[1]):
            j = int(nbr[i, h])
            rel = [s_pad[j][d] - q[i][d] for d in range(3)]
            if sum(x_pad[j]) > 0:
                count += 1
            for k in range(len(kp)):
                dist = math.sqrt(sum((rel[d] - kp[k][d]) ** 2 for d in range(3)))
                w = max(0.0, 1.0 - dist / sigma)
                if w == 0.0:
                    continue
                for c in range(c_in):
                    for o in range(c_out):
                        acc[o] += w * x_pad[j][c] * W[k][c][o]
        div = max(count, 1) if normalize else 1
        out.append([a / div for a in acc])
    return np.array(out)


@pytest.fixture
def small_case(rng):
    s = rng.uniform(-0.5, 0.5, (12, 3))
    q = s[:7] + rng.normal(0, 0.05, (7, 3))
    nbr = np.argsort(np.linalg.norm(q[:, None] - s[None], axis=2), axis=1)[:, :6]
    nbr[0, 3:] = 12   # shadow neighbours (index == Ns)
    nbr[1, :] = 12    # a query with no neighbour at all -> count floored at 1
    nbr[2, 5] = 12
    x = rng.normal(0, 1, (12, 3))
    x[3] = -np.abs(x[3])  # row sum < 0: not counted by the normalisation
    return q, s, nbr, x


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("tiles", [1, 4])  # 3 input channels: channels-first aggregation; 12: kernel-major
def test_matches_python_formula(small_case, normalize, tiles):
    q, s, nbr, x = small_case
    x = np.tile(x, (1, tiles))  # row sums keep their signs
    kp = scaled_kernel_points(0.3, seed=3)
    conv = KPConv(x.shape[1], 4, kp, sigma=0.25, normalize_by_neighbors=normalize).double()
    with torch.no_grad():
        got = conv(torch.from_numpy(q), torch.from_numpy(s), torch.from_numpy(nbr), torch.from_numpy(x))
    expected = reference_kpconv(q, s, nbr, x, kp.astype(np.float64), conv.weights.detach().numpy(), 0.25,
                                normalize)
    assert got.shape == (7, 4) and got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=1e-6)
    assert np.abs(expected).max() > 0.1  # the case is not trivially zero
    np.testing.assert_array_equal(got[1].numpy(), 0.0)  # all-shadow neighbourhood


def test_float32_and_chunking_agree(small_case):
    q, s, nbr, x = (torch.from_numpy(a) for a in small_case)
    q, s, x = q.float(), s.float(), x.float()
    conv = KPConv(3, 5, scaled_kernel_points(0.3), sigma=0.25)
    tiny = KPConv(3, 5, scaled_kernel_points(0.3), sigma=0.25, chunk_elements=1)  # one query per chunk
    tiny.load_state_dict(conv.state_dict())
    with torch.no_grad():
        a, b = conv(q, s, nbr, x), tiny(q, s, nbr, x)
    assert a.dtype == torch.float32
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def test_strided_queries_and_gradients(rng):
    s = torch.from_numpy(rng.uniform(0, 1, (50, 3))).float()
    q = s[::5].clone()
    d = torch.cdist(q, s)
    nbr = torch.argsort(d, dim=1)[:, :8]
    nbr[d.gather(1, nbr) > 0.3] = len(s)
    x = torch.rand(50, 6, requires_grad=True)
    conv = KPConv(6, 7, scaled_kernel_points(0.3), sigma=0.25)
    out = conv(q, s, nbr, x)
    assert out.shape == (10, 7)
    out.square().sum().backward()
    assert conv.weights.grad is not None and conv.weights.grad.abs().sum() > 0
    assert x.grad is not None and x.grad.abs().sum() > 0
    # kernel points: persistent buffer, not a (trainable or counted) parameter
    assert [n for n, _ in conv.named_parameters()] == ["weights"]
    assert set(conv.state_dict()) == {"weights", "kernel_points"}
    assert conv.kernel_points.shape == (15, 3) and not conv.kernel_points.requires_grad


def test_weight_init_is_kaiming_uniform_sqrt5():
    torch.manual_seed(0)
    conv = KPConv(32, 64, scaled_kernel_points(1.0), sigma=1.0)
    # kaiming_uniform_(a=sqrt(5)) bound = sqrt(6 / ((1 + 5) * fan_in)) with fan_in = size(1) * prod(size(2:))
    bound = 1.0 / math.sqrt(32 * 64)
    w = conv.weights.detach()
    assert w.shape == (15, 32, 64) and w.abs().max() <= bound
    assert w.abs().max() > 0.95 * bound


def test_kernel_points_deterministic_and_shaped():
    a = kernel_points()
    b = kernel_points(15, 3, "center", 0)
    assert a.shape == (15, 3)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], 0.0)
    radii = np.linalg.norm(a[1:], axis=1)
    assert abs(radii.mean() - 0.66) < 1e-9
    assert radii.min() > 0.6 and radii.max() < 0.7  # one shell around the centre, as in k_015_center_3D.ply
    sep = np.linalg.norm(a[:, None] - a[None], axis=2) + np.eye(15)
    assert sep.min() > 0.5  # well spread
    assert np.linalg.norm(a.mean(axis=0)) < 1e-3  # balanced around the centre
    free = kernel_points(15, 3, "none", 0)
    assert free.shape == (15, 3) and np.linalg.norm(free[0]) > 0.1
    with pytest.raises(ValueError):
        kernel_points(fixed="verticals")


def test_scaled_kernel_points():
    unit = kernel_points()
    a = scaled_kernel_points(0.5, seed=1)
    assert a.shape == (15, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, scaled_kernel_points(0.5, seed=1))
    # a z-rotation of the radius-scaled disposition: z and distances to the origin are kept
    np.testing.assert_allclose(a[:, 2], 0.5 * unit[:, 2], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 0.5 * np.linalg.norm(unit, axis=1), atol=1e-6)
    b = scaled_kernel_points(0.5, seed=2)
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(a[0], 0.0)
    noisy = scaled_kernel_points(0.5, seed=1, noise_std=0.01)
    assert 0 < np.abs(noisy - a).max() < 0.5 * 0.01 * 6
