"""model_summary against closed-form parameter and MAC counts written from the architecture."""

from __future__ import annotations

from hybridpoint.models import model_summary
from hybridpoint.models.paper.info import format_summary


def _resnet_layers(widths, head, dim, size):
    """(cin, cout, k, out_side) of every conv of the paper topology, by hand."""
    w0, w1, w2, w3 = widths
    s = size
    L = [(1, w0, 3, s), (w0, w0, 3, s)]  # stem: convs 1, 2
    L += [(w0, w0, 3, s)] * 3 + [(w0, w0, 3, s // 2)]  # stage 1: convs 3-5, pool, 6
    L += [(w0, w1, 3, s // 2), (w1, w1, 3, s // 2), (w0, w1, 1, s // 2)] + [(w1, w1, 3, s // 2)] * 2  # stage 2 + proj
    L += [(w1, w2, 3, s // 4), (w2, w2, 3, s // 4), (w1, w2, 1, s // 4)] + [(w2, w2, 3, s // 4)] * 2  # stage 3 + proj
    L += [(w2, w3, 3, s // 8), (w3, w3, 3, s // 8), (w2, w3, 1, s // 8)] + [(w3, w3, 3, s // 8)] * 2  # stage 4 + proj
    det = [(w3, head, 3, s // 8), (head, 65, 1, s // 8)]
    des = [(w3, head, 3, s // 8), (head, dim, 1, s // 8)]
    return L, det, des


def _macs(layers):
    return sum(ci * co * k * k * o * o for ci, co, k, o in layers)


def _params(layers):
    # convs followed by BN have no bias; BN has weight and bias per channel
    return sum(ci * co * k * k + 2 * co for ci, co, k, o in layers)


def test_paper_macs_and_params_closed_form():
    enc, det, des = _resnet_layers((64, 128, 256, 512), 256, 256, 320)
    s = model_summary("paper", size=320)
    assert s["macs"]["encoder"] == _macs(enc)
    assert s["macs"]["detector"] == _macs(det)
    assert s["macs"]["descriptor"] == _macs(des)
    assert s["flops"]["total"] == 2 * (_macs(enc) + _macs(det) + _macs(des))
    assert s["parameters"]["encoder"] == _params(enc)
    # heads: the last 1x1 has a bias and no BN
    assert s["parameters"]["detector"] == _params(det[:1]) + 256 * 65 + 65
    assert s["parameters"]["descriptor"] == _params(des[:1]) + 256 * 256 + 256
    assert 110 < s["gflops"] < 130


def test_superpoint_matches_the_published_size():
    # SuperPoint (DeTone et al. 2018): 1.3 M parameters; convs: 1-64-64 | 64-64 | 64-128-128 | 128-128
    enc = [
        (1, 64, 3, 64),
        (64, 64, 3, 64),
        (64, 64, 3, 32),
        (64, 64, 3, 32),
        (64, 128, 3, 16),
        (128, 128, 3, 16),
        (128, 128, 3, 8),
        (128, 128, 3, 8),
    ]
    s = model_summary("superpoint", size=64)
    assert s["macs"]["encoder"] == _macs(enc)
    assert s["parameters"]["encoder"] == _params(enc)
    assert abs(s["parameters"]["total"] - 1.30e6) < 0.01e6
    assert "superpoint" in format_summary(s)


def test_tiny_is_small():
    s = model_summary("tiny")
    enc, det, des = _resnet_layers((8, 16, 32, 64), 32, 64, 320)
    assert s["macs"]["encoder"] == _macs(enc)
    assert s["parameters"]["total"] < 250_000 and s["gflops"] < 2.5
