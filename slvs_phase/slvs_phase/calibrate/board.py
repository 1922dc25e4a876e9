"""Planar calibration targets: a ChArUco board or a plain checkerboard, and their detection.

Board frame: origin at the outer top-left corner of the top-left square, x along the
`squares_x` squares (to the right as printed), y along the `squares_y` squares (down),
z = x cross y into the board (the printed face is z = 0 and faces -z). Inner corner (i, j),
i = 0 .. squares_x - 2, j = 0 .. squares_y - 2, is at ((i + 1) s, (j + 1) s, 0) with s the
square size (m) and has id j (squares_x - 1) + i: OpenCV's ChArUco numbering (and the
row-major order of a checkerboard's inner corners). Square (0, 0) is black; in a ChArUco
board the markers sit in the white squares.

Image points are (N, 2) float64 pixel coordinates with pixel centres at integers (OpenCV).
"""

from dataclasses import dataclass
import math

import cv2
import numpy as np

KINDS = ('charuco', 'checkerboard')


@dataclass(frozen=True)
class Board:
    """A planar target.

    Attributes
    ----------
    kind : str
        'charuco' (an ArUco marker in each white square: partial views work, ids are
        unambiguous) or 'checkerboard' (must be seen whole; squares_x + squares_y odd so
        that its orientation is unambiguous).
    squares_x, squares_y : int
        Squares across and down (>= 3).
    square_m : float
        Square side, m.
    marker_m : float
        ArUco marker side, m (ChArUco only; < square_m).
    dictionary : str
        cv2.aruco predefined dictionary name (ChArUco only).
    """

    kind: str = 'charuco'
    squares_x: int = 11
    squares_y: int = 8
    square_m: float = 0.02
    marker_m: float = 0.01
    dictionary: str = 'DICT_4X4_50'

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f'board kind must be one of {", ".join(KINDS)}, got {self.kind!r}')
        for name in ('squares_x', 'squares_y'):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 3):
                raise ValueError(f'board {name} must be an integer >= 3, got {v!r}')
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            raise ValueError(f'board square_m must be a positive size in m, got {self.square_m!r}')
        if self.kind == 'charuco':
            if not (math.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
                raise ValueError(f'ChArUco marker_m must be in (0, square_m = {self.square_m}) '
                                 f'm, got {self.marker_m!r}')
            if not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f'unknown ArUco dictionary {self.dictionary!r} (e.g. '
                                 f'DICT_4X4_50, DICT_5X5_100)')
            need = (self.squares_x * self.squares_y) // 2
            have = int(cv2.aruco.getPredefinedDictionary(
                getattr(cv2.aruco, self.dictionary)).bytesList.shape[0])
            if have < need:
                raise ValueError(f'{self.dictionary} has {have} markers, the board needs {need}')
        elif (self.squares_x + self.squares_y) % 2 == 0:
            raise ValueError(f'a checkerboard of {self.squares_x} x {self.squares_y} squares '
                             f'looks the same turned by 180 deg; use an odd + even size '
                             f'(e.g. {self.squares_x} x {self.squares_y + 1})')

    # -- geometry ----------------------------------------------------------------------

    @property
    def n_corners(self):
        """Number of inner corners."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self):
        """(width, height) of the squares' area, m."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def object_points(self, ids=None):
        """Board-frame corner positions (N, 3) float64, m, of `ids` (all corners if None)."""
        n = self.squares_x - 1
        ids = np.arange(self.n_corners) if ids is None else np.asarray(ids, np.int64).ravel()
        i, j = ids % n, ids // n
        return np.stack([(i + 1) * self.square_m, (j + 1) * self.square_m,
                         np.zeros(ids.size)], axis=1)

    def cv_board(self):
        """The cv2.aruco.CharucoBoard (ChArUco only)."""
        if self.kind != 'charuco':
            raise ValueError('a checkerboard has no ArUco board object')
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m,
                                      self.marker_m, d)

    def texture(self, texels_per_square=60):
        """The printed squares as an image, (squares_y n, squares_x n) uint8 (0 / 255).

        Square edges fall exactly on texel boundaries (multiples of n), so a renderer that
        looks the texture up by nearest texel has exact square edges.
        """
        n = int(texels_per_square)
        if n < 8:
            raise ValueError(f'texels_per_square must be >= 8, got {n}')
        shape = (self.squares_y * n, self.squares_x * n)
        if self.kind == 'charuco':
            img = self.cv_board().generateImage((shape[1], shape[0]), marginSize=0,
                                                borderBits=1)
        else:
            jj, ii = np.indices((self.squares_y, self.squares_x))
            img = np.where((ii + jj) % 2 == 0, 0, 255).astype(np.uint8)
            img = np.repeat(np.repeat(img, n, axis=0), n, axis=1)
        return np.ascontiguousarray(img, dtype=np.uint8)

    def to_dict(self):
        d = {'kind': self.kind, 'squares_x': int(self.squares_x),
             'squares_y': int(self.squares_y), 'square_m': float(self.square_m)}
        if self.kind == 'charuco':
            d.update(marker_m=float(self.marker_m), dictionary=self.dictionary)
        return d

    @classmethod
    def from_dict(cls, d):
        if not isinstance(d, dict):
            raise ValueError(f'board: expected a mapping (kind, squares_x, squares_y, '
                             f'square_m, marker_m, dictionary), got {d!r}')
        unknown = set(d) - {'kind', 'squares_x', 'squares_y', 'square_m', 'marker_m',
                            'dictionary'}
        if unknown:
            raise ValueError(f'board: unknown keys {sorted(unknown)}')
        kw = dict(d)
        for k in ('squares_x', 'squares_y'):
            if k in kw:
                kw[k] = int(kw[k])
        for k in ('square_m', 'marker_m'):
            if k in kw:
                kw[k] = float(kw[k])
        return cls(**kw)


