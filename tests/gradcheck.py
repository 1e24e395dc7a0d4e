"""Gradient-checking tools shared by the tests (CS231n-style, with torch as the oracle).

Two tiers, both with a random upstream gradient ``dout``:

* ``torch_grads``: run the same computation in torch float64 and backpropagate ``dout``;
  compare with ``assert_close`` (rtol 1e-10).
* ``numerical_grad``: centred finite differences of ``sum(f(x) * dout)``; compare with
  ``rel_error(...) < 1e-7``.
"""
import numpy as np


def rel_error(a, b):
    """Max relative error, ``max |a - b| / max(|a| + |b|)`` over all entries (scale-aware)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    denom = np.maximum(np.abs(a) + np.abs(b), 1e-300)
    scale = max(np.max(np.abs(a) + np.abs(b), initial=0.0), 1e-300)
    # entries that are tiny relative to the array scale are judged against the scale
    return float(np.max(np.abs(a - b) / np.maximum(denom, 1e-8 * scale), initial=0.0))


def assert_close(actual, expected, rtol=1e-10, name=""):
    """``assert_allclose`` with rtol and an atol tied to the array's scale (not an absolute-only check)."""
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    scale = max(float(np.max(np.abs(expected), initial=0.0)), 1e-300)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * 1e-2 * scale, err_msg=name)


def readonly(*arrays):
    """Copies of the arrays with ``writeable=False``: a backward that writes to its inputs then raises."""
    out = []
    for a in arrays:
        a = np.array(a, dtype=np.float64, copy=True) if np.asarray(a).dtype.kind == "f" else np.array(a, copy=True)
        a.setflags(write=False)
        out.append(a)
    return out if len(out) != 1 else out[0]


def numerical_grad(f, x, dout, h=1e-5):
    """Centred differences of ``sum(f(x) * dout)`` with respect to the float array ``x``.

    ``f`` takes a float array shaped like ``x`` and returns an array shaped like ``dout``.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        idx = it.multi_index
        old = x[idx]
        x[idx] = old + h
        fp = np.sum(np.asarray(f(x)) * dout)
        x[idx] = old - h
        fm = np.sum(np.asarray(f(x)) * dout)
        x[idx] = old
        grad[idx] = (fp - fm) / (2 * h)
    return grad


def torch_grads(torch_fn, inputs, dout, torch=None):
    """Backpropagate ``dout`` through ``torch_fn(**tensors)`` in float64.

    ``inputs``: dict name -> np array; float arrays become leaf tensors with ``requires_grad``,
    integer / bool arrays are passed as plain tensors. Returns (out as np array, dict of np grads).
    """
    if torch is None:
        import torch
    tensors = {}
    for k, v in inputs.items():
        v = np.asarray(v)
        if v.dtype.kind == "f":
            tensors[k] = torch.tensor(v, dtype=torch.float64, requires_grad=True)
        else:
            tensors[k] = torch.tensor(v)
    out = torch_fn(**tensors)
    out.backward(torch.tensor(np.asarray(dout), dtype=torch.float64))
    grads = {k: t.grad.detach().numpy().copy() for k, t in tensors.items()
             if isinstance(t, torch.Tensor) and t.requires_grad and t.grad is not None}
    return out.detach().numpy().copy(), grads
