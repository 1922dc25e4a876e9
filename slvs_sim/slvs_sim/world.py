"""Worlds: the set of real-cell effects a simulation renders, as one YAML file.

A world file (slvs_sim/config/world_<name>.yaml; `load_world('realistic')` or a path) has
the sections

- `scene`: `PipeScene` keys. A world gives the imperfect-joint and surface effects
  (scene.EFFECT_KEYS, roughness); radius, gap, length and w_T_pipe stay those of the run
  (`World.apply_to_scene`), except that a world's `gap` is used when the run gives none;
- `radiometry`: `slvs_sim.render.Radiometry` keys (specular lobe, inverse-square fall-off,
  ambient flicker, projector gamma and its compensation, levels);
- `noise`: `Noise` keys, or null for noise-free images;
- `optics`: `Optics` keys (thin-lens defocus, pixel-area supersampling);
- `robot`: `slvs_sim.robot_model.RobotErrors` keys.

Every key is optional; a missing one takes the neutral default, which reproduces the
ideal world (`ideal`: today's renderer, bit for bit). The presets: `ideal`, `pixel_area`
(the ideal world with pixel-area integration at edges: a continuous sub-pixel seam) and
`realistic` (the effects of a real cell, each documented in its file).
"""

from dataclasses import asdict, dataclass, field, fields, replace
import os

from slvs_phase.calibration import read_yaml
from slvs_sim.render import Noise, Optics, Radiometry
from slvs_sim.robot_model import RobotErrors
from slvs_sim.scene import EFFECT_KEYS, PipeScene

PRESETS = ('ideal', 'pixel_area', 'realistic')
SECTIONS = ('scene', 'radiometry', 'noise', 'optics', 'robot')
#: scene keys a world may set (the joint's imperfections and surface)
WORLD_SCENE_KEYS = EFFECT_KEYS + ('roughness', 'roughness_length', 'roughness_seed')


def config_dir():
    """slvs_sim's config folder (source tree or installed share)."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config')
    if os.path.isdir(here):
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        return os.path.join(get_package_share_directory('slvs_sim'), 'config')
    except (ImportError, LookupError) as exc:
        raise ValueError(f'cannot find slvs_sim/config: {exc}') from exc


def _kw(cls, d, section):
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ValueError(f'world: section {section} must be a mapping, got {d!r}')
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f'world: unknown {section} keys {sorted(unknown)}')
    out = {}
    for k, v in d.items():
        default = cls.__dataclass_fields__[k].default
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ValueError(f'world: {section}.{k} must be true or false, got {v!r}')
            out[k] = v
        elif isinstance(default, int):
            out[k] = int(v)
        else:
            out[k] = float(v)
    return out


@dataclass
class World:
    """One world: scene effects, radiometry, noise, optics, robot errors.

    Attributes
    ----------
    name : str
    scene : dict
        Scene keys of the world (a subset of WORLD_SCENE_KEYS, plus `gap`).
    radiometry : Radiometry
    noise : Noise or None
    optics : Optics
    robot : RobotErrors
    """

    name: str = 'ideal'
    scene: dict = field(default_factory=dict)
    radiometry: Radiometry = field(default_factory=Radiometry)
    noise: Noise = field(default_factory=Noise)
    optics: Optics = field(default_factory=Optics)
    robot: RobotErrors = field(default_factory=RobotErrors)

    @classmethod
    def from_dict(cls, d, name='world'):
        if not isinstance(d, dict):
            raise ValueError(f'world {name}: expected a mapping of sections, got {d!r}')
        unknown = set(d) - set(SECTIONS) - {'name'}
        if unknown:
            raise ValueError(f'world {name}: unknown sections {sorted(unknown)}')
        scene = dict(d.get('scene') or {})
        bad = set(scene) - set(WORLD_SCENE_KEYS) - {'gap'}
        if bad:
            raise ValueError(f'world {name}: scene keys {sorted(bad)} are not world effects '
                             f'(allowed: {", ".join(WORLD_SCENE_KEYS)}, gap)')
        PipeScene.from_dict(scene)          # validates values
        noise = None if ('noise' in d and d['noise'] is None) else \
            Noise(**_kw(Noise, d.get('noise'), 'noise'))
        return cls(name=str(d.get('name', name)), scene=scene,
                   radiometry=Radiometry(**_kw(Radiometry, d.get('radiometry'), 'radiometry')),
                   noise=noise, optics=Optics(**_kw(Optics, d.get('optics'), 'optics')),
                   robot=RobotErrors.from_dict(d.get('robot') or {}))

    def to_dict(self):
        return {'name': self.name, 'scene': dict(self.scene),
                'radiometry': asdict(self.radiometry),
                'noise': None if self.noise is None else asdict(self.noise),
                'optics': asdict(self.optics), 'robot': self.robot.to_dict()}

    def apply_to_scene(self, scene, keep_gap=True):
        """`scene` with this world's effects (its radius, length, pose and gap kept).

        keep_gap False takes the world's `gap` when it has one.
        """
        kw = {k: v for k, v in PipeScene.from_dict(self.scene).to_dict().items()
              if k in self.scene and k != 'gap'}
        kw.pop('w_T_pipe', None)
        if not keep_gap and 'gap' in self.scene:
            kw['gap'] = float(self.scene['gap'])
        return replace(scene, **kw)

    def effects(self):
        """Names of the effects that are on (not neutral), for reports."""
        on = []
        ideal = World()
        sc = PipeScene.from_dict({k: v for k, v in self.scene.items() if k != 'gap'})
        # the radiometry with the named effects neutral: what is left are the light levels
        effect_free = {k: getattr(ideal.radiometry, k) for k in (
            'specular_weight', 'reference_distance', 'flicker_depth', 'gamma',
            'gamma_compensation', 'mains_hz', 'flicker_phase', 'frame_rate', 'exposure_time',
            'specular_roughness', 'fresnel_f0', 'compensation_bits')}
        checks = {
            'specular': self.radiometry.specular_weight > 0,
            'albedo': not sc.uniform_albedo,
            'inverse_square': self.radiometry.reference_distance > 0,
            'defocus': self.optics.aperture_m > 0,
            'pixel_area': self.optics.supersampling > 1,
            'ambient_flicker': self.radiometry.flicker_depth > 0,
            'projector_gamma': self.radiometry.gamma != 1.0,
            'ovality': sc.ovality > 0,
            'high_low': sc.high_low > 0,
            'kink': sc.kink > 0,
            'gap_variation': sc.gap_variation > 0,
            'tacks': sc.tacks > 0,
            'roughness': sc.roughness > 0,
            'robot': not self.robot.exact,
            'noise': self.noise != ideal.noise,
            'light_levels': replace(self.radiometry, **effect_free) != ideal.radiometry,
        }
        for k, v in checks.items():
            if v:
                on.append(k)
        return on


def load_world(name_or_path):
    """A preset (PRESETS) or a world YAML file; ValueError when wrong."""
    if not isinstance(name_or_path, (str, os.PathLike)) or not str(name_or_path):
        raise ValueError(f'a world is a preset ({", ".join(PRESETS)}) or a YAML path, '
                         f'got {name_or_path!r}')
    key = str(name_or_path)
    path = os.path.join(config_dir(), f'world_{key}.yaml') if key in PRESETS else key
    d = read_yaml(path, 'world')
    name = key if key in PRESETS else os.path.splitext(os.path.basename(path))[0]
    try:
        return World.from_dict(d or {}, name)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{path}: {exc}') from exc
