"""The region of interest around the pipe: crop prediction, crop rig, cut check (no ROS).

The critical path after the last fringe frame carries only the image region the features
need (issue 15): the phase_decoder crops its map and modulation to the pipe's footprint in
the previous map with valid features, plus a margin, and the feature_extractor extracts on
the crop. A `Crop` is a rectangle of the full camera image, in full-frame pixels (x
columns, y rows, 0 the first), with the full image size it was cut from: the
sensor_msgs/CameraInfo.roi convention (REP 104: the camera_info keeps the full-frame size
and intrinsics, `roi` says which part the image is). The extractor turns it into a rig
whose camera is the crop (`crop_rig`: principal point shifted by the offsets, size of the
crop; the distortion is about the same principal point, so the model is unchanged) and
keeps the full frame's sampling strides (`full_frame_sampling`), so that the crop gives
the same features as the full map.

The crop is trusted only when the pipe does not reach one of its inner edges (an edge that
is not the image border): `pipe_at_crop_edge` looks at the crop's outermost columns and
rows; a pipe there continues beyond the crop, and the full map is used instead.
"""

from dataclasses import dataclass, replace
import math

import numpy as np

#: crop offsets and sizes are multiples of this, px (row starts stay 32-byte aligned)
ALIGN_PX = 8


@dataclass(frozen=True)
class Crop:
    """A rectangle of the full image: columns x_offset .. x_offset + width - 1, rows likewise.

    Attributes
    ----------
    x_offset, y_offset : int
        First column and row of the crop in the full image, px.
    width, height : int
        Size of the crop, px.
    full_width, full_height : int
        Size of the full image the crop is cut from, px.
    """

    x_offset: int
    y_offset: int
    width: int
    height: int
    full_width: int
    full_height: int

    def __post_init__(self):
        vals = (self.x_offset, self.y_offset, self.width, self.height, self.full_width,
                self.full_height)
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in vals):
            raise TypeError(f'crop fields must be integers, got {vals}')
        if not (self.full_width >= 1 and self.full_height >= 1):
            raise ValueError(f'crop of an empty image ({self.full_width} x '
                             f'{self.full_height})')
        if not (0 <= self.x_offset and self.width >= 1
                and self.x_offset + self.width <= self.full_width
                and 0 <= self.y_offset and self.height >= 1
                and self.y_offset + self.height <= self.full_height):
            raise ValueError(f'crop {self.width} x {self.height} at ({self.x_offset}, '
                             f'{self.y_offset}) is not inside the {self.full_width} x '
                             f'{self.full_height} image')

    @classmethod
    def full(cls, width, height):
        """The whole `width` x `height` image."""
        return cls(0, 0, int(width), int(height), int(width), int(height))

    @property
    def is_full(self):
        """True when the crop is the whole image."""
        return self.width == self.full_width and self.height == self.full_height

    @property
    def slices(self):
        """(rows, columns) slices of the full image that give the crop."""
        return (slice(self.y_offset, self.y_offset + self.height),
                slice(self.x_offset, self.x_offset + self.width))

    def inner_edges(self):
        """The crop's edges that are not the image border: subset of left/right/top/bottom."""
        out = []
        if self.x_offset > 0:
            out.append('left')
        if self.x_offset + self.width < self.full_width:
            out.append('right')
        if self.y_offset > 0:
            out.append('top')
        if self.y_offset + self.height < self.full_height:
            out.append('bottom')
        return tuple(out)


