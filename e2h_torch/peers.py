"""What a practitioner writes with OpenCV: the peer pipelines of the benchmark and accuracy tools.

- :func:`cv2_hough`: ``medianBlur(5)``, HSV masks by ``cv2.inRange`` (red: H <= 10 or H >= 170;
  blue: 100 <= H <= 130; S >= 90, V >= 40), ``GaussianBlur`` of the mask,
  ``HoughCircles(HOUGH_GRADIENT, dp=1, minDist=2 r_max, param1=100,
  param2=12, radius range)``, the strongest circle per colour;
- :func:`cv2_moments`: the same HSV masks, the largest external contour, its
  centroid from ``cv2.moments`` (found if its area is at least 30% of a disk
  of radius r_min).

Input: (T, H, W, 3) uint8 RGB frames (numpy). Output: (T, 2, 2) centres
(x, y) of (red, blue), NaN where not found.

- :func:`cv2_hough_circles`: ``cv2.HoughCircles`` alone, with the parameters
  the circle benchmarks give it, on one grey image.
"""
from __future__ import annotations

import math
from typing import Tuple

import cv2
import numpy as np

__all__ = ["hsv_masks", "cv2_hough", "cv2_moments", "cv2_hough_circles"]


def hsv_masks(bgr: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The (H, W) uint8 masks (0 / 255) of red and blue in an (H, W, 3) uint8 BGR image, by ``cv2.inRange`` (the
    way OpenCV users threshold colour)."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    red = cv2.bitwise_or(cv2.inRange(hsv, (0, 90, 40), (10, 255, 255)),
                         cv2.inRange(hsv, (170, 90, 40), (255, 255, 255)))
    blue = cv2.inRange(hsv, (100, 90, 40), (130, 255, 255))
    return red, blue


def cv2_hough(frames: np.ndarray, r_min: float, r_max: float) -> np.ndarray:
    out = np.full((len(frames), 2, 2), np.nan)
    for i, rgb in enumerate(frames):
        bgr = cv2.medianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), 5)
        for k, mask in enumerate(hsv_masks(bgr)):
            m = cv2.GaussianBlur(mask, (5, 5), 1.5)
            c = cv2.HoughCircles(m, cv2.HOUGH_GRADIENT, dp=1, minDist=2 * r_max, param1=100, param2=12,
                                 minRadius=int(r_min), maxRadius=int(math.ceil(r_max)))
            if c is not None and len(c[0]):
                out[i, k] = c[0][0][:2]
    return out


def cv2_moments(frames: np.ndarray, r_min: float, r_max: float) -> np.ndarray:
    out = np.full((len(frames), 2, 2), np.nan)
    min_area = 0.3 * math.pi * r_min ** 2
    for i, rgb in enumerate(frames):
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        for k, mask in enumerate(hsv_masks(bgr)):
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if not contours:
                continue
            c = max(contours, key=cv2.contourArea)
            m = cv2.moments(c)
            if m["m00"] >= min_area:
                out[i, k] = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    return out


def cv2_hough_circles(grey: np.ndarray, r_min: float, r_max: float, alt: bool = False) -> object:
    """``cv2.HoughCircles`` on a (H, W) uint8 grey image (smoothed by the caller), as the benchmarks call it.

    ``HOUGH_GRADIENT``: ``dp=1``, ``minDist=r_min``, ``param1=100`` (Canny
    50 / 100), ``param2=15`` (a low accumulator threshold, so that faint
    circles are found). ``alt``: ``HOUGH_GRADIENT_ALT``, ``dp=1.5``,
    ``param1=300``, ``param2=0.8`` (OpenCV's recommended 0.9 relaxed for
    noise). Radii ``floor(r_min)`` to ``ceil(r_max)``. Returns OpenCV's
    (1, N, 3) array of (x, y, r), or None.
    """
    lo, hi, dist = int(math.floor(r_min)), int(math.ceil(r_max)), max(1.0, r_min)
    if alt:
        return cv2.HoughCircles(grey, cv2.HOUGH_GRADIENT_ALT, 1.5, dist, param1=300, param2=0.8, minRadius=lo,
                                maxRadius=hi)
    return cv2.HoughCircles(grey, cv2.HOUGH_GRADIENT, 1, dist, param1=100, param2=15, minRadius=lo, maxRadius=hi)
