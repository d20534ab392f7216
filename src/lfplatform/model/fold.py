"""BatchNorm folded into the convolution before it, for inference (eval mode).

In eval mode a BatchNorm is the per-channel affine map y = gamma (x - mean) / sqrt(var + eps) + beta with its
running statistics; after a convolution it can be merged into the convolution's weights and bias
(W' = W s, b' = (b - mean) s + beta, s = gamma / sqrt(var + eps)), which saves one full pass over every
activation map. The folded network computes the same function (to float rounding: the tests hold it to
1e-5) with the same convolution FLOPs; it is for inference only: it has no BatchNorm left to train.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from lfplatform.model.blocks import ResidualBlock
from lfplatform.model.runtime import memory_format_of


@torch.no_grad()
def fold_into(conv: nn.Conv2d | nn.ConvTranspose2d, bn: nn.BatchNorm2d) -> None:
    """Merge eval-mode ``bn`` into ``conv`` (in place; ``conv`` gains a bias). Computed in float64."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("fold_batchnorm: a BatchNorm without running statistics cannot be folded")
    scale = bn.running_var.double().add(bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.double()
    shift = -bn.running_mean.double() * scale
    if bn.bias is not None:
        shift = shift + bn.bias.double()
    weight = conv.weight
    # Conv2d weights are (out, in/groups, kh, kw); ConvTranspose2d weights are (in, out/groups, kh, kw).
    if isinstance(conv, nn.ConvTranspose2d):
        if conv.groups != 1:
            raise ValueError("fold_batchnorm: grouped transposed convolutions are not supported")
        view = (1, -1, 1, 1)
    else:
        view = (-1, 1, 1, 1)
    new_weight = (weight.double() * scale.view(view)).to(weight.dtype)
    old_bias = conv.bias.double() if conv.bias is not None else torch.zeros_like(scale)
    new_bias = (old_bias * scale + shift).to(weight.dtype)
    weight.copy_(new_weight)
    if conv.bias is None:
        conv.bias = nn.Parameter(new_bias.to(weight.device), requires_grad=False)
    else:
        conv.bias.copy_(new_bias)


def _is_pair(first: nn.Module, second: nn.Module) -> bool:
    return isinstance(first, (nn.Conv2d, nn.ConvTranspose2d)) and type(second) is nn.BatchNorm2d


def _fold_children(module: nn.Module) -> int:
    folded = 0
    if isinstance(module, ResidualBlock):
        for conv_name, bn_name in (("conv1", "bn1"), ("conv2", "bn2")):
            conv, bn = getattr(module, conv_name), getattr(module, bn_name)
            if _is_pair(conv, bn):
                fold_into(conv, bn)
                setattr(module, bn_name, nn.Identity())
                folded += 1
    if isinstance(module, nn.Sequential):
        names = list(module._modules)
        for first, second in zip(names, names[1:]):
            if _is_pair(module._modules[first], module._modules[second]):
                fold_into(module._modules[first], module._modules[second])
                module._modules[second] = nn.Identity()
                folded += 1
    for child in module.children():
        folded += _fold_children(child)
    return folded


def fold_batchnorm(network: nn.Module) -> nn.Module:
    """An eval-mode copy of ``network`` with every BatchNorm2d that directly follows a convolution (in a
    :class:`~torch.nn.Sequential` or a :class:`~lfplatform.model.blocks.ResidualBlock`) folded into it and
    replaced by ``nn.Identity``. ``network`` itself is left unchanged. The copy keeps the memory format.

    Its outputs equal ``network.eval()``'s to float rounding (1e-5 in the tests); the copy is for inference.
    """
    memory_format = memory_format_of(network)
    folded = copy.deepcopy(network).eval()
    _fold_children(folded)
    for parameter in folded.parameters():
        parameter.requires_grad_(False)
    return folded.to(memory_format=memory_format)


def count_batchnorms(network: nn.Module) -> int:
    """BatchNorm2d layers left in ``network`` (0 after :func:`fold_batchnorm` of a LaserFlow network)."""
    return sum(isinstance(m, nn.BatchNorm2d) for m in network.modules())
