"""ONNX export of the shipped extractor (the ``aliked`` family): ``hybrid-train export --onnx OUT.onnx``.

The exported graph is the whole of ``HybridAliked.extract`` after the resize, for a fixed
top-k size K = min(``max_keypoints``, H W):

input
  ``image``: float32 (1, 1, H, W), a grayscale image in [0, 1] (uint8 / 255), already
  resized by the inference rule's scale (below). H and W are fixed, or any (``dynamic``).
outputs
  ``keypoints`` (K, 2) float32 (x, y) pixels of the input (centre of pixel (0, 0) at (0, 0)),
  ``scores`` (K,), ``descriptors`` (K, D) unit rows, ``num_keypoints`` () int64: the first
  ``num_keypoints`` rows are the keypoints, by descending score; the rest are zeros.
  ``score_map`` (1, 1, H, W) and ``feature_map`` (1, D, H, W), the dense maps (``AlikedNet.dense``).

Steps inside the graph (exactly ``aliked.detect`` and ``SDDH``; README "Outside Python: ONNX"):

1. dense maps: replicate-pad to a multiple of 32 (the odd pixel at the bottom / right), the
   network, crop back;
2. NMS on the score map S with radius r = ``nms_radius``: a pixel is a maximum if it equals the
   max of its (2r+1)^2 window; two more rounds recover maxima suppressed only by suppressed
   pixels (SuperGlue's ``simple_nms``); keep S > ``threshold``; of kept pixels within r of
   each other (exact ties) only the one with the largest raster index y * W + x stays;
3. drop pixels with x < border, x > W - 1 - border (and the same for y);
4. top-K by score, ties in raster order;
5. soft-argmax refinement over the (2r+1)^2 window (outside the map counts as 0):
   offset = sum softmax((S_win - max S_win) / 0.1) * (dx, dy); the score is S bilinearly
   sampled at the refined point (align_corners: pixel centres at integers); keypoints
   with score < ``min_score`` are dropped (0: none); re-sorted by that score (stable);
6. SDDH descriptors at the refined points (see ``aliked.SDDH``), L2-normalised.

Outside the graph (``onnx_extract``, written into the file's metadata): a fisheye image is
resized by ``fisheye_scale``, or where the metadata's ``fisheye_scales`` lists (side, scale)
points by the scale of the point nearest the image's longer side by ratio (a perspective one by
``perspective_scale``), with bilinear
interpolation on pixel centres (OpenCV ``INTER_LINEAR``) to round(W s) x round(H s), and the
keypoints are mapped back by x_in = (x + 0.5) / s - 0.5.

What had to be rewritten for torch.export (torch 2.13, ``torch.onnx.export(dynamo=True)``),
with the same parameters and arithmetic: ``AlikedNet.dense`` branches on the size
(``if ph or pw``), which torch.export cannot decide for a symbolic H and W, so
``OnnxExtractor.dense`` always pads (by 0 where nothing is needed) and crops around the
same network body (``AlikedNet.dense_padded``); ``detect`` takes a
variable number of keypoints (``torch.nonzero``, Python loops over the batch), so here
NMS, the border and the top-K are masks and ``TopK`` over the flattened map with a fixed
K = min(``max_keypoints``, H W) and a validity count; ``SDDH.forward`` branches on the
keypoint count (``if n == 0``, data-dependent in a dynamic export), so ``_sddh`` repeats it
without the branch, gathering patches by flat indices. The rest of the network, the
pure-torch deformable convolution included (``deform.py``: ``grid_sample`` becomes ONNX
``GridSample``, bilinear, zeros outside, align_corners), exports as it is.

Needs the optional packages onnx and onnxscript (torch's ONNX exporter), and onnxruntime to
run the result: ``pip install 'hybridpoint[onnx]'``.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import json
import logging
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...io import InputError, atomic_path
from ..checkpoint import shipped_checkpoint, to_float_image
from ..paper.model import HybridPoint
from .model import HybridAliked, InferenceConfig
from .net import SDDH, AlikedNet

ONNX_FORMAT = "hybridpoint-onnx"
ONNX_FORMAT_VERSION = 1
INPUT_NAME = "image"
OUTPUT_NAMES = ("keypoints", "scores", "descriptors", "num_keypoints", "score_map", "feature_map")
# 8: the SDDH patch and the refinement window fit; 4096: raster indices (the NMS tie break,
# float32) stay exact up to 2^24 pixels
MIN_SIDE, MAX_SIDE = 8, 4096
REFINE_TEMPERATURE = 0.1  # aliked.refine_keypoints' default
DYNAMIC_EXAMPLE = (250, 230)  # the traced example of a dynamic export: not multiples of 32, H != W


def check_size(height: int | None, width: int | None, dynamic: bool = False) -> tuple[int, int] | None:
    """The export's input size from the command's options: (H, W), or None for any size."""
    if dynamic and (height is not None or width is not None):
        raise InputError("--dynamic: give either --dynamic or --height and --width, not both")
    if height is None and width is None:
        return None
    if height is None or width is None:
        raise InputError("--height and --width: give both (or neither, for any size)")
    for name, v in (("--height", height), ("--width", width)):
        if not MIN_SIDE <= v <= MAX_SIDE:
            raise InputError(f"{name}: expected {MIN_SIDE} to {MAX_SIDE} pixels, got {v}")
    return int(height), int(width)


def _max_pool(x: torch.Tensor, r: int) -> torch.Tensor:
    """(1, 1, H, W) -> the max over each (2r+1)^2 window (outside ignored), as postprocess._max_pool."""
    return F.max_pool2d(x, kernel_size=2 * r + 1, stride=1, padding=r)


def _nms(scores: torch.Tensor, r: int, threshold: float) -> torch.Tensor:
    """postprocess.nms (iterations 2, threshold, raster tie break) on (1, 1, H, W) -> bool mask."""
    if r == 0:
        return scores > threshold
    zeros = torch.zeros_like(scores)
    keep = scores == _max_pool(scores, r)
    for _ in range(2):
        suppressed = _max_pool(keep.to(scores.dtype), r) > 0
        rest = torch.where(suppressed, zeros, scores)
        keep = keep | ((rest == _max_pool(rest, r)) & ~suppressed)
    keep = keep & (scores > threshold)
    h, w = scores.shape[-2:]
    index = torch.arange(h * w, device=scores.device, dtype=scores.dtype).reshape(1, 1, h, w)
    marked = torch.where(keep, index, torch.full_like(index, -1.0))
    return keep & (marked == _max_pool(marked, r))


def _refine(score: torch.Tensor, kp: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
    """aliked.refine_keypoints on (1, 1, H, W) and (K, 2) int64 (x, y) -> refined (K, 2), scores (K,)."""
    h, w = score.shape[-2:]
    k = 2 * r + 1
    padded = F.pad(score, (r, r, r, r)).reshape(-1)  # zeros outside, rows of w + 2r
    d = torch.arange(k, device=score.device)
    rows = kp[:, 1, None, None] + d[None, :, None]
    cols = kp[:, 0, None, None] + d[None, None, :]
    win = padded[(rows * (w + 2 * r) + cols).reshape(-1, k * k)]  # (K, k*k) rows then cols
    dd = d.to(score.dtype) - r
    grid = torch.stack([dd.repeat(k), dd.repeat_interleave(k)], dim=-1)  # (k*k, 2) (dx, dy)
    wgt = torch.softmax((win - win.max(dim=1, keepdim=True).values) / REFINE_TEMPERATURE, dim=1)
    xy = kp.to(score.dtype) + wgt @ grid
    gx = xy[:, 0] * (2.0 / torch.sym_max(w - 1, 1)) - 1.0
    gy = xy[:, 1] * (2.0 / torch.sym_max(h - 1, 1)) - 1.0
    g = torch.stack([gx, gy], dim=-1).reshape(1, 1, -1, 2)
    s = F.grid_sample(score, g, mode="bilinear", align_corners=True).reshape(-1)
    return xy, s


def _sddh(head: SDDH, fmap: torch.Tensor, kp: torch.Tensor) -> torch.Tensor:
    """SDDH.forward for one (1, C, H, W) map and (K, 2) float keypoints -> (K, C) unit rows."""
    _, c, h, w = fmap.shape
    ps, m = head.kernel, head.n_pos
    lim = torch.sym_max(h, w) / 4.0
    corner = (kp.long() - ps / 2 + 1).long()  # truncation towards zero, as SDDH._patches
    cx = corner[:, 0].clamp(min=0, max=w - 1 - ps)
    cy = corner[:, 1].clamp(min=0, max=h - 1 - ps)
    rr = torch.arange(ps, device=fmap.device)
    rows = (cy[:, None] + rr[None]).reshape(-1, ps, 1).expand(-1, ps, ps)
    cols = (cx[:, None] + rr[None]).reshape(-1, 1, ps).expand(-1, ps, ps)
    n = kp.shape[0]
    patch = fmap.reshape(c, h * w)[:, (rows * w + cols).reshape(-1)].reshape(c, n, ps, ps).permute(1, 0, 2, 3)
    off = head.offset_conv(patch).clamp(-lim, lim)[:, :, 0, 0].reshape(n, 2, m).permute(0, 2, 1)  # (K, M, 2)
    px = (kp[:, None, 0] + off[..., 0]) * (2.0 / (w - 1)) - 1.0
    py = (kp[:, None, 1] + off[..., 1]) * (2.0 / (h - 1)) - 1.0
    pos = torch.stack([px, py], dim=-1).reshape(1, n * m, 1, 2)
    feat = F.grid_sample(fmap, pos, mode="bilinear", align_corners=True)
    feat = feat.reshape(c, n, m, 1).permute(1, 0, 2, 3)  # (K, C, M, 1)
    feat = F.selu(head.sf_conv(feat)).squeeze(-1)  # (K, C, M)
    desc = torch.einsum("ncp,pcd->nd", feat, head.agg_weights)
    return F.normalize(desc, p=2.0, dim=1)


class OnnxExtractor(nn.Module):
    """What the ONNX graph computes (module docstring); ``forward`` runs in torch too."""

    def __init__(
        self,
        net: AlikedNet,
        threshold: float,
        nms_radius: int,
        border: int,
        max_keypoints: int,
        min_score: float = 0.0,
    ):
        super().__init__()
        self.net = net
        self.threshold, self.nms_radius, self.border = float(threshold), int(nms_radius), int(border)
        self.max_keypoints, self.min_score = int(max_keypoints), float(min_score)

    def dense(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """AlikedNet.dense without its shape branch (always pads, by 0 where nothing is needed)."""
        image = image.expand(-1, 3, -1, -1)
        h, w = image.shape[-2:]
        ph, pw = (h + 31) // 32 * 32 - h, (w + 31) // 32 * 32 - w  # (-h) % 32, (-w) % 32
        pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)
        fmap, score = self.net.dense_padded(F.pad(image, pad, mode="replicate"))
        fmap = fmap[..., pad[2] : pad[2] + h, pad[0] : pad[0] + w]
        score = score[..., pad[2] : pad[2] + h, pad[0] : pad[0] + w]
        return fmap, score

    def forward(self, image: torch.Tensor):
        fmap, score = self.dense(image)
        h, w = score.shape[-2:]
        r, b = self.nms_radius, self.border
        keep = _nms(score, r, self.threshold)
        ys = torch.arange(h, device=score.device)[:, None]
        xs = torch.arange(w, device=score.device)[None, :]
        keep = keep & ((ys >= b) & (ys < h - b) & (xs >= b) & (xs < w - b))
        flat_keep = keep.reshape(-1)
        k = torch.sym_min(self.max_keypoints, h * w)
        # ONNX TopK breaks ties towards the lower index: raster order, as the stable sort of detect
        flat = score.reshape(-1)
        top = torch.topk(torch.where(flat_keep, flat, torch.full_like(flat, -1.0)), k)
        valid = flat_keep[top.indices]
        # (K, 2) int64 (x, y), gathered from coordinate grids (a remainder by a symbolic W does not export)
        grid_x, grid_y = (xs + 0 * ys).reshape(-1), (ys + 0 * xs).reshape(-1)
        kp = torch.stack([grid_x[top.indices], grid_y[top.indices]], dim=-1)
        xy, s = _refine(score, kp, r)
        if self.min_score > 0:
            valid = valid & (s >= self.min_score)
        order = torch.topk(torch.where(valid, s, torch.full_like(s, -1.0)), k).indices  # refined scores are >= 0
        xy, s, valid = xy[order], s[order], valid[order]
        desc = _sddh(self.net.desc_head, fmap, xy)
        zero = torch.zeros_like(s)
        return (
            torch.where(valid[:, None], xy, zero[:, None]),
            torch.where(valid, s, zero),
            torch.where(valid[:, None], desc, torch.zeros_like(desc)),
            valid.sum(),
            score,
            fmap,
        )


def fisheye_rule_text(inf) -> str:
    """How a fisheye image's scale is chosen, in words (the metadata's inference_rule)."""
    if not inf.fisheye_scales:
        return f"fisheye_scale={inf.fisheye_scale:g}"
    pts = ", ".join(f"{side} px: {scale:g}" for side, scale in inf.fisheye_scales)
    return (
        f"the scale of the fisheye_scales point ({pts}) whose side is nearest the image's longer side "
        "by ratio, |log(side / point)| least (a tie: the smaller point)"
    )


def inference_metadata(model, size: tuple[int, int] | None, max_keypoints: int, checkpoint: str) -> dict[str, str]:
    """The ONNX file's metadata_props: the inference rule, for users outside Python."""
    inf = model.inference
    rule = {
        "fisheye_scale": inf.fisheye_scale,
        "fisheye_scales": [list(p) for p in inf.fisheye_scales],
        "perspective_scale": inf.perspective_scale,
        "threshold": inf.threshold,
        "nms_radius": inf.nms_radius,
        "border": inf.border,
        "min_score": inf.min_score,
        "max_keypoints": int(max_keypoints),
        "refinement_radius": inf.nms_radius,
        "refinement_temperature": REFINE_TEMPERATURE,
    }
    meta = {
        "hybridpoint.format": f"{ONNX_FORMAT}/{ONNX_FORMAT_VERSION}",
        "model": model.config.variant,
        "descriptor_dim": str(model.net.descriptor_dim),
        "checkpoint": checkpoint,
        "input_size": "dynamic" if size is None else f"{size[0]}x{size[1]}",
        "input": "image: float32 (1, 1, H, W), grayscale in [0, 1] (uint8 / 255), already resized by the scale",
        "outputs": (
            "keypoints (K, 2) x, y; scores (K,); descriptors (K, D) unit rows; num_keypoints (): the first "
            "num_keypoints rows are valid, by descending score, the rest zeros; score_map (1, 1, H, W); "
            "feature_map (1, D, H, W)"
        ),
        "inference_rule": (
            f"resize a fisheye image by {fisheye_rule_text(inf)} (a perspective one by "
            f"perspective_scale={inf.perspective_scale:g}) with bilinear interpolation on pixel centres "
            "(OpenCV INTER_LINEAR) to round(W*s) x round(H*s); run; keep the first num_keypoints rows; "
            "map keypoints back by x_in = (x + 0.5) / s - 0.5. Inside the graph: NMS radius "
            f"{inf.nms_radius}, score > {inf.threshold:g}, border {inf.border}, top {max_keypoints}, "
            f"soft-argmax refinement (radius {inf.nms_radius}, temperature {REFINE_TEMPERATURE:g}), "
            f"min_score {inf.min_score:g}, SDDH descriptors, L2-normalised"
        ),
        "inference": json.dumps(rule, sort_keys=True),
    }
    meta.update(
        {
            k: f"{v:g}" if isinstance(v, float) else json.dumps(v) if isinstance(v, list) else str(v)
            for k, v in rule.items()
        }
    )
    return meta


