"""The loopback DDS profile really confines a node's sockets to 127.0.0.1 (and multicast on lo)."""
from __future__ import annotations

import ipaddress
import os
import socket
import struct
from pathlib import Path

from ros_helpers import GraphProbe, interrupt, start_refiner, wait_for


def _udp_sockets_by_inode() -> dict[int, str]:
    """inode -> local IPv4/IPv6 address, from /proc/net/udp{,6}."""
    table: dict[int, str] = {}
    for name, family in (("udp", socket.AF_INET), ("udp6", socket.AF_INET6)):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            cols = line.split()
            hex_addr = cols[1].split(":")[0]
            raw = bytes.fromhex(hex_addr)
            if family == socket.AF_INET:
                addr = socket.inet_ntop(family, struct.pack("<I", int.from_bytes(raw, "big")))
            else:
                words = struct.unpack(">4I", raw)
                addr = socket.inet_ntop(family, struct.pack("<4I", *words))
            table[int(cols[9])] = addr
    return table


def _process_socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def test_refiner_binds_only_loopback_udp_sockets():
    proc = start_refiner()
    try:
        def bound() -> list[str]:
            table = _udp_sockets_by_inode()
            return [table[i] for i in _process_socket_inodes(proc.pid) if i in table]

        with GraphProbe() as probe:
            assert probe.wait_for_node("refiner"), "refiner never joined the graph over loopback"
        assert wait_for(lambda: len(bound()) >= 2, timeout_s=20.0), "refiner opened no UDP sockets"
        addresses = bound()
        for addr in addresses:
            ip = ipaddress.ip_address(addr)
            assert ip.is_loopback or ip.is_multicast, f"DDS socket bound to non-loopback {addr}: {addresses}"
    finally:
        rc, _ = interrupt(proc)
        proc.communicate()
    assert rc == 0
