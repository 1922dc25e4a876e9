"""README parameter tables and config YAMLs agree with the params dataclasses.

Each node module's `PARAMETER_CLASSES` is the one source (slvs_phase.parameters). The
README tables between `<!-- parameters: <module> -->` and `<!-- end parameters -->` and
slvs_phase/config/trigger_driver.yaml are generated from them; every config YAML entry
must be a declared parameter of its node with a value the spec accepts.

After changing a params dataclass, regenerate:

    python slvs_bringup/test/test_architecture_params.py --update
"""

import importlib
import os
import re
import sys

import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: node name -> module with PARAMETER_CLASSES
NODES = {
    'trigger_driver': 'slvs_phase.nodes.trigger_driver',
    'phase_decoder': 'slvs_phase.nodes.phase_decoder',
    'feature_extractor': 'slvs_phase.nodes.feature_extractor',
    'servo_controller': 'slvs_servo.nodes.servo_controller',
    'egm_bridge': 'slvs_servo.nodes.egm_bridge',
    'sim_camera': 'slvs_sim.nodes.sim_camera',
    'sim_egm_robot': 'slvs_sim.nodes.sim_egm_robot',
}
#: README -> the node modules whose tables it holds
READMES = {
    'slvs_phase/README.md': ('slvs_phase.nodes.trigger_driver', 'slvs_phase.nodes.phase_decoder',
                             'slvs_phase.nodes.feature_extractor'),
    'slvs_servo/README.md': ('slvs_servo.nodes.servo_controller',
                             'slvs_servo.nodes.egm_bridge'),
    'slvs_sim/README.md': ('slvs_sim.nodes.sim_camera', 'slvs_sim.nodes.sim_egm_robot'),
}
GENERATED_YAML = {'slvs_phase/config/trigger_driver.yaml': 'slvs_phase.nodes.trigger_driver'}
YAML_HEADER = ('{node} parameters, generated from {module}.PARAMETER_CLASSES\n'
               '(python slvs_bringup/test/test_architecture_params.py --update).\n'
               'ros2 run {pkg} {node} --ros-args --params-file this')
BLOCK = re.compile(r'(<!-- parameters: (?P<module>[\w.]+) -->\n)(?P<body>.*?)'
                   r'(<!-- end parameters -->)', re.S)


def node_specs(module):
    from slvs_phase.parameters import specs
    mod = importlib.import_module(module)
    return [s for cls in mod.PARAMETER_CLASSES for s in specs(cls)]


def readme_text(path):
    from slvs_phase.parameters import markdown_table
    with open(os.path.join(ROOT, path)) as f:
        text = f.read()
    return BLOCK.sub(lambda m: m.group(1) + markdown_table(node_specs(m.group('module')))
                     + m.group(4), text), text


def yaml_generated(path):
    from slvs_phase.parameters import yaml_text
    module = GENERATED_YAML[path]
    node = module.rsplit('.', 1)[1]
    header = YAML_HEADER.format(node=node, module=module, pkg=module.split('.')[0])
    return yaml_text(node_specs(module), header=header)


def flatten(d, prefix=''):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def config_files():
    out = []
    for pkg in ('slvs_phase', 'slvs_servo', 'slvs_sim', 'slvs_bringup'):
        d = os.path.join(ROOT, pkg, 'config')
        if os.path.isdir(d):
            out += [os.path.join(pkg, 'config', f) for f in sorted(os.listdir(d))
                    if f.endswith('.yaml')]
    return out


@pytest.mark.parametrize('path', sorted(READMES))
def test_readme_parameter_tables_are_generated(path):
    new, old = readme_text(path)
    modules = [m.group('module') for m in BLOCK.finditer(old)]
    assert sorted(modules) == sorted(READMES[path]), \
        f'{path}: parameter tables for {modules}, expected {READMES[path]}'
    assert new == old, f'{path}: parameter tables differ from the dataclasses; run ' \
                       'python slvs_bringup/test/test_architecture_params.py --update'


@pytest.mark.parametrize('path', sorted(GENERATED_YAML))
def test_generated_yaml_files_are_current(path):
    with open(os.path.join(ROOT, path)) as f:
        assert f.read() == yaml_generated(path), f'{path} differs from the dataclasses'


@pytest.mark.parametrize('path', config_files())
def test_config_values_are_declared_and_allowed(path):
    with open(os.path.join(ROOT, path)) as f:
        doc = yaml.safe_load(f)
    checked = 0
    for key, section in doc.items():
        if not isinstance(section, dict) or 'ros__parameters' not in section:
            continue
        node = key.rsplit('/', 1)[1] if key != '/**' else \
            os.path.basename(path)[:-len('.yaml')]
        assert node in NODES, f'{path}: {key} is not an SLVS node'
        specs = {s.name: s for s in node_specs(NODES[node])}
        for name, value in flatten(section['ros__parameters']).items():
            assert name in specs, f'{path}: {node} has no parameter {name}'
            if specs[name].kind == 'float' and isinstance(value, int):
                pytest.fail(f'{path}: {node}.{name} = {value:g} needs a decimal point')
            specs[name].check(value)
            checked += 1
    if path.endswith('scene_default.yaml'):
        from slvs_sim.scene import PipeScene
        from slvs_phase.parameters import specs as specs_of
        scene = {s.name: s for s in specs_of(PipeScene)}
        for name, value in doc.items():
            if name in scene:
                scene[name].check(value)
                assert value == scene[name].default, f'{path}: {name} is not the default'
                checked += 1
    if os.path.basename(path).startswith('world_'):
        from slvs_sim.world import load_world      # a simulator world: its own loader checks
        load_world(os.path.join(ROOT, path))
        checked += 1
    if 'rig_sim' not in path:
        assert checked, f'{path}: nothing checked'


def update():
    for path in READMES:
        new, old = readme_text(path)
        if new != old:
            with open(os.path.join(ROOT, path), 'w') as f:
                f.write(new)
            print(f'updated {path}')
    for path in GENERATED_YAML:
        with open(os.path.join(ROOT, path), 'w') as f:
            f.write(yaml_generated(path))
        print(f'wrote {path}')


if __name__ == '__main__':
    if sys.argv[1:] == ['--update']:
        update()
    else:
        sys.exit(__doc__)
