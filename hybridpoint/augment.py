"""Photometric augmentation for training: Gaussian blur, brightness, noise. Nothing geometric.

Geometry comes from the shards only (design.md: training never synthesises views on
the fly), so augmentation must not move a pixel: keypoint labels and descriptor
correspondences stay exact. Every draw comes from the ``rng`` the caller passes,
which the training loader seeds per sample from ``(seed, epoch, index)``: the same
sample gets the same augmentation whatever the worker count or rank.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class AugmentConfig:
    enabled: bool = True  # false: images pass through unchanged (evaluation, tests)
    blur_prob: float = 0.3  # probability of a Gaussian blur (paper: "random Gaussian blur")
    blur_sigma: tuple[float, float] = (0.3, 1.5)  # blur sigma range, pixels
    brightness_prob: float = 0.5  # probability of a brightness change (paper: "random brightness")
    brightness_delta: float = 0.2  # additive brightness offset drawn from [-delta, delta], image in [0, 1]
    contrast: tuple[float, float] = (0.8, 1.2)  # multiplicative gain range applied with the brightness change
    noise_prob: float = 0.3  # probability of additive Gaussian noise
    noise_sigma: tuple[float, float] = (0.0, 0.03)  # noise standard deviation range, image in [0, 1]


def augment(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Photometrically augment one grayscale image.

    Args:
        image: (H, W) float32 in [0, 1].
        rng: the sample's generator; draws are made in a fixed order whether or not
            a step applies, so enabling one step never changes another's draws.
        cfg: probabilities and ranges.

    Returns:
        (H, W) float32 in [0, 1], same geometry.
    """
    if not cfg.enabled:
        return image
    u = rng.random(3)
    sigma = rng.uniform(*cfg.blur_sigma)
    delta = rng.uniform(-cfg.brightness_delta, cfg.brightness_delta)
    gain = rng.uniform(*cfg.contrast)
    noise_sigma = rng.uniform(*cfg.noise_sigma)
    out = np.asarray(image, dtype=np.float32)
    if u[0] < cfg.blur_prob and sigma > 0:
        import cv2

        # ksize 0: OpenCV picks the kernel size from sigma (about 6 sigma + 1)
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(sigma), borderType=cv2.BORDER_REFLECT_101)
    if u[1] < cfg.brightness_prob:
        out = out * np.float32(gain) + np.float32(delta)
    if u[2] < cfg.noise_prob and noise_sigma > 0:
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise_sigma)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)
