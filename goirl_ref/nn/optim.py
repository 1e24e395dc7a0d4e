"""AdamW (Loshchilov & Hutter, 2019) with ``torch.optim.AdamW`` semantics, on plain dicts of arrays.

One step ``t`` for every parameter ``p`` with gradient ``g`` (torch's single-tensor AdamW, amsgrad off):

    p  <- p (1 - lr wd)                                   decoupled weight decay
    m  <- beta1 m + (1 - beta1) g                         first moment (torch's lerp form)
    v  <- beta2 v + (1 - beta2) g^2                       second moment
    p  <- p - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

The state is a flat dict of arrays, so a checkpoint is one ``.npz`` (no pickle).
"""
import numpy as np

from .params import DTYPE


class AdamW:
    """``torch.optim.AdamW(params, lr, betas, eps, weight_decay)`` for a dict of float64 arrays.

    ``params``: dict name -> float64 array; the optimizer holds these arrays (like torch holds tensors)
    and ``step(grads)`` updates them in place. Every parameter is decayed (one torch param group);
    to freeze a parameter leave it out of ``params``. ``lr`` is a plain attribute (set it to schedule).

    ``step(grads)``: ``grads`` must have exactly the keys of ``params`` and matching shapes; a
    non-finite gradient raises ``ValueError`` naming it before anything is updated.
    ``state_dict()`` -> ``{"step": int64 0-d array, "exp_avg.<name>": m, "exp_avg_sq.<name>": v}``
    (copies); ``load_state_dict(d)`` restores it (copies, validated).
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-2):
        if not params:
            raise ValueError("AdamW: params is empty")
        for name, p in params.items():
            if not isinstance(p, np.ndarray) or p.dtype != DTYPE or not p.flags.writeable:
                raise ValueError(f"AdamW: params['{name}'] must be a writeable float64 numpy array "
                                 f"(updated in place), got {type(p).__name__} "
                                 f"{getattr(p, 'dtype', '')}")
        if not lr >= 0.0:
            raise ValueError(f"AdamW: lr must be >= 0, got {lr}")
        if not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"AdamW: betas must lie in [0, 1), got {betas}")
        if not eps >= 0.0 or not weight_decay >= 0.0:
            raise ValueError(f"AdamW: eps and weight_decay must be >= 0, got {eps}, {weight_decay}")
        self.params = dict(params)
        self.lr, self.betas = float(lr), (float(betas[0]), float(betas[1]))
        self.eps, self.weight_decay = float(eps), float(weight_decay)
        self.step_count = 0
        self.exp_avg = {k: np.zeros_like(p) for k, p in self.params.items()}
        self.exp_avg_sq = {k: np.zeros_like(p) for k, p in self.params.items()}

    def step(self, grads):
        """Apply one AdamW update with ``grads`` (dict, same keys and shapes as ``params``)."""
        missing = [k for k in self.params if k not in grads]
        extra = [k for k in grads if k not in self.params]
        if missing or extra:
            raise ValueError(f"AdamW.step: grads must have the keys of params; missing {missing}, "
                             f"unexpected {extra}")
        for k, p in self.params.items():
            g = np.asarray(grads[k])
            if g.shape != p.shape:
                raise ValueError(f"AdamW.step: grads['{k}'] has shape {g.shape}, params['{k}'] {p.shape}")
            if not np.all(np.isfinite(g)):
                raise ValueError(f"AdamW.step: grads['{k}'] holds NaN or inf; no parameter was updated")
        beta1, beta2 = self.betas
        self.step_count += 1
        t = self.step_count
        step_size = self.lr / (1.0 - beta1 ** t)
        bias_correction2_sqrt = np.sqrt(1.0 - beta2 ** t)
        for k, p in self.params.items():
            g = np.asarray(grads[k], dtype=DTYPE)
            m, v = self.exp_avg[k], self.exp_avg_sq[k]
            p *= 1.0 - self.lr * self.weight_decay
            m += (1.0 - beta1) * (g - m)                      # = beta1 m + (1 - beta1) g
            v *= beta2
            v += (1.0 - beta2) * g * g
            denom = np.sqrt(v) / bias_correction2_sqrt + self.eps
            p -= step_size * (m / denom)

    def state_dict(self):
        """Flat dict of arrays (copies) for ``np.savez``: step, exp_avg.<name>, exp_avg_sq.<name>."""
        state = {"step": np.array(self.step_count, dtype=np.int64)}
        state.update({f"exp_avg.{k}": m.copy() for k, m in self.exp_avg.items()})
        state.update({f"exp_avg_sq.{k}": v.copy() for k, v in self.exp_avg_sq.items()})
        return state

    def load_state_dict(self, state):
        """Restore ``state_dict()`` output (e.g. read back from ``np.load(..., allow_pickle=False)``)."""
        expected = ["step"] + [f"{s}.{k}" for s in ("exp_avg", "exp_avg_sq") for k in self.params]
        missing = [k for k in expected if k not in state]
        extra = [k for k in state if k not in expected]
        if missing or extra:
            raise ValueError(f"AdamW.load_state_dict: missing keys {missing}, unexpected keys {extra}")
        step = np.asarray(state["step"])
        if step.shape != () or step.dtype.kind not in "iu" or int(step) < 0:
            raise ValueError(f"AdamW.load_state_dict: 'step' must be a non-negative int scalar, got {step!r}")
        exp_avg, exp_avg_sq = {}, {}
        for k, p in self.params.items():
            m = np.array(state[f"exp_avg.{k}"], dtype=DTYPE)
            v = np.array(state[f"exp_avg_sq.{k}"], dtype=DTYPE)
            if m.shape != p.shape or v.shape != p.shape:
                raise ValueError(f"AdamW.load_state_dict: moments of '{k}' have shapes {m.shape} and "
                                 f"{v.shape}, params['{k}'] is {p.shape}")
            if not (np.all(np.isfinite(m)) and np.all(np.isfinite(v)) and np.all(v >= 0)):
                raise ValueError(f"AdamW.load_state_dict: moments of '{k}' must be finite "
                                 f"(exp_avg_sq >= 0)")
            exp_avg[k], exp_avg_sq[k] = m, v
        self.step_count, self.exp_avg, self.exp_avg_sq = int(step), exp_avg, exp_avg_sq
