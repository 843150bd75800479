"""Line plots of training curves, drawn with OpenCV only (no matplotlib).

``hybrid-train plot RUN ... --out loss.png`` draws the ``metrics.jsonl`` of one or more
runs (``hybrid-train train`` and ``hybrid-train finetune`` write the same format: one
JSON object per logged step, with ``step`` and the averaged loss terms): one panel per
quantity, one line per run.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .io import InputError, atomic_path

COLORS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]  # RGB
NOT_PLOTTED = ("step", "lr", "elapsed_s", "epoch", "positives")  # bookkeeping columns of metrics.jsonl
MARGIN = (64, 16, 28, 40)  # left, right, top, bottom (pixels around the axes box)


@dataclass(frozen=True)
class Axes:
    """Where data coordinates land: the axes box (pixels) and the data limits it spans."""

    x0: int
    y0: int
    x1: int
    y1: int
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def to_px(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.asarray(x, float), np.asarray(y, float)
        px = self.x0 + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.x1 - self.x0)
        py = self.y1 - (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.y1 - self.y0)
        return px, py


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values (1, 2, 5 x 10^k steps) covering [lo, hi]."""
    if not hi > lo:
        hi = lo + (abs(lo) if lo else 1.0)
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.floor(lo / step) * step
    last = math.ceil(hi / step) * step
    return np.round(np.arange(first, last + step / 2, step), 12)


def _label(v: float) -> str:
    return f"{v:.4g}"


def line_plot(
    series: dict[str, tuple],
    title: str = "",
    xlabel: str = "step",
    size: tuple[int, int] = (640, 300),
    styles: dict[str, tuple[int, bool]] | None = None,
) -> tuple[np.ndarray, Axes]:
    """One panel: ``series`` maps a name to (x, y) arrays; ``styles`` a name to (colour index,
    light), a light line being thin and pale (raw values under their moving average).
    Returns (RGB uint8 image, Axes)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    xs = [np.asarray(x, float) for x, _ in series.values() if len(x)]
    ys = [np.asarray(y, float) for _, y in series.values() if len(y)]
    finite = [v[np.isfinite(v)] for v in ys]
    if not xs or not any(len(v) for v in finite):
        raise InputError(f"plot {title!r}: nothing to draw")
    xt = nice_ticks(min(x.min() for x in xs), max(x.max() for x in xs))
    yt = nice_ticks(min(v.min() for v in finite if len(v)), max(v.max() for v in finite if len(v)))
    left, right, top, bottom = MARGIN
    ax = Axes(left, top, w - right, h - bottom, (float(xt[0]), float(xt[-1])), (float(yt[0]), float(yt[-1])))
    grey, black = (225, 225, 225), (0, 0, 0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for t in xt:
        px = int(round(float(ax.to_px(t, ax.ylim[0])[0])))
        cv2.line(img, (px, ax.y0), (px, ax.y1), grey, 1)
        s = _label(t)
        (tw, _), _ = cv2.getTextSize(s, font, 0.4, 1)
        cv2.putText(img, s, (px - tw // 2, ax.y1 + 15), font, 0.4, black, 1, cv2.LINE_AA)
    for t in yt:
        py = int(round(float(ax.to_px(ax.xlim[0], t)[1])))
        cv2.line(img, (ax.x0, py), (ax.x1, py), grey, 1)
        s = _label(t)
        (tw, th), _ = cv2.getTextSize(s, font, 0.4, 1)
        cv2.putText(img, s, (ax.x0 - tw - 6, py + th // 2), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (ax.x0, ax.y0), (ax.x1, ax.y1), black, 1)
    cv2.putText(img, title, (ax.x0, ax.y0 - 9), font, 0.5, black, 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(xlabel, font, 0.4, 1)
    cv2.putText(img, xlabel, ((ax.x0 + ax.x1 - tw) // 2, h - 6), font, 0.4, black, 1, cv2.LINE_AA)
    styles = styles or {}
    order = sorted(series, key=lambda n: not styles.get(n, (0, False))[1])  # pale lines first, underneath
    for rank, name in enumerate(order):
        ci, light = styles.get(name, (list(series).index(name), False))
        color = COLORS[ci % len(COLORS)]
        if light:
            color = tuple(int(c + (255 - c) * 0.6) for c in color)
        x, y = (np.asarray(v, float) for v in series[name])
        ok = np.isfinite(x) & np.isfinite(y)
        px, py = ax.to_px(x[ok], y[ok])
        pts = np.round(np.stack([px, py], 1) * 16).astype(np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, color, 1 if light else 2, cv2.LINE_AA, shift=4)
        elif len(pts):
            cv2.circle(img, tuple(int(v) for v in pts[0]), 3 * 16, color, -1, cv2.LINE_AA, shift=4)
        if len(series) > 1:  # legend, top right inside the box
            (tw, _), _ = cv2.getTextSize(name, font, 0.4, 1)
            ly = ax.y0 + 16 + 16 * rank
            cv2.line(img, (ax.x1 - tw - 36, ly - 4), (ax.x1 - tw - 14, ly - 4), color, 1 if light else 2)
            cv2.putText(img, name, (ax.x1 - tw - 8, ly), font, 0.4, black, 1, cv2.LINE_AA)
    return img, ax


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a ``metrics.jsonl`` in step order; where a step appears twice (a run that
    died after logging and resumed from an earlier checkpoint) the later row wins."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.jsonl"
    if not path.is_file():
        raise InputError(f"{path}: no such metrics file (a run folder of hybrid-train writes metrics.jsonl)")
    rows: dict[int, dict] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            step = int(row["step"])
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{path}:{n}: not a metrics row ({e})") from None
        rows[step] = row
    if not rows:
        raise InputError(f"{path}: no metrics rows yet")
    return [rows[s] for s in sorted(rows)]


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each point (fewer at the start)."""
    c = np.cumsum(np.concatenate([[0.0], np.asarray(y, float)]))
    n = np.arange(1, len(y) + 1)
    lo = np.maximum(n - window, 0)
    return (c[n] - c[lo]) / (n - lo)


