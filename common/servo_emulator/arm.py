"""An emulated arm: six servos behind a pty (and a stable symlink), served by a thread
that answers LeRobot's bus as a USB adapter at 1 Mbaud would; unplug and replug."""

from __future__ import annotations

import collections
import fcntl
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Iterable, Mapping
from pathlib import Path

from teledemo.common.servo_emulator.calibration import SO101_CALIBRATION, ServoCalibration
from teledemo.common.servo_emulator.protocol import (
    ACTION,
    BROADCAST_ID,
    BYTE_TIME_S,
    PING,
    READ,
    REG_WRITE,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    split_packets,
    status_packet,
)
from teledemo.common.servo_emulator.servo import (
    BAUD_RATES,
    FAULT_KINDS,
    Fault,
    HandTrajectory,
    Servo,
)


class EmulatedArm:
    """An arm of STS3215 servos on one emulated bus, behind the symlink `path`.

    `start()` opens the pty and serves it from a thread until `stop()`. `hands` makes servos
    follow a human trajectory while their torque is off (a leader arm). Every goal a host
    writes is logged in `goal_writes` (stamped when the write arrived) and every
    Present_Position a host reads in `position_reads` (stamped when the answer was written),
    each as (time.monotonic_ns(), {id: present-position ticks}).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        ids: Iterable[int] = range(1, 7),
        calibration: Mapping[int, ServoCalibration] | None = SO101_CALIBRATION,
        hands: Mapping[int, HandTrajectory] | None = None,
        positions: Mapping[int, float] | None = None,
        log_size: int = 200_000,
    ) -> None:
        """`calibration` None leaves the servos as from the factory (offset 0, full range).
        `positions`: encoder ticks to start at (default: the middle of each range)."""
        self.path = Path(path)
        self.servos = {
            i: Servo(
                i,
                calibration.get(i) if calibration else None,
                (positions or {}).get(i),
                (hands or {}).get(i),
            )
            for i in ids
        }
        self.goal_writes: collections.deque[tuple[int, dict[int, int]]] = collections.deque(
            maxlen=log_size
        )
        self.position_reads: collections.deque[tuple[int, dict[int, int]]] = collections.deque(
            maxlen=log_size
        )
        self.requests = 0
        self._faults: list[Fault] = []
        self._baud: int | None = None
        self._lock = threading.Lock()
        self.started_ns = time.monotonic_ns()
        """When the hands' trajectories start (time.monotonic_ns())."""
        self._t0 = self.started_ns / 1e9
        self._last_advance = self._t0
        self._master: int | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._commands: collections.deque[tuple[str, threading.Event]] = collections.deque()
        self._stopping = False

    # -- control, from any thread ---------------------------------------------------------

    def start(self) -> EmulatedArm:
        self._wake_r, self._wake_w = os.pipe()
        self._open_port()
        self._thread = threading.Thread(
            target=self._serve, name=f"servo-bus {self.path.name}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stopping = True
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5)
        self._thread = None
        self._close_port()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> EmulatedArm:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def unplug(self) -> None:
        """The port vanishes: the pty is closed (the host's reads and writes fail) and the
        symlink removed."""
        self._command("unplug")

    def replug(self) -> None:
        """The port returns: a new pty behind the same symlink."""
        self._command("replug")

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def device(self) -> str | None:
        """The pty slave the symlink points at now, None while unplugged."""
        return os.readlink(self.path) if self.plugged else None

    def set_fault(
        self, kind: str, ids: Iterable[int] | None = None, count: int | None = None
    ) -> None:
        """Inject a fault on `ids` (None: every servo) for `count` status packets (None:
        until `clear_faults()`)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}: one of {', '.join(FAULT_KINDS)}")
        with self._lock:
            self._faults.append(Fault(kind, frozenset(ids) if ids is not None else None, count))

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def present_positions(self) -> dict[int, int]:
        """Each servo's Present_Position now, in ticks."""
        with self._lock:
            self._advance(time.monotonic())
            return {i: s.get("Present_Position") for i, s in self.servos.items()}

    def register(self, servo_id: int, name: str) -> int:
        with self._lock:
            self._advance(time.monotonic())
            return self.servos[servo_id].get(name)

    # -- the bus, in the serving thread ---------------------------------------------------

    def handle(
        self, packet: bytes, now_ns: int | None = None, baud: int | None = None
    ) -> list[bytes]:
        """Carry out one instruction packet (checksum already verified) sent at `baud` (None:
        whatever the servos are set to); return the status packets the servos send back, in
        bus order. A servo set to another baud rate sees noise, not a packet."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            self._baud = baud
            self.requests += 1
            self._advance(now_ns / 1e9)
            return self._handle(packet, now_ns)

    def _handle(self, packet: bytes, now_ns: int) -> list[bytes]:
        target, instruction, params = packet[2], packet[4], packet[5:-1]
        if instruction == SYNC_WRITE:
            addr, length = params[0], params[1]
            goals: dict[int, int] = {}
            for k in range(2, len(params) - length + 1, length + 1):
                servo = self._present(params[k])
                if servo is not None:
                    data = params[k + 1 : k + 1 + length]
                    servo.write(addr, data)
                    if addr <= 42 < addr + length:
                        goals[servo.id] = servo.get("Goal_Position")
            if goals:
                self.goal_writes.append((now_ns, goals))
            return []
        if instruction == SYNC_READ:
            addr, length = params[0], params[1]
            replies, values = [], {}
            for servo_id in params[2:]:
                servo = self._present(servo_id)
                if servo is None:
                    continue
                if addr <= 56 and addr + length >= 58:
                    values[servo_id] = servo.get("Present_Position")
                replies.append(self._status(servo, servo.read(addr, length)))
            if values:
                self.position_reads.append((now_ns, values))
            return [r for r in replies if r]
        if target == BROADCAST_ID:
            servos = [s for s in (self._present(i) for i in list(self.servos)) if s is not None]
            if instruction == PING:  # a scan: every servo answers, in id order
                return [r for s in servos if (r := self._status(s))]
            for servo in servos:
                self._execute(servo, instruction, params, now_ns)
            return []
        servo = self._present(target)
        if servo is None:
            return []
        reply_id = servo.id
        reply = self._execute(servo, instruction, params, now_ns)
        if reply is None:
            return []
        level = servo.get("Response_Status_Level")
        if instruction not in (PING, READ) and level == 0:
            return []
        status = self._status(servo, reply, reply_id)
        return [status] if status else []

    def _execute(self, servo: Servo, instruction: int, params: bytes, now_ns: int) -> bytes | None:
        """One servo's part of an instruction; the parameters of its status, None if it sends
        none (an instruction it does not know)."""
        if instruction == PING:
            return b""
        if instruction == READ:
            addr, length = params[0], params[1]
            if addr <= 56 and addr + length >= 58:
                self.position_reads.append((now_ns, {servo.id: servo.get("Present_Position")}))
            return servo.read(addr, length)
        if instruction == WRITE:
            servo_id = servo.id
            servo.write(params[0], params[1:])
            if params[0] <= 42 < params[0] + len(params) - 1:
                self.goal_writes.append((now_ns, {servo.id: servo.get("Goal_Position")}))
            if servo.id != servo_id:  # a new ID; the status still comes from the old one
                self.servos[servo.id] = self.servos.pop(servo_id)
            return b""
        if instruction == REG_WRITE:
            servo.pending_write = (params[0], bytes(params[1:]))
            return b""
        if instruction == ACTION:
            if servo.pending_write is not None:
                addr, data = servo.pending_write
                servo.pending_write = None
                servo.write(addr, data)
                if addr <= 42 < addr + len(data):
                    self.goal_writes.append((now_ns, {servo.id: servo.get("Goal_Position")}))
            return b""
        return None

    def _present(self, servo_id: int) -> Servo | None:
        """The servo `servo_id` if it is on the bus and not faulted out."""
        servo = self.servos.get(servo_id)
        if servo is None or self._fault("missing", servo_id):
            return None
        if self._baud is not None and BAUD_RATES.get(servo.get("Baud_Rate")) != self._baud:
            return None
        return servo

    def _fault(self, kind: str, servo_id: int) -> bool:
        for fault in self._faults:
            if fault.kind == kind and (fault.ids is None or servo_id in fault.ids):
                if fault.remaining is not None:
                    fault.remaining -= 1
                    if fault.remaining <= 0:
                        self._faults.remove(fault)
                return True
        return False

    def _status(self, servo: Servo, params: bytes = b"", reply_id: int | None = None) -> bytes:
        """The servo's status packet, from `reply_id` (default: its id), spoiled as the faults
        say (empty: lost)."""
        if self._fault("no_reply", servo.id):
            return b""
        corrupt = self._fault("corrupt_checksum", servo.id)
        return status_packet(servo.id if reply_id is None else reply_id, 0, params, corrupt)

    def _advance(self, now: float) -> None:
        dt = now - self._last_advance
        if dt < 0:
            return
        self._last_advance = now
        for servo in self.servos.values():
            servo.advance(now - self._t0, dt)

    # -- the pty --------------------------------------------------------------------------

    def _command(self, name: str) -> None:
        done = threading.Event()
        self._commands.append((name, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout=5):
            raise TimeoutError(f"emulated bus {self.path} did not {name}")

    def _open_port(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        device = os.ttyname(slave)
        # The host opens the slave itself; holding it open here would keep an exclusive
        # lock (TIOCEXCL, set by rustypot) alive across the host's reconnects.
        os.close(slave)
        os.set_blocking(master, False)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(device, tmp)
        os.replace(tmp, self.path)
        self._master = master

    def _close_port(self) -> None:
        if self._master is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._master)
        self._master = None

    def _host_baud(self) -> int | None:
        """The baud rate the host set on its end of the pty (None if it cannot be read).
        TCGETS2 gives the rate as a number, custom rates (BOTHER: 250k, 128k) included."""
        try:
            termios2 = fcntl.ioctl(self._master, _TCGETS2, bytes(44))
        except OSError:
            return None
        return struct.unpack_from("I", termios2, 40)[0]

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._stopping:
            while self._commands:
                name, done = self._commands.popleft()
                if name == "unplug":
                    self._close_port()
                    buffer.clear()
                elif name == "replug" and self._master is None:
                    self._open_port()
                done.set()
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            ready, _, broken = select.select(fds, [], fds, 1.0)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
            if self._master is None or self._master not in ready + broken:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:  # no host has the port open: wait for one
                time.sleep(0.002)
                continue
            arrived = time.monotonic()
            buffer += chunk
            for packet in split_packets(buffer):
                self._answer(packet, arrived)

    def _answer(self, packet: bytes, arrived: float) -> None:
        arrived_ns = int(arrived * 1e9)
        replies = self.handle(packet, arrived_ns, self._host_baud())
        if not replies:
            return
        reply = b"".join(replies)
        first = next(iter(self.servos.values()), None)
        delay = 2e-6 * (first.get("Return_Delay_Time") if first else 0)
        due = arrived + (len(packet) + len(reply)) * BYTE_TIME_S + delay
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        try:
            os.write(self._master, reply)
        except OSError:
            return  # the host closed the port between its request and our reply
        with self._lock:
            # A position read is stamped with when its answer went out, not when it came.
            if self.position_reads and self.position_reads[-1][0] == arrived_ns:
                self.position_reads[-1] = (time.monotonic_ns(), self.position_reads[-1][1])


_TCGETS2 = 0x802C542A  # Linux ioctl: struct termios2 (44 bytes), c_ospeed at offset 40
