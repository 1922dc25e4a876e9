"""Fringe image renderer: what the rig's camera sees of the pipe scene under each pattern.

Independent of the decoder and the extractor: it shares only the pattern definition
(slvs_phase.patterns) and the rig format (slvs_phase.calibration).

Per camera pixel (pixel centre, rays undistorted once per rig with the camera's plumb_bob
coefficients):

1. geometry, once per pose (`Renderer.geometry`): the nearest front-facing hit of the
   pixel ray on the pipes' outer cylinder (none in the groove, beyond the pipe ends or
   behind the camera), moved by the scene's roughness; the projector sees the point when
   the surface faces the projector centre (the cylinder is convex, so facing is visibility)
   and it projects inside the projector image; the true projector column U_p (and row V_p)
   of the point, through the projector's own plumb_bob distortion; the shading
   E = projector_dn * cos(incidence) (Lambertian), optionally
   * (reference_distance / distance)^2.
2. frames (`Renderer.frames`, `Renderer.frame`): signal
   S = gain * albedo * (ambient_dn + E * pattern(U_p) ** gamma) on the pipe, 0 behind it;
   Gaussian read noise and shot noise (variance gain * S / electrons_per_dn, DN^2) added;
   black level added; rounded and clipped to the bit depth (saturation). The Gaussian
   draws come from a 16-bit inverse-CDF table fed with the generator's raw bits (4x faster
   than numpy's ziggurat; exact to 1e-4 sigma, tails cut at 4.3 sigma).

All DN figures are on the 8-bit scale (full scale 255); a 12-bit image is the same exposure
on a 4095 scale. Images are (H, W) arrays, row = camera V, column = camera U.

The per-ray and per-pixel loops are numba kernels (`slvs_sim.render_kernels`: the imperfect
joint's hits, the projector and shading of the hits, the maps; per frame the pattern light,
the supersampled edges, the defocus mix fused with noise and quantisation), the same
arithmetic in the same order as the numpy forms they replaced (bit for bit in the ideal
world); the defocus blurs are OpenCV's.
"""

from dataclasses import dataclass, field
import math
import threading

import cv2
import numpy as np
from scipy.special import ndtri
from slvs_phase.calibration import Rig
from slvs_phase.parameters import param
from slvs_phase.patterns import Pattern, PatternSet

from . import render_kernels as _k
from .scene import ALBEDO_STEP, PipeScene


