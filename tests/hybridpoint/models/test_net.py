"""Model topology (conv count, pool positions, shortcuts), output contract per preset, config errors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hybridpoint.config import merge
from hybridpoint.io import InputError
from hybridpoint.models import PRESETS, ModelConfig, build_model, model_config
from hybridpoint.models.paper.encoder import BasicBlock


def _conv_resolutions(encoder: nn.Module, size: int):
    """(kernel, in, out, output height) of every conv of the encoder, in execution order."""
    seen = []
    hooks = [
        m.register_forward_hook(
            lambda mod, i, o: seen.append((mod.kernel_size[0], mod.in_channels, mod.out_channels, o.shape[-2]))
        )
        for m in encoder.modules()
        if isinstance(m, nn.Conv2d)
    ]
    with torch.no_grad():
        encoder.eval()(torch.zeros(1, 1, size, size))
    for h in hooks:
        h.remove()
    return seen


def test_paper_encoder_has_18_convs_pooled_after_5_10_14():
    seen = _conv_resolutions(build_model("tiny").encoder, 64)  # same topology as paper
    convs = [s for s in seen if s[0] == 3]
    proj = [s for s in seen if s[0] == 1]
    assert len(convs) == 18
    # convs 1-5 at full resolution, 6-10 at 1/2, 11-14 at 1/4, 15-18 at 1/8
    assert [c[3] for c in convs] == [64] * 5 + [32] * 5 + [16] * 4 + [8] * 4
    w = (8, 16, 32, 64)
    assert [c[2] for c in convs] == [w[0]] * 6 + [w[1]] * 4 + [w[2]] * 4 + [w[3]] * 4
    # 1x1 projection shortcuts where the width changes: first block of stages 2, 3, 4
    assert [(p[1], p[2], p[3]) for p in proj] == [(8, 16, 32), (16, 32, 16), (32, 64, 8)]


def test_superpoint_encoder_is_vgg_with_128_channels():
    seen = _conv_resolutions(build_model("superpoint").encoder, 64)
    assert [(s[0], s[2], s[3]) for s in seen] == [
        (3, 64, 64),
        (3, 64, 64),
        (3, 64, 32),
        (3, 64, 32),
        (3, 128, 16),
        (3, 128, 16),
        (3, 128, 8),
        (3, 128, 8),
    ]


def test_block_with_inner_pool_pools_its_shortcut():
    torch.manual_seed(0)
    cfg = PRESETS["tiny"]
    block = BasicBlock(8, 8, cfg, pool_mid=True, pool_end=False).eval()
    for m in block.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.normal_()
            m.running_var.uniform_(0.5, 2)
    x = torch.randn(2, 8, 16, 16)
    c1, bn1, c2, bn2 = block.conv1[0], block.conv1[1], block.conv2[0], block.conv2[1]

    def bn(t, m):
        return (t - m.running_mean[:, None, None]) / torch.sqrt(m.running_var[:, None, None] + m.eps) * m.weight[
            :, None, None
        ] + m.bias[:, None, None]

    y = F.leaky_relu(bn(F.conv2d(x, c1.weight, padding=1), bn1), 0.01)
    y = bn(F.conv2d(F.max_pool2d(y, 2), c2.weight, padding=1), bn2)
    ref = F.leaky_relu(y + F.max_pool2d(x, 2), 0.01)
    torch.testing.assert_close(block(x), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("preset,dim", [("tiny", 64), ("small", 128), ("superpoint", 256), ("paper", 256)])
def test_output_contract(preset, dim):
    net = build_model(preset).eval()
    size = (64, 64) if preset == "paper" else (40, 56)
    with torch.no_grad():
        out = net(torch.rand(2, 1, *size))
    h, w = size[0] // 8, size[1] // 8
    assert out["logits"].shape == (2, 65, h, w)
    assert out["descriptors"].shape == (2, dim, h, w)
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(2, h, w))


def test_channels_last_gives_the_same_output():
    net = build_model("tiny").eval()
    x = torch.rand(2, 1, 32, 48)
    with torch.no_grad():
        ref = net(x)
        net_cl = net.to(memory_format=torch.channels_last)
        out = net_cl(x.to(memory_format=torch.channels_last))
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-5, rtol=1e-4)


def test_bad_inputs_and_configs():
    net = build_model("tiny")
    with pytest.raises(InputError, match="multiples of 8"):
        net(torch.rand(1, 1, 30, 32))
    with pytest.raises(InputError, match=r"\(B, 1, H, W\)"):
        net(torch.rand(1, 3, 32, 32))
    with pytest.raises(InputError, match="unknown preset"):
        build_model("huge")
    with pytest.raises(InputError, match="pool_after"):
        ModelConfig(pool_after=(5, 10, 18))
    with pytest.raises(InputError, match="unknown key"):
        model_config({"preset": "tiny", "widht": 3})
    # a dict over a preset; a checkpoint's dict round-trips
    cfg = model_config({"preset": "tiny", "descriptor_dim": 32})
    assert cfg.widths == (8, 16, 32, 64) and cfg.descriptor_dim == 32
    assert model_config(PRESETS["small"].to_dict()) == PRESETS["small"]
    assert merge(ModelConfig(), {"pool_after": [6, 10, 14]}).pool_after == (6, 10, 14)
