"""``AlikedNet.features`` for inference on the CPU, the two finest resolutions in row strips.

What it computes is ``features``' (the same ``FeatureField`` and score map, equal up to float
rounding: ``tests/hybridpoint/models/test_strips.py``); how differs. On a CPU most of
``features``' time at the two finest resolutions is not arithmetic: each tensor there (16
or 32 channels of a 736 x 736 or 368 x 368 map: 17 to 35 MB) is fresh memory whose pages
the kernel faults in one by one (about 0.6 ms per MB on the development machine, as long
as the 3x3 convolution that fills it takes), every elementwise pass (SELU, adds,
upsampling) streams it through memory again, and a 1x1 convolution on one thread takes
torch's slow path. Here those layers run strip by strip of image rows, each strip's
intermediates small enough to stay in cache and to be reused from the allocator's free
list. The tensors made at those resolutions are only what later passes or the result read
(block 1's output, which the ``FeatureField`` reads at the keypoints; block 2's
projection, likewise; the two pooled maps; the 8-channel shares of the score head's first
layer; the score map), in a ``Workspace`` that a caller can reuse from call to call. The
passes:

A. Block 1 (two 3x3 convolutions, SELU) per strip of ``rows`` rows, with the two rows of
   halo its convolutions need; each convolution's zero padding is zero rows added at the
   image's top and bottom (and the convolution's own column padding). From the strip:
   its 2 x 2 average pool (block 2's input) and its projection's share of the score
   head's first layer (1x1 to dim/4 channels, SELU, 1x1 to 8), both without halo.
B. Block 2 (the residual block at 1/2 resolution) the same way on the pooled map, and
   from each strip its projection (kept: the field's second part), that projection's
   8 channels of the head's first layer, and its 4 x 4 pool (block 3's input).
C. Blocks 3 and 4 and their projections as ``features`` runs them (1/8 and 1/32).
D. The score head per strip, with three rows of halo for its three 3x3 convolutions:
   the full-resolution share plus the coarse ones upsampled (bilinear,
   ``align_corners=True``: ``F.interpolate``'s source rows and weights, in two separable
   passes: along the columns once per map, along the rows per strip), SELU, the head.

SELU (the network's gate, ``net.Selu``) runs ``fastselu``'s C loop (built on first use with
the system's C compiler): torch's own SELU kernel evaluates expm1 for every vector holding a negative
value, 3.5x the loop's time, and SELU is most of what these layers do besides convolving.
Where no C compiler works (or ``HYBRIDPOINT_COMPILE=0``), torch's SELU runs; the outputs are
the same to float rounding either way (a test runs both).

It needs the inference copy of the network (``fold_batch_norm``: no batch norm left) and
a gray image, and runs without gradients: ``HybridAliked.extract`` runs it on the CPU (under
``inference_mode``). (Fine-tuning's frozen teacher through it took the same s/step as through
``features``, bench/finetune_step.py: the student's backward pass dominates the step.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .net import AlikedNet, FeatureField, _pad32

ROWS = 32  # full-resolution image rows per strip and torch thread, up to MAX_ROWS (multiples of 8: whole
# rows after the two pools); more threads need taller strips to share a strip's convolutions well
MAX_ROWS = 256

_CL = torch.channels_last
_MKLDNN = torch.backends.mkldnn.is_available()


def _take(src: torch.Tensor, src_lo: int, lo: int, hi: int, n: int) -> torch.Tensor:
    """Rows [lo, hi) of a tensor (B, C, rows, W) that holds rows [src_lo, ...) of an n-row map,
    with zero rows where [lo, hi) leaves [0, n) (a 3x3 convolution's zero padding)."""
    a, b = max(lo, 0), min(hi, n)
    t = src[:, :, a - src_lo : b - src_lo]
    if a > lo or b < hi:
        t = F.pad(t, (0, 0, a - lo, hi - b)).contiguous(memory_format=_CL)
    return t


def _conv(x: torch.Tensor, weight: torch.Tensor, bias=None, padding=(0, 0)) -> torch.Tensor:
    """``F.conv2d`` through oneDNN where torch has it: on one thread torch sends a 1x1 (or
    one-channel) convolution of a small batch to its slow path, at a third of oneDNN's speed."""
    if _MKLDNN and x.device.type == "cpu":
        return torch.ops.aten.mkldnn_convolution(x, weight, bias, padding, (1, 1), (1, 1), 1)
    return F.conv2d(x, weight, bias, padding=padding)


def _conv_rows(src, src_lo, lo, hi, n, weight, bias=None):
    """Rows [lo, hi) ∩ [0, n) of a 3x3 convolution (padding 1) of an n-row map, from ``src``
    holding its rows [src_lo, ...) (at least [lo - 1, hi + 1) ∩ [0, n)); the rows and the
    index of the first."""
    lo, hi = max(lo, 0), min(hi, n)
    return _conv(_take(src, src_lo, lo - 1, hi + 1, n), weight, bias, padding=(0, 1)), lo


def _cl(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous(memory_format=_CL)


class _Weights:
    """The inference network's weights in the forms the strips use (made per call: a few tiny
    copies, so that weights changed in place are seen)."""

    def __init__(self, net: AlikedNet):
        b1, b2 = net.block1, net.block2
        for block in (b1, b2, net.block3, net.block4):
            if not (isinstance(block.bn1, torch.nn.Identity) and isinstance(block.bn2, torch.nn.Identity)):
                raise ValueError("strip_features: the network's batch norms are not folded (fold_batch_norm)")
        self.w1, self.b1 = b1.conv1.weight, b1.conv1.bias
        self.w2, self.b2 = b1.conv2.weight, b1.conv2.bias
        self.r1, self.rb1 = b2.conv1.weight, b2.conv1.bias
        self.r2, self.rb2 = b2.conv2.weight, b2.conv2.bias
        self.rd, self.rbd = b2.downsample.weight, b2.downsample.bias
        self.lift1, self.lift2 = net.conv1.weight, net.conv2.weight  # 1x1, no bias
        self.lift3, self.lift4 = net.conv3.weight, net.conv4.weight
        first = net.score_head[0].weight  # (8, dim, 1, 1): the concatenation's channel blocks in order
        c = net.conv1.out_channels
        self.first = [_cl(first[:, j * c : (j + 1) * c]) for j in range(4)]
        self.head = [net.score_head[k].weight for k in (2, 4, 6)]


def _row_lerp(h_in: int, h_out: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``F.interpolate``'s bilinear rows (align_corners=True) from h_in to h_out rows: for each
    output row its two source rows and the second's weight (float32, as torch computes them)."""
    scale = torch.tensor((h_in - 1) / (h_out - 1) if h_out > 1 else 0.0, dtype=torch.float32)
    src = torch.arange(h_out, dtype=torch.float32) * scale
    r0 = src.long().clamp(max=h_in - 1)
    r1 = torch.where(r0 < h_in - 1, r0 + 1, r0)
    lam = (src - r0.float()).clamp(min=0)
    return r0.to(device), r1.to(device), lam.to(device)


class Workspace:
    """Buffers for ``strip_features``' kept tensors, reused from call to call: fresh memory of
    that size is faulted in page by page on every call (on the development machine, a 736 x 736
    image took 368 ms a call with new buffers and 329 ms with reused ones). What a call returns
    lives in these buffers, so it is valid until the next call with the same workspace
    (``HybridAliked.extract`` holds one per thread and uses each result before the next)."""

    def __init__(self):
        self.buffers: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor, cl: bool = True) -> torch.Tensor:
        t = self.buffers.get(name)
        # made under torch.inference_mode, a buffer cannot be written outside it (and the reverse
        # would make every result an ordinary tensor): a new buffer when the mode changed
        if (
            t is None
            or tuple(t.shape) != shape
            or t.dtype != like.dtype
            or t.device != like.device
            or t.is_inference() != torch.is_inference_mode_enabled()
        ):
            fmt = _CL if cl else torch.contiguous_format
            t = self.buffers[name] = torch.empty(shape, device=like.device, dtype=like.dtype, memory_format=fmt)
        return t


@torch.no_grad()
def strip_features(
    net: AlikedNet,
    image: torch.Tensor,
    rows: int | None = None,
    workspace: Workspace | None = None,
) -> tuple[FeatureField, torch.Tensor]:
    """``net.features(image)`` for a gray ``image`` (B, 1, H, W) in [0, 1], ``net`` the inference
    copy (batch norms folded), strip by strip (module docstring) of ``rows`` rows (None:
    ``ROWS`` per torch thread, at most ``MAX_ROWS``); ``workspace``: buffers to reuse (the
    result is valid until its next use), None: new ones."""
    if image.ndim != 4 or image.shape[1] != 1:
        raise ValueError(f"strip_features: a gray image (B, 1, H, W), got {tuple(image.shape)}")
    if rows is None:
        rows = min(ROWS * max(torch.get_num_threads(), 1), MAX_ROWS)
    if rows < 8 or rows % 8:
        raise ValueError(f"strip_features: rows must be a multiple of 8, got {rows}")
    w = _Weights(net)
    ws = workspace if workspace is not None else Workspace()

    act = net.gate  # in place, without gradients by fastselu's loop (net.Selu)

    img, pad, (h, wd) = _pad32(image.float())  # (B, 3, Hp, Wp): the gray image three times
    img = _cl(img)  # (one channel would be the same convolution with summed weights, but oneDNN
    # writes a one-channel input's output channels-first, and converting it costs 3x the layer)
    b, _, hp, wp = img.shape
    c1, c2 = w.w2.shape[0], w.r2.shape[0]
    k8 = w.first[0].shape[0]
    # A. block 1 per strip: its pool and its share of the score head's first layer
    x1 = ws.get("x1", (b, c1, hp, wp), img)
    x1p = ws.get("x1p", (b, c1, hp // 2, wp // 2), img)
    s1 = ws.get("s1", (b, k8, hp, wp), img)
    for r0 in range(0, hp, rows):
        r1 = min(r0 + rows, hp)
        y, lo = _conv_rows(img, 0, r0 - 1, r1 + 1, hp, w.w1, w.b1)
        y, _ = _conv_rows(act(y), lo, r0, r1, hp, w.w2, w.b2)
        y = act(y)
        x1[:, :, r0:r1] = y
        x1p[:, :, r0 // 2 : r1 // 2] = F.avg_pool2d(y, 2)
        s1[:, :, r0:r1] = _conv(act(_conv(y, w.lift1)), w.first[0])
    # B. block 2 per strip of the pooled map: its projection (kept), that one's share, its pool
    hh, wh = hp // 2, wp // 2
    p2 = ws.get("p2", (b, w.lift2.shape[0], hh, wh), img)
    s2 = ws.get("s2", (b, k8, hh, wh), img)
    x2p = ws.get("x2p", (b, c2, hh // 4, wh // 4), img)
    rh = rows // 2
    for r0 in range(0, hh, rh):
        r1 = min(r0 + rh, hh)
        y, lo = _conv_rows(x1p, 0, r0 - 1, r1 + 1, hh, w.r1, w.rb1)
        y, _ = _conv_rows(act(y), lo, r0, r1, hh, w.r2, w.rb2)
        y = act(y.add_(_conv(x1p[:, :, r0:r1], w.rd, w.rbd)))
        x2p[:, :, r0 // 4 : r1 // 4] = F.avg_pool2d(y, 4)
        p = act(_conv(y, w.lift2))
        p2[:, :, r0:r1] = p
        s2[:, :, r0:r1] = _conv(p, w.first[1])
    # C. blocks 3 and 4 as features runs them
    x3 = net.block3(x2p)
    x4 = net.block4(net.pool4(x3))
    # channels-last parts: grid_sample (the descriptors' reads) is 4x faster on them than on planes
    p3, p4 = act(_conv(_cl(x3), w.lift3)), act(_conv(_cl(x4), w.lift4))
    ups = []  # each coarse share upsampled along the columns: (B, h_j, Wp * 8), and its row weights
    for e in (s2, F.conv2d(p3, w.first[2]), F.conv2d(p4, w.first[3])):
        e = F.interpolate(e, size=(e.shape[2], wp), mode="bilinear", align_corners=True)
        ups.append((e.permute(0, 2, 3, 1).reshape(b, e.shape[2], wp * k8), *_row_lerp(e.shape[2], hp, img.device)))
    # D. the score head per strip
    score = ws.get("score", (b, 1, hp, wp), img, cl=False)
    for r0 in range(0, hp, rows):
        r1 = min(r0 + rows, hp)
        c0, c1_ = max(r0 - 3, 0), min(r1 + 3, hp)
        s = s1[:, :, c0:c1_].permute(0, 2, 3, 1).reshape(b, c1_ - c0, wp * k8)  # a view of s1: not written
        for u, i0, i1, lam in ups:
            # the strip's rows of the share: a (rows, span) matrix of the two weights of each row times
            # the span of source rows they read (a few rows; a gather along rows is 10x slower)
            lo, hi = int(i0[c0]), int(i1[c1_ - 1]) + 1
            a = torch.zeros((c1_ - c0, hi - lo), dtype=s.dtype, device=s.device)
            r = torch.arange(c1_ - c0, device=s.device)
            a.index_put_((r, i0[c0:c1_] - lo), 1 - lam[c0:c1_], accumulate=True)
            a.index_put_((r, i1[c0:c1_] - lo), lam[c0:c1_], accumulate=True)
            s = torch.baddbmm(s, a.expand(b, -1, -1), u[:, lo:hi])
        t = act(s.view(b, c1_ - c0, wp, k8)).permute(0, 3, 1, 2)  # (B, 8, rows, Wp), channels-last
        t, lo = _conv_rows(t, c0, r0 - 2, r1 + 2, hp, w.head[0])
        t, lo = _conv_rows(act(t), lo, r0 - 1, r1 + 1, hp, w.head[1])
        t, _ = _conv_rows(act(t), lo, r0, r1, hp, w.head[2])
        score[:, :, r0:r1] = torch.sigmoid_(t)
    if any(pad):
        score = score[..., pad[2] : pad[2] + h, pad[0] : pad[0] + wd]
    return FeatureField([x1, p2, p3, p4], (h, wd), (pad[0], pad[2]), lift=net.conv1), score


def inference_features(
    net, image: torch.Tensor, workspace: Workspace | None = None
) -> tuple[FeatureField, torch.Tensor]:
    """``net.features(image)`` without gradients for an inference copy (batch norms folded): on
    a CPU, for an ``AlikedNet`` and a gray image, ``strip_features`` (in ``workspace``'s buffers
    where one is given: the result is valid until its next use); otherwise (a GPU, CPU autocast)
    ``features``."""
    if not isinstance(net, AlikedNet):
        with torch.no_grad():
            return net.features(image)
    if image.device.type == "cpu" and image.ndim == 4 and image.shape[1] == 1 and not torch.is_autocast_enabled("cpu"):
        return strip_features(net, image, workspace=workspace)  # (float32 throughout: not under autocast)
    with torch.no_grad():
        return AlikedNet.features(net, image)
