"""Elementwise activations: ReLU, LeakyReLU, tanh, sigmoid, log-sigmoid (forward / backward pairs).

Used throughout the encoders (ReLU after every Linear / LayerNorm, App. A.1), the attention score
(tanh, Sec. 3.5 Eq. 7) and the reward head, which ends in ``logsigmoid`` so that rewards are <= 0 and
soft value iteration stays finite (docs/design.md "The MaxEnt IRL core").

All ops are parameter-free and work on arrays of any shape; ``*_backward(dout, cache) -> dx`` with
``dx`` shaped like ``x``. Each cache keeps the one array its derivative needs.

NaN / inf: inputs are not checked here. A NaN in ``x`` gives NaN at the same position of the output
(every op below); the derivative at a NaN entry is 0 for ReLU and ``negative_slope`` for LeakyReLU
(``NaN > 0`` is False, exactly as torch) and NaN for the others. Model-level code calls
``params.check_finite`` where a NaN must not pass.
"""
from typing import NamedTuple

import numpy as np
from scipy.special import expit

from .dtypes import DTYPE, as_float


def tanh(x, out=None):
    """``tanh(x)`` for the decoder's hot spots (the attention score, the GRU's candidate state):
    ``2 sigma(2x) - 1`` in one ``scipy.special.expit`` pass for float64, ``2 / (1 + exp(-2x)) - 1``
    with numpy's ``exp`` for float32.

    Why not ``np.tanh``: numpy's float64 tanh is a scalar loop on CPUs without AVX-512 (about 3 x
    slower than ``expit`` there), and the decoder evaluates
    it on (L, H, A) arrays; in float32 numpy's ``exp`` is faster than both its ``tanh`` and ``expit``.
    Accuracy: absolute error <= 4e-16 (float64) and <= 2.4e-7 (float32) for every x
    (``tests/test_nn_activations.py``); the relative error is larger only where |tanh x| is tiny, far
    below what any check of this project resolves. Overflow-free (``exp`` may reach inf, which gives
    exactly -1; no warning); NaN propagates. ``out``: optional array to write into (may be ``x``).
    """
    x = as_float(x)
    if x.dtype != np.float64:
        with np.errstate(over="ignore"):
            y = np.multiply(x, -2.0, out=out)
            np.exp(y, out=y)
        y += 1.0
        np.divide(2.0, y, out=y)
        y -= 1.0
        return y
    with np.errstate(over="ignore"):                 # |x| > 9e307: 2x = +-inf, expit(+-inf) = 1 or 0: right
        y = np.multiply(x, 2.0, out=out)
    expit(y, out=y)
    y *= 2.0
    y -= 1.0
    return y


# ---------------------------------------------------------------- ReLU / LeakyReLU

class ReluCache(NamedTuple):
    x: np.ndarray        # input, any shape


def relu_forward(x):
    """ReLU, ``y = max(x, 0)``.

    Backward: ``dx = dout * [x > 0]`` (the kink at 0 gets derivative 0, as torch).

    Inputs:  x (...)  float
    Returns: (y (...), ReluCache)
    """
    x = as_float(x)
    out = np.maximum(x, 0.0)                # np.maximum propagates NaN
    return out, ReluCache(x)


def relu_backward(dout, cache):
    """``dx = dout * [x > 0]``; dout shaped like x."""
    return np.where(cache.x > 0, dout, 0.0)


class LeakyReluCache(NamedTuple):
    x: np.ndarray
    negative_slope: float


def leaky_relu_forward(x, negative_slope=0.01):
    """Leaky ReLU, ``y = x if x > 0 else negative_slope * x`` (torch.nn.functional.leaky_relu).

    Backward: ``dx = dout * (1 if x > 0 else negative_slope)``.

    Inputs:  x (...), negative_slope float (torch default 0.01)
    Returns: (y (...), LeakyReluCache)
    """
    x = as_float(x)
    negative_slope = float(negative_slope)
    out = np.where(x > 0, x, negative_slope * x)
    return out, LeakyReluCache(x, negative_slope)


def leaky_relu_backward(dout, cache):
    """``dx = dout * (1 if x > 0 else negative_slope)``."""
    return dout * np.where(cache.x > 0, 1.0, cache.negative_slope)


# ---------------------------------------------------------------- tanh / sigmoid

class TanhCache(NamedTuple):
    out: np.ndarray      # tanh(x): the derivative is 1 - tanh(x)^2


def tanh_forward(x):
    """``y = tanh(x)``.

    Backward: ``dx = dout * (1 - y^2)``.

    Inputs:  x (...)
    Returns: (y (...), TanhCache)
    """
    out = np.tanh(as_float(x))
    return out, TanhCache(out)


def tanh_backward(dout, cache):
    """``dx = dout * (1 - y^2)``."""
    return dout * (1.0 - cache.out * cache.out)


def _sigmoid(x):
    """Overflow-free ``1 / (1 + exp(-x))``: only ``exp(-|x|) <= 1`` is ever evaluated."""
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


class SigmoidCache(NamedTuple):
    out: np.ndarray      # sigma(x): the derivative is sigma(x) (1 - sigma(x))


def sigmoid_forward(x):
    """``y = sigma(x) = 1 / (1 + exp(-x))``, evaluated without overflow for large |x|.

    Backward: ``dx = dout * y * (1 - y)``.

    Inputs:  x (...)
    Returns: (y (...), SigmoidCache)
    """
    out = _sigmoid(as_float(x))
    return out, SigmoidCache(out)


def sigmoid_backward(dout, cache):
    """``dx = dout * y * (1 - y)``."""
    return dout * cache.out * (1.0 - cache.out)


# ---------------------------------------------------------------- log-sigmoid

class LogSigmoidCache(NamedTuple):
    sigmoid_neg: np.ndarray   # sigma(-x) = 1 - sigma(x), the derivative of log sigma(x)


def logsigmoid_forward(x):
    """``y = log sigma(x) = -softplus(-x) = min(x, 0) - log1p(exp(-|x|))`` (the reward head's last op).

    The form on the right never overflows and keeps full precision for large |x|
    (``logsigmoid(-800) = -800``, ``logsigmoid(40) = -4.2e-18``), as torch.nn.functional.logsigmoid.

    Backward: ``d/dx log sigma(x) = 1 - sigma(x) = sigma(-x)``, so ``dx = dout * sigma(-x)``.

    Inputs:  x (...)
    Returns: (y (...) <= 0, LogSigmoidCache)
    """
    x = as_float(x)
    out = np.minimum(x, 0.0) - np.log1p(np.exp(-np.abs(x)))
    return out, LogSigmoidCache(_sigmoid(-x))


def logsigmoid_backward(dout, cache):
    """``dx = dout * sigma(-x)``."""
    return dout * cache.sigmoid_neg
