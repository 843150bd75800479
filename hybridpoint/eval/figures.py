"""Match figures like the paper's Figure 4: fisheye | perspective side by side, correct
matches in green, wrong ones in red. Drawn with OpenCV only (no matplotlib)."""

from __future__ import annotations

import numpy as np

GREEN = (40, 200, 40)  # RGB
RED = (230, 40, 40)
GAP = 8  # pixels between the two images
LABEL_H = 22  # height of the caption strip above each row


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, dtype=np.uint8)
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image.copy()


def draw_matches(
    img1: np.ndarray,
    img2: np.ndarray,
    kp1: np.ndarray,
    kp2: np.ndarray,
    correct: np.ndarray | None = None,
    label: str = "",
) -> np.ndarray:
    """One row: img1 (fisheye) left, img2 (perspective) right, a line per match.

    Args:
        img1, img2: (H, W) or (H, W, 3) uint8.
        kp1, kp2: (M, 2) matched keypoints (x, y), pixel centres at integers.
        correct: (M,) bool; green where True, red where False; None = all green.
        label: caption drawn above the row.
    Returns (LABEL_H + max(H1, H2), W1 + GAP + W2, 3) RGB uint8.
    """
    import cv2  # off the start-up path: cv2 (hybrid-eval --help imports figures)

    a, b = _rgb(img1), _rgb(img2)
    h = max(a.shape[0], b.shape[0])
    canvas = np.full((LABEL_H + h, a.shape[1] + GAP + b.shape[1], 3), 255, np.uint8)
    canvas[LABEL_H : LABEL_H + a.shape[0], : a.shape[1]] = a
    off = a.shape[1] + GAP
    canvas[LABEL_H : LABEL_H + b.shape[0], off : off + b.shape[1]] = b
    kp1 = np.asarray(kp1, dtype=np.float64).reshape(-1, 2)
    kp2 = np.asarray(kp2, dtype=np.float64).reshape(-1, 2)
    ok = np.ones(len(kp1), bool) if correct is None else np.asarray(correct, bool)
    shift = 4  # cv2 fixed-point drawing: sub-pixel positions in 1/16 pixel
    for p, q, c in zip(kp1, kp2, ok):
        colour = GREEN if c else RED
        p1 = (int(round(p[0] * 16)), int(round((p[1] + LABEL_H) * 16)))
        p2 = (int(round((q[0] + off) * 16)), int(round((q[1] + LABEL_H) * 16)))
        cv2.line(canvas, p1, p2, colour, 1, cv2.LINE_AA, shift)
        cv2.circle(canvas, p1, 2 * 16, colour, 1, cv2.LINE_AA, shift)
        cv2.circle(canvas, p2, 2 * 16, colour, 1, cv2.LINE_AA, shift)
    if label:
        cv2.putText(canvas, label, (4, LABEL_H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    """Rows of possibly different widths, top to bottom, padded white on the right."""
    w = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 4), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(padded, axis=0)
