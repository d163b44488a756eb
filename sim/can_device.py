"""A whole simulated TankDAQ-C device in one call, for `rig simdevice can` and for tests.

    dev = start_can_device(board, transport="slcan")     # node + SLCAN adapter on a pty
    print(dev.where())          # "slcan on /dev/pts/7, node 1"
    dev.connect_options()       # {"daq.backend": "can", "daq.can.interface": "slcan", ...}
    dev.unplug(); dev.replug()  # the node leaves / rejoins the bus (the adapter stays)
    dev.stop()

Transports:
- "slcan": the node on a private python-can virtual channel, behind sim.slcan_adapter on a
  pseudo-terminal. The only one another process can reach (python-can's virtual bus lives
  inside one process): a host connects with `--can-interface slcan --can-channel <pty>`.
- "virtual": the node alone on a virtual channel (in-process hosts: tests, benchmarks).
- "bus": the node on any python-can interface and channel, e.g. socketcan on a vcan device
  (`ip link add vcan0 type vcan`), reachable by every process on the machine.
The board (sim.board.TankDAQBoard) decides the timing mode (lock-step or free-running) and
carries the fault injection (board.faults).
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from typing import Any

from sim.board import TankDAQBoard
from sim.can_node import CanNode
from sim.slcan_adapter import SlcanAdapter

TRANSPORTS = ("slcan", "virtual", "bus")
_ids = itertools.count()


@dataclass
class CanDevice:
    board: TankDAQBoard
    node: CanNode
    adapter: SlcanAdapter | None
    interface: str  # what a host passes to python-can / --can-interface
    channel: str  # ... and --can-channel

    def where(self) -> str:
        return f"{self.interface} on {self.channel}, node {self.node.node}"

    def connect_options(self) -> dict[str, Any]:
        """Config overrides (rig.config.override) that point the CAN backend here."""
        return {"daq.backend": "can", "daq.can.interface": self.interface,
                "daq.can.channel": self.channel, "daq.can.node": self.node.node}

    def connect_args(self) -> list[str]:
        """The same as command-line options of the rig commands."""
        return ["--backend", "can", "--can-interface", self.interface, "--can-channel",
                self.channel, "--node", str(self.node.node)]

    def unplug(self) -> None:
        self.node.unplug()

    def replug(self) -> None:
        self.node.replug()

    def stop(self) -> None:
        if self.adapter is not None:
            self.adapter.stop()
        self.node.stop()

    def __enter__(self) -> CanDevice:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def start_can_device(board: TankDAQBoard, *, transport: str = "slcan", node: int = 1,
                     interface: str = "virtual", channel: str | None = None,
                     seed: int = 2) -> CanDevice:
    """Start a node (and for "slcan" its adapter) serving `board`; see the module doc."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
    if transport == "bus":
        if not channel:
            raise ValueError("transport 'bus' needs a channel (e.g. vcan0)")
        n = CanNode(board, interface=interface, channel=channel, node=node, seed=seed).start()
        return CanDevice(board, n, None, interface, channel)
    vchannel = channel or f"tankdaq-sim-{os.getpid()}-{next(_ids)}"
    n = CanNode(board, channel=vchannel, node=node, seed=seed).start()
    if transport == "virtual":
        return CanDevice(board, n, None, "virtual", vchannel)
    try:
        a = SlcanAdapter(vchannel).start()
    except BaseException:
        n.stop()
        raise
    return CanDevice(board, n, a, "slcan", a.port)
