"""Quality checks of a calibration set: per-view image checks, coverage, degeneracy."""

import math

import cv2
import numpy as np

REGIONS = (('top-left', 'top', 'top-right'), ('left', 'centre', 'right'),
           ('bottom-left', 'bottom', 'bottom-right'))


class DegenerateSetError(ValueError):
    """The views cannot determine the calibration; the message says what to add."""


def blur_sigma_px(gray, points, half):
    """Edge blur at the corners: the Gaussian sigma (px) of the step edges around them.

    For a step of contrast C blurred by a Gaussian of sigma s the steepest gradient is
    C / (s sqrt(2 pi)); the median over the corners of C / (sqrt(2 pi) max |grad|), with C
    the 2-98 % range of the window and the gradient from a Scharr filter.
    """
    img = np.asarray(gray, dtype=np.float32)
    gx = cv2.Scharr(img, cv2.CV_32F, 1, 0) / 32.0
    gy = cv2.Scharr(img, cv2.CV_32F, 0, 1) / 32.0
    g = np.hypot(gx, gy)
    H, W = img.shape
    est = []
    h = max(int(half), 3)
    for x, y in np.asarray(points).reshape(-1, 2):
        x0, y0 = int(round(x)), int(round(y))
        if x0 - h < 0 or y0 - h < 0 or x0 + h >= W or y0 + h >= H:
            continue
        win = img[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        c = float(np.percentile(win, 98) - np.percentile(win, 2))
        gm = float(g[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1].max())
        if c > 0 and gm > 0:
            est.append(c / (math.sqrt(2.0 * math.pi) * gm))
    return float(np.median(est)) if est else float('nan')


def saturated_fraction(image, points, full_scale):
    """Fraction of pixels at full scale inside the corners' bounding box."""
    pts = np.asarray(points).reshape(-1, 2)
    x0, y0 = np.floor(pts.min(axis=0)).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
    img = np.asarray(image)
    roi = img[max(y0, 0):max(y1 + 1, 0), max(x0, 0):max(x1 + 1, 0)]
    return float(np.mean(roi >= full_scale)) if roi.size else 0.0


def coverage(points, width, height, min_per_cell=4):
    """Which thirds of an image hold fewer than `min_per_cell` corners over all views.

    Returns
    -------
    counts : ndarray (3, 3) int
        Corners per region (rows top to bottom).
    missing : list of str
        Region names (REGIONS) lacking corners.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    counts = np.zeros((3, 3), np.int64)
    if pts.size:
        cx = np.clip((pts[:, 0] + 0.5) * 3 // width, 0, 2).astype(int)
        cy = np.clip((pts[:, 1] + 0.5) * 3 // height, 0, 2).astype(int)
        np.add.at(counts, (cy, cx), 1)
    missing = [REGIONS[r][c] for r in range(3) for c in range(3) if counts[r, c] < min_per_cell]
    return counts, missing


def check_view_spread(rotations, min_views, min_tilt_deg=10.0, what='views'):
    """Stop with what to add when the board normals do not span two tilt directions.

    Parameters
    ----------
    rotations : sequence of (3, 3)
        c_R_target of every view (the board normal is its third column).

    Raises
    ------
    DegenerateSetError
    """
    n = len(rotations)
    if n < min_views:
        raise DegenerateSetError(
            f'only {n} good {what}: capture at least {min_views - n} more, with the board '
            f'tilted 20-40 deg about its horizontal and its vertical axis in turn')
    normals = np.array([np.asarray(R)[:, 2] for R in rotations])
    mean = normals.mean(axis=0)
    mean /= np.linalg.norm(mean)
    tilt = np.degrees(np.arccos(np.clip(normals @ mean, -1.0, 1.0)))
    if tilt.max() < min_tilt_deg:
        raise DegenerateSetError(
            f'all {what} are (nearly) parallel: the board tilts at most {tilt.max():.1f} deg '
            f'from the mean; the focal length is not observable. Add views tilted '
            f'20-40 deg about the horizontal and the vertical axis of the board')
    # tangential components of the normals: both directions must vary
    a = np.cross(mean, [1.0, 0.0, 0.0] if abs(mean[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(mean, a)
    tang = np.stack([normals @ a, normals @ b], axis=1)
    ev = np.linalg.eigvalsh(np.cov(tang.T))
    if math.degrees(math.asin(min(1.0, math.sqrt(max(ev[0], 0.0))))) < 0.3 * min_tilt_deg:
        raise DegenerateSetError(
            f'the {what} tilt the board about one axis only; add views tilted about the '
            f'other axis (20-40 deg)')
