"""The one initialisation of every network (SPEC §7): the paper's Sonnet/TF defaults.

The authors' stack (Sonnet on TensorFlow) initialises every linear and
convolutional layer with a truncated normal of std ``1/√fan_in`` (cut at two
standard deviations, as ``tf.truncated_normal_initializer``), biases at zero,
and its LSTM with the same rule over the concatenated [input, hidden] (one
matrix in Sonnet) plus a forget-gate bias of 1.

Why not PyTorch's defaults: their uniform ±1/√fan_in biases dominate the
vision encoder's last layer, so its latents hardly differ between frames at
step 0 (per-dimension std 0.0004–0.0015 over real frames), raw dot-product
logits start constant and L3/CMDC sit at a saddle; and an LSTM forget bias of
~0 makes the last step forget all but the last few inputs of 200.
"""

from __future__ import annotations

import math

import torch
from torch import nn

FORGET_GATE_BIAS = 1.0
TRUNCATION = 2.0  # in standard deviations (TF's truncated normal)


def _trunc_normal_(weight: torch.Tensor, fan_in: int) -> None:
    std = 1.0 / math.sqrt(max(1, fan_in))
    nn.init.trunc_normal_(weight, mean=0.0, std=std, a=-TRUNCATION * std, b=TRUNCATION * std)


def _init_lstm_(lstm: nn.LSTM) -> None:
    hidden = lstm.hidden_size
    for name, param in lstm.named_parameters():
        layer_in = lstm.input_size if "_l0" in name else hidden * (2 if lstm.bidirectional else 1)
        if name.startswith("weight_"):
            _trunc_normal_(param.data, layer_in + hidden)  # Sonnet: one linear over [input, h]
        elif name.startswith("bias_"):
            nn.init.zeros_(param.data)
            if name.startswith("bias_ih"):  # PyTorch gate order i, f, g, o; bias_hh stays 0, sum = 1
                param.data[hidden : 2 * hidden] = FORGET_GATE_BIAS


@torch.no_grad()
def paper_init_(module: nn.Module) -> nn.Module:
    """Re-initialises every Linear, Conv2d and LSTM inside ``module`` in place (Sonnet/TF defaults).

    Args:
      module: any network (encoders, heads, predictors, decoder, classifier).

    Returns:
      ``module`` itself, for chaining.
    """
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)):
            fan_in = m.weight[0].numel()  # in_features, or in_channels × kernel size
            _trunc_normal_(m.weight.data, fan_in)
            if m.bias is not None:
                nn.init.zeros_(m.bias.data)
        elif isinstance(m, nn.LSTM):
            _init_lstm_(m)
    return module
