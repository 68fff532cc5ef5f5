"""The viewer's channels made while a client is connected (``nodes.viewer.Channels``), with
foxglove-sdk's server and a WebSocket client on loopback."""

from __future__ import annotations

import threading
import time

import foxglove
import numpy as np
import pytest
from foxglove.websocket import ServerListener

from nodes.viewer.__main__ import Channels, Latched, make_channel, refresh
from nodes.viewer.views import View, height_grid
from tests.viewer.foxglove_client import FoxgloveClient

TOPIC = "/fusion/dem/refined"


@pytest.fixture
def served():
    """(server url, Channels, Latched, stop event): a thread runs the viewer's timer work
    (``refresh``) every 20 ms."""
    latched = Latched()
    channels = Channels(make_channel, latched)
    channels.READVERTISE_S = (0.5, 1.0)  # the guarantee, in less of the test's time

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            latched.on_subscribe(client, channel)

    server = foxglove.start_server(
        name="test", host="127.0.0.1", port=0, server_listener=Listener()
    )
    channels.serving()
    stop = threading.Event()

    def loop():
        while not stop.wait(0.02):
            refresh(channels, latched, time.monotonic())

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    yield f"ws://127.0.0.1:{server.port}", channels, latched, stop
    stop.set()
    t.join(5)
    server.stop()


@pytest.mark.parametrize("refused", [0, 1, 2])
def test_a_dem_made_while_a_client_is_connected_reaches_it_though_its_first_subscribes_fail(
    served, refused
):
    url, channels, latched, _ = served
    client = FoxgloveClient(url)
    try:
        time.sleep(0.2)  # connected before the channel is made
        grid = View(
            TOPIC,
            "foxglove.Grid",
            "protobuf",
            height_grid(np.ones((3, 4), np.float32), 0.0, 0.0, 0.003, "bin", 5).SerializeToString(),
        )
        ch = channels.get(TOPIC, "foxglove.Grid", "protobuf")
        ch.log(grid.data, log_time=5)  # before anyone could subscribe: only the latch has it
        latched.sent(ch, grid, 5)
        got = client.collect([TOPIC], lambda g: bool(g[TOPIC]), 6.0, refused=refused)
    finally:
        client.close()
    ads = [a for batch in client.advertised for a in batch if a[1] == TOPIC]
    assert got[TOPIC], f"nothing on {TOPIC} after {refused} refused subscribe(s): {ads}"
    assert len(ads) >= refused + 1 and len({i for i, _ in ads}) == len(ads), ads  # new ids
    assert got[TOPIC][0].cell_size.x == pytest.approx(0.003)
    assert client.log_times[TOPIC][0] == 5  # the message of before, with its log time
    deadline = time.monotonic() + 5.0
    while channels.renewed < len(channels.READVERTISE_S) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert channels.renewed == len(channels.READVERTISE_S)  # made anew twice, then no more


def test_channels_made_before_the_server_serves_are_not_made_again():
    latched = Latched()
    made = []

    def make(topic, schema, encoding):
        made.append(topic)
        return make_channel(topic, schema, encoding)

    channels = Channels(make, latched)
    a = channels.get("/tf", "foxglove.FrameTransforms", "protobuf")
    channels.serving()
    assert channels.get("/tf", "foxglove.FrameTransforms", "protobuf") is a
    channels.renew(time.monotonic() + 10.0)
    assert made == ["/tf"] and channels.renewed == 0
    a.close()