@dataclass(frozen=True)
class Radiometry:
    """Light, surface and camera response (DN on the 8-bit scale, at camera gain 1).

    Attributes
    ----------
    projector_dn : float
        Camera signal from a full-white projector pixel on the surface at normal incidence
        and at `reference_distance` from the projector (the modulation at normal incidence
        is projector_dn * pattern amplitude B, 80 DN with the defaults).
    ambient_dn : float
        Signal from ambient light on the pipe (uniform, Lambertian).
    reference_distance : float
        Projector-surface distance (m) where `projector_dn` holds; irradiance then falls
        with the inverse square of the distance. 0 (default) disables the fall-off: at the
        paper's desired pose (w = 1) the visible pipe spans 0.3 .. 0.6 m of depth, and the
        inverse-square law would saturate its near end at the modulation asked for.
    gamma : float
        Projector gamma: emitted light is pattern_value ** gamma (1: linear).
    gain : float
        Camera analog gain, multiplies the signal and its shot noise.
    albedo : float
        Surface reflectance factor.
    black_level_dn : float
        Offset added to every pixel after noise (the dark level).
    bit_depth : int
        8 (uint8 images) or 12 (uint16 images, values 0 .. 4095).
    pixelated_projector : bool
        True: each projector pixel shows its pattern value at its centre (piecewise
        constant, an in-focus projector); False: the sinusoid is continuous (defocus).
    projector_bits : int
        Quantise pattern values to this many bits (0: no quantisation).
    specular_weight : float
        Weight of the steel's specular (GGX / Cook-Torrance) lobe beside the Lambertian
        diffuse one (0: diffuse only). The specular signal is gain * albedo *
        specular_weight * projector_dn * falloff * pi D G F / (4 cos_o) * pattern: on the
        scale where the diffuse signal is projector_dn * cos_i (no spatial albedo on it).
    specular_roughness : float
        GGX alpha of the lobe (0.3 rough mill-finish steel, 0.05 polished).
    fresnel_f0 : float
        Schlick Fresnel reflectance at normal incidence (0.56: iron).
    flicker_depth, mains_hz, flicker_phase : float
        Relative ripple of the ambient light at twice the mains frequency (Hz) and its
        phase at t = 0 (rad); 0 depth: steady ambient.
    frame_rate : float
        Frames per second of a sequence: frame k of a sequence is exposed at t = k /
        frame_rate unless `Renderer.frame` is given the time.
    exposure_time : float
        Exposure, s (0: instantaneous); averages the flicker.
    gamma_compensation : bool
        The projector's input is pre-distorted by an inverse-gamma lookup table of
        `compensation_bits` bits, so the emitted light is linear up to its quantisation
        (False: the pattern goes through the projector's gamma uncompensated).
    compensation_bits : int
        Depth of the compensation table (8: the LightCrafter's 8-bit patterns).
    """

    projector_dn: float = param(160.0, 'signal of a white projector pixel at normal '
                                'incidence (8-bit scale)', 'DN', lo=0.0, hi=1e4,
                                read_only=True)
    ambient_dn: float = param(15.0, 'ambient signal on the pipe', 'DN', lo=0.0, hi=1e4,
                              read_only=True)
    reference_distance: float = param(0.0, 'inverse-square fall-off reference distance (0: '
                                      'off)', 'm', lo=0.0, hi=10.0, read_only=True)
    gamma: float = param(1.0, 'projector gamma', lo=0.1, hi=5.0, read_only=True)
    gain: float = param(1.0, 'camera gain', lo=0.01, hi=100.0, read_only=True)
    albedo: float = 1.0
    black_level_dn: float = param(0.0, 'dark offset', 'DN', lo=0.0, hi=255.0,
                                  read_only=True)
    bit_depth: int = param(8, '8 (mono8) or 12 (mono16, 0 .. 4095)', choices=(8, 12),
                           read_only=True)
    pixelated_projector: bool = False
    projector_bits: int = 0
    specular_weight: float = 0.0
    specular_roughness: float = 0.3
    fresnel_f0: float = 0.56
    flicker_depth: float = 0.0
    mains_hz: float = 50.0
    flicker_phase: float = 0.0
    frame_rate: float = 60.0
    exposure_time: float = 0.0
    gamma_compensation: bool = False
    compensation_bits: int = 8

    def __post_init__(self):
        for name in ('projector_dn', 'ambient_dn', 'reference_distance', 'black_level_dn'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f'radiometry: {name} must be a non-negative number, got {v!r}')
        for name in ('gamma', 'gain', 'albedo'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f'radiometry: {name} must be a positive number, got {v!r}')
        if self.bit_depth not in (8, 12):
            raise ValueError(f'radiometry: bit_depth must be 8 or 12, got {self.bit_depth!r}')
        for name, lo, hi in (('specular_weight', 0.0, 10.0), ('specular_roughness', 1e-3, 1.0),
                             ('fresnel_f0', 0.0, 1.0), ('flicker_depth', 0.0, 1.0),
                             ('mains_hz', 1.0, 1000.0), ('frame_rate', 1e-3, 1e5),
                             ('exposure_time', 0.0, 10.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f'radiometry: {name} must be in [{lo:g}, {hi:g}], got {v!r}')
        if not math.isfinite(self.flicker_phase):
            raise ValueError(f'radiometry: flicker_phase must be finite, '
                             f'got {self.flicker_phase!r}')
        if not (isinstance(self.compensation_bits, (int, np.integer))
                and 1 <= self.compensation_bits <= 16):
            raise ValueError(f'radiometry: compensation_bits must be 1 .. 16, '
                             f'got {self.compensation_bits!r}')
        if not (isinstance(self.projector_bits, (int, np.integer))
                and 0 <= self.projector_bits <= 16):
            raise ValueError(f'radiometry: projector_bits must be 0 .. 16, '
                             f'got {self.projector_bits!r}')

    @property
    def dtype(self):
        return np.dtype(np.uint8 if self.bit_depth == 8 else np.uint16)

    def ambient_factor(self, time_s):
        """Ambient light at time `time_s` (s) relative to its mean (1 without flicker).

        Lamps on the mains flicker at twice its frequency: the ambient is
        1 + flicker_depth * sinc(2 f T) cos(2 pi 2 f t + flicker_phase), the exposure
        window T = exposure_time centred on t averaging the ripple (sinc(x) = sin(pi x) /
        (pi x)).
        """
        if self.flicker_depth == 0.0:
            return 1.0
        f = 2.0 * self.mains_hz
        return 1.0 + self.flicker_depth * float(np.sinc(f * self.exposure_time)) * math.cos(
            2.0 * math.pi * f * time_s + self.flicker_phase)

    @property
    def full_scale(self):
        return (1 << self.bit_depth) - 1


@dataclass(frozen=True)
class Noise:
    """Camera noise (DN on the 8-bit scale).

    Attributes
    ----------
    read_noise_dn : float
        Standard deviation of the Gaussian read noise.
    electrons_per_dn : float
        Conversion at gain 1, e-/DN: shot-noise variance is gain * S / electrons_per_dn
        (DN^2) for a signal S (DN). 0 or inf disables shot noise.
    """

    read_noise_dn: float = param(2.0, 'read noise std', 'DN', lo=0.0, hi=100.0,
                                 read_only=True)
    electrons_per_dn: float = param(40.0, 'e-/DN at gain 1 (0: no shot noise)', lo=0.0,
                                    hi=1e6, read_only=True)

    def __post_init__(self):
        if not (math.isfinite(self.read_noise_dn) and self.read_noise_dn >= 0):
            raise ValueError(f'noise: read_noise_dn must be >= 0, got {self.read_noise_dn!r}')
        if not (self.electrons_per_dn >= 0):
            raise ValueError(f'noise: electrons_per_dn must be >= 0, '
                             f'got {self.electrons_per_dn!r}')

    @property
    def shot_factor(self):
        """Shot-noise variance per DN of signal at gain 1 (DN)."""
        e = self.electrons_per_dn
        return 0.0 if (e == 0 or not math.isfinite(e)) else 1.0 / e


@dataclass(frozen=True)
class Optics:
    """Camera lens and pixel sampling (the neutral defaults: a pinhole, pixel centres).

    Attributes
    ----------
    aperture_m : float
        Entrance-pupil diameter of the thin lens, m (0: pinhole, no defocus). A point at
        depth z images to a disc of diameter b = aperture_m * fx / (focus_distance_m -
        focal_length_m) * |z - focus_distance_m| / z pixels; the renderer blurs with a
        Gaussian of the disc's standard deviation b / 4 (per axis) of the local depth.
    focus_distance_m : float
        Depth in focus, m (camera z). The blur is applied to the noise-free image as a
        per-pixel mix of Gaussian blurs at 0.5 px steps of sigma, weighted so that the
        local variance is sigma^2 (a gather approximation: off the pipe, the largest blur
        of the surface within 3 sigma).
    focal_length_m : float
        Lens focal length, m (16 mm for the rig's lens).
    supersampling : int
        n: pixels where the surface, its lighting or the groove changes within the pixel's
        3 x 3 neighbourhood integrate n x n sub-pixel rays over the pixel area (the box
        filter of the pixel; 1: pixel centre only).
    subsample_rooks : bool
        False: the n x n rays on a square grid (an edge along the rows or columns sees n
        coverage levels); True: one ray per cell of the grid but offset so that the n^2
        rays take n^2 distinct rows and columns (n-rooks), so that such an edge sees n^2
        levels (a sensor's continuous area integral has infinitely many).
    """

    aperture_m: float = 0.0
    focus_distance_m: float = 0.45
    focal_length_m: float = 0.016
    supersampling: int = 1
    subsample_rooks: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.aperture_m) and 0.0 <= self.aperture_m <= 0.1):
            raise ValueError(f'optics: aperture_m must be in [0, 0.1] m, got {self.aperture_m!r}')
        if not (math.isfinite(self.focal_length_m) and self.focal_length_m > 0):
            raise ValueError(f'optics: focal_length_m must be > 0, got {self.focal_length_m!r}')
        if not (math.isfinite(self.focus_distance_m)
                and self.focus_distance_m > self.focal_length_m):
            raise ValueError(f'optics: focus_distance_m must exceed the focal length, '
                             f'got {self.focus_distance_m!r}')
        if not (isinstance(self.supersampling, (int, np.integer))
                and 1 <= self.supersampling <= 16):
            raise ValueError(f'optics: supersampling must be an integer 1 .. 16, '
                             f'got {self.supersampling!r}')

    def blur_sigma_px(self, depth, fx):
        """Gaussian blur sigma (px) of a point at camera depth `depth` (m) for focal fx."""
        if self.aperture_m == 0.0:
            return np.zeros_like(np.asarray(depth, dtype=np.float64))
        z = np.asarray(depth, dtype=np.float64)
        b = self.aperture_m * fx / (self.focus_distance_m - self.focal_length_m) \
            * np.abs(z - self.focus_distance_m) / z
        return 0.25 * b


