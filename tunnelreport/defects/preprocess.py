"""Image normalisation shared by the classical chain, the learned model and its training script.

Imports only numpy and OpenCV, so ``training/`` can use it from a separate (PyTorch) environment and
the network sees exactly the input at training time that it sees at run time.
"""

from __future__ import annotations

import cv2
import numpy as np

# Background and contrast are estimated over ~2.5 sigma = 40 px: several times the widest crack we
# target (5 px at 480 x 320, CrackForest) so a crack does not pull its own background down.
BACKGROUND_SIGMA_PX = 16.0
NORMALISED_CLIP = 6.0  # |z| beyond this is a saturated speck or hole, not more crack evidence


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR / (H, W, 4) BGRA uint8 -> (H, W) float32 luminance in [0, 255]."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_BGR2GRAY)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {a.shape}")
    return a.astype(np.float32)


def normalise_illumination(gray: np.ndarray, sigma_px: float = BACKGROUND_SIGMA_PX) -> np.ndarray:
    """Local zero-mean, unit-contrast image: (g - background) / local RMS contrast.

    Removes shadows, vignetting and uneven lighting (multiplicative and additive, slowly varying).

    Parameters
    ----------
    gray : (H, W) float luminance.
    sigma_px : Gaussian scale of the background and contrast estimates, px.

    Returns
    -------
    (H, W) float32, clipped to +-``NORMALISED_CLIP``; cracks are negative.
    """
    g = np.asarray(gray, np.float32)
    bg = cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    d = g - bg
    rms = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT))
    # Floor at 1 grey level so a flat (saturated or synthetic) patch does not blow noise up.
    z = d / np.maximum(rms, 1.0)
    return np.clip(z, -NORMALISED_CLIP, NORMALISED_CLIP).astype(np.float32)