def plot_runs(
    runs: dict[str, list[dict]], keys: list[str] | None = None, width: int = 640, smooth: int = 0
) -> np.ndarray:
    """Panels stacked vertically, one per key (default: every numeric column but bookkeeping),
    one line per run; ``smooth`` > 1 draws each run's moving average over that many rows on
    top of its pale raw values. Returns an RGB uint8 image."""
    if keys is None:
        keys = []
        for rows in runs.values():
            for row in rows:
                for k, v in row.items():
                    if k not in NOT_PLOTTED and isinstance(v, (int, float)) and k not in keys:
                        keys.append(k)
    panels = []
    for key in keys:
        series, styles = {}, {}
        for ci, (name, rows) in enumerate(runs.items()):
            pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float))]
            if not pts:
                continue
            x, y = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
            if smooth > 1:
                series[name] = (x, y)
                styles[name] = (ci, True)
                label = f"{name}, mean of {smooth}"
                series[label] = (x, moving_average(y, smooth))
                styles[label] = (ci, False)
            else:
                series[name] = (x, y)
                styles[name] = (ci, False)
        if not series:
            raise InputError(f"plot: no run logs {key!r} (columns: {', '.join(sorted(runs[next(iter(runs))][0]))})")
        panels.append(line_plot(series, title=key, size=(width, 240), styles=styles)[0])
    return np.concatenate(panels, axis=0)


def plot_metrics(run_dirs: list[str | Path], out: str | Path, keys: list[str] | None = None, smooth: int = 0) -> Path:
    """``hybrid-train plot``: read each run's metrics.jsonl, write the panels as a PNG (atomically)."""
    runs = {}
    for d in run_dirs:
        d = Path(d)
        name = d.name if d.is_dir() else d.parent.name
        while name in runs:
            name += "'"
        runs[name] = read_metrics(d)
    img = plot_runs(runs, keys, smooth=smooth)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        ok, buf = cv2.imencode(".png", img[..., ::-1])
        if not ok:
            raise InputError(f"{out}: could not encode the plot")
        tmp.write_bytes(buf.tobytes())
    return out
