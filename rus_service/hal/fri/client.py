"""A pure-Python KUKA FRI client (UDP + protobuf): the robot-arm HAL on the real robot.

The robot speaks first: every send period it sends a monitoring message; the client
answers every `receiveMultiplier`-th one (0 behaves like 1) with a command, to the source
address/port of the last monitoring datagram. Use it either step-wise
(`sample = client.receive(); client.send(command)`) or with a callback
(`client.run_cycle(command_fn)`, where `command_fn(sample) -> ArmCommand` is called only in
COMMANDING_WAIT / COMMANDING_ACTIVE).

What goes out (FRI facts sheet):
- IDLE: nothing.
- MONITORING_*: FRI 1.x echoes monitorData.commandedJointPosition as jointPosition; 2.x sends the header only.
- COMMANDING_*: jointPosition (7) always, + jointTorque (7) in TORQUE mode, + cartesianWrenchFeedForward (6)
  in WRENCH mode (the mode is the robot's ipoData.clientCommandMode). The 2.x CARTESIAN_POSE mode
  is not supported (only jointPosition would be sent), nor are IO values and transformations.
Counters: the client's sequenceCounter starts at 0 and grows by one per command; the
reflected counter is the sequenceCounter of the monitoring message being answered.

A datagram that cannot be used (bad framing or CRC, not a protobuf message, a missing
required field, a foreign message id, a joint array without exactly 7 values, a part the
sample needs missing) is dropped and counted per reason, never raised. When several
datagrams are waiting, only the newest is answered; the older ones are dropped as "stale",
so no command is ever computed for an older state than the newest one received.
"""
from __future__ import annotations

import math
import select
import socket
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rus_service.hal.arm import (
    NUMBER_OF_JOINTS, ArmCommand, ArmEvent, ArmSample, DatagramDropped, QualityChanged, ReceiveTimeout,
    SessionStateChanged,
)
from rus_service.hal.fri.codec import DatagramError, decode_datagram, encode_message
from rus_service.hal.fri.enums import (
    COMMANDING_STATES, ClientCommandMode, ConnectionQuality, ControlMode, DriveState, OperationMode, OverlayType,
    SafetyState, SessionState,
)
from rus_service.hal.fri.messages import COMMAND_MESSAGE_ID, MONITORING_MESSAGE_ID, fri_protocol

DEFAULT_CLIENT_PORT = 30200
# A counter 1..REORDER_WINDOW behind the last accepted one is "out_of_order"; further behind, the
# robot counts anew (restart). The reference is forgotten in IDLE and after a receive timeout.
REORDER_WINDOW = 1000
_RECV_BYTES = 4096
_U32 = 0xFFFFFFFF
_ZEROS_7 = (0.0,) * NUMBER_OF_JOINTS
_ZEROS_6 = (0.0,) * 6


def _members(enum_cls) -> dict:
    """int -> member; an unknown number stays a plain int."""
    return {int(member): member for member in enum_cls}


_SESSION_STATES = _members(SessionState)
_QUALITIES = _members(ConnectionQuality)
_SAFETY_STATES = _members(SafetyState)
_OPERATION_MODES = _members(OperationMode)
_CONTROL_MODES = _members(ControlMode)
_COMMAND_MODES = _members(ClientCommandMode)
_OVERLAY_TYPES = _members(OverlayType)
_ALL_DRIVES_ACTIVE = [int(DriveState.ACTIVE)] * NUMBER_OF_JOINTS


@dataclass
class FriClientCounters:
    """Cumulative counts since the client was created."""

    datagrams: int = 0          # datagrams read from the socket
    accepted: int = 0           # monitoring messages turned into samples
    answered: int = 0           # command messages sent
    timeouts: int = 0           # receive() calls that timed out
    send_errors: int = 0        # sendto() failures (OSError), counted, not raised
    dropped: dict[str, int] = field(default_factory=dict)   # reason -> count