@dataclass
class Geometry:
    """What one camera pose sees, independent of the pattern (maps are (H, W) float64).

    Attributes
    ----------
    c_T_pipe : ndarray (4, 4)
        The pose rendered.
    U_p, V_p : ndarray
        True projector column and row lighting each pixel, projector pixels; NaN where no
        lit pipe (groove, background, shadow, outside the projector image).
    depth : ndarray
        Camera z of the surface point, m; NaN off the pipe.
    z_pipe : ndarray
        Axial pipe-frame coordinate of the surface point, m; NaN off the pipe.
    shading : ndarray
        Signal per unit pattern value (DN, including gain and albedo), 0 where not lit.
    ambient : ndarray
        Ambient signal (DN, including gain and albedo), 0 off the pipe.
    pipe_mask, lit_mask, groove_mask : ndarray of bool
        The ray hits the pipe surface; ... and the projector lights it; the ray enters the
        groove (the outer cylinder within the gap).
    """

    c_T_pipe: np.ndarray
    U_p: np.ndarray
    V_p: np.ndarray
    depth: np.ndarray
    z_pipe: np.ndarray
    shading: np.ndarray
    ambient: np.ndarray
    pipe_mask: np.ndarray
    lit_mask: np.ndarray
    groove_mask: np.ndarray
    lit_index: np.ndarray = field(repr=False)
    _U_lit: np.ndarray = field(repr=False)
    _shade_lit: np.ndarray = field(repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def shape(self):
        return self.U_p.shape


_NORMAL_TABLE = None


def standard_normal(rng, shape):
    """Standard-normal float32 samples from 16 random bits each (inverse-CDF table).

    The table holds the normal quantiles at (k + 0.5) / 65536, k = 0 .. 65535, so the draws
    have the exact distribution up to a 1e-4 sigma rounding and |z| <= 4.33.
    """
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((n + 3) // 4)
    return _normal_table()[raw.view(np.uint16)[:n]].reshape(shape)


def _normal_table():
    """The 65536 normal quantiles of `standard_normal`, float32 (built once)."""
    global _NORMAL_TABLE
    if _NORMAL_TABLE is None:
        _NORMAL_TABLE = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
    return _NORMAL_TABLE


def _distort(x, y, dist):
    """plumb_bob (k1, k2, p1, p2, k3) forward distortion of normalised coordinates."""
    k = np.zeros(5)
    k[:min(5, dist.size)] = dist[:5]
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _undistort(xd, yd, dist, iterations=20):
    """Invert `_distort` by fixed-point iteration (enough for the usual small lenses)."""
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        fx, fy = _distort(x, y, dist)
        x -= fx - xd
        y -= fy - yd
    return x, y


class Renderer:
    """Renders fringe images of a `PipeScene` through a `Rig` for a `PatternSet`.

    Parameters
    ----------
    rig : slvs_phase.calibration.Rig
    scene : PipeScene
    pattern_set : slvs_phase.patterns.PatternSet
        The frames `frames` renders, in order; also supplies the pattern amplitudes.
    noise : Noise or None
        None renders noise-free images (still quantised).
    radiometry : Radiometry
    optics : Optics
        Lens defocus and pixel-area sampling (default: pinhole, pixel centres).
    """

    def __init__(self, rig, scene, pattern_set, noise=Noise(), radiometry=Radiometry(),
                 optics=Optics()):
        if not isinstance(rig, Rig):
            raise TypeError(f'rig must be a slvs_phase.calibration.Rig, got {type(rig)}')
        if not isinstance(scene, PipeScene):
            raise TypeError(f'scene must be a slvs_sim.scene.PipeScene, got {type(scene)}')
        if not isinstance(pattern_set, PatternSet):
            raise TypeError(f'pattern_set must be a slvs_phase.patterns.PatternSet, '
                            f'got {type(pattern_set)}')
        if noise is not None and not isinstance(noise, Noise):
            raise TypeError(f'noise must be a slvs_sim.render.Noise or None, got {type(noise)}')
        if not isinstance(radiometry, Radiometry):
            raise TypeError(f'radiometry must be a slvs_sim.render.Radiometry, '
                            f'got {type(radiometry)}')
        if not isinstance(optics, Optics):
            raise TypeError(f'optics must be a slvs_sim.render.Optics, got {type(optics)}')
        if pattern_set.width != rig.projector.width:
            raise ValueError(f'the pattern set is {pattern_set.width} px wide but the rig '
                             f'projector has {rig.projector.width} columns')
        self.rig, self.scene, self.pattern_set = rig, scene, pattern_set
        self.noise, self.radiometry, self.optics = noise, radiometry, optics
        self.c_T_p = np.linalg.inv(rig.p_T_c)
        self._gamma_table = None
        cam = rig.camera
        U, V = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                           np.arange(cam.height, dtype=np.float64))
        self._rays = self._pixel_rays(U.ravel(), V.ravel())

    def _pixel_rays(self, U, V):
        """Camera rays (3, N) with unit z through image points (U, V) (px)."""
        cam = self.rig.camera
        xn, yn = (U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy
        if cam.has_distortion:
            xn, yn = _undistort(xn, yn, cam.dist)
        # camera rays with unit z: the ray parameter is the depth
        return np.stack([xn, yn, np.ones_like(xn)])

    @property
    def shape(self):
        """Image size as a tuple (H, W)."""
        return self.rig.camera.height, self.rig.camera.width

    # -- geometry --------------------------------------------------------------------------

    def geometry(self, c_T_pipe):
        """Ray-trace the scene for one camera pose (pipe frame in the camera frame).

        Raises
        ------
        ValueError
            Not a rigid transform, or the camera centre inside the pipe.
        """
        T = np.asarray(c_T_pipe, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValueError('c_T_pipe must be a finite 4 x 4 rigid transform')
        R = self.scene.radius
        pipe_T_c = np.linalg.inv(T)
        o = pipe_T_c[:3, 3]
        if o[0] ** 2 + o[1] ** 2 <= R * R:
            raise ValueError('the camera centre is inside the pipe cylinder')
        tr = self._trace(pipe_T_c, self._rays)
        idx, lit, on_pipe, in_groove = tr['idx'], tr['lit'], tr['on_pipe'], tr['in_groove']
        Up, Vp, t, z, shade, amb = tr['Up'], tr['Vp'], tr['t'], tr['z'], tr['shade'], tr['amb']

        H, W = self.shape
        maps = [np.empty((H, W)) for _ in range(6)]
        masks = [np.empty((H, W), dtype=bool) for _ in range(3)]
        _k.scatter_maps(idx, lit, on_pipe, in_groove, Up, Vp, t, z, shade,
                        np.broadcast_to(amb, idx.shape), *(m.reshape(-1) for m in maps),
                        *(m.reshape(-1) for m in masks))
        lit_index = idx[lit]
        g = Geometry(
            c_T_pipe=T.copy(), U_p=maps[0], V_p=maps[1], depth=maps[2], z_pipe=maps[3],
            shading=maps[4], ambient=maps[5], pipe_mask=masks[0], lit_mask=masks[1],
            groove_mask=masks[2], lit_index=lit_index, _U_lit=Up[lit].copy(),
            _shade_lit=shade[lit].astype(np.float32))
        if self.optics.supersampling > 1:
            self._supersample(g, pipe_T_c)
        return g

    def _trace(self, pipe_T_c, rays):
        """Surface hits, projector column and shading of camera rays (3, N).

        Returns a dict of per-hit arrays: idx (ray indices of the rays that hit the pipe
        cylinder or enter the groove), lit, on_pipe, in_groove (bool), Up, Vp, t (depth),
        z (axial), shade (DN per unit pattern value), amb (ambient DN; a scalar when
        uniform).
        """
        sc, rad = self.scene, self.radiometry
        o = pipe_T_c[:3, 3]
        d = pipe_T_c[:3, :3] @ rays                 # ray directions, pipe frame (3, N)
        if sc.ideal_geometry:
            idx, t, (x, y, z), (nx, ny, nz), in_groove, on_pipe = self._hit_cylinders(o, d)
        else:
            idx, t, (x, y, z), (nx, ny, nz), in_groove, on_pipe = self._hit_imperfect(o, d)

        # projector: centre, visibility (facing), projection, shading (one pass per hit,
        # render_kernels.shade_hits)
        pipe_T_p = pipe_T_c @ self.c_T_p
        p_T_pipe = np.linalg.inv(pipe_T_p)
        proj = self.rig.projector
        kdist = np.zeros(5)
        if proj.has_distortion:
            kdist[:min(5, proj.dist.size)] = proj.dist[:5]
        alb_on, grid, n_s, z_max = 0, np.ones((1, 1)), 1, 0.0
        marks = np.zeros((0, 2))
        if not sc.uniform_albedo:
            alb_on = 1
            marks = np.ascontiguousarray(sc._albedo_waves()[2], dtype=np.float64)
            if sc.albedo_variation > 0.0:
                alb_on = 2
                sc._albedo_field(np.zeros(1), np.zeros(1))        # builds the table
                grid, n_s, z_max = sc._albedo_grid
        n = idx.size
        lit = np.empty(n, dtype=bool)
        Up, Vp, shade, amb = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        c64 = np.ascontiguousarray
        k = rad.gain * rad.albedo
        _k.shade_hits(
            c64(x), c64(y), c64(z), c64(nx), c64(ny), c64(nz), c64(on_pipe), o,
            c64(pipe_T_p[:3, 3]), c64(p_T_pipe[:3, :3]), c64(p_T_pipe[:3, 3]),
            np.array([proj.fx, proj.fy, proj.cx, proj.cy, proj.width, proj.height], float),
            kdist, bool(proj.has_distortion), k, rad.projector_dn, rad.ambient_dn,
            rad.reference_distance, alb_on, grid, n_s, z_max, ALBEDO_STEP, marks, sc.radius,
            sc.ink_width, sc.ink_albedo, rad.specular_weight, rad.specular_roughness,
            rad.fresnel_f0, lit, Up, Vp, shade, amb)
        return {'idx': idx, 'lit': lit, 'on_pipe': on_pipe, 'in_groove': in_groove,
                'Up': Up, 'Vp': Vp, 't': t, 'z': z, 'shade': shade, 'amb': amb}

    def _hit_cylinders(self, o, d):
        """Front hits on the two coaxial cylinders (the ideal joint), roughness included."""
        sc = self.scene
        R = sc.radius
        dx, dy, dz = d
        a = dx * dx + dy * dy
        b = o[0] * dx + o[1] * dy
        c = o[0] ** 2 + o[1] ** 2 - R * R
        disc = b * b - a * c
        hit = (disc > 0.0) & (b < 0.0)                # b < 0 with c > 0: both roots ahead
        idx = np.flatnonzero(hit)
        a, b, disc = a[idx], b[idx], disc[idx]
        dx, dy, dz = dx[idx], dy[idx], dz[idx]
        t = (-b - np.sqrt(disc)) / a                  # nearest root: front-facing hit
        x, y, z = o[0] + t * dx, o[1] + t * dy, o[2] + t * dz
        nx, ny, nz = x / R, y / R, np.zeros_like(x)
        if sc.roughness > 0.0:
            # the radius grows at rate (d_perp . n) < 0 along the ray: bumps come nearer;
            # two fixed-point steps solve radius(t) = R + h(theta(t), z(t)) to second order
            rate = np.minimum(dx * nx + dy * ny, -1e-6)
            t0 = t
            for _ in range(2):
                theta = np.arctan2(y, x)
                h, h_s, h_z = sc.surface_deviation(theta, z)
                t = t0 + h / rate
                x, y, z = o[0] + t * dx, o[1] + t * dy, o[2] + t * dz
            # n = radial - grad h (tangent s = (-sin, cos, 0), axial e_z), normalised
            nx, ny, nz = nx + h_s * ny, ny - h_s * nx, -h_z
            nn = np.sqrt(nx * nx + ny * ny + nz * nz)
            nx, ny, nz = nx / nn, ny / nn, nz / nn
        half = 0.5 * sc.gap
        az = np.abs(z)
        in_groove = az < half
        on_pipe = (~in_groove) & (az <= half + sc.length)
        return idx, t, (x, y, z), (nx, ny, nz), in_groove, on_pipe

    def _hit_imperfect(self, o, d):
        """Front hits on two oval, misaligned pipes with a varying gap and tack welds.

        Each pipe is an elliptic cylinder in its own frame (`PipeScene.pipe_T_part`),
        intersected exactly; roughness and the tack beads are first-order radial
        deviations (fixed-point steps). The nearest valid hit wins (a pipe hit counts only
        on its own side of its end at -+ gap(theta) / 2); rays into the gap of either pipe
        that hit nothing are the groove. Not modelled: the end faces of the pipes (seen in
        the groove) and shadows cast by one pipe or a tack onto the other. One pass per ray
        (render_kernels.hit_imperfect).
        """
        sc = self.scene
        R = sc.radius
        # only rays that meet a cylinder bounding both pipes and the tacks can hit anything
        bound = R * (1.0 + 0.5 * sc.ovality) + 0.5 * sc.high_low \
            + sc.length * math.sin(0.5 * sc.kink) + sc.tack_height + 6.0 * sc.roughness + 1e-4
        ae, be = R * (1.0 + 0.5 * sc.ovality), R * (1.0 - 0.5 * sc.ovality)
        M, oe, Rs, cphi, sphi = np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros((2, 3, 3)), \
            np.zeros(2), np.zeros(2)
        for j, side in enumerate((-1, 1)):
            Tj = sc.pipe_T_part(side)
            Rj, pj = Tj[:3, :3], Tj[:3, 3]
            phi = sc.ovality_angle if side < 0 else sc.ovality_angle_b
            c, s = math.cos(phi), math.sin(phi)
            # rays in the ellipse-normalised frame of the part: X / ae, Y / be
            M[j] = np.diag([1.0 / ae, 1.0 / be, 1.0]) @ np.array(
                [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ Rj.T
            oe[j] = M[j] @ (o - pj)
            if oe[j, 0] ** 2 + oe[j, 1] ** 2 <= 1.0:
                raise ValueError('the camera centre is inside a pipe')
            Rs[j], cphi[j], sphi[j] = Rj, c, s
        if sc.roughness > 0.0:
            waves, phase, amp = sc._wave_table()
        else:
            waves, phase, amp = np.zeros((1, 2)), np.zeros(1), 0.0
        centres = np.asarray(sc.tack_centres(), dtype=np.float64) if sc.tacks else np.zeros(0)
        N = d.shape[1]
        idx, flag = np.empty(N, np.int64), np.empty(N, np.int8)
        T, X, Nrm = np.empty(N), np.empty((3, N)), np.empty((3, N))
        n = _k.hit_imperfect(
            o, np.ascontiguousarray(d), o[0] ** 2 + o[1] ** 2 - bound ** 2, M, oe, Rs, cphi,
            sphi, ae, be, sc.roughness > 0.0, np.ascontiguousarray(waves, dtype=np.float64),
            np.ascontiguousarray(phase, dtype=np.float64), float(amp), R, sc.gap,
            sc.gap_variation, math.cos(sc.gap_angle), math.sin(sc.gap_angle), sc.length,
            centres, o[0] ** 2 + o[1] ** 2 - R * R,
            0.5 * (sc.gap + sc.gap_variation) + sc.tack_overlap + 0.003,
            (sc.tack_length + 0.006) / R, 0.5 * sc.tack_length,
            0.5 * (sc.gap + sc.gap_variation) + sc.tack_overlap, sc.tack_height,
            idx, flag, T, X, Nrm)
        on_i = flag[:n] == 1
        X, Nrm = X[:, :n], Nrm[:, :n]
        return idx[:n], T[:n], (X[0], X[1], X[2]), (Nrm[0], Nrm[1], Nrm[2]), ~on_i, on_i

    def _supersample(self, g, pipe_T_c):
        """Pixel-area integration at the pixels whose 3 x 3 neighbourhood changes state."""
        state = g.pipe_mask.astype(np.uint8) + 2 * g.lit_mask + 4 * g.groove_mask
        H, W = state.shape
        pad = np.pad(state, 1, mode='edge')
        edge = np.zeros((H, W), dtype=bool)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                if dv or du:
                    edge |= pad[1 + dv:1 + dv + H, 1 + du:1 + du + W] != state
        V, U = np.nonzero(edge)
        if U.size == 0:
            return
        ns = self.optics.supersampling
        off = (np.arange(ns) + 0.5) / ns - 0.5
        ou, ov = np.meshgrid(off, off)
        if self.optics.subsample_rooks:
            j, i = np.meshgrid(np.arange(ns), np.arange(ns))
            ou, ov = (j + (i + 0.5) / ns) / ns - 0.5, (i + (j + 0.5) / ns) / ns - 0.5
        Us = (U[:, None] + ou.ravel()[None]).ravel()
        Vs = (V[:, None] + ov.ravel()[None]).ravel()
        tr = self._trace(pipe_T_c, self._pixel_rays(Us, Vs))
        S = ns * ns
        m = U.size * S
        Up = np.full(m, np.nan)
        shade = np.zeros(m)
        amb = np.zeros(m)
        lit_rays = tr['idx'][tr['lit']]
        Up[lit_rays] = tr['Up'][tr['lit']]
        shade[lit_rays] = tr['shade'][tr['lit']]
        on = tr['idx'][tr['on_pipe']]
        amb[on] = tr['amb'][tr['on_pipe']] if np.ndim(tr['amb']) else tr['amb']
        flat = V * W + U
        g.shading.reshape(-1)[flat] = shade.reshape(-1, S).mean(1)
        g.ambient.reshape(-1)[flat] = amb.reshape(-1, S).mean(1)
        lit = np.isfinite(Up)
        g._cache['edges'] = (flat, np.flatnonzero(lit), Up[lit],
                             shade[lit].astype(np.float32),
                             amb.reshape(-1, S).mean(1).astype(np.float32), S)

    # -- patterns --------------------------------------------------------------------------

    def _emit(self, cs, phase_shift):
        """Emitted light (0 .. 1) from cos / sin of the pattern phase, float32."""
        rad = self.radiometry
        A, B = self.pattern_set.amplitude_offset, self.pattern_set.amplitude
        c, s = cs
        # A + B cos(th - shift) = A + B (cos th cos shift + sin th sin shift)
        v = c * np.float32(B * math.cos(phase_shift))
        v += s * np.float32(B * math.sin(phase_shift))
        v += np.float32(A)
        if rad.projector_bits:
            q = np.float32((1 << rad.projector_bits) - 1)
            v = np.round(v * q) / q
        if rad.gamma != 1.0:
            v = np.clip(v, 0.0, 1.0)
            if rad.gamma_compensation:
                # the inverse-gamma lookup table the projector input goes through; its
                # output has 2^bits levels, so the gamma of the level is a table too (the
                # same float32 power of the same float32 level: the same values)
                n = (1 << rad.compensation_bits) - 1
                q = np.float32(n)
                k = np.round(np.power(v, np.float32(1.0 / rad.gamma)) * q).astype(np.intp)
                return np.power(np.arange(n + 1, dtype=np.float32) / q,
                                np.float32(rad.gamma))[k]
            v = np.power(v, np.float32(rad.gamma))
        return v

    def _cos_sin(self, x, period_px):
        rad = self.radiometry
        if rad.pixelated_projector:
            x = np.clip(np.round(x), 0, self.rig.projector.width - 1)
        th = (2.0 * np.pi / period_px) * x
        return np.cos(th).astype(np.float32), np.sin(th).astype(np.float32)

    def _pattern_values(self, geom, period_px, phase_shift):
        """Emitted light (0 .. 1) of one pattern at the lit pixels, float32 (n_lit,)."""
        key = ('cs', float(period_px))
        cs = geom._cache.get(key)
        if cs is None:
            cs = self._cos_sin(geom._U_lit, period_px)
            geom._cache[key] = cs
        return self._emit(cs, phase_shift)

    def frame_time(self, pattern, start_time=0.0):
        """Exposure time of a pattern's frame in its sequence: start + index / frame_rate."""
        return start_time + pattern.index / self.radiometry.frame_rate

    def signal(self, geom, pattern, time_s=None):
        """The noise-free image under one pattern: DN on the 8-bit scale, float32, (H, W).

        `time_s` (s) sets the ambient flicker phase (default `frame_time(pattern)`).
        """
        if not isinstance(pattern, Pattern):
            raise TypeError(f'pattern must be a slvs_phase.patterns.Pattern, got {type(pattern)}')
        if geom.shape != self.shape:
            raise ValueError(f'geometry of shape {geom.shape} does not belong to this '
                             f'renderer ({self.shape})')
        return self._signal(geom, pattern, time_s)

    def _signal(self, geom, pattern, time_s, defocus=True, out=None):
        """`signal`, the defocus left out when `defocus` is False (frame fuses it).

        out: a float32 (H, W) array to build the image in (default: a new one).
        """
        rad = self.radiometry
        base = geom._cache.get('ambient32')
        if base is None:
            base = geom.ambient.astype(np.float32)
            geom._cache['ambient32'] = base
        sig = np.empty_like(base) if out is None else out
        amb_k = 1.0
        if rad.flicker_depth > 0.0:
            amb_k = rad.ambient_factor(self.frame_time(pattern) if time_s is None else time_s)
            np.multiply(base, np.float32(amb_k), out=sig)
        else:
            np.copyto(sig, base)
        flat = sig.reshape(-1)
        emit = self._emit_args(pattern.phase_shift)
        c, s = self._kernel_cos_sin(geom, 'cs', geom._U_lit, pattern, emit)
        _k.add_lit(flat, geom.lit_index, geom._shade_lit, c, s, *emit)
        edges = geom._cache.get('edges')
        if edges is not None:
            fl, lit_sub, U_sub, shade_sub, amb_px, S = edges
            c, s = self._kernel_cos_sin(geom, 'edge_cs', U_sub, pattern, emit)
            _k.set_edges(flat, fl, lit_sub, shade_sub, c, s, amb_px, np.float32(amb_k), S,
                         *emit)
        if defocus and self.optics.aperture_m > 0.0:
            sig = self._defocus(geom, sig)
        return sig

    def _cached_cos_sin(self, geom, name, x, period_px):
        key = (name, float(period_px))
        cs = geom._cache.get(key)
        if cs is None:
            cs = self._cos_sin(x, period_px)
            geom._cache[key] = cs
        return cs

    def _emit_args(self, phase_shift):
        """The pattern scalars and tables of render_kernels._emit (float32)."""
        rad = self.radiometry
        A, B = self.pattern_set.amplitude_offset, self.pattern_set.amplitude
        f32 = np.float32
        q = f32((1 << rad.projector_bits) - 1) if rad.projector_bits else f32(0.0)
        thresholds = table = np.zeros(1, np.float32)
        start = np.zeros(1, np.int32)
        if rad.gamma == 1.0:
            mode = _k.EMIT_LINEAR
        elif rad.gamma_compensation:
            mode = _k.EMIT_TABLE
            if self._gamma_table is None:
                n = (1 << rad.compensation_bits) - 1
                # the same float32 power of the same float32 level as `_emit`
                thresholds = _k.compensation_thresholds(rad.gamma, rad.compensation_bits)
                self._gamma_table = (
                    np.power(np.arange(n + 1, dtype=np.float32) / f32(n), f32(rad.gamma)),
                    thresholds, _k.level_starts(thresholds))
            table, thresholds, start = self._gamma_table
        else:
            mode = _k.EMIT_GIVEN
        return (f32(B * math.cos(phase_shift)), f32(B * math.sin(phase_shift)), f32(A), q,
                mode, thresholds, start, table)

    def _kernel_cos_sin(self, geom, name, x, pattern, emit):
        """(c, s) for the kernels: cos / sin of the phase, or (emitted light, -) in numpy."""
        cs = self._cached_cos_sin(geom, name, x, pattern.period_px)
        if emit[4] == _k.EMIT_GIVEN:
            return self._emit(cs, pattern.phase_shift), cs[1]
        return cs

    def _defocus_mix(self, geom):
        """Blur levels and per-pixel weights of the defocus, once per geometry (cached).

        Returns (levels, weights) as the reference mix (`_reference_defocus`) uses them, and
        the plan of the fast route: the weight of level 0 (float32 (H, W) or None); per
        blurred level, (sigma px, crop slices of the input, slices of the output inside the
        crop, the level's weights over the output box, float32); the per-pixel form the
        kernels read (lower level int8, its weight and the next level's, float32, flat;
        per level the offset of its blurred crop in one buffer, the crop's origin and width;
        the buffer's size).
        """
        plan = geom._cache.get('defocus')
        if plan is not None:
            return plan
        sigma = self.optics.blur_sigma_px(geom.depth, self.rig.camera.fx)
        on = np.isfinite(sigma)
        # background and groove: the largest blur of the surface within 3 sigma (the
        # light of an edge spreads by the edge's own circle of confusion)
        s0 = np.where(on, sigma, 0.0).astype(np.float32)
        k = 2 * int(math.ceil(3.0 * float(s0.max()))) + 1
        sigma = np.where(on, sigma, cv2.dilate(s0, np.ones((k, k), np.uint8)))
        step = 0.5
        top = int(math.ceil(float(sigma.max()) / step))
        levels = [step * j for j in range(top + 1)]
        # mix the two bracketing levels so that the variance is sigma^2 (the second
        # moment of the blur exact; a mix of Gaussians, not one, between levels)
        lo = np.minimum(np.floor(sigma / step).astype(np.int64), max(top - 1, 0))
        s_lo, s_hi = step * lo, step * (lo + 1)
        w = np.clip((sigma ** 2 - s_lo ** 2) / (s_hi ** 2 - s_lo ** 2), 0.0, 1.0)
        w = w.astype(np.float32)
        weights = []
        for j in range(len(levels)):
            wj = np.where(lo == j, 1.0 - w, 0.0) + np.where(lo + 1 == j, w, 0.0)
            weights.append(wj.astype(np.float32))
        # the fast route: a level is blurred only over the box of its non-zero weights
        # grown by its kernel radius (cv2's float kernel: round(8 sigma + 1) | 1 taps), so
        # that every output pixel sees the same input as a whole-image blur (the box
        # keeps the image's own borders, where BORDER_REPLICATE acts)
        H, W = sigma.shape
        w0, blurred = None, []
        for s_px, wj in zip(levels, weights):
            rows, cols = np.flatnonzero(wj.any(1)), np.flatnonzero(wj.any(0))
            if rows.size == 0:
                continue
            if s_px == 0.0:
                w0 = wj
                continue
            r = (int(round(8.0 * s_px + 1.0)) | 1) // 2 + 1
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            c0, c1 = int(cols[0]), int(cols[-1]) + 1
            i0, i1 = max(r0 - r, 0), min(r1 + r, H)
            j0, j1 = max(c0 - r, 0), min(c1 + r, W)
            blurred.append((s_px, (slice(i0, i1), slice(j0, j1)),
                            (slice(r0 - i0, r1 - i0), slice(c0 - j0, c1 - j0)),
                            (slice(r0, r1), slice(c0, c1)),
                            np.ascontiguousarray(wj[r0:r1, c0:c1])))
        # per pixel: the lower level and the two weights (zero where a level is not used),
        # and where each blurred level's crop sits in one flat buffer
        lo8 = lo.astype(np.int8).ravel()
        wl = np.zeros(H * W, np.float32)
        wh = np.zeros(H * W, np.float32)
        for j, wj in enumerate(weights):
            f = wj.ravel()
            wl[lo8 == j] = f[lo8 == j]
            wh[lo8 + 1 == j] = f[lo8 + 1 == j]
        L = len(levels)
        off, i0s, j0s, cws = (np.zeros(L, np.int64) for _ in range(4))
        total = 0
        for s_px, crop, _, _, _ in blurred:
            j = levels.index(s_px)
            i0s[j], j0s[j] = crop[0].start, crop[1].start
            cws[j] = crop[1].stop - crop[1].start
            off[j] = total
            total += (crop[0].stop - crop[0].start) * cws[j]
        mix = (lo8, wl, wh, off, i0s, j0s, cws, total)
        plan = (levels, weights, w0, blurred, mix)
        geom._cache['defocus'] = plan
        return plan

    def _defocus(self, geom, sig):
        """Depth-dependent Gaussian blur (thin lens): blur levels mixed per pixel.

        The same sum as `_reference_defocus` in the same order (level 0, then the blurred
        levels by increasing sigma), each level blurred only over the box where it has
        weight (plus its kernel radius).
        """
        out = np.empty_like(sig)
        _k.mix_levels(sig.reshape(-1), *self._blur_levels(geom, sig), out.reshape(-1))
        return out

    def _blur_levels(self, geom, sig):
        """Blur each level's crop of `sig` into the geometry's buffer.

        Returns the arguments of render_kernels.mix_levels / mix_expose between the image
        and the rest.
        """
        levels, _, _, blurred, (lo8, wl, wh, off, i0s, j0s, cws, total) = \
            self._defocus_mix(geom)
        buf = geom._cache.get('defocus_buffer')
        if buf is None:
            buf = np.empty(max(total, 1), np.float32)
            geom._cache['defocus_buffer'] = buf
        for s_px, crop, _, _, _ in blurred:
            j = levels.index(s_px)
            h, w = crop[0].stop - crop[0].start, crop[1].stop - crop[1].start
            cv2.GaussianBlur(sig[crop], (0, 0), s_px,
                             dst=buf[off[j]:off[j] + h * w].reshape(h, w),
                             borderType=cv2.BORDER_REPLICATE)
        return sig.shape[1], lo8, wl, wh, buf, off, i0s, j0s, cws

    def _reference_defocus(self, geom, sig):
        """The whole-image form of `_defocus` (every level blurred over the whole image).

        Kept as the reference of slvs_sim/test/test_world_render_fast.py.
        """
        levels, weights = self._defocus_mix(geom)[:2]
        out = np.zeros_like(sig)
        for s_px, wj in zip(levels, weights):
            if not wj.any():
                continue
            b = sig if s_px == 0.0 else cv2.GaussianBlur(sig, (0, 0), s_px,
                                                         borderType=cv2.BORDER_REPLICATE)
            out += wj * b
        return out

    def frame(self, geom, pattern, rng=None, time_s=None, light_scale=1.0):
        """One camera image under `pattern` (a slvs_phase.patterns.Pattern), (H, W).

        Parameters
        ----------
        geom : Geometry
            From `geometry` of this renderer.
        pattern : slvs_phase.patterns.Pattern
            Any pattern (period, phase shift); amplitudes come from the renderer's set.
        rng : numpy.random.Generator, optional
            Noise source (a fresh unseeded one when None and noise is on).
        time_s : float, optional
            Exposure time, s (the ambient flicker's phase; default `frame_time(pattern)`).
        light_scale : float
            Factor on the collected light (projector and ambient) before noise and
            saturation: a camera exposure of light_scale x the radiometry's (>= 0).

        Returns
        -------
        ndarray, uint8 (8-bit) or uint16 (12-bit), shape (H, W)
        """
        if not (math.isfinite(light_scale) and light_scale >= 0):
            raise ValueError(f'light_scale must be a finite factor >= 0, got {light_scale!r}')
        if not isinstance(pattern, Pattern):
            raise TypeError(f'pattern must be a slvs_phase.patterns.Pattern, got {type(pattern)}')
        if geom.shape != self.shape:
            raise ValueError(f'geometry of shape {geom.shape} does not belong to this '
                             f'renderer ({self.shape})')
        # the noise-free image in a scratch array of this geometry and thread (frames of
        # one geometry rendered one after the other reuse it: no 4 MB allocation each)
        key = ('frame_scratch', threading.get_ident())
        scratch = geom._cache.get(key)
        if scratch is None:
            scratch = geom._cache[key] = np.empty(self.shape, np.float32)
        sig = self._signal(geom, pattern, time_s, defocus=False, out=scratch)
        rad, noise = self.radiometry, self.noise
        scale = np.float32(rad.full_scale / 255.0)
        noise_on = noise is not None and (noise.read_noise_dn > 0 or noise.shot_factor > 0)
        n = sig.size
        if noise_on:
            if rng is None:
                rng = np.random.default_rng()
            raw = rng.bit_generator.random_raw((n + 3) // 4).view(np.uint16)
            shot_k = np.float32(rad.gain * noise.shot_factor)
            read2 = np.float32(noise.read_noise_dn ** 2)
        else:
            raw, shot_k, read2 = np.zeros(1, np.uint16), np.float32(0.0), np.float32(0.0)
        out = np.empty(sig.shape, dtype=rad.dtype)
        camera = (np.float32(light_scale), light_scale != 1.0, noise_on, raw, _normal_table(),
                  shot_k, read2, np.float32(rad.black_level_dn + 0.5 / scale), scale,
                  np.float32(rad.full_scale), out.reshape(-1))
        if self.optics.aperture_m > 0.0:
            # the defocus mix and the camera in one pass
            _k.mix_expose(sig.reshape(-1), *self._blur_levels(geom, sig), *camera)
        else:
            _k.expose(sig.reshape(-1), *camera)
        return out

    def frames(self, geom, rng=None, start_time=0.0):
        """The image stack of the whole pattern set, (count, H, W) uint8 / uint16.

        Frame k is exposed at start_time + k / frame_rate (s; the ambient flicker).
        """
        H, W = self.shape
        out = np.empty((self.pattern_set.count, H, W), dtype=self.radiometry.dtype)
        for p in self.pattern_set.patterns():
            out[p.index] = self.frame(geom, p, rng, self.frame_time(p, start_time))
        return out

    def render(self, c_T_pipe, rng=None):
        """Geometry and frames of one pose: (Geometry, (count, H, W) images)."""
        g = self.geometry(c_T_pipe)
        return g, self.frames(g, rng)
