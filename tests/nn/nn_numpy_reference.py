"""Independent float64 numpy implementations of the dense layers, written from the PyTorch formulas.

Shared by the tests in this folder; nothing here imports foarjax.
"""

import numpy as np


def f64(tree):
    """Convert a (nested dict) pytree of arrays to float64 numpy."""
    if isinstance(tree, dict):
        return {k: f64(v) for k, v in tree.items()}
    return np.asarray(tree, np.float64)


def dense(p, x):
    y = x @ p["w"]
    return y + p["b"] if "b" in p else y


def relu(x):
    return np.maximum(x, 0.0)


def mish(x):
    softplus = np.where(x > 20, x, np.log1p(np.exp(np.minimum(x, 20))))
    return x * np.tanh(softplus)


def layer_norm(p, x, eps=1e-5):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def group_norm(p, x, groups, eps=1e-5):
    """x (B, spatial..., C): loop over samples and groups."""
    out = np.empty_like(x)
    c = x.shape[-1]
    size = c // groups
    for b in range(x.shape[0]):
        for g in range(groups):
            chunk = x[b, ..., g * size:(g + 1) * size]
            out[b, ..., g * size:(g + 1) * size] = (chunk - chunk.mean()) / np.sqrt(chunk.var() + eps)
    return out * p["scale"] + p["bias"]


def conv1d(p, x, stride=1, padding=0):
    """x (B, L, Ci), w (k, Ci, Co): y[b, o] = sum_j xpad[b, o*stride + j] @ w[j]."""
    w = p["w"]
    k = w.shape[0]
    xp = np.pad(x, ((0, 0), (padding, padding), (0, 0)))
    length = (xp.shape[1] - k) // stride + 1
    y = np.zeros((x.shape[0], length, w.shape[2]))
    for o in range(length):
        for j in range(k):
            y[:, o] += xp[:, o * stride + j] @ w[j]
    return y + p["b"] if "b" in p else y


def conv2d(p, x, stride=1, padding=0):
    w = p["w"]
    kh, kw = w.shape[:2]
    xp = np.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    h_out = (xp.shape[1] - kh) // stride + 1
    w_out = (xp.shape[2] - kw) // stride + 1
    y = np.zeros((x.shape[0], h_out, w_out, w.shape[3]))
    for i in range(h_out):
        for j in range(w_out):
            patch = xp[:, i * stride:i * stride + kh, j * stride:j * stride + kw]
            y[:, i, j] = np.einsum("bhwc,hwco->bo", patch, w)
    return y + p["b"] if "b" in p else y


def conv_transpose1d(p, x, stride=1, padding=0):
    """Scatter definition: x[i] @ w[j] lands on output index i*stride - padding + j."""
    w = p["w"]
    k = w.shape[0]
    length = (x.shape[1] - 1) * stride - 2 * padding + k
    y = np.zeros((x.shape[0], length, w.shape[2]))
    for i in range(x.shape[1]):
        for j in range(k):
            n = i * stride - padding + j
            if 0 <= n < length:
                y[:, n] += x[:, i] @ w[j]
    return y + p["b"] if "b" in p else y


def multihead_attention(p, q_in, k_in, v_in, num_heads, key_valid=None):
    """Per-head loops; a query with no valid key gets zero weights (our documented convention)."""
    b, lq, d = q_in.shape
    lk = k_in.shape[1]
    hd = d // num_heads
    w, bias = p["in_proj"]["w"], p["in_proj"]["b"]
    q = q_in @ w[:, :d] + bias[:d]
    k = k_in @ w[:, d:2 * d] + bias[d:2 * d]
    v = v_in @ w[:, 2 * d:] + bias[2 * d:]
    valid = np.ones((b, lk), bool) if key_valid is None else key_valid
    out = np.zeros((b, lq, d))
    for n in range(b):
        for h in range(num_heads):
            sl = slice(h * hd, (h + 1) * hd)
            logits = q[n, :, sl] @ k[n, :, sl].T / np.sqrt(hd)
            weights = np.zeros((lq, lk))
            if valid[n].any():
                z = np.exp(logits[:, valid[n]] - logits[:, valid[n]].max(-1, keepdims=True))
                weights[:, valid[n]] = z / z.sum(-1, keepdims=True)
            out[n, :, sl] = weights @ v[n, :, sl]
    return out @ p["out_proj"]["w"] + p["out_proj"]["b"]


def sparse_keys(coords):
    """(n, 3) int coordinates -> (n,) int64 keys: x and y in 10 bits, z in 11, offset to be non-negative."""
    offset = np.asarray(coords, np.int64) - np.array([-512, -512, -1024])
    return (offset[:, 0] << 21) | (offset[:, 1] << 11) | offset[:, 2]


def key_hash_unit(keys):
    """murmur3's 32-bit finalizer of each key, top 24 bits as a fraction in [0, 1)."""
    mask = np.uint64(0xFFFFFFFF)
    h = np.asarray(keys, np.uint64) & mask
    h = ((h ^ (h >> np.uint64(16))) * np.uint64(0x85EBCA6B)) & mask
    h = ((h ^ (h >> np.uint64(13))) * np.uint64(0xC2B2AE35)) & mask
    h = h ^ (h >> np.uint64(16))
    return (h >> np.uint64(8)).astype(np.float64) / float(1 << 24)


def thin_sites(unique_coords, capacity):
    """Boolean mask over lexicographically sorted distinct sites (n, 3): which a level of ``capacity`` keeps.
    All if they fit; else those whose key hash is below (capacity - 2 sqrt(capacity)) / n, at most the
    first ``capacity`` of them."""
    n = len(unique_coords)
    keep = np.ones(n, bool)
    if n > capacity:
        fraction = np.float32(max(capacity - 2.0 * np.sqrt(capacity), 1.0)) / np.float32(n)
        keep = key_hash_unit(sparse_keys(unique_coords)) < fraction
    keep &= np.cumsum(keep) <= capacity
    return keep