class FriClient:
    """FRI client on a UDP socket bound to (bind_host, port); port 0 picks a free port.

    version: one of rus_service.hal.fri.messages.FRI_VERSIONS ("1.11" .. "2.7"), chosen by config.
    event_capacity: the event queue keeps at most this many (oldest dropped first).
    """

    def __init__(self, version: str = "2.7", *, bind_host: str = "0.0.0.0", port: int = DEFAULT_CLIENT_PORT,
                 event_capacity: int = 1024) -> None:
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an integer 0..65535, got {port!r}")
        if not isinstance(event_capacity, int) or event_capacity < 1:
            raise ValueError(f"event_capacity must be a positive integer, got {event_capacity!r}")
        self._protocol = fri_protocol(version)
        self.version = version
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((bind_host, port))
        except OSError:
            self._socket.close()
            raise
        self._socket.setblocking(False)
        self._poller = select.poll()
        self._poller.register(self._socket.fileno(), select.POLLIN)
        self._best = self._protocol.monitoring_message()
        self._scratch = self._protocol.monitoring_message()
        self._command = self._protocol.command_message()
        self._sequence_counter = 0
        self._last_accepted_counter: int | None = None
        self._reply_address = None
        self._session_state = SessionState.IDLE
        self._connection_quality = ConnectionQuality.POOR
        self._received_since_answer = 0
        self._pending: ArmSample | None = None
        self._best_receive_ns = 0
        self._events: deque[ArmEvent] = deque(maxlen=event_capacity)
        self.counters = FriClientCounters()
        self.last_latency_ns: int | None = None

    # ----------------------------------------------------------------- properties
    @property
    def local_address(self) -> tuple[str, int]:
        return self._socket.getsockname()

    @property
    def session_state(self) -> SessionState:
        """The robot's session state as of the last accepted monitoring message."""
        return self._session_state

    @property
    def quality(self) -> ConnectionQuality:
        return self._connection_quality

    @property
    def next_sequence_counter(self) -> int:
        """The sequenceCounter the next command will carry."""
        return self._sequence_counter

    # ----------------------------------------------------------------- receiving
    def receive(self, timeout_s: float = 0.1) -> ArmSample | None:
        """Wait up to timeout_s (s) for the newest valid monitoring message and return it as a sample.

        Returns None after timeout_s, with a ReceiveTimeout event. Invalid datagrams do not end the wait.
        """
        if not isinstance(timeout_s, (int, float)) or not math.isfinite(timeout_s) or timeout_s < 0:
            raise ValueError(f"timeout_s must be a finite number >= 0, got {timeout_s!r}")
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if self._drain():
                return self._make_sample()
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0:
                self._last_accepted_counter = None      # the stream broke off: a restarted robot may count anew
                self.counters.timeouts += 1
                self._events.append(ReceiveTimeout(time.monotonic_ns(), float(timeout_s)))
                return None
            self._poller.poll(-(-remaining_ns // 1_000_000))   # ms, rounded up

    def _drain(self) -> bool:
        """Read every waiting datagram; keep the newest valid one in self._best. True if one was found."""
        found = False
        sock = self._socket
        while True:
            try:
                datagram, address = sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            now_ns = time.monotonic_ns()
            self.counters.datagrams += 1
            scratch = self._scratch
            try:
                decode_datagram(datagram, scratch, self._protocol, MONITORING_MESSAGE_ID)
                _check_monitoring_content(scratch, self._protocol.echoes_commanded_position)
            except DatagramError as error:
                self._drop(error.reason, now_ns)
                continue
            counter = scratch.header.sequenceCounter
            last = self._last_accepted_counter
            if last is not None:
                behind = (last - counter) & _U32
                if behind == 0:
                    self._drop("duplicate", now_ns)
                    continue
                if behind <= REORDER_WINDOW:
                    self._drop("out_of_order", now_ns)
                    continue
            if found:
                self._drop("stale", now_ns)
            self._best, self._scratch = scratch, self._best
            self._best_receive_ns = now_ns
            self._reply_address = address
            self._last_accepted_counter = counter
            found = True
        if found:
            # a newer sample supersedes one that was received but not answered
            self._pending = None
        return found

    def _drop(self, reason: str, now_ns: int) -> None:
        dropped = self.counters.dropped
        dropped[reason] = dropped.get(reason, 0) + 1
        self._events.append(DatagramDropped(now_ns, reason))

    def _make_sample(self) -> ArmSample:
        message = self._best
        receive_ns = self._best_receive_ns
        info = message.connectionInfo
        state = _SESSION_STATES.get(info.sessionState, info.sessionState)
        quality = _QUALITIES.get(info.quality, info.quality)
        if state != self._session_state:
            self._events.append(SessionStateChanged(receive_ns, self._session_state, state))
            self._session_state = state
        if quality != self._connection_quality:
            self._events.append(QualityChanged(receive_ns, self._connection_quality, quality))
            self._connection_quality = quality
        if state == SessionState.IDLE:
            self._received_since_answer = 0
            self._last_accepted_counter = None          # a new session may count from 0
            answer_expected = False
        else:
            self._received_since_answer += 1
            answer_expected = self._received_since_answer >= max(1, info.receiveMultiplier)
        monitor = message.monitorData
        robot = message.robotInfo
        ipo = message.ipoData
        timestamp = monitor.timestamp
        fromiter, f64, n = np.fromiter, np.float64, NUMBER_OF_JOINTS
        q_commanded = None
        if self._protocol.echoes_commanded_position and monitor.HasField("commandedJointPosition"):
            q_commanded = fromiter(monitor.commandedJointPosition.value, f64, n)
        sample = ArmSample(
            receive_ns,
            message.header.sequenceCounter,
            timestamp.sec * 1_000_000_000 + timestamp.nanosec,
            state,
            quality,
            _SAFETY_STATES.get(robot.safetyState, robot.safetyState),
            _OPERATION_MODES.get(robot.operationMode, robot.operationMode),
            _CONTROL_MODES.get(robot.controlMode, robot.controlMode),
            _COMMAND_MODES.get(ipo.clientCommandMode, ipo.clientCommandMode),
            _OVERLAY_TYPES.get(ipo.overlayType, ipo.overlayType),
            list(robot.driveState) == _ALL_DRIVES_ACTIVE,
            fromiter(monitor.measuredJointPosition.value, f64, n),
            fromiter(monitor.measuredTorque.value, f64, n),
            fromiter(monitor.externalTorque.value, f64, n),
            fromiter(monitor.commandedTorque.value, f64, n),
            q_commanded,
            fromiter(ipo.jointPosition.value, f64, n) if ipo.HasField("jointPosition") else None,
            answer_expected,
            info.sendPeriod * 1e-3,
        )   # positional, in ArmSample field order (keyword arguments cost time on this path)
        self.counters.accepted += 1
        self._pending = sample
        return sample

    # ----------------------------------------------------------------- sending
    def send(self, command: ArmCommand | None = None) -> int | None:
        """Answer the last received sample; returns receive-to-send latency (ns) or None if nothing was sent.

        Nothing is sent in IDLE, for a sample the receiveMultiplier skips, or twice for one sample.
        In MONITORING_* the command is ignored (the protocol fixes the answer). In COMMANDING_* a
        missing joint_position_rad becomes the robot's interpolator position, a missing torque or
        wrench becomes zeros.
        """
        if command is not None and not isinstance(command, ArmCommand):
            raise ValueError(f"command must be an ArmCommand or None, got {type(command).__name__}")
        sample = self._pending
        if sample is None or not sample.answer_expected:
            return None
        message = self._command
        message.Clear()
        header = message.header
        header.messageIdentifier = COMMAND_MESSAGE_ID
        header.sequenceCounter = self._sequence_counter
        header.reflectedSequenceCounter = sample.sequence_counter
        state = sample.session_state
        if state in COMMANDING_STATES:
            data = message.commandData
            if command is not None and command.joint_position_rad is not None:
                position = command.joint_position_rad
            else:
                position = sample.q_ipo_rad if sample.q_ipo_rad is not None else sample.q_rad
            data.jointPosition.value.extend(position.tolist())
            mode = sample.command_mode
            if mode == ClientCommandMode.TORQUE:
                torque = command.joint_torque_nm if command is not None else None
                data.jointTorque.value.extend(_ZEROS_7 if torque is None else torque.tolist())
            elif mode == ClientCommandMode.WRENCH:
                wrench = command.wrench_ff if command is not None else None
                data.cartesianWrenchFeedForward.element.extend(_ZEROS_6 if wrench is None else wrench.tolist())
        elif self._protocol.echoes_commanded_position and sample.q_commanded_rad is not None:
            message.commandData.jointPosition.value.extend(sample.q_commanded_rad.tolist())
        datagram = encode_message(message, self._protocol)
        self._pending = None
        try:
            self._socket.sendto(datagram, self._reply_address)
        except OSError:
            self.counters.send_errors += 1
            return None
        latency_ns = time.monotonic_ns() - sample.host_monotonic_ns
        self._sequence_counter = (self._sequence_counter + 1) & _U32
        self._received_since_answer = 0
        self.counters.answered += 1
        self.last_latency_ns = latency_ns
        return latency_ns

    def run_cycle(self, command_fn, timeout_s: float = 0.1) -> ArmSample | None:
        """One cycle: receive; if an answer is due, send command_fn(sample) (COMMANDING_*) or the
        monitoring answer. Returns the sample, or None on timeout."""
        sample = self.receive(timeout_s)
        if sample is not None and sample.answer_expected:
            self.send(command_fn(sample) if sample.session_state in COMMANDING_STATES else None)
        return sample

    # ----------------------------------------------------------------- events and life cycle
    def drain_events(self) -> list[ArmEvent]:
        events = list(self._events)
        self._events.clear()
        return events

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> FriClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_SAMPLE_PARTS = ("connectionInfo", "robotInfo", "monitorData", "ipoData")
_SAMPLE_ARRAYS = ("measuredJointPosition", "measuredTorque", "externalTorque", "commandedTorque")


def _check_monitoring_content(message, has_commanded_position: bool) -> None:
    """Every part a robot fills is present (the KUKA client would read stale values of a missing
    one; this client drops the datagram) and every joint array has exactly 7 values."""
    for part in _SAMPLE_PARTS:
        if not message.HasField(part):
            raise DatagramError("missing_field", part)
    monitor = message.monitorData
    for name in _SAMPLE_ARRAYS:
        if not monitor.HasField(name):
            raise DatagramError("missing_field", f"monitorData.{name}")
        if len(getattr(monitor, name).value) != NUMBER_OF_JOINTS:
            raise DatagramError("wrong_joint_count", f"monitorData.{name}")
    if has_commanded_position and monitor.HasField("commandedJointPosition") \
            and len(monitor.commandedJointPosition.value) != NUMBER_OF_JOINTS:
        raise DatagramError("wrong_joint_count", "monitorData.commandedJointPosition")
    ipo = message.ipoData
    if ipo.HasField("jointPosition") and len(ipo.jointPosition.value) != NUMBER_OF_JOINTS:
        raise DatagramError("wrong_joint_count", "ipoData.jointPosition")
    robot = message.robotInfo
    if robot.HasField("numberOfJoints") and robot.numberOfJoints != NUMBER_OF_JOINTS:
        raise DatagramError("wrong_joint_count", "robotInfo.numberOfJoints")
