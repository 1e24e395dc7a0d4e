"""Autograd-free neural-network ops: pure ``*_forward`` / ``*_backward`` function pairs.

Conventions (docs/design.md, "The op convention"):

* float64 by default (``DTYPE``); float32 inputs stay float32 (``dtypes.as_float``).
* ``op_forward(x, [params,] ...) -> (out, cache)``; ``cache`` is a NamedTuple.
* Parameter-free ops: ``op_backward(dout, cache) -> dx`` (a tuple when the op has several inputs).
* Parametrised ops: ``op_backward(dout, cache) -> (dx, grads)``; ``params`` and ``grads`` are plain
  dicts of arrays with the same keys, in torch's layout and torch's ``state_dict`` names.
* Backward never writes to its inputs or to the cache.

This package imports nothing else of the project.
"""

from .activations import (
    relu_forward, relu_backward, leaky_relu_forward, leaky_relu_backward,
    tanh_forward, tanh_backward, sigmoid_forward, sigmoid_backward,
    logsigmoid_forward, logsigmoid_backward,
)
from .softmax import (
    softmax_forward, softmax_backward, log_softmax_forward, log_softmax_backward,
    logsumexp_forward, logsumexp_backward,
)
from .linear import linear_forward, linear_backward, init_linear
from .norm import (
    layer_norm_forward, layer_norm_backward, group_norm_forward, group_norm_backward,
    init_layer_norm, init_group_norm,
)
from .conv import (
    conv1d_forward, conv1d_backward, conv2d_forward, conv2d_backward,
    conv1x1_forward, conv1x1_backward, upsample1d_forward, upsample1d_backward, init_conv,
)
from .graph import (
    gather_forward, gather_backward, scatter_add_forward, scatter_add_backward,
    segment_max_forward, segment_max_backward, segment_softmax_forward, segment_softmax_backward,
)
from .rnn import (
    gru_cell_forward, gru_cell_backward, gru_forward, gru_backward, bigru_forward, bigru_backward,
    init_gru_cell, init_bigru,
)
from .attention import (  # noqa: E402
    additive_attention_forward, additive_attention_backward, init_attention, project_keys,
)
from .blocks import (  # noqa: E402
    mlp_forward, mlp_backward, residual_block_forward, residual_block_backward, init_mlp, init_residual_block,
)
from .losses import (
    huber_distance_forward, huber_distance_backward, hinge_forward, hinge_backward,
)
from .optim import AdamW  # noqa: E402
from .params import subparams, accumulate, save_npz, load_npz, check_finite  # noqa: E402
from .dtypes import DTYPE, as_float, cast_params, check_dtype  # noqa: E402