def predict_crop(footprint, margin_px, full_width, full_height, align=ALIGN_PX):
    """The crop for the next map: the footprint grown by the margin, aligned, clipped.

    Parameters
    ----------
    footprint : Crop or None
        The pipe's extent in the last map with valid features (full-frame px); None (no
        valid features yet, or they were lost) gives the full image.
    margin_px : int
        Pixels added on every side (how far the pipe may move between two maps); 0 gives
        the full image (the ROI route off).
    full_width, full_height : int
        Size of the image to crop, px; a footprint of another size gives the full image.
    align : int
        Offsets and the crop's far edges are rounded outwards to multiples of it.

    Returns
    -------
    Crop
    """
    W, H = int(full_width), int(full_height)
    if footprint is None or margin_px <= 0 or \
            (footprint.full_width, footprint.full_height) != (W, H):
        return Crop.full(W, H)
    m = int(margin_px)
    a = max(1, int(align))
    x0 = max(0, (footprint.x_offset - m) // a * a)
    y0 = max(0, (footprint.y_offset - m) // a * a)
    x1 = min(W, -(-(footprint.x_offset + footprint.width + m) // a) * a)
    y1 = min(H, -(-(footprint.y_offset + footprint.height + m) // a) * a)
    return Crop(x0, y0, x1 - x0, y1 - y0, W, H)


def crop_rig(rig, crop):
    """The rig whose camera image is `crop` of `rig`'s (principal point shifted).

    Raises
    ------
    ValueError
        The crop is not of an image of the rig camera's size.
    """
    cam = rig.camera
    if (crop.full_width, crop.full_height) != (cam.width, cam.height):
        raise ValueError(f'a crop of a {crop.full_width} x {crop.full_height} image does not '
                         f'fit the {cam.width} x {cam.height} camera calibration')
    if crop.is_full:
        return rig
    cam = replace(cam, width=crop.width, height=crop.height, cx=cam.cx - crop.x_offset,
                  cy=cam.cy - crop.y_offset, dist=cam.dist.copy())
    return replace(rig, camera=cam)


def full_frame_sampling(params, full_width):
    """`params` (ExtractionParams) with the map-width-dependent strides of the full image.

    The extraction derives a few sampling strides from the map's width when they are left
    at 0 (generatrix close_px and col_step, seam col_step); on a crop they are set to the
    full image's values, so that the crop samples the pipe as the full map does.
    """
    W = int(full_width)
    g, s = params.generatrix, params.seam
    g = replace(g, close_px=g.close_px or max(1, 48 * W // 1280),
                col_step=g.col_step or max(1, W // 1280))
    s = replace(s, col_step=s.col_step or max(1, W // 1280))
    return replace(params, generatrix=g, seam=s)


def pipe_at_crop_edge(up, crop, min_valid=0.02):
    """Why the crop cuts the lit pipe, or '' when no inner edge of it shows the pipe.

    Parameters
    ----------
    up : ndarray (crop.height, crop.width) float
        The cropped phase map, NaN where invalid.
    crop : Crop
    min_valid : float
        An inner edge (outermost column or row of the crop) with more than this fraction
        of valid pixels shows the pipe; isolated valid pixels (noise) do not.
    """
    up = np.asarray(up)
    if up.shape != (crop.height, crop.width):
        raise ValueError(f'the cropped map is of shape {up.shape}, the crop '
                         f'{crop.height} x {crop.width}')
    lines = {'left': up[:, 0], 'right': up[:, -1], 'top': up[0, :], 'bottom': up[-1, :]}
    for edge in crop.inner_edges():
        frac = float(np.count_nonzero(np.isfinite(lines[edge]))) / lines[edge].size
        if frac > min_valid:
            return (f"the lit region reaches the ROI's {edge} edge ({100 * frac:.1f} % of "
                    f'it valid): the pipe may continue beyond the crop')
    return ''


def around_principal_point(footprint, cx, cy):
    """`footprint` grown towards the principal point so that crops holding it are calibrated.

    The calibration checks accept a principal point at most one image size outside the
    image (`triangulation.check_intrinsics`); a narrow crop far from the image centre would
    break that. The footprint is widened towards (cx, cy) (full-frame px) just enough that
    it, and every crop that contains it, keeps the principal point within those bounds.
    """
    if footprint is None:
        return None
    x0, x1 = footprint.x_offset, footprint.x_offset + footprint.width
    y0, y1 = footprint.y_offset, footprint.y_offset + footprint.height

    def grow(a, b, c, size):
        if a - c > b - a:                  # c before the footprint: needs a - c <= width
            a = int(math.floor((b + c) / 2.0))
        elif c - a > 2 * (b - a):          # c after it: needs c - a <= 2 width
            b = int(math.ceil((c + a) / 2.0)) + 1
        return max(0, a), min(size, b)
    x0, x1 = grow(x0, x1, float(cx), footprint.full_width)
    y0, y1 = grow(y0, y1, float(cy), footprint.full_height)
    return Crop(x0, y0, x1 - x0, y1 - y0, footprint.full_width, footprint.full_height)


def footprint_of_runs(runs, crop, row_step=1):
    """The pipe's extent (Crop in full-frame px) from its per-row lit runs on the map `crop`.

    Parameters
    ----------
    runs : slvs_phase.generatrix.PipeRuns
        Runs found on the (cropped) map: rows, left, right in the crop's pixels.
    crop : Crop
        The crop the runs' map is.
    row_step : int
        Row stride the runs were found with: the extent grows by it at the top and bottom.

    Returns
    -------
    Crop or None
        None when there are no runs.
    """
    if runs.rows.size == 0:
        return None
    st = max(1, int(row_step))
    y0 = max(0, int(runs.rows.min()) - st + 1) + crop.y_offset
    y1 = min(crop.height, int(runs.rows.max()) + st) + crop.y_offset
    x0 = int(runs.left.min()) + crop.x_offset
    x1 = int(runs.right.max()) + 1 + crop.x_offset
    return Crop(x0, y0, x1 - x0, y1 - y0, crop.full_width, crop.full_height)
