"""An SLCAN (Lawicel) USB-CAN adapter emulated on a real pseudo-terminal.

    adapter = SlcanAdapter("tankdaq").start()      # bridges to python-can virtual channel
    bus = can.Bus(interface="slcan", channel=adapter.port, bitrate=500000,
                  sleep_after_open=0)               # python-can's real slcan driver
    ...
    adapter.stop()

The host side is the pty's slave (`.port`, e.g. /dev/pts/7): anything that speaks SLCAN
opens it like a CANable or a Lawicel CANUSB. The CAN side is a python-can bus of its own
(`interface`, default virtual, on `bus_channel`), where a `sim.can_node.CanNode` sits.
Received CAN frames are forwarded to the pty only while the channel is open (O or L).

Commands (ASCII, each ended by CR; the answer is CR for OK or BEL for an error):
  Sn       bit rate n = 0..9 (10k..1M, 83.3k), only while closed
  sxxyy    BTR0/BTR1 bit timing, only while closed
  O / L    open the channel (L: listen only, t/T/r/R refused); C close it
  tiiildd  send a standard frame (answer z CR); Tiiiiiiiildd extended (answer Z CR)
  riiil    standard remote frame (answer z CR); Riiiiiiiil extended (answer Z CR)
  V / v    hardware+software version ("V1013"), N serial number ("NTKDA")
  F        status flags (hex byte; bit 7 bus error, bit 3 data overrun), cleared by reading
  Zn timestamps, Xn auto-poll, Qn auto-start, Wn filter mode, Mxxxxxxxx / mxxxxxxxx
  acceptance code / mask, Un UART rate, an empty line: accepted (CR), no effect here
  Yn (CAN FD data rate), d/D/b/B (FD frames), P/A (polling, auto-poll is always on): BEL
Frames to the host are t/T/r/R lines without timestamps. Error frames on the CAN side have no
SLCAN form: they are not forwarded, they set the F bus-error bit and are counted.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from collections import Counter
from typing import Any

import can

OK = b"\r"
ERR = b"\a"
_BITRATES = {"0": 10000, "1": 20000, "2": 50000, "3": 100000, "4": 125000, "5": 250000,
             "6": 500000, "7": 750000, "8": 1000000, "9": 83300}
F_DATA_OVERRUN = 0x08
F_BUS_ERROR = 0x80


class SlcanAdapter:
    """Lawicel SLCAN on a pty <-> a python-can bus (virtual by default)."""

    def __init__(self, bus_channel: str = "tankdaq", *, interface: str = "virtual",
                 version: str = "1013", serial_number: str = "TKDA", **bus_kwargs: Any):
        self.bus_channel = bus_channel
        self.interface = interface
        self.version = version
        self.serial_number = serial_number
        self._bus_kwargs = bus_kwargs
        self.bitrate = 500000
        self.is_open = False
        self.listen_only = False
        self.flags = 0
        self.counts: Counter[str] = Counter()  # commands, frames each way, errors
        self._master = -1
        self._slave = -1
        self.port = ""
        self._bus: can.BusABC | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._wlock = threading.Lock()

    # ------------------------------------------------------------------ public API
    def start(self) -> SlcanAdapter:
        if self._threads:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.bus_channel,
                            **self._bus_kwargs)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes as a USB CDC port
        # The adapter keeps the slave open too, so the master never sees a hang-up when the
        # host closes and reopens the port.
        self.port = os.ttyname(self._slave)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._serial_loop, daemon=True,
                                          name="slcan-serial"),
                         threading.Thread(target=self._bus_loop, daemon=True,
                                          name="slcan-bus")]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop and close the pty (to the host, the adapter is unplugged)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> SlcanAdapter:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ host -> adapter
    def _write(self, data: bytes) -> None:
        with self._wlock:
            try:
                os.write(self._master, data)
            except OSError:
                self.counts["write_errors"] += 1

    def _serial_loop(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.05)
            if not r:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:
                if self._stop.is_set():
                    return
                continue
            buf += chunk
            while True:
                i = buf.find(b"\r")
                if i < 0:
                    if len(buf) > 64:  # no command is that long: garbage
                        self.counts["garbage"] += len(buf)
                        buf.clear()
                    break
                line = bytes(buf[:i])
                del buf[:i + 1]
                self._write(self._command(line))

    def _command(self, line: bytes) -> bytes:
        """Execute one command line, return the answer bytes."""
        self.counts["commands"] += 1
        try:
            text = line.decode("ascii").lstrip("\n")
        except UnicodeDecodeError:
            return ERR
        if not text:
            return OK
        c, arg = text[0], text[1:]
        if c == "S":
            if self.is_open or arg not in _BITRATES:
                return ERR
            self.bitrate = _BITRATES[arg]
            return OK
        if c == "s":
            if self.is_open or len(arg) != 4 or not _is_hex(arg):
                return ERR
            return OK
        if c in "OL":
            if self.is_open or arg:
                return ERR
            self.is_open, self.listen_only = True, c == "L"
            return OK
        if c == "C":
            if not self.is_open:
                return ERR
            self.is_open = False
            return OK
        if c in "tTrR":
            return self._transmit(c, arg)
        if c == "V":
            return f"V{self.version}\r".encode()
        if c == "v":
            return f"v{self.version}\r".encode()
        if c == "N":
            return f"N{self.serial_number}\r".encode()
        if c == "F":
            flags, self.flags = self.flags, 0
            return f"F{flags:02X}\r".encode()
        if c in "ZXQWU" and len(arg) == 1 and arg.isdigit():
            return OK
        if c in "Mm" and len(arg) == 8 and _is_hex(arg):
            return OK
        self.counts["refused"] += 1
        return ERR

    def _transmit(self, c: str, arg: str) -> bytes:
        if not self.is_open or self.listen_only:
            return ERR
        extended = c in "TR"
        n_id = 8 if extended else 3
        if len(arg) < n_id + 1 or not _is_hex(arg[:n_id]) or not arg[n_id].isdigit():
            return ERR
        arbitration_id, dlc = int(arg[:n_id], 16), int(arg[n_id])
        if dlc > 8 or arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
            return ERR
        remote = c in "rR"
        hexdata = arg[n_id + 1:]
        if (remote and hexdata) or (not remote and (len(hexdata) != 2 * dlc
                                                     or not _is_hex(hexdata))):
            return ERR
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=extended,
                          is_remote_frame=remote, dlc=dlc,
                          data=b"" if remote else bytes.fromhex(hexdata))
        try:
            self._bus.send(msg)
        except can.CanError:
            self.counts["bus_send_errors"] += 1
            self.flags |= F_BUS_ERROR
            return ERR
        self.counts["to_bus"] += 1
        return b"Z\r" if extended else b"z\r"

    # ------------------------------------------------------------------ bus -> host
    def _bus_loop(self) -> None:
        bus = self._bus
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except can.CanError:
                self.flags |= F_BUS_ERROR
                continue
            if msg is None:
                continue
            if msg.is_error_frame:
                self.counts["error_frames"] += 1
                self.flags |= F_BUS_ERROR
                continue
            if not self.is_open or msg.is_fd:
                continue
            self._write(_frame_line(msg))
            self.counts["to_host"] += 1


def _is_hex(s: str) -> bool:
    return bool(s) and all(ch in "0123456789abcdefABCDEF" for ch in s)


def _frame_line(msg: can.Message) -> bytes:
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    body = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + body + "\r").encode("ascii")
