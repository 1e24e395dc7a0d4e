"""Float dtypes of the op library: float64 is the default (every gradient check runs in it); an op
given float32 inputs computes and returns float32 (training may run in float32, ``Stage1Config.dtype``).

Rule for every op: the float inputs set the dtype (``as_float``), parameters are cast to it
(``params_as``), and every allocation (zeros, empty) uses it, so nothing upcasts silently.
"""
import numpy as np

DTYPE = np.float64  # the project's one float type (docs/design.md "Conventions"), exported as goirl_ref.nn.DTYPE
FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def as_float(x):
    """``x`` as an array of a float dtype: float32 / float64 kept, anything else (ints, lists) float64."""
    x = np.asarray(x)
    return x if x.dtype in FLOATS else x.astype(DTYPE)


def check_dtype(name, dtype):
    """'float32' / 'float64' (or the numpy dtypes) -> np.dtype; else ValueError naming ``name``."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        dt = None
    if dt not in FLOATS:
        raise ValueError(f"{name} must be 'float32' or 'float64', got {dtype!r}")
    return dt


def cast_params(params, dtype):
    """A dict of the same keys with every array in ``dtype`` (the arrays themselves when they already are)."""
    dtype = np.dtype(dtype)
    return {k: np.asarray(v, dtype=dtype) for k, v in params.items()}
