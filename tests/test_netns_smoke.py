"""Two real processes exchanging CAN frames over udp_multicast inside a private network namespace."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.can_peer import PING_ID, PONG_ID, in_named_network_namespace, invert, open_bus, ping_payload, wait_ready
from tests.netns import CAN_MULTICAST_GROUP, network_namespace, unavailable_reason

pytestmark = pytest.mark.netns

PEER = str(Path(__file__).with_name("can_peer.py"))
BUS_ARGS = ["--interface", "udp_multicast", "--channel", CAN_MULTICAST_GROUP]


def test_two_processes_round_trip_100_frames_over_udp_multicast() -> None:
    with network_namespace() as ns:
        peer = ns.popen([sys.executable, PEER, "serve", *BUS_ARGS], stdout=subprocess.PIPE)
        wait_ready(peer, timeout_s=60.0)
        client = ns.popen(
            [sys.executable, PEER, "ping", *BUS_ARGS, "--count", "100", "--stop"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        out, err = client.communicate(timeout=120)
        assert client.returncode == 0, err.decode(errors="replace")
        assert peer.wait(timeout=30) == 0, "the peer did not obey the stop command"

    result = json.loads(out)
    assert [bytes.fromhex(d) for _, _, d in result["requests"]] == [ping_payload(i) for i in range(100)]
    assert result["replies"] == [[PONG_ID, False, invert(ping_payload(i)).hex()] for i in range(100)]
    # udp_multicast loops a sender's frames back to it: the client sees its own pings, nothing else.
    assert result["skipped"] == [[PING_ID, False, ping_payload(i).hex()] for i in range(100)]


def test_namespace_is_private_and_deleted_even_when_the_test_fails() -> None:
    if (reason := unavailable_reason()) is not None:
        pytest.skip(reason)
    with pytest.raises(ZeroDivisionError), network_namespace() as ns:
        links = ns.run(["ip", "-o", "link", "show"]).stdout.splitlines()
        routes = ns.run(["ip", "route", "show", "table", "all"]).stdout
        sleeper = ns.popen(["sleep", "600"])
        name = ns.name
        1 / 0  # noqa: B018  # the failing test body
    assert len(links) == 1 and ": lo: " in links[0], links
    flags = set(links[0].split("<", 1)[1].split(">", 1)[0].split(","))
    assert {"UP", "MULTICAST", "LOOPBACK"} <= flags
    assert "224.0.0.0/4 dev lo" in routes
    assert sleeper.returncode is not None, "the leftover process was not ended"
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert name not in listed.split()


def test_the_peer_refuses_udp_multicast_on_the_host_network() -> None:
    if in_named_network_namespace():
        pytest.skip("this test process already runs in a network namespace of its own")
    with pytest.raises(RuntimeError, match="would reach the host's network"):
        open_bus("udp_multicast", CAN_MULTICAST_GROUP)


def test_a_process_in_the_namespace_knows_it_is_in_one() -> None:
    with network_namespace() as ns:
        code = "import sys, can_peer; sys.exit(0 if can_peer.in_named_network_namespace() else 1)"
        ns.run([sys.executable, "-c", code], cwd=Path(PEER).parent)
