"""RosPeer.sync_with: waits for a node with parameter services, not for one without."""

import time

import pytest
import rclpy
from slvs_bringup.testing import RosPeer, WaitTimeout


@pytest.mark.process
def test_sync_with_proves_a_node_with_parameter_services_and_skips_a_peer_without():
    with RosPeer('sync_asker') as asker, RosPeer('sync_bare') as bare:
        # a node with parameter services, spun in the bare peer's context
        full = rclpy.create_node('sync_full', namespace='slvs', context=bare.context)
        bare.executor.add_node(full)
        try:
            assert asker.sync_with('sync_full', '/slvs', timeout=20.0) is True
            # a peer built without parameter services: not waited for (returns False well
            # before the timeout once its later get_type_description service is listed)
            t0 = time.monotonic()
            assert asker.sync_with('sync_bare', '/slvs', timeout=20.0) is False
            assert time.monotonic() - t0 < 15.0
            # a node that does not exist: the bounded wait ends with WaitTimeout
            with pytest.raises(WaitTimeout, match='did not answer'):
                asker.sync_with('sync_nobody', '/slvs', timeout=1.5)
        finally:
            bare.executor.remove_node(full)
            full.destroy_node()
