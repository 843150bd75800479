"""Photometric augmentation for training. Nothing geometric.

Two recipes, each with its ranges in its objective's config:

- ``augment`` (``AugmentConfig``, the cell objective's ``data.augment``): Gaussian blur,
  brightness and contrast, noise, each with a probability (the paper's recipe).
- ``jitter`` (``JitterConfig``, the fine-tuning objective's ``jitter``): contrast about
  mid-grey, brightness offset and gamma, drawn for every image (the shipped model's
  recipe), on uint8 images.

Geometry comes from the shards only (design.md: training never synthesises views on
the fly), so augmentation must not move a pixel: keypoint labels and descriptor
correspondences stay exact. Every draw comes from the ``rng`` the caller passes, which
the cell objective's loader seeds per sample from ``(seed, set, epoch, index)`` and the
fine-tuning objective per sample from ``(seed, sample number)``: the same sample gets the
same augmentation whatever the worker count, rank or resume point.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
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
        # ksize 0: OpenCV picks the kernel size from sigma (about 6 sigma + 1)
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(sigma), borderType=cv2.BORDER_REFLECT_101)
    if u[1] < cfg.brightness_prob:
        out = out * np.float32(gain) + np.float32(delta)
    if u[2] < cfg.noise_prob and noise_sigma > 0:
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise_sigma)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


@dataclass
class JitterConfig:
    contrast: tuple[float, float] = (0.7, 1.3)  # gain about mid-grey
    brightness: tuple[float, float] = (-0.12, 0.12)  # additive offset, image in [0, 1]
    gamma: tuple[float, float] = (0.8, 1.25)  # exponent applied to the [0, 1] image first


def jitter(image: np.ndarray, rng: np.random.Generator, cfg: JitterConfig) -> np.ndarray:
    """Brightness/contrast/gamma jitter of one image.

    Args:
        image: (H, W) uint8.
        rng: the step's generator; three draws (contrast, brightness, gamma) in that order.
        cfg: the ranges.

    Returns:
        (H, W) float32 in [0, 1]: ``clip(a * (x ** g - 0.5) + 0.5 + b)``, x the image in [0, 1].
    """
    a = rng.uniform(*cfg.contrast)
    b = rng.uniform(*cfg.brightness)
    g = rng.uniform(*cfg.gamma)
    x = np.clip(image.astype(np.float32) / 255.0, 0, 1) ** g
    return np.clip(a * (x - 0.5) + 0.5 + b, 0.0, 1.0).astype(np.float32)
