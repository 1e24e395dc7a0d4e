"""Parameter dicts: prefixes, gradient accumulation, ``.npz`` checkpoints, NaN / inf checks.

A model's parameters are one flat dict of float64 arrays keyed like torch's ``state_dict``
(``"agent.fpn.0.weight"``). A sub-module's op sees the sub-dict without the prefix
(``subparams(params, "agent.fpn.0") -> {"weight": ..., "bias": ...}``) and returns a gradient dict with
the same keys, which ``accumulate`` adds back under the prefix. Shared weights (time steps, layers,
plans) simply accumulate several times (``+=``, docs/design.md "The op convention").

Checkpoints are ``.npz`` archives of plain arrays, written atomically and read with
``allow_pickle=False``: no code is ever unpickled from a file.
"""
import os
import tempfile
import zipfile
from collections.abc import Mapping

import numpy as np

from .dtypes import DTYPE, as_float  # DTYPE: the project's one float type, exported as goirl_ref.nn.DTYPE


def check_keys(op, params, required, optional=()):
    """Raise ValueError unless ``params`` is a dict holding every ``required`` key and nothing else
    than ``required`` + ``optional`` (used by the parametrised ops to validate their ``params``)."""
    if not isinstance(params, Mapping):
        raise ValueError(f"{op}: params must be a dict of arrays, got {type(params).__name__}")
    missing = [k for k in required if k not in params]
    unexpected = [k for k in params if k not in required and k not in optional]
    if missing or unexpected:
        allowed = list(required) + [f"[{k}]" for k in optional]
        raise ValueError(f"{op}: params has keys {sorted(params)}; missing {missing}, unexpected {unexpected} "
                         f"(expected {allowed})")


def subparams(params, prefix):
    """The entries of ``params`` under ``prefix``, with ``prefix + "."`` stripped from their keys.

    The arrays are the same objects (views, no copy). ``prefix = ""`` returns every entry.

    Inputs:  params dict str -> array; prefix str, e.g. ``"lin1"``
    Returns: dict, e.g. ``{"weight": params["lin1.weight"]}``
    """
    if not prefix:
        return dict(params)
    head = prefix + "."
    return {k[len(head):]: v for k, v in params.items() if k.startswith(head)}


def accumulate(total, grads, prefix):
    """``total[prefix + "." + k] += grads[k]`` for every k (a zeros array is created where absent).

    ``total`` is modified in place and returned; the arrays of ``grads`` are never aliased.
    ``prefix = ""`` adds under the keys of ``grads`` as they are.

    Raises:  ValueError if an existing entry has a different shape.
    """
    for k, g in grads.items():
        key = f"{prefix}.{k}" if prefix else k
        g = as_float(g)
        if key not in total:
            total[key] = np.zeros(g.shape, dtype=g.dtype)
        elif np.shape(total[key]) != g.shape:
            raise ValueError(f"accumulate: gradient {key!r} has shape {g.shape}, "
                             f"the accumulated one {np.shape(total[key])}")
        total[key] += g
    return total


def check_finite(name, array):
    """Raise ``ValueError("<name> holds NaN or inf ...")`` unless every entry of ``array`` is finite.

    The message says how many NaN / inf entries there are and where the first one is. Integer and
    bool arrays are always finite.
    """
    a = np.asarray(array)
    if a.dtype.kind in "biu":
        return
    if a.dtype.kind not in "fc":
        raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    finite = np.isfinite(a)
    if not finite.all():
        first = tuple(int(i) for i in np.unravel_index(np.argmin(finite), a.shape))
        raise ValueError(f"{name} holds NaN or inf: {int(np.isnan(a).sum())} NaN and {int(np.isinf(a).sum())} "
                         f"inf among {a.size} entries of shape {a.shape}, the first at index {first}")


# ---------------------------------------------------------------- .npz checkpoints

def save_npz(path, params, **extra):
    """Write ``params`` and ``extra`` arrays to the ``.npz`` archive ``path`` (used as given: no suffix
    is appended), atomically: the archive is written to a temporary file in the same folder, flushed to
    disk, then renamed over ``path``, so an interrupted save never leaves a half-written checkpoint.

    Values may be numeric arrays, numbers or strings (e.g. a JSON config in ``extra``: it loads back as a
    0-d string array, ``str(d["config"])``); object arrays are refused because they need pickle.

    Raises:  ValueError for a non-string / empty key, a key in both ``params`` and ``extra``, or an
             object array.
    """
    path = os.fspath(path)
    arrays = {}
    for source in (params, extra):
        for key, value in source.items():
            if not isinstance(key, str) or not key:
                raise ValueError(f"save_npz({path}): keys must be non-empty strings, got {key!r}")
            if key in arrays:
                raise ValueError(f"save_npz({path}): key {key!r} is given both in params and as an extra")
            a = np.asarray(value)
            if a.dtype.hasobject:
                raise ValueError(f"save_npz({path}): {key!r} has dtype object, which would need pickle; "
                                 "store numeric arrays or strings")
            arrays[key] = a
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            # the same layout as np.savez (one "<key>.npy" member per array), without its keyword
            # arguments, so that any key (even "file") is allowed
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
                for key, a in arrays.items():
                    with archive.open(key + ".npy", "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, a, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_npz(path):
    """Read a ``.npz`` archive written by ``save_npz`` (or ``np.savez``) into a plain dict of arrays.

    Every member is read eagerly (so corruption surfaces here), with ``allow_pickle=False``.

    Raises:  FileNotFoundError if ``path`` does not exist; ValueError naming ``path`` if it is not a
             readable ``.npz`` archive (truncated, corrupt, a plain ``.npy``, or holding object arrays).
    """
    path = os.fspath(path)
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as err:   # BadZipFile, EOFError, "Cannot parse header", ...: all mean a bad file
        raise ValueError(f"load_npz: {path} is not a readable .npz archive (truncated or corrupt?): "
                         f"{type(err).__name__}: {err}") from err
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"load_npz: {path} holds a single .npy array, not a .npz archive of named arrays")
    try:
        with data:
            return {key: data[key] for key in data.files}
    except Exception as err:   # a bad CRC, a truncated member, an object array (needs pickle)
        raise ValueError(f"load_npz: {path} is not a readable .npz archive (truncated or corrupt?): "
                         f"{type(err).__name__}: {err}") from err
