"""The SROS2 policy is generated from the graph's interface list, and that list is true.

The policy cannot be enforced here (the wheels' Fast DDS has no security plugins); what
can be checked is that every node's enclave grants exactly what the running node uses.
"""

import xml.etree.ElementTree as ET

import pytest
from slvs_bringup import sros2_policy
from slvs_bringup.bringup import node_specs
from slvs_bringup.rosutil import GraphPeer
from slvs_bringup.supervisor import Supervisor
from slvs_bringup.testing import wait_until


def test_policy_has_one_enclave_per_node_with_its_interfaces():
    interfaces = sros2_policy.load_interfaces()
    root = ET.fromstring(sros2_policy.policy_xml(interfaces))
    assert root.tag == 'policy' and root.get('version') == '0.2.0'
    enclaves = {e.get('path'): e for e in root.iter('enclave')}
    assert set(enclaves) == {f'/slvs/{n}' for n in interfaces}
    for node, kinds in interfaces.items():
        profile = enclaves[f'/slvs/{node}'].find('profiles/profile')
        assert profile.get('ns') == '/slvs' and profile.get('node') == node
        for kind in sros2_policy.KINDS:
            granted = {el.text for group in profile if group.get(kind) == 'ALLOW'
                       for el in group}
            want = set(kinds[kind]) | set(sros2_policy.NODE_INTERFACES.get(kind, []))
            assert granted == want, (node, kind)
    srv = enclaves['/slvs/servo_controller'].find('profiles/profile')
    assert [a.text for g in srv if g.get('execute') for a in g] == ['servo/servo_to']


def test_malformed_interface_lists_are_refused():
    with pytest.raises(ValueError, match='unknown kinds'):
        sros2_policy.load_interfaces({'n': {'publsh': ['x']}})
    with pytest.raises(ValueError, match='non-empty'):
        sros2_policy.load_interfaces({})


# endpoints a node makes in one variant only: (node, kind, name) -> variant
VARIANT_ONLY = {('sim_camera', 'subscribe', 'cmd_vel'): 'sim_twist',
                ('sim_camera', 'subscribe', 'sim/flange_pose'): 'sim_egm'}


@pytest.mark.process
def test_interface_list_matches_the_running_graphs(tmp_path):
    """Each node of sim_egm and sim_twist uses what the list says, and nothing else."""
    declared = sros2_policy.load_interfaces()
    seen = {n: {k: set() for k in sros2_policy.KINDS} for n in declared}
    for variant in ('sim_egm', 'sim_twist'):
        specs = node_specs(variant)
        names = [s.name for s in specs]
        with Supervisor(specs, tmp_path / variant, echo=False) as sup:
            sup.wait_for_nodes(60.0)
            peer = GraphPeer(f'policy_check_{variant}')
            try:
                # discovery of every endpoint: wait until two looks in a row agree and every
                # node shows at least its publishers
                wait_until(lambda: set(names) <= set(peer.node.get_node_names()), 30.0,
                           what=f'the nodes {names}')
                # every endpoint this variant's nodes make, seen (a node may create one late:
                # feature_extractor subscribes to phase/map after its kernels are warm)
                expected = {n: {k: set(v) - {t for (node, kind, t), only in VARIANT_ONLY.items()
                                             if node == n and kind == k and only != variant}
                                for k, v in declared[n].items()} for n in names}
                last = [None]

                def complete():
                    got = sros2_policy.observed_interfaces(peer.node, names)
                    last[0] = got
                    return all(expected[n][k] <= set(got[n][k]) for n in names
                               for k in sros2_policy.KINDS)
                wait_until(complete, 90.0, interval=0.5, what='every declared endpoint')
                observed = last[0]
            finally:
                peer.close()
        for node, kinds in observed.items():
            for kind, items in kinds.items():
                extra = set(items) - set(declared[node][kind])
                assert not extra, f'{variant}: {node} {kind}s {sorted(extra)}, not in the list'
                seen[node][kind] |= set(items)
    for node, kinds in declared.items():
        for kind, items in kinds.items():
            unused = set(items) - seen[node][kind]
            assert not unused, f'{node} {kind}s {sorted(unused)} in the list, used by no graph'
