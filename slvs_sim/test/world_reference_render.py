"""A frozen copy of slvs_sim.render as it was before the world model (issue 13).

The world tests render with it and with the new renderer and require bitwise-equal
images for the ideal world and every knob at its neutral value. Do not edit.

Original docstring:

Fringe image renderer: what the rig's camera sees of the pipe scene under each pattern.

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
"""

from dataclasses import dataclass, field
import math

import numpy as np
from scipy.special import ndtri
from slvs_phase.calibration import Rig
from slvs_phase.patterns import Pattern, PatternSet

from slvs_sim.scene import PipeScene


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
    """

    projector_dn: float = 160.0
    ambient_dn: float = 15.0
    reference_distance: float = 0.0
    gamma: float = 1.0
    gain: float = 1.0
    albedo: float = 1.0
    black_level_dn: float = 0.0
    bit_depth: int = 8
    pixelated_projector: bool = False
    projector_bits: int = 0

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
        if not (isinstance(self.projector_bits, (int, np.integer))
                and 0 <= self.projector_bits <= 16):
            raise ValueError(f'radiometry: projector_bits must be 0 .. 16, '
                             f'got {self.projector_bits!r}')

    @property
    def dtype(self):
        return np.dtype(np.uint8 if self.bit_depth == 8 else np.uint16)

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

    read_noise_dn: float = 2.0
    electrons_per_dn: float = 40.0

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
    global _NORMAL_TABLE
    if _NORMAL_TABLE is None:
        _NORMAL_TABLE = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((n + 3) // 4)
    return _NORMAL_TABLE[raw.view(np.uint16)[:n]].reshape(shape)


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
    """

    def __init__(self, rig, scene, pattern_set, noise=Noise(), radiometry=Radiometry()):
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
        if pattern_set.width != rig.projector.width:
            raise ValueError(f'the pattern set is {pattern_set.width} px wide but the rig '
                             f'projector has {rig.projector.width} columns')
        self.rig, self.scene, self.pattern_set = rig, scene, pattern_set
        self.noise, self.radiometry = noise, radiometry
        self.c_T_p = np.linalg.inv(rig.p_T_c)
        cam = rig.camera
        U, V = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                           np.arange(cam.height, dtype=np.float64))
        xn, yn = (U.ravel() - cam.cx) / cam.fx, (V.ravel() - cam.cy) / cam.fy
        if cam.has_distortion:
            xn, yn = _undistort(xn, yn, cam.dist)
        # camera rays with unit z: the ray parameter is the depth
        self._rays = np.stack([xn, yn, np.ones_like(xn)])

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
        sc, rad = self.scene, self.radiometry
        R = sc.radius
        pipe_T_c = np.linalg.inv(T)
        o = pipe_T_c[:3, 3]
        if o[0] ** 2 + o[1] ** 2 <= R * R:
            raise ValueError('the camera centre is inside the pipe cylinder')
        d = pipe_T_c[:3, :3] @ self._rays            # ray directions, pipe frame (3, N)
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

        # projector: centre, visibility (facing), projection, shading
        pipe_T_p = pipe_T_c @ self.c_T_p
        cp = pipe_T_p[:3, 3]
        lx, ly, lz = cp[0] - x, cp[1] - y, cp[2] - z
        dist = np.sqrt(lx * lx + ly * ly + lz * lz)
        cos_i = (nx * lx + ny * ly + nz * lz) / dist
        p_T_pipe = np.linalg.inv(pipe_T_p)
        Pr, Pt = p_T_pipe[:3, :3], p_T_pipe[:3, 3]
        X = Pr[0, 0] * x + Pr[0, 1] * y + Pr[0, 2] * z + Pt[0]
        Y = Pr[1, 0] * x + Pr[1, 1] * y + Pr[1, 2] * z + Pt[1]
        Z = Pr[2, 0] * x + Pr[2, 1] * y + Pr[2, 2] * z + Pt[2]
        proj = self.rig.projector
        with np.errstate(divide='ignore', invalid='ignore'):
            xp, yp = X / Z, Y / Z
        if proj.has_distortion:
            xp, yp = _distort(xp, yp, proj.dist)
        Up = proj.fx * xp + proj.cx
        Vp = proj.fy * yp + proj.cy
        in_fov = (Z > 0) & (Up >= -0.5) & (Up <= proj.width - 0.5) \
            & (Vp >= -0.5) & (Vp <= proj.height - 0.5)
        lit = on_pipe & (cos_i > 0.0) & in_fov

        k = rad.gain * rad.albedo
        falloff = (rad.reference_distance / dist) ** 2 if rad.reference_distance > 0 else 1.0
        shade = k * rad.projector_dn * np.clip(cos_i, 0.0, None) * falloff

        H, W = self.shape
        n = H * W

        def full(values, mask, fill):
            out = np.full(n, fill, dtype=np.float64)
            out[idx[mask]] = values[mask] if np.ndim(values) else values
            return out.reshape(H, W)

        def flag(mask):
            out = np.zeros(n, dtype=bool)
            out[idx[mask]] = True
            return out.reshape(H, W)

        lit_index = idx[lit]
        return Geometry(
            c_T_pipe=T.copy(),
            U_p=full(Up, lit, np.nan), V_p=full(Vp, lit, np.nan),
            depth=full(t, on_pipe, np.nan), z_pipe=full(z, on_pipe, np.nan),
            shading=full(shade, lit, 0.0), ambient=full(k * rad.ambient_dn, on_pipe, 0.0),
            pipe_mask=flag(on_pipe), lit_mask=flag(lit), groove_mask=flag(in_groove),
            lit_index=lit_index, _U_lit=Up[lit].copy(),
            _shade_lit=shade[lit].astype(np.float32))

    # -- patterns --------------------------------------------------------------------------

    def _pattern_values(self, geom, period_px, phase_shift):
        """Emitted light (0 .. 1) of one pattern at the lit pixels, float32 (n_lit,)."""
        key = ('cs', float(period_px))
        cs = geom._cache.get(key)
        rad = self.radiometry
        if cs is None:
            x = geom._U_lit
            if rad.pixelated_projector:
                x = np.clip(np.round(x), 0, self.rig.projector.width - 1)
            th = (2.0 * np.pi / period_px) * x
            cs = (np.cos(th).astype(np.float32), np.sin(th).astype(np.float32))
            geom._cache[key] = cs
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
            v = np.power(np.clip(v, 0.0, 1.0), np.float32(rad.gamma))
        return v

    def signal(self, geom, pattern):
        """The noise-free image under one pattern: DN on the 8-bit scale, float32, (H, W)."""
        if not isinstance(pattern, Pattern):
            raise TypeError(f'pattern must be a slvs_phase.patterns.Pattern, got {type(pattern)}')
        if geom.shape != self.shape:
            raise ValueError(f'geometry of shape {geom.shape} does not belong to this '
                             f'renderer ({self.shape})')
        base = geom._cache.get('ambient32')
        if base is None:
            base = geom.ambient.astype(np.float32)
            geom._cache['ambient32'] = base
        sig = base.copy()
        flat = sig.reshape(-1)
        flat[geom.lit_index] += geom._shade_lit * self._pattern_values(
            geom, pattern.period_px, pattern.phase_shift)
        return sig

    def frame(self, geom, pattern, rng=None):
        """One camera image under `pattern` (a slvs_phase.patterns.Pattern), (H, W).

        Parameters
        ----------
        geom : Geometry
            From `geometry` of this renderer.
        pattern : slvs_phase.patterns.Pattern
            Any pattern (period, phase shift); amplitudes come from the renderer's set.
        rng : numpy.random.Generator, optional
            Noise source (a fresh unseeded one when None and noise is on).

        Returns
        -------
        ndarray, uint8 (8-bit) or uint16 (12-bit), shape (H, W)
        """
        sig = self.signal(geom, pattern)
        rad, noise = self.radiometry, self.noise
        scale = np.float32(rad.full_scale / 255.0)
        if noise is not None and (noise.read_noise_dn > 0 or noise.shot_factor > 0):
            if rng is None:
                rng = np.random.default_rng()
            var = sig * np.float32(rad.gain * noise.shot_factor)
            var += np.float32(noise.read_noise_dn ** 2)
            np.sqrt(var, out=var)
            var *= standard_normal(rng, sig.shape)
            sig += var
        sig += np.float32(rad.black_level_dn + 0.5 / scale)
        sig *= scale
        np.clip(sig, 0.0, rad.full_scale, out=sig)
        return np.floor(sig, out=sig).astype(rad.dtype)

    def frames(self, geom, rng=None):
        """The image stack of the whole pattern set, (count, H, W) uint8 / uint16."""
        H, W = self.shape
        out = np.empty((self.pattern_set.count, H, W), dtype=self.radiometry.dtype)
        for p in self.pattern_set.patterns():
            out[p.index] = self.frame(geom, p, rng)
        return out

    def render(self, c_T_pipe, rng=None):
        """Geometry and frames of one pose: (Geometry, (count, H, W) images)."""
        g = self.geometry(c_T_pipe)
        return g, self.frames(g, rng)
