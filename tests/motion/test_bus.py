"""The CANopen layer between processes over the real python-can-remote hub."""

import time

import canopen
import pytest

from nodes.lib.canbus import open_bus
from nodes.motion.axis import Axis, AxisSettings, MotionError
from tests.motion.mo_helpers import OUR_EDS, VENDOR_EDS, Procs


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    p.hub()
    yield p
    p.close()


def master(procs, node_id, eds):
    net = canopen.Network(open_bus("remote", procs.channel))
    node = canopen.RemoteNode(node_id, eds)
    net.add_node(node)
    net.connect()
    return net, node


@pytest.mark.parametrize("eds", [OUR_EDS, VENDOR_EDS], ids=["ours", "vendor"])
def test_sdo_round_trip_and_heartbeat_survives_nmt_change(procs, eds):
    procs.drive("drive", 5, eds)
    net, node = master(procs, 5, eds)
    try:
        assert node.nmt.wait_for_heartbeat(10) == "PRE-OPERATIONAL"
        node.sdo[0x607A].raw = -123456
        assert node.sdo[0x607A].raw == -123456
        assert node.sdo[0x6041].raw & 0x4F == 0x40  # SWITCH ON DISABLED
        node.nmt.state = "OPERATIONAL"
        # python-can-remote's modify_data bug would stop the heartbeat at this change
        time.sleep(0.5)
        assert node.nmt.wait_for_heartbeat(1) == "OPERATIONAL"
        t0 = node.nmt.timestamp
        time.sleep(0.5)
        assert node.nmt.wait_for_heartbeat(1) == "OPERATIONAL" and node.nmt.timestamp > t0
    finally:
        net.disconnect()


def test_unknown_object_is_an_sdo_abort(procs):
    procs.drive("drive", 6)
    net, node = master(procs, 6, OUR_EDS)
    try:
        node.nmt.wait_for_heartbeat(10)
        with pytest.raises(canopen.SdoAbortedError) as e:
            node.sdo.upload(0x5FFF, 0)
        assert e.value.code == 0x06020000
    finally:
        net.disconnect()


def test_a_drive_gone_during_configuration_is_a_motion_error(procs):
    """The SDO client's timeout while the master configures a drive that has died is a
    MotionError naming the axis (the error the beam's boot reports), not an AttributeError."""
    procs.drive("drive", 7)
    ax = Axis("a", 7, OUR_EDS, AxisSettings())
    net = canopen.Network(open_bus("remote", procs.channel))
    net.add_node(ax)
    net.connect()
    try:
        deadline = time.monotonic() + 10
        while ax.heartbeat_t is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ax.heartbeat_t is not None, "the drive never sent a heartbeat"
        procs.kill("drive")
        with pytest.raises(MotionError, match=r"axis a \(node 7\): configuration over SDO failed"):
            ax.configure()
    finally:
        net.disconnect()
