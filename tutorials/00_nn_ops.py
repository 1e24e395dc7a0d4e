# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
# ---

# %% [markdown]
# # 00 · The ops: a GRU cell, forward and backward by hand
#
# Every network in goirl-ref is built from small NumPy function pairs in `goirl_ref.nn`:
#
# ```python
# out, cache = op_forward(inputs..., params)      # params: a dict of arrays, torch's names and layout
# dx, ..., grads = op_backward(dout, cache)       # grads: a dict with the keys of params
# ```
#
# No autograd: each backward is derived on paper and written out. This notebook does that once, in full,
# for the op the trajectory decoder leans on: the GRU cell $\mathcal{G}$ of Sec. 3.5, Eq. (9),
# $h_{i+1} = \mathcal{G}(\texttt{Att}(\mathcal{E}(\tau), h_i), h_i)$ (the BiGRU plan encoder runs the same
# cell over the states of a plan). We
#
# 1. write the forward equations in torch's gate order and check them against `gru_cell_forward`,
# 2. derive the backward step by step and check it against `gru_cell_backward`,
# 3. check the backward numerically with a centred finite difference,
# 4. compare with `torch.nn.GRUCell` (only if torch is installed; this notebook does not need it).

# %%
import numpy as np

from goirl_ref.nn import gru_cell_forward, gru_cell_backward, gru_forward, init_gru_cell

rng = np.random.default_rng(0)
B, F_IN, H = 2, 3, 4                    # batch rows, input features, hidden size

params = init_gru_cell(rng, F_IN, H)    # torch's init: U(-1/sqrt(H), 1/sqrt(H))
x = rng.normal(size=(B, F_IN))          # the cell's input (in the decoder: the attention context)
h = rng.normal(size=(B, H))             # the previous hidden state h_i
for name, value in params.items():
    print(f"{name:10s} {value.shape}")

# %% [markdown]
# ## 1. Forward, in torch's gate order (r, z, n)
#
# `torch.nn.GRUCell` stacks the three gates' weights in the order reset, update, new:
# `weight_ih` $= [W_{ir}; W_{iz}; W_{in}]$ of shape $(3H, F_{in})$, `weight_hh` $= [W_{hr}; W_{hz}; W_{hn}]$
# of shape $(3H, H)$, and the biases `bias_ih`, `bias_hh` $(3H,)$ split the same way. With rows as batch
# items ($x$ is $B \times F_{in}$, so $W x$ is written `x @ W.T` in code):
#
# $$
# \begin{aligned}
# r &= \sigma(W_{ir} x + b_{ir} + W_{hr} h + b_{hr}) && \text{reset gate} \\
# z &= \sigma(W_{iz} x + b_{iz} + W_{hz} h + b_{hz}) && \text{update gate} \\
# n &= \tanh\big(W_{in} x + b_{in} + r \odot (W_{hn} h + b_{hn})\big) && \text{candidate state} \\
# h' &= (1 - z) \odot n + z \odot h
# \end{aligned}
# $$
#
# Note where the reset gate acts: on $W_{hn} h + b_{hn}$ *after* the matrix product, bias included (the
# original GRU paper puts $r$ before the product; torch and cuDNN do it this way, and so do we).

# %%
def sigmoid(a):
    return 1.0 / (1.0 + np.exp(-a))


W_ir, W_iz, W_in = np.split(params["weight_ih"], 3)      # each (H, F_in)
W_hr, W_hz, W_hn = np.split(params["weight_hh"], 3)      # each (H, H)
b_ir, b_iz, b_in = np.split(params["bias_ih"], 3)
b_hr, b_hz, b_hn = np.split(params["bias_hh"], 3)

r = sigmoid(x @ W_ir.T + b_ir + h @ W_hr.T + b_hr)       # B, H
z = sigmoid(x @ W_iz.T + b_iz + h @ W_hz.T + b_hz)       # B, H
hn = h @ W_hn.T + b_hn                                   # B, H   the part the reset gate multiplies
n = np.tanh(x @ W_in.T + b_in + r * hn)                  # B, H
h_new_by_hand = (1 - z) * n + z * h

h_new, cache = gru_cell_forward(x, h, params)
print("max |by hand - gru_cell_forward| =", np.abs(h_new_by_hand - h_new).max())
assert np.allclose(h_new_by_hand, h_new, rtol=1e-13, atol=0)

