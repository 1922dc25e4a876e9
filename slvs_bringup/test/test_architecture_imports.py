"""The project's import graph, read from the sources (ast; nothing is imported).

- no import circles between project modules (function-level imports count: a lazy
  import is still a dependency);
- pure cores import neither rclpy nor message packages: only `slvs_phase.ros.*`, the
  `*.nodes.*` modules and slvs_bringup's ROS tools (ROS_TOOLS) may;
- kernels (`*_kernels.py`) import nothing of their callers.
"""

import ast
import functools
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PACKAGES = ('slvs_phase', 'slvs_servo', 'slvs_sim', 'slvs_bringup')

#: slvs_bringup modules that are ROS tools by nature (graph start-up, recording, the
#: path optimiser's ROS client, test harness); everything else in the project is a core
ROS_TOOLS = {
    'slvs_bringup.cli', 'slvs_bringup.fuzz', 'slvs_bringup.graph', 'slvs_bringup.linkprobe',
    'slvs_bringup.path_optimizer',
    'slvs_bringup.recorder', 'slvs_bringup.rosutil', 'slvs_bringup.simrun',
    'slvs_bringup.supervisor', 'slvs_bringup.testing', 'slvs_bringup.bringup',
    'slvs_bringup.demo',
    # the path optimiser's parts (issue 16 split): its ROS client, cells, and the
    # simulated RAPID program with the pose tracker it shares with them
    'slvs_bringup.cells', 'slvs_bringup.servo_client',
    'slvs_sim.pose_tracker', 'slvs_sim.rapid_emulator',
    # calibration capture through the running graph (issue 14): placers, frame collector,
    # and the calibrate command that runs it
    'slvs_bringup.calibrate', 'slvs_bringup.calibrate_live',
}


def project_modules():
    """{module name: path} of every project module (package sources, not tests)."""
    out = {}
    for pkg in PACKAGES:
        base = os.path.join(ROOT, pkg)
        for dirpath, _, files in os.walk(os.path.join(base, pkg)):
            for f in files:
                if not f.endswith('.py'):
                    continue
                rel = os.path.relpath(os.path.join(dirpath, f), base)[:-3]
                parts = rel.split(os.sep)
                if parts[-1] == '__init__':
                    parts = parts[:-1]
                out['.'.join(parts)] = os.path.join(dirpath, f)
    return out


def imports_of(path, module):
    """The absolute module names imported anywhere in the file (relative ones resolved)."""
    with open(path) as f:
        tree = ast.parse(f.read(), path)
    is_pkg = path.endswith('__init__.py')
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split('.')
                base = base[:len(base) - node.level + (1 if is_pkg else 0)]
                name = '.'.join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.add(name)
            out.update(f'{name}.{a.name}' for a in node.names)
    return out


@functools.lru_cache(maxsize=1)
def graph():
    """{module: set of project modules it imports}."""
    mods = project_modules()
    g = {}
    for m, path in mods.items():
        deps = set()
        for name in imports_of(path, m):
            # 'a.b.c' may be a module, or a name in module 'a.b'
            while name and name not in mods:
                name = name.rpartition('.')[0]
            if name and name != m and not (m.startswith(name + '.') and
                                           mods[name].endswith('__init__.py')):
                deps.add(name)
        g[m] = deps
    return g


def strongly_connected(g):
    """Tarjan's strongly connected components with more than one module."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def is_ros(name):
    top = name.split('.')[0]
    return top == 'rclpy' or top.endswith(('_msgs', '_srvs', '_interfaces'))


def is_ros_layer(module):
    return ('.nodes.' in module + '.' or module.startswith('slvs_phase.ros')
            or module in ROS_TOOLS)


def test_the_graph_sees_known_edges():
    g = graph()
    assert 'slvs_phase.parameters' in g['slvs_phase.decode']
    assert 'slvs_phase.ros.entry' in g['slvs_phase.nodes.phase_decoder']
    assert len(g) > 60


def test_no_import_circles():
    circles = strongly_connected(graph())
    assert not circles, f'import circles: {[sorted(c) for c in circles]}'


def test_cores_import_neither_rclpy_nor_messages():
    bad = {}
    for m, path in project_modules().items():
        if is_ros_layer(m):
            continue
        ros = sorted({n.split('.')[0] for n in imports_of(path, m) if is_ros(n)})
        if ros:
            bad[m] = ros
    assert not bad, f'pure cores importing ROS: {bad}'


def test_cores_never_import_the_node_layer():
    g = graph()
    bad = {m: sorted(d for d in deps if is_ros_layer(d))
           for m, deps in g.items() if not is_ros_layer(m)}
    bad = {m: d for m, d in bad.items() if d}
    assert not bad, f'cores importing nodes / slvs_phase.ros: {bad}'


@pytest.mark.parametrize('kernel', sorted(m for m in project_modules()
                                          if m.endswith('_kernels')))
def test_kernels_import_nothing_of_their_callers(kernel):
    g = graph()
    callers = set()
    frontier = {m for m, deps in g.items() if kernel in deps}
    while frontier:
        callers |= frontier
        frontier = {m for m, deps in g.items() if deps & frontier} - callers
    imported = g[kernel] & callers
    assert not imported, f'{kernel} imports its callers {sorted(imported)}'