def _need(*modules: str) -> None:
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(
            f"ONNX export needs the optional package(s) {', '.join(missing)}: pip install 'hybridpoint[onnx]'"
        )


def export_onnx(
    out: str | Path,
    checkpoint: str | Path | None = None,
    size: tuple[int, int] | None = None,
    max_keypoints: int = 1000,
    model=None,
) -> Path:
    """Write the extractor of ``checkpoint`` (default: the shipped model) as ONNX to ``out``, atomically.

    ``size`` (H, W): a fixed input size; None: any H and W (``MIN_SIDE``..``MAX_SIDE``).
    ``model``: an already loaded ``HybridAliked`` instead of ``checkpoint``.
    """

    if max_keypoints < 1:
        raise InputError(f"--max-keypoints: expected a positive number, got {max_keypoints}")
    if size is not None:
        check_size(*size)
    if model is None:
        path = Path(checkpoint) if checkpoint is not None else shipped_checkpoint()
        try:
            model = HybridPoint.load(path, device="cpu")
        except KeyError as e:  # torch's weights-only unpickler on a text file; read_checkpoint lets it through
            raise InputError(f"{path}: not a readable torch checkpoint (KeyError: {e})") from None
        name = path.name
    else:
        name = "(in memory)"
    if not isinstance(model, HybridAliked):
        raise InputError(f"{name}: ONNX export supports the aliked family (the shipped model's), not this checkpoint")
    _need("onnx", "onnxscript")
    import onnx  # optional: onnx

    inf = model.inference
    net = copy.deepcopy(model.net).cpu().eval()  # the caller's model stays where and as it was
    module = OnnxExtractor(net, inf.threshold, inf.nms_radius, inf.border, max_keypoints, inf.min_score).eval()
    h, w = size if size is not None else DYNAMIC_EXAMPLE
    example = (torch.rand(1, 1, h, w, generator=torch.Generator().manual_seed(0)),)
    dynamic = None
    if size is None:
        dim = torch.export.Dim.DYNAMIC
        dynamic = {"image": {2: dim, 3: dim}}
    # the exporter reports progress on stdout and notes (missing torchvision) by logging: not for the user
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                _Named(module),
                example,
                input_names=[INPUT_NAME],
                output_names=list(OUTPUT_NAMES),
                dynamo=True,
                external_data=False,
                dynamic_shapes=dynamic,
                verbose=False,
            )
    finally:
        quiet.setLevel(level)
    proto = program.model_proto
    _name_axes(proto, size is None)
    for k, v in inference_metadata(model, size, max_keypoints, name).items():
        proto.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    proto.doc_string = __doc__.split("\n\n")[0]
    onnx.checker.check_model(proto)
    out = Path(out)
    with atomic_path(out) as tmp:
        onnx.save(proto, str(tmp))
    return out