# %% [markdown]
# ## 2. Backward, step by step
#
# Some loss $L$ downstream gives us $g = \partial L / \partial h'$ (shape $B \times H$). We walk the
# forward equations from the bottom up, applying the chain rule to one line at a time
# ($\odot$ elementwise; every line is a $B \times H$ array).
#
# **Output mix** $h' = (1 - z) \odot n + z \odot h$:
# $$
# \frac{\partial L}{\partial n} = g \odot (1 - z), \qquad
# \frac{\partial L}{\partial z} = g \odot (h - n), \qquad
# \left.\frac{\partial L}{\partial h}\right|_{\text{direct}} = g \odot z .
# $$
#
# **Candidate** $n = \tanh(a_n)$ with $a_n = i_n + r \odot hn$, $i_n = W_{in} x + b_{in}$,
# $hn = W_{hn} h + b_{hn}$; since $\tanh' = 1 - \tanh^2$:
# $$
# \frac{\partial L}{\partial a_n} = \frac{\partial L}{\partial n} \odot (1 - n^2), \qquad
# \frac{\partial L}{\partial r} = \frac{\partial L}{\partial a_n} \odot hn, \qquad
# \frac{\partial L}{\partial\, hn} = \frac{\partial L}{\partial a_n} \odot r .
# $$
#
# **Gates** $r = \sigma(a_r)$, $z = \sigma(a_z)$; since $\sigma' = \sigma (1 - \sigma)$:
# $$
# \frac{\partial L}{\partial a_r} = \frac{\partial L}{\partial r} \odot r \odot (1 - r), \qquad
# \frac{\partial L}{\partial a_z} = \frac{\partial L}{\partial z} \odot z \odot (1 - z).
# $$
#
# **The two affine maps.** Each pre-activation is a sum of an input part and a hidden part,
# $a_r = i_r + h_r$, $a_z = i_z + h_z$, and $a_n = i_n + r \odot hn$. Stacking the gradients in the
# (r, z, n) order of the weights:
# $$
# \delta_i = \frac{\partial L}{\partial (x W_{ih}^\top + b_{ih})}
#   = \Big[\tfrac{\partial L}{\partial a_r},\ \tfrac{\partial L}{\partial a_z},\ \tfrac{\partial L}{\partial a_n}\Big],
# \qquad
# \delta_h = \frac{\partial L}{\partial (h W_{hh}^\top + b_{hh})}
#   = \Big[\tfrac{\partial L}{\partial a_r},\ \tfrac{\partial L}{\partial a_z},\ \tfrac{\partial L}{\partial a_n} \odot r\Big]
# $$
# (both $B \times 3H$). For an affine map $y = u W^\top + b$ the gradients are
# $\partial L/\partial W = \delta^\top u$, $\partial L / \partial b = \sum_{\text{rows}} \delta$,
# $\partial L / \partial u = \delta W$. So
# $$
# \begin{aligned}
# \frac{\partial L}{\partial W_{ih}} &= \delta_i^\top x, & \frac{\partial L}{\partial b_{ih}} &= \textstyle\sum_b \delta_i, &
# \frac{\partial L}{\partial x} &= \delta_i W_{ih}, \\
# \frac{\partial L}{\partial W_{hh}} &= \delta_h^\top h, & \frac{\partial L}{\partial b_{hh}} &= \textstyle\sum_b \delta_h, &
# \frac{\partial L}{\partial h} &= \delta_h W_{hh} + g \odot z .
# \end{aligned}
# $$
#
# The cache keeps exactly what these lines read: $x, h, W_{ih}, W_{hh}, r, z, n, hn$.

# %%
g = rng.normal(size=(B, H))             # a random upstream gradient dL/dh'

dn = g * (1 - z)
dz = g * (h - n)
dh_direct = g * z
da_n = dn * (1 - n**2)
dr = da_n * hn
da_r = dr * r * (1 - r)
da_z = dz * z * (1 - z)
delta_i = np.concatenate([da_r, da_z, da_n], axis=1)       # B, 3H
delta_h = np.concatenate([da_r, da_z, da_n * r], axis=1)   # B, 3H

dx_by_hand = delta_i @ params["weight_ih"]
dh_by_hand = delta_h @ params["weight_hh"] + dh_direct
grads_by_hand = {"weight_ih": delta_i.T @ x, "weight_hh": delta_h.T @ h,
                 "bias_ih": delta_i.sum(axis=0), "bias_hh": delta_h.sum(axis=0)}

dx, dh, grads = gru_cell_backward(g, cache)
assert np.allclose(dx_by_hand, dx, rtol=1e-13, atol=0)
assert np.allclose(dh_by_hand, dh, rtol=1e-13, atol=0)
assert all(np.allclose(grads_by_hand[k], grads[k], rtol=1e-13, atol=0) for k in params)
print("the derivation and gru_cell_backward agree on dx, dh and", sorted(grads))

# %% [markdown]
# ## 3. Is the derivation right? A centred finite difference
#
# Agreeing with our own derivation proves nothing if the derivation is wrong. The gradient is checked
# against the definition instead. Take the scalar $L(\theta) = \sum g \odot h'(\theta)$ (its gradient is
# what the backward computes for the upstream $g$), pick a random direction $u$ for *every* input and
# parameter at once, and compare
# $$
# \frac{L(\theta + \epsilon u) - L(\theta - \epsilon u)}{2\epsilon}
# \;=\; \langle \nabla L, u \rangle + O(\epsilon^2)
# \;=\; \langle dx, u_x\rangle + \langle dh, u_h\rangle + \textstyle\sum_k \langle \texttt{grads}[k], u_k\rangle .
# $$
# A wrong sign, a missing term or a swapped gate in any of the six gradients shows up here. The test
# suite (`tests/test_nn_rnn.py`) also checks every single entry this way, and against torch autograd.