@dataclass
class Detection:
    """Corners found in one image.

    Attributes
    ----------
    ids : ndarray (N,) int64
        Corner ids (see the module docstring), ascending.
    points : ndarray (N, 2) float64
        Refined pixel coordinates.
    square_px : float
        Mean distance of neighbouring corners, px (the board's scale in the image).
    """

    ids: np.ndarray
    points: np.ndarray
    square_px: float

    def __len__(self):
        return int(self.ids.size)


def _to_gray8(image):
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f'corner detection needs a (H, W) grey image, got shape {img.shape}')
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        top = max(int(img.max()), 1)
        return np.clip(img.astype(np.float64) * (255.0 / top), 0, 255).astype(np.uint8)
    raise TypeError(f'corner detection needs a uint8 or uint16 image, got {img.dtype}')


def _square_px(board, ids, pts):
    n = board.squares_x - 1
    lut = {int(i): k for k, i in enumerate(ids)}
    d = []
    for k, i in enumerate(ids):
        for nb in ((i + 1) if (i % n) < n - 1 else None, i + n):
            if nb is not None and nb in lut:
                d.append(np.linalg.norm(pts[lut[nb]] - pts[k]))
    return float(np.median(d)) if d else float('nan')


def detect(board, image, min_corners=6):
    """Find the board's inner corners in a (white-lit) image and refine them.

    ChArUco: cv2.aruco.CharucoDetector; checkerboard: cv2.findChessboardCornersSB, its
    orientation fixed by the colour of square (0, 0). Both are then refined by
    cv2.cornerSubPix (window inside the markers' white border) and by point symmetry
    (`refine_symmetric`, 3x more accurate: 0.019 px RMS simulated).

    Parameters
    ----------
    board : Board
    image : ndarray (H, W) uint8 or uint16
    min_corners : int
        Fewer corners than this counts as not found.

    Returns
    -------
    Detection or None
        None when the board is not found (or fewer than `min_corners` corners).
    """
    gray = _to_gray8(image)
    if board.kind == 'charuco':
        det = cv2.aruco.CharucoDetector(board.cv_board())
        corners, ids, _, _ = det.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            return None
        ids = ids.ravel().astype(np.int64)
        pts = corners.reshape(-1, 2).astype(np.float64)
    else:
        size = (board.squares_x - 1, board.squares_y - 1)
        ok, corners = cv2.findChessboardCornersSB(
            gray, size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        pts = corners.reshape(-1, 2).astype(np.float64)
        pts = _orient_checkerboard(board, gray, pts)
        if pts is None:
            return None
        ids = np.arange(board.n_corners, dtype=np.int64)
    order = np.argsort(ids)
    ids, pts = ids[order], pts[order]
    sq = _square_px(board, ids, pts)
    if not np.isfinite(sq) or sq < 6:
        return None
    half = subpix_half_window(board, sq)
    refined = cv2.cornerSubPix(gray, pts.astype(np.float32).reshape(-1, 1, 2), (half, half),
                               (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT,
                                          100, 1e-4))
    pts = refine_symmetric(gray, refined.reshape(-1, 2).astype(np.float64),
                           symmetric_half_window(board, sq))
    return Detection(ids, pts, sq)


def subpix_half_window(board, square_px):
    """Half window (px) of cornerSubPix: inside the white border around ChArUco markers.

    A window reaching a marker's edge pulls the saddle point; within the border the
    estimate is best at the largest window (simulated, 0.7 px blur: 0.03 px RMS at 0.8
    of the border, 0.25 px once the window covers marker edges).
    """
    if board.kind == 'charuco':
        border = 0.5 * (board.square_m - board.marker_m) / board.square_m * square_px
        half = 0.8 * border
    else:
        half = 0.3 * square_px
    return int(max(2, min(15, round(half))))


def symmetric_half_window(board, square_px):
    """Half window (px) of `refine_symmetric`: past the white border, into the markers.

    Simulated (640 x 512, 0.7 px blur, 2 DN noise): 0.018-0.020 px RMS at 1.2-1.4 border
    widths, where cornerSubPix gives 0.058 px.
    """
    if board.kind == 'charuco':
        return 1.3 * 0.5 * (board.square_m - board.marker_m) / board.square_m * square_px
    return 0.4 * square_px


def _orient_checkerboard(board, gray, pts):
    """Order the SB corners so that corner 0 is next to the black square (0, 0).

    findChessboardCornersSB returns the grid row by row from one of its two 180-degree
    orientations (or transposed when the board is square in corners); with squares_x +
    squares_y odd the two orientations differ in the colour of the first square.
    """
    nx, ny = board.squares_x - 1, board.squares_y - 1
    g = pts.reshape(ny, nx, 2)

    def first_square_value(grid):
        c0, cx, cy = grid[0, 0], grid[0, 1], grid[1, 0]
        p = c0 - 0.5 * (cx - c0) - 0.5 * (cy - c0)
        x, y = int(round(p[0])), int(round(p[1]))
        h, w = gray.shape
        if not (0 <= x < w and 0 <= y < h):
            return None
        return float(gray[y, x])

    a, b = first_square_value(g), first_square_value(g[::-1, ::-1])
    if a is None or b is None:
        return None
    if b < a:
        g = g[::-1, ::-1]
    return np.ascontiguousarray(g.reshape(-1, 2))


def refine_symmetric(image, points, half, iterations=8, step=0.5):
    """Refine corners by point symmetry: I(c + d) = I(c - d) around a checker corner.

    Gauss-Newton (first-step Jacobian kept) on the corner c (px) minimising
    sum_d w(d) (I(c + d) - I(c - d))^2 over offsets d on a grid of `step` px within
    +-half px (Gaussian weights of sigma half / 2), the image interpolated by cubic
    splines. Around a ChArUco corner the two white squares and their markers' black
    borders are point-symmetric too, so `half` may reach just past the markers' first
    bit. Corners whose update diverges keep the input.

    Parameters
    ----------
    image : ndarray (H, W)
    points : ndarray (N, 2) float64
    half : float
        Window half size, px.

    Returns
    -------
    ndarray (N, 2) float64
    """
    from scipy import ndimage
    img = ndimage.spline_filter(np.asarray(image, dtype=np.float64), order=3)
    g = np.arange(-half, half + 1e-9, step)
    dx, dy = np.meshgrid(g, g)
    keep = (dx > 0) | ((dx == 0) & (dy > 0))          # each pair (d, -d) once
    dx, dy = dx[keep], dy[keep]
    w = np.sqrt(np.exp(-(dx * dx + dy * dy) / (2 * (0.5 * half) ** 2)))
    H, W = img.shape
    c0 = np.array(points, dtype=np.float64).reshape(-1, 2)
    c = c0.copy()
    e = 0.25

    def sample(x, y):
        return ndimage.map_coordinates(img, [y.ravel(), x.ravel()], order=3, prefilter=False,
                                       mode='nearest').reshape(x.shape)

    # all corners at once: (N, M) sample grids
    jx = jy = None
    for _ in range(iterations):
        xa, ya = c[:, :1] + dx, c[:, 1:] + dy
        xb, yb = c[:, :1] - dx, c[:, 1:] - dy
        r = (sample(xa, ya) - sample(xb, yb)) * w
        if jx is None:
            # the Jacobian of the first step is kept (the start is within ~0.1 px)
            jx = ((sample(xa + e, ya) - sample(xa - e, ya))
                  - (sample(xb + e, yb) - sample(xb - e, yb))) / (2 * e) * w
            jy = ((sample(xa, ya + e) - sample(xa, ya - e))
                  - (sample(xb, yb + e) - sample(xb, yb - e))) / (2 * e) * w
            a11, a12, a22 = (jx * jx).sum(1), (jx * jy).sum(1), (jy * jy).sum(1)
        b1, b2 = (jx * r).sum(1), (jy * r).sum(1)
        det = a11 * a22 - a12 * a12
        ok = det > 1e-12 * np.maximum(a11 * a22, 1e-300)
        with np.errstate(divide='ignore', invalid='ignore'):
            d1 = np.where(ok, -(a22 * b1 - a12 * b2) / det, 0.0)
            d2 = np.where(ok, -(a11 * b2 - a12 * b1) / det, 0.0)
        c += np.stack([d1, d2], axis=1)
        if np.all(np.hypot(d1, d2) < 1e-4):
            break
    good = np.all(np.isfinite(c), axis=1) & (np.hypot(*(c - c0).T) < 0.5 * half) \
        & (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
    return np.where(good[:, None], c, c0)