class _Named(nn.Module):
    """``forward(image)``: the exporter's dynamic_shapes are keyed by the argument's name."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, image):
        return self.inner(image)


def _name_axes(proto, dynamic: bool) -> None:
    """Call the symbolic axes of the inputs and outputs height, width and keypoints."""
    if not dynamic:
        return
    names = {"image": {2: "height", 3: "width"}, "score_map": {2: "height", 3: "width"}}
    names["feature_map"] = names["score_map"]
    for k in ("keypoints", "scores", "descriptors"):
        names[k] = {0: "keypoints"}
    for v in [*proto.graph.input, *proto.graph.output]:
        for axis, label in names.get(v.name, {}).items():
            d = v.type.tensor_type.shape.dim[axis]
            if not d.HasField("dim_value"):
                d.dim_param = label


def read_metadata(session_or_path) -> dict[str, str]:
    """The metadata_props of an ONNX file (a path) or an onnxruntime InferenceSession."""
    if hasattr(session_or_path, "get_modelmeta"):
        return dict(session_or_path.get_modelmeta().custom_metadata_map)
    import onnx  # optional: onnx

    model = onnx.load(str(session_or_path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def _resize_bilinear(img: np.ndarray, s: float) -> np.ndarray:
    """Bilinear resize by ``s`` on pixel centres to round(W s) x round(H s) (OpenCV INTER_LINEAR)."""
    if s == 1.0:
        return img

    h, w = img.shape
    return cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_LINEAR)


def onnx_extract(session, image: np.ndarray, fisheye: bool = False) -> dict[str, np.ndarray]:
    """The reference use of an exported file: what ``HybridAliked.extract`` returns, from onnxruntime.

    ``session``: an ``onnxruntime.InferenceSession`` of a file ``export_onnx`` wrote;
    ``image``: a grayscale (H, W) image, uint8 or float in [0, 1]; ``fisheye``: apply the
    file's fisheye rule (``fisheye_scales`` at the image's size, else ``fisheye_scale``;
    without it ``perspective_scale``). Returns ``keypoints`` (N, 2) (x, y)
    in ``image``'s pixels, ``scores`` (N,) descending, ``descriptors`` (N, D) unit rows.

    Steps (any language): 1. to float32 in [0, 1] (uint8 / 255); 2. s from the metadata: for
    a fisheye image the scale of the ``fisheye_scales`` point [side, scale]
    nearest max(H, W) by |log(max(H, W) / side)| (a tie: the smaller side), or ``fisheye_scale``
    if that list is empty; else ``perspective_scale``; resize by s, bilinear on pixel centres, to
    round(W s) x round(H s); 3. run with input ``image`` (1, 1, H', W'); 4. n = num_keypoints,
    keep the first n rows of keypoints, scores, descriptors; 5. x_in = (x + 0.5) / s - 0.5 (and y).
    """
    meta = read_metadata(session)
    if not meta.get("hybridpoint.format", "").startswith(ONNX_FORMAT + "/"):
        raise InputError("onnx_extract: not a hybridpoint ONNX export (no hybridpoint.format in its metadata)")
    x = to_float_image(image, "onnx_extract")[0].numpy()  # the checks and the [0, 1] scaling of extract
    if fisheye:  # the file's size rule ([side, scale] points; none in files written before it)
        rule = InferenceConfig(
            float(meta["fisheye_scale"]), fisheye_scales=json.loads(meta.get("fisheye_scales", "[]"))
        )
        s = rule.fisheye_scale_at(*x.shape)
    else:
        s = float(meta["perspective_scale"])
    x = np.ascontiguousarray(_resize_bilinear(x, s))
    if meta["input_size"] != "dynamic":
        want = tuple(int(v) for v in meta["input_size"].split("x"))
        if x.shape != want:
            raise InputError(
                f"onnx_extract: this file takes {want[0]}x{want[1]} (H x W) network inputs, "
                f"the image gives {x.shape[0]}x{x.shape[1]} (export with --dynamic for any size)"
            )
    kp, sc, desc, n = session.run(["keypoints", "scores", "descriptors", "num_keypoints"], {INPUT_NAME: x[None, None]})
    n = int(n)
    kp = kp[:n]
    if s != 1.0:
        kp = (kp + 0.5) / np.float32(s) - 0.5
    return {
        "keypoints": kp.astype(np.float32),
        "scores": sc[:n].astype(np.float32),
        "descriptors": desc[:n].astype(np.float32),
    }


__all__ = [
    "MAX_SIDE",
    "MIN_SIDE",
    "ONNX_FORMAT",
    "OnnxExtractor",
    "check_size",
    "export_onnx",
    "inference_metadata",
    "onnx_extract",
    "read_metadata",
]