# %%
eps = 1e-5
u_x = rng.normal(size=x.shape)
u_h = rng.normal(size=h.shape)
u_params = {k: rng.normal(size=v.shape) for k, v in params.items()}


def L(s):
    """The scalar sum(g * h') at theta + s * u."""
    moved = {k: params[k] + s * u_params[k] for k in params}
    return np.sum(g * gru_cell_forward(x + s * u_x, h + s * u_h, moved)[0])


numeric = (L(+eps) - L(-eps)) / (2 * eps)
analytic = np.sum(dx * u_x) + np.sum(dh * u_h) + sum(np.sum(grads[k] * u_params[k]) for k in params)
relative_error = abs(numeric - analytic) / (abs(numeric) + abs(analytic))
print(f"finite difference {numeric:.12f}")
print(f"analytic backward {analytic:.12f}")
print(f"relative error    {relative_error:.1e}")
assert relative_error < 1e-7

# %% [markdown]
# The same check for one single weight, CS231n-style: nudge entry `weight_hh[5, 2]` (a row of $W_{hz}$,
# the update gate, since rows $H \ldots 2H-1$ belong to $z$) and compare with that entry of the gradient.

# %%
row, col = 5, 2
bump = np.zeros_like(params["weight_hh"])
bump[row, col] = eps
L_plus = np.sum(g * gru_cell_forward(x, h, {**params, "weight_hh": params["weight_hh"] + bump})[0])
L_minus = np.sum(g * gru_cell_forward(x, h, {**params, "weight_hh": params["weight_hh"] - bump})[0])
numeric_entry = (L_plus - L_minus) / (2 * eps)
analytic_entry = grads["weight_hh"][row, col]
entry_error = abs(numeric_entry - analytic_entry) / (abs(numeric_entry) + abs(analytic_entry))
print(f"dL/dW_hh[{row},{col}]: finite difference {numeric_entry:.10f}, backward {analytic_entry:.10f}, "
      f"relative error {entry_error:.1e}")
assert entry_error < 1e-7

# %% [markdown]
# ## 4. Same numbers as `torch.nn.GRUCell`
#
# The parameter names and shapes are torch's `state_dict`, so weights copy across unchanged. If torch is
# installed we load our parameters into a `torch.nn.GRUCell`, run it in float64, backpropagate the same
# $g$ and compare everything. (Nothing else in goirl-ref needs torch; the tests use it as the oracle.)

# %%
try:
    import torch
except ImportError:
    torch = None
    print("torch is not installed: skipping the comparison with torch.nn.GRUCell")

if torch is not None:
    cell = torch.nn.GRUCell(F_IN, H, dtype=torch.float64)
    cell.load_state_dict({k: torch.tensor(v) for k, v in params.items()})   # strict: same keys, same shapes
    x_t = torch.tensor(x, requires_grad=True)
    h_t = torch.tensor(h, requires_grad=True)
    out_t = cell(x_t, h_t)
    out_t.backward(torch.tensor(g))
    ours = {"h_new": h_new, "dx": dx, "dh": dh, **grads}
    theirs = {"h_new": out_t.detach().numpy(), "dx": x_t.grad.numpy(), "dh": h_t.grad.numpy(),
              **{k: p.grad.numpy() for k, p in cell.named_parameters()}}
    worst = max(np.abs(ours[k] - theirs[k]).max() / np.abs(theirs[k]).max() for k in ours)
    print(f"largest difference to torch, relative to each array's scale: {worst:.1e}")
    assert worst < 1e-12

# %% [markdown]
# ## 5. From one cell to a sequence
#
# `gru_forward(x, mask, h0, params)` runs the cell over the time axis (a loop over time steps, never over
# batch rows). Where `mask` is False the state is carried unchanged and the output row is 0, so padded
# plans of different lengths share one batch; `bigru_forward` runs it both ways, as
# `torch.nn.GRU(bidirectional=True)` on a packed sequence. Row 1 below has only 2 valid steps: its final
# state is the state after step 2.

# %%
T = 4
xs = rng.normal(size=(B, T, F_IN))
mask = np.array([[True, True, True, True], [True, True, False, False]])
outputs, h_last, _ = gru_forward(xs, mask, h, params)
print("outputs of row 1 (steps 3 and 4 are padding):\n", np.round(outputs[1], 4))
assert np.array_equal(h_last[1], outputs[1, 1]) and np.all(outputs[1, 2:] == 0)
assert np.array_equal(h_last[0], outputs[0, 3])

# %% [markdown]
# The other ops follow the same pattern and are tested the same way (torch autograd at rtol $10^{-10}$
# in float64 and centred differences): `graph` (gather, scatter-add, segment max / softmax for the
# fusion layers), `attention` (the additive attention $\texttt{Att}$ of Eq. (9)), `losses` (Huber on the
# per-step distance and the hinge loss of App. A.2) and `optim.AdamW`.
