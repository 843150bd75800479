"""Parameter counts and FLOPs of a model (``hybrid-train model-info``).

FLOPs are counted analytically from the convolutions actually run on one
``size x size`` image (forward hooks record each Conv2d's output shape):
MACs of a conv = output elements x (in_channels / groups) x kh x kw, and
FLOPs = 2 x MACs (a multiply and an add). Batch norm, activations, pooling, biases,
the softmax and the L2 normalisation are O(outputs) and left out (< 1% here).
"""

from __future__ import annotations

import torch
from torch import nn

from .net import build_model
from .presets import ModelConfig, model_config, preset_name

NETWORKS = {"encoder": "f", "detector": "g", "descriptor": "d"}


def conv_macs(net: nn.Module, size: int | tuple[int, int] = 320) -> dict[str, int]:
    """MACs per named child of ``net`` (encoder, detector, descriptor) for one image."""
    h, w = (size, size) if isinstance(size, int) else size
    macs: dict[str, int] = {name: 0 for name, _ in net.named_children()}
    hooks = []
    for name, child in net.named_children():
        for m in child.modules():
            if isinstance(m, nn.Conv2d):

                def hook(mod, inp, out, name=name):
                    kh, kw = mod.kernel_size
                    macs[name] += out.numel() // out.shape[0] * (mod.in_channels // mod.groups) * kh * kw

                hooks.append(m.register_forward_hook(hook))
    was_training = net.training
    net.eval()
    try:
        with torch.no_grad():
            net(torch.zeros(1, 1, h, w))
    finally:
        net.train(was_training)
        for hk in hooks:
            hk.remove()
    return macs


def model_summary(preset_or_config: str | ModelConfig | dict = "paper", size: int = 320) -> dict:
    """Parameters and FLOPs per ``size x size`` image of a model.

    Returns:
        ``{"preset": name or None, "config": dict, "size": size,
        "parameters": {"total", "encoder", "detector", "descriptor"},
        "macs": {same keys}, "flops": {same keys} (= 2 x macs), "gflops": total / 1e9}``.
        encoder, detector and descriptor are the paper's f, g and d.
    """
    cfg = model_config(preset_or_config)
    net = build_model(cfg)
    params = {name: sum(p.numel() for p in getattr(net, name).parameters()) for name in NETWORKS}
    params = {"total": sum(params.values()), **params}
    macs = conv_macs(net, size)
    macs = {"total": sum(macs.values()), **{k: macs[k] for k in NETWORKS}}
    flops = {k: 2 * v for k, v in macs.items()}
    return {
        "preset": preset_or_config if isinstance(preset_or_config, str) else preset_name(cfg),
        "config": cfg.to_dict(),
        "size": size,
        "parameters": params,
        "macs": macs,
        "flops": flops,
        "gflops": flops["total"] / 1e9,
    }


def format_summary(summary: dict) -> str:
    """A few human-readable lines of a ``model_summary``."""
    p, f = summary["parameters"], summary["flops"]
    s = summary["size"]
    lines = [
        f"model {summary['preset'] or '(custom)'}: {p['total'] / 1e6:.3f} M parameters, "
        f"{f['total'] / 1e9:.2f} GFLOPs per {s}x{s} image"
    ]
    for name, letter in NETWORKS.items():
        lines.append(f"  {letter} {name:<10} {p[name] / 1e6:8.3f} M params  {f[name] / 1e9:8.2f} GFLOPs")
    return "\n".join(lines)
