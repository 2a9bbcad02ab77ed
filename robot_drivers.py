"""One driver per part of the real cell, each with its config section: UR7e arm, Robotiq 2F-85 gripper,
two Robotiq TSF-85 tactile pads, two RealSense D455f cameras (paper Sec. IV-A).

Holds `HardwareError`, the part configs (`ArmConfig`, `GripperConfig`, `TactileConfig`, `CameraConfig`;
sections of `robot.RobotConfig`) and their drivers (`Arm`, `Gripper`, `TactilePads` with
`TactileCalibration`, `Cameras` with `resize_image`). The safety layer and `RealEnv` that use them
are in `robot.py`. Shape letters follow the glossary at the top of foretac.py.

Design choices:
- One small class per part, each built on the library made for that hardware (`ur_rtde`,
  the Robotiq URCap socket protocol, `pyrobotiqtactile`, `pyrealsense2`). The libraries are optional
  and imported only when a part is connected (`common.require`); a missing one is a `UserError`
  naming the package.
- `Arm` wraps any pair of objects with ur_rtde's RTDEControlInterface / RTDEReceiveInterface methods
  (`Arm(cfg, control_hz, control=..., receive=...)`); `Arm.connect` opens the real ones. The other
  drivers open their link in `.connect()`.
- Socket, serial and camera reads have timeouts and the RTDE connect runs under one
  (`_call_with_timeout`), so a dead part is an error, not a hang. A failed part is a `HardwareError`
  (a `UserError`: one sentence naming the part, its address and what to do; exit status 2, no traceback).
- The gripper reads each reply up to its newline and reopens its socket after a failed exchange, so
  neither a reply split across TCP segments nor one that arrives after its timeout is misread.
- The tactile stream is framed here with its CRC-8 checked (`split_packets`; bad packets are dropped
  and counted in `TactilePads.bad_packets`), and freshness is tracked per pad, not per serial port.
- A tactile calibration file records the setup it was made with and is refused under another one.
"""
from __future__ import annotations

import json
import math
import re
import select
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

import kinematics
from common import UserError, atomic_write_text, require

RTDE_PORT = 30004  # UR controller's RTDE server; probed before ur_rtde is asked to connect (it can block)
TAXEL_ROWS, TAXEL_COLS = 7, 4  # TSF-85 static pressure grid per finger


class HardwareError(UserError):
    """A part of the cell is unreachable, failed or disconnected; the message names it and what to do."""


# ---------------------------------------------------------------------------------------------
# connection helpers
# ---------------------------------------------------------------------------------------------
def _probe_tcp(host: str, port: int, timeout_s: float, part: str) -> None:
    """Raise HardwareError naming `part` and the address when nothing answers on host:port in time."""
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise HardwareError(f"{part}: cannot reach {host}:{port} within {timeout_s:g} s ({e}); check the cable, "
                            f"the address in the robot config and that the controller is on.") from None


def _call_with_timeout(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Run a blocking library constructor in a daemon thread so that a hung connect cannot hang us."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller below
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise HardwareError(f"{what} did not finish within {timeout_s:g} s; check the controller and retry.")
    if "error" in box:
        raise HardwareError(f"{what} failed ({box['error']}); check the controller (remote control mode, no "
                            f"other RTDE client controlling it) and retry.")
    return box["value"]


# ---------------------------------------------------------------------------------------------
# arm: UR7e over RTDE
# ---------------------------------------------------------------------------------------------
@dataclass
class ArmConfig:
    """UR7e over RTDE (ur_rtde).

    ip: controller address. servo_lookahead_s / servo_gain: servoJ's lookahead_time (0.03..0.2 s,
    longer is smoother but lags) and proportional gain (100..2000). watchdog_hz: ur_rtde's RTDE
    watchdog; the controller stops the script when no command or keep-alive arrives for
    1/watchdog_hz s (process died, cable pulled). home_q: joint configuration `reset()` returns to.
    dh_a / dh_d / dh_alpha: UR DH table, by default the nominal one in kinematics.py (UR7e = UR5e
    geometry); a calibrated arm's values go here. tcp_offset_m: flange -> fingertip centre along
    tool z (2F-85 + coupling); robot-check prints its disagreement with the TCP pose the controller
    reports.
    """

    ip: str = "192.168.1.10"
    connect_timeout_s: float = 5.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0
    watchdog_hz: float = 1.0
    home_q: tuple[float, ...] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    home_tolerance_rad: float = 0.005
    dh_a: tuple[float, ...] = kinematics.UR_A
    dh_d: tuple[float, ...] = kinematics.UR_D
    dh_alpha: tuple[float, ...] = kinematics.UR_ALPHA
    tcp_offset_m: float = 0.174

    def __post_init__(self) -> None:
        for name in ("home_q", "dh_a", "dh_d", "dh_alpha"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"arm.{name} must have 6 entries, got {len(getattr(self, name))}")
        if not 0.03 <= self.servo_lookahead_s <= 0.2:
            raise ValueError(f"arm.servo_lookahead_s={self.servo_lookahead_s} is outside servoJ's range [0.03, 0.2]")
        if not 100 <= self.servo_gain <= 2000:
            raise ValueError(f"arm.servo_gain={self.servo_gain} is outside servoJ's range [100, 2000]")
        for name in ("connect_timeout_s", "servo_lookahead_s", "servo_gain", "watchdog_hz", "home_tolerance_rad",
                     "tcp_offset_m", "home_q", "dh_a", "dh_d", "dh_alpha"):
            v = getattr(self, name)
            if not all(math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,))):
                raise ValueError(f"arm.{name}={v} must be finite")
        if not 0 < self.watchdog_hz <= 500 or not 0 < self.connect_timeout_s <= 60:
            raise ValueError(f"arm.watchdog_hz={self.watchdog_hz} must lie in (0, 500] and arm.connect_timeout_s="
                             f"{self.connect_timeout_s} in (0, 60]")
        if not 0 < self.home_tolerance_rad <= 0.05:
            raise ValueError(f"arm.home_tolerance_rad={self.home_tolerance_rad} must lie in (0, 0.05] rad")
        if not 0 <= self.tcp_offset_m <= 0.5:
            raise ValueError(f"arm.tcp_offset_m={self.tcp_offset_m} must lie in [0, 0.5] m (flange to fingertips)")

class Arm:
    """UR7e through ur_rtde: servoJ streaming paced by initPeriod/waitPeriod, state from RTDE receive.

    `control` may be None (read-only: dry runs, external teleoperation), then nothing can move
    the arm and pacing uses the local clock.
    """

    def __init__(self, cfg: ArmConfig, control_hz: float, control: Any = None, receive: Any = None):
        self.cfg = cfg
        self.dt = 1.0 / control_hz
        self.control = control
        self.receive = receive
        self.address = f"{cfg.ip}:{RTDE_PORT}"
        self.script_stopped = False  # after stopScript nothing can move the arm until a new connection

    @classmethod
    def connect(cls, cfg: ArmConfig, control_hz: float, read_only: bool = False) -> "Arm":
        """Connect receive (and control unless read_only) interfaces; HardwareError naming the address."""
        _probe_tcp(cfg.ip, RTDE_PORT, min(cfg.connect_timeout_s, 3.0), "arm (RTDE)")
        rtde_receive = require("rtde_receive", "ur_rtde", "driving the UR7e arm")
        receive = _call_with_timeout(lambda: rtde_receive.RTDEReceiveInterface(cfg.ip), cfg.connect_timeout_s,
                                     f"arm: RTDE receive connection to {cfg.ip}")
        control = None
        if not read_only:
            try:
                rtde_control = require("rtde_control", "ur_rtde", "driving the UR7e arm")
                # Uploads and starts ur_rtde's control script; from here on the watchdog guards the arm.
                control = _call_with_timeout(lambda: rtde_control.RTDEControlInterface(cfg.ip), cfg.connect_timeout_s,
                                             f"arm: RTDE control connection to {cfg.ip}")
                control.setWatchdog(cfg.watchdog_hz)
            except BaseException:
                receive.disconnect()
                raise
        return cls(cfg, control_hz, control=control, receive=receive)

    def q(self) -> np.ndarray:
        """Measured joint positions [6] (rad)."""
        return self._read(self.receive.getActualQ, "joint positions")

    def target_q(self) -> np.ndarray:
        """Joint positions [6] the controller is currently commanded to (an external teleop's command)."""
        return self._read(self.receive.getTargetQ, "target joint positions")

    def tcp_pose(self) -> np.ndarray:
        """Controller-reported TCP pose [6] (x, y, z, rx, ry, rz)."""
        return self._read(self.receive.getActualTCPPose, "TCP pose")

    def tcp_force(self) -> np.ndarray:
        """Controller-reported TCP wrench [6] (N, Nm)."""
        return self._read(self.receive.getActualTCPForce, "TCP force")

    def _read(self, fn: Callable[[], list[float]], what: str) -> np.ndarray:
        if not self.receive.isConnected():
            raise HardwareError(f"arm: lost the RTDE connection to {self.address} while reading {what}; "
                                f"check the network cable and the controller, then rerun.")
        return np.asarray(fn(), dtype=np.float64)

    def init_period(self) -> Any:
        """Start of a control period (ur_rtde's initPeriod, or the local clock when read-only)."""
        return self.control.initPeriod() if self.control is not None else time.perf_counter()

    def wait_period(self, t_start: Any) -> None:
        """Sleep until the control period that began at t_start is over."""
        if self.control is not None:
            self.control.waitPeriod(t_start)
        else:
            time.sleep(max(0.0, t_start + self.dt - time.perf_counter()))

    def servo(self, q: np.ndarray) -> None:
        """Stream one joint target with servoJ (speed/acceleration are unused by ur_rtde's servoJ)."""
        if self.control is None:
            raise RuntimeError("Arm.servo called on a read-only arm")
        if self.script_stopped:
            raise HardwareError("arm: the control script was stopped after an error; fix the cause and rerun.")
        self.control.kickWatchdog()
        ok = self.control.servoJ([float(v) for v in q], 0.5, 0.5, self.dt, self.cfg.servo_lookahead_s,
                                 self.cfg.servo_gain)
        if not ok:
            raise HardwareError(f"arm: servoJ was refused by {self.cfg.ip} (script stopped: watchdog, protective "
                                f"stop or another client); check the pendant, then rerun.")

    def keepalive(self) -> None:
        """Kick the RTDE watchdog while waiting for the operator."""
        if self.control is not None:
            self.control.kickWatchdog()

    def protective_stop(self) -> bool:
        """True when the controller is in protective or emergency stop."""
        return bool(self.receive.isProtectiveStopped() or self.receive.isEmergencyStopped())

    def teach_mode(self, on: bool) -> None:
        """Freedrive on/off, for recording by hand guiding."""
        if self.control is None:
            raise RuntimeError("freedrive needs the RTDE control interface")
        (self.control.teachMode if on else self.control.endTeachMode)()

    def servo_stop(self) -> None:
        """Decelerate and end servoing; the control script keeps running."""
        if self.control is not None:
            self.control.servoStop()

    def stop(self) -> list[str]:
        """servoStop then stopScript, each attempted even if the other fails; returns what failed."""
        failed: list[str] = []
        if self.control is not None and not self.script_stopped:
            self.script_stopped = True
            for name in ("servoStop", "stopScript"):
                try:
                    getattr(self.control, name)()
                except Exception as e:  # a dead link must not keep the second call from running
                    failed.append(f"{name} ({e})")
        return failed

    def close(self) -> None:
        """Stop and disconnect."""
        self.stop()
        for iface in (self.control, self.receive):
            if iface is not None:
                try:
                    iface.disconnect()
                except Exception:
                    pass  # already gone; nothing else to release


# ---------------------------------------------------------------------------------------------
# gripper: Robotiq 2F-85 through the URCap socket
# ---------------------------------------------------------------------------------------------
@dataclass
class GripperConfig:
    """Robotiq 2F-85 through the Robotiq URCap's ASCII socket on the UR controller.

    timeout_s bounds every socket call. pos_open / pos_closed: the POS register (0..255) read at
    fully open / fully closed on *this* gripper (its calibration); the [0, 1] command and the
    reported opening are mapped linearly between them. speed / force: SPE / FOR registers (0..255).
    """

    port: int = 63352
    timeout_s: float = 1.0
    activation_timeout_s: float = 10.0
    speed: int = 255
    force: int = 100
    pos_open: int = 0
    pos_closed: int = 255

    def __post_init__(self) -> None:
        for name in ("speed", "force", "pos_open", "pos_closed"):
            if not 0 <= getattr(self, name) <= 255:
                raise ValueError(f"gripper.{name}={getattr(self, name)} must be in [0, 255]")
        if self.pos_open == self.pos_closed:
            raise ValueError("gripper.pos_open and gripper.pos_closed must differ")
        if self.timeout_s <= 0 or self.activation_timeout_s <= 0:
            raise ValueError("gripper timeouts must be positive")

class Gripper:
    """Robotiq 2F-85 through the Robotiq URCap's ASCII socket (port 63352 on the UR controller).

    Request/response lines: `SET VAR value [VAR value ...]` -> `ack`, `GET VAR` -> `VAR value`.
    Registers: ACT activate, GTO go-to, POS position (0 open .. 255 closed; GET returns the measured
    one), SPE speed, FOR force, STA status (3 = activated), OBJ object detection (0 moving,
    1 contact while opening, 2 contact while closing, 3 at requested position), FLT fault code.
    Every socket call has a timeout; a closed or silent peer is a HardwareError, never a hang.
    """

    OBJ_NAMES = {0: "moving", 1: "contact opening", 2: "contact closing", 3: "at position"}
    # How long the socket must stay quiet before a `VAR value` without a newline counts as whole, on a
    # URCap that has shown it ends no reply with one (a reply split into TCP segments arrives faster on a LAN).
    QUIET_S = 0.005

    def __init__(self, cfg: GripperConfig, host: str):
        self.cfg = cfg
        self.host = host
        self.address = f"{host}:{cfg.port}"
        self._sock: socket.socket | None = None
        self._opened = False  # connect() was called and close() was not: a dropped socket is reopened
        self._line_endings: bool | None = None  # does this URCap end replies with a newline? None: not seen yet
        self._last_pos: int | None = None

    def connect(self) -> "Gripper":
        """Open the socket (bounded by timeout_s)."""
        try:
            self._sock = socket.create_connection((self.host, self.cfg.port), timeout=self.cfg.timeout_s)
        except OSError as e:
            raise HardwareError(f"gripper: cannot reach the Robotiq URCap at {self.address} within "
                                f"{self.cfg.timeout_s:g} s ({e}); check that the URCap is installed and the IP.") from None
        self._sock.settimeout(self.cfg.timeout_s)
        self._opened = True
        return self

    def _drain(self) -> None:
        """Drop bytes that arrived unasked (the protocol is strict request/response)."""
        while self._sock is not None and select.select([self._sock], [], [], 0)[0]:
            if not self._sock.recv(4096):
                raise HardwareError(f"gripper: the URCap at {self.address} closed the connection; check the "
                                    f"controller and rerun.")

    def _exchange(self, line: str) -> str:
        """Send one request line, return the reply without its line ending.

        A failed exchange (timeout, closed or broken socket) closes the socket and the next request
        opens a new one: the protocol carries no request ids, so a reply that arrives after its
        timeout would otherwise be read as the answer to the next request.
        """
        if self._sock is None:
            if not self._opened:
                raise RuntimeError("Gripper used before connect()")
            self.connect()
        try:
            return self._request(line)
        except BaseException:
            self._sock.close()
            self._sock = None
            self._last_pos = None  # a failed SET POS may or may not have reached the gripper: send it again
            raise

    def _request(self, line: str) -> str:
        """One request on the open socket; the reply is read up to its newline within timeout_s.

        Without a newline only two replies are whole: a bare `ack` (no other reply starts so), and
        a `VAR value` from a URCap that ends no reply with a newline, after QUIET_S of silence. Such
        a URCap is recognized once, when its first `VAR value` reply is still unterminated at the
        timeout; one that has sent a newline is always read up to the newline, so a reply split
        across TCP segments (`POS 25`, `5\\n`) is never cut short.
        """
        deadline = time.monotonic() + self.cfg.timeout_s
        try:
            self._drain()
            self._sock.sendall((line + "\n").encode("ascii"))
            buf = b""
            while True:
                *lines, head = buf.split(b"\n")
                for reply in lines:
                    if reply.strip():  # an empty line is the late newline of an earlier bare `ack`
                        self._line_endings = True
                        return reply.decode("ascii", "replace").strip()
                head = head.strip()
                if head == b"ack":
                    return "ack"
                left = deadline - time.monotonic()
                whole = re.fullmatch(rb"[A-Z]{3} -?\d+", head) is not None
                if whole and self._line_endings is False:
                    if not select.select([self._sock], [], [], max(0.0, min(self.QUIET_S, left)))[0]:
                        return head.decode("ascii")
                if left <= 0:
                    if whole and self._line_endings is None:
                        self._line_endings = False
                        return head.decode("ascii")
                    raise socket.timeout
                if not select.select([self._sock], [], [], left)[0]:
                    continue  # the deadline passed: decide above
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise HardwareError(f"gripper: the URCap at {self.address} closed the connection during "
                                        f"'{line}'; check the controller and rerun.")
                buf += chunk
        except socket.timeout:
            raise HardwareError(f"gripper: no answer to '{line}' from {self.address} within {self.cfg.timeout_s:g} s; "
                                f"check that the Robotiq URCap is running.") from None
        except OSError as e:
            raise HardwareError(f"gripper: lost the connection to {self.address} during '{line}' ({e}); check the "
                                f"network and rerun.") from None

    def set(self, **registers: int) -> None:
        """SET one or more registers in one line; the URCap must answer `ack`."""
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in registers.items())
        reply = self._exchange(line)
        if reply != "ack":
            raise HardwareError(f"gripper: '{line}' was answered '{reply}' instead of 'ack' by {self.address}; "
                                f"check the URCap version.")

    def get(self, register: str) -> int:
        """GET one register; the URCap answers `REGISTER value`."""
        reply = self._exchange(f"GET {register}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != register or not re.fullmatch(r"-?\d+", parts[1]):
            raise HardwareError(f"gripper: 'GET {register}' was answered '{reply}' by {self.address}; "
                                f"check the URCap version.")
        return int(parts[1])

    def _wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise HardwareError(f"gripper at {self.address}: {what} did not happen within {timeout_s:g} s "
                                    f"(FLT={self.get('FLT')}); check the gripper's LED and cable.")
            time.sleep(0.02)

    def activate(self) -> None:
        """Reset + activate and wait for STA = 3; an already active gripper is left alone (keeps its grasp)."""
        if self.get("ACT") == 1 and self.get("STA") == 3:
            return
        self.set(ACT=0)
        self._wait_for(lambda: self.get("STA") == 0, self.cfg.activation_timeout_s, "reset (STA = 0)")
        self.set(ACT=1)
        self._wait_for(lambda: self.get("STA") == 3, self.cfg.activation_timeout_s, "activation (STA = 3)")
        self.set(SPE=self.cfg.speed, FOR=self.cfg.force, GTO=1)
        self._last_pos = None

    def command_to_pos(self, command: float) -> int:
        """[0 open, 1 closed] -> POS register."""
        c = min(max(float(command), 0.0), 1.0)
        return int(round(self.cfg.pos_open + c * (self.cfg.pos_closed - self.cfg.pos_open)))

    def move(self, command: float) -> int:
        """Request opening `command` (0 open .. 1 closed); sends nothing when POS is unchanged."""
        pos = self.command_to_pos(command)
        if pos != self._last_pos:
            self.set(POS=pos, SPE=self.cfg.speed, FOR=self.cfg.force, GTO=1)
            self._last_pos = pos
        return pos

    def pos_to_command(self, pos: int) -> float:
        """POS register -> [0 open, 1 closed] (unclipped), the inverse of `command_to_pos`."""
        return (pos - self.cfg.pos_open) / (self.cfg.pos_closed - self.cfg.pos_open)

    def opening(self) -> float:
        """Measured opening, normalized like the simulator's state (0 open .. 1 closed)."""
        return min(max(self.pos_to_command(self.get("POS")), 0.0), 1.0)

    def status(self) -> dict[str, int]:
        """Registers worth printing: STA, OBJ, FLT, POS."""
        return {name: self.get(name) for name in ("STA", "OBJ", "FLT", "POS")}

    def close(self) -> None:
        """Close the socket; the gripper keeps whatever it holds."""
        self._opened = False
        if self._sock is not None:
            self._sock.close()
            self._sock = None


# ---------------------------------------------------------------------------------------------
# tactile: two TSF-85 pads through pyrobotiqtactile
# ---------------------------------------------------------------------------------------------
@dataclass
class TactileConfig:
    """Two TSF-85 pads through pyrobotiqtactile (serial, autosend).

    Both fingers usually share one serial port (the Robotiq master hub); give the same port twice
    with the hub's finger ids (0 and 1). update_period_ms: the sensor's autosend period (faster than the
    60 Hz control period, so every step sees a fresh frame). stale_after_s: no new map from a pad for this
    long is a lost pad. full_scale_counts: raw counts above baseline that map to the simulator's
    1.0 (sim.SimConfig.taxel_full_scale = 2 N on one taxel). overload checks use the unclipped
    normalized value. flip_rows / flip_cols (left, right): mirror a pad's map so that row 0 is at the
    palm end and column 0 at the finger's -x side, the simulator's layout, whatever way it is mounted.
    check_crc: drop packets whose CRC-8 byte is wrong (see `tsf_crc8`); turn it off for a firmware
    that leaves the byte unset, which `connect()` reports.
    """

    left_port: str = "/dev/ttyACM0"
    left_finger: int = 0
    right_port: str = "/dev/ttyACM0"
    right_finger: int = 1
    update_period_ms: int = 10
    read_timeout_s: float = 0.02
    connect_timeout_s: float = 2.0
    stale_after_s: float = 0.25
    full_scale_counts: float = 2000.0
    flip_rows: tuple[bool, bool] = (False, False)
    flip_cols: tuple[bool, bool] = (False, False)
    check_crc: bool = True
    calibration_file: str = "calibration/tactile.json"
    calibration_frames: int = 120

    def __post_init__(self) -> None:
        if not 0 <= self.update_period_ms <= 255:
            raise ValueError(f"tactile.update_period_ms={self.update_period_ms} must be in [0, 255]")
        if self.full_scale_counts <= 0 or self.calibration_frames < 1:
            raise ValueError("tactile.full_scale_counts and tactile.calibration_frames must be positive")
        for name in ("left_finger", "right_finger"):
            finger = getattr(self, name)
            if finger not in (0, 1):
                raise ValueError(f"tactile.{name}={finger} is not a finger id of the TSF-85 hub; use 0 or 1")
        if self.left_port == self.right_port and self.left_finger == self.right_finger:
            raise ValueError(f"tactile.left_finger and tactile.right_finger are both {self.left_finger} on the shared "
                             f"port {self.left_port}; give one finger id 0 and the other 1")
        for name in ("flip_rows", "flip_cols"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"tactile.{name} must have 2 entries (left, right), got {len(getattr(self, name))}")


# TSF-85 packet: [0x9A start byte, crc8, command, data length, data ...]. Robotiq's host code
# (github.com/robotiq/tactile_sensors, sdk_cpp/RobotiqTactileSensor.cpp) documents the crc8 byte as
# computed "over command, data_length and data" but never computes it: its calcCrc8 is a placeholder
# that returns the received byte (the firmware ignores the CRC of what it is sent), and
# pyrobotiqtactile's PacketParser.feed() skips the byte. No source we found names the polynomial or
# the initial value, so the variant below is an assumption: the common CRC-8 (polynomial 0x07,
# initial value 0, not reflected, no final xor; b"123456789" -> 0xF4). A sensor whose every packet
# fails it fills the byte some other way; `TactilePads.connect` says so and `tactile.check_crc: false`
# turns the check off.
TSF_START, TSF_HEADER = 0x9A, 4
TSF_CRC8_POLY = 0x07


def _crc8_table(poly: int) -> tuple[int, ...]:
    """The 256 CRC-8 remainders of one byte for `poly` (MSB first), for byte-at-a-time updates."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(TSF_CRC8_POLY)


def tsf_crc8(data: bytes) -> int:
    """CRC-8 of a packet's command, data length and data bytes (the variant assumed above)."""
    crc = 0
    for b in data:
        crc = _CRC8_TABLE[crc ^ b]
    return crc


def split_packets(buf: bytearray, check_crc: bool = True) -> tuple[list[bytes], int]:
    """Take every whole packet off the front of `buf` (in place) -> (packets, candidates dropped for a bad CRC).

    Framing as in Robotiq's host code: skip to a start byte, read the length from the header, wait
    for the rest. A candidate whose CRC is wrong loses only its start byte, so a real packet that
    begins inside it (after a garbled stretch) is found on the next pass.
    """
    packets: list[bytes] = []
    bad = 0
    while True:
        start = buf.find(TSF_START)
        if start < 0:
            buf.clear()
            break
        del buf[:start]
        if len(buf) < TSF_HEADER or len(buf) < TSF_HEADER + buf[3]:
            break  # wait for the rest
        size = TSF_HEADER + buf[3]
        if check_crc and buf[1] != tsf_crc8(buf[2:size]):
            bad += 1
            del buf[:1]
            continue
        packets.append(bytes(buf[:size]))
        del buf[:size]
    return packets, bad


CALIBRATION_FORMAT, CALIBRATION_VERSION = "foretac-tactile-calibration", 2


@dataclass
class TactileCalibration:
    """Per-taxel baseline and scale: normalized = (raw - baseline) / scale, arrays [F, 7, 4] (left, right).

    setup: everything else the conversion depends on (`setup_for`): pad ports and finger ids, flips,
    full_scale_counts and the map shape; a file made with another setup is refused.
    """

    baseline: np.ndarray
    scale: np.ndarray
    noise_std: np.ndarray
    setup: dict[str, Any]
    frames: int
    created: str

    @staticmethod
    def setup_for(cfg: TactileConfig) -> dict[str, Any]:
        """The tactile config values raw counts -> normalized units depend on, as a calibration file records them."""
        return {**pad_ids(cfg), "flip_rows": [bool(v) for v in cfg.flip_rows],
                "flip_cols": [bool(v) for v in cfg.flip_cols], "full_scale_counts": float(cfg.full_scale_counts),
                "shape": [2, TAXEL_ROWS, TAXEL_COLS]}

    def save(self, path: str | Path) -> None:
        """Write as JSON (atomic)."""
        d = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "created": self.created,
             "frames": self.frames, "setup": self.setup, "baseline": self.baseline.tolist(),
             "scale": self.scale.tolist(), "noise_std": self.noise_std.tolist()}
        atomic_write_text(path, json.dumps(d, indent=1))

    @classmethod
    def load(cls, path: str | Path, cfg: TactileConfig) -> "TactileCalibration":
        """Read and check a calibration file; a missing, old or foreign one is a UserError saying to calibrate."""
        p = Path(path)
        todo = "run `python cli.py calibrate-tactile --robot <robot.yaml>` with nothing touching the pads"
        if not p.is_file():
            raise UserError(f"no tactile calibration at '{p}'; {todo}.")
        try:
            d = json.loads(p.read_text())
            if d.get("format") != CALIBRATION_FORMAT:
                raise UserError(f"'{p}' is not a tactile calibration file; {todo}.")
            if d.get("version") != CALIBRATION_VERSION:
                raise UserError(f"tactile calibration '{p}' has format version {d.get('version')}, this code reads "
                                f"version {CALIBRATION_VERSION}; {todo}.")
            cal = cls(baseline=np.asarray(d["baseline"], dtype=np.float32), scale=np.asarray(d["scale"], dtype=np.float32),
                      noise_std=np.asarray(d["noise_std"], dtype=np.float32), setup=dict(d["setup"]),
                      frames=int(d["frames"]), created=str(d["created"]))
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise UserError(f"tactile calibration '{p}' is unreadable ({e}); {todo}.") from None
        shape = (2, TAXEL_ROWS, TAXEL_COLS)
        if cal.baseline.shape != shape or cal.scale.shape != shape or not (cal.scale > 0).all():
            raise UserError(f"tactile calibration '{p}' does not hold two positive 7x4 maps; {todo}.")
        for key, now in cls.setup_for(cfg).items():
            if key not in cal.setup:
                raise UserError(f"tactile calibration '{p}' does not record tactile.{key}; {todo}.")
            if cal.setup[key] != now:
                name = "the map shape" if key == "shape" else f"tactile.{key}"
                raise UserError(f"tactile calibration '{p}' was recorded for pads with {name} = {cal.setup[key]}, "
                                f"but it is {now} now; {todo}.")
        return cal


def pad_ids(cfg: TactileConfig) -> dict[str, Any]:
    """The ports and finger ids of both pads, keyed by their config names."""
    return {"left_port": cfg.left_port, "left_finger": int(cfg.left_finger),
            "right_port": cfg.right_port, "right_finger": int(cfg.right_finger)}


class TactilePads:
    """Left and right TSF-85 pads through pyrobotiqtactile; raw counts -> simulator units via a calibration.

    One RobotiqTactileSensor per serial port (a master hub carries both fingers). pyrobotiqtactile
    opens the port, starts autosend and decodes a packet's fields; the stream is framed here
    (`split_packets`) because its own framing never checks the CRC byte. A read takes the newest
    decoded map of each pad; a pad (port + finger) whose map has not arrived for stale_after_s is a
    lost pad, even when the other finger on its hub still streams.
    """

    def __init__(self, cfg: TactileConfig, calibration: TactileCalibration | None = None):
        self.cfg = cfg
        self.calibration = calibration
        self.sensors: dict[str, Any] = {}
        self._pads = (("left", cfg.left_port, cfg.left_finger), ("right", cfg.right_port, cfg.right_finger))
        self._buffers: dict[str, bytearray] = {}  # port -> bytes not yet framed
        self._bad: dict[str, int] = {}  # port -> candidates dropped for a wrong CRC
        self._fresh: dict[tuple[str, int], float] = {}  # (port, finger) -> time its last map arrived
        self._errors: tuple[type[BaseException], ...] = (OSError,)  # serial.SerialException is an OSError

    @property
    def bad_packets(self) -> dict[str, int]:
        """Packets dropped for a wrong CRC, per pad ("left", "right"); pads sharing a hub port share the count."""
        return {name: self._bad.get(port, 0) for name, port, _ in self._pads}

    def connect(self) -> "TactilePads":
        """Open each port, start autosend, wait for a first map from each pad (bounded by connect_timeout_s)."""
        tactile = require("pyrobotiqtactile", "pyrobotiqtactile", "reading the TSF-85 tactile pads")
        require("serial", "pyserial", "reading the TSF-85 tactile pads")
        self._errors = (OSError, tactile.RobotiqTactileError)
        try:
            for port in dict.fromkeys([self.cfg.left_port, self.cfg.right_port]):
                sensor = tactile.RobotiqTactileSensor(port=port, timeout=self.cfg.read_timeout_s)
                try:
                    sensor.connect()
                    self.sensors[port] = sensor
                    sensor.configure(update_period_ms=self.cfg.update_period_ms, synchronous=True)
                except self._errors as e:
                    raise HardwareError(f"tactile: cannot open the TSF-85 on {port} ({e}); check the USB cable, the "
                                        f"port in the robot config and its permissions (dialout group).") from None
                self._buffers[port], self._bad[port] = bytearray(), 0
            deadline = time.monotonic() + self.cfg.connect_timeout_s
            while missing := [pad for pad in self._pads if pad[1:] not in self._fresh]:
                if time.monotonic() > deadline:
                    raise self._no_data(*missing[0])
                for port in self.sensors:
                    self._poll(port)
        except BaseException:
            self.close()
            raise
        return self

    def _no_data(self, name: str, port: str, finger: int) -> HardwareError:
        """The error for a pad that sent no map within connect_timeout_s, with the likeliest cause."""
        within = f"within {self.cfg.connect_timeout_s:g} s"
        if any(p == port for p, _ in self._fresh):
            return HardwareError(f"tactile: the TSF-85 on {port} sent no map for finger {finger} (the {name} pad) "
                                 f"{within}; check that pad's cable at the hub and tactile.{name}_finger.")
        if self._bad[port]:
            return HardwareError(f"tactile: the TSF-85 on {port} sent {self._bad[port]} packets {within} but none "
                                 f"passed the CRC-8 check; if its firmware leaves the CRC byte unset, set "
                                 f"tactile.check_crc: false in the robot config.")
        return HardwareError(f"tactile: no data from the TSF-85 on {port} {within}; check the cable and the port.")

    def _poll(self, port: str) -> None:
        """Read what the port holds (waiting up to read_timeout_s for a first byte) and decode each whole packet."""
        link = self.sensors[port].serial_port
        try:
            data = link.read(max(link.in_waiting, 1))  # read(1) waits up to the port's timeout, read_timeout_s
            data += link.read(link.in_waiting)
        except self._errors as e:
            raise HardwareError(f"tactile: lost the TSF-85 on {port} ({e}); check the USB cable and rerun.") from None
        buf = self._buffers[port]
        buf += data
        packets, bad = split_packets(buf, self.cfg.check_crc)
        self._bad[port] += bad
        parser, now = self.sensors[port].parser, time.monotonic()
        for packet in packets:
            parser.clear_updated_flags()  # so that the flags below say which fingers this packet carried
            for finger, updated in enumerate(parser.parse_sensor_packet(packet)):
                if updated:
                    self._fresh[(port, finger)] = now
        parser.clear_updated_flags()

    def read_raw(self) -> np.ndarray:
        """Raw static pressure counts [F, 7, 4] (left, right)."""
        for port in self.sensors:
            self._poll(port)
        now = time.monotonic()
        pads = []
        for i, (name, port, finger) in enumerate(self._pads):
            age = now - self._fresh[(port, finger)]
            if age > self.cfg.stale_after_s:
                raise HardwareError(f"tactile: the TSF-85 on {port} sent nothing for finger {finger} (the {name} pad) "
                                    f"for {age:.2f} s; check the USB cable and that pad's cable at the hub, then rerun.")
            m = np.asarray(self.sensors[port].parser.fingers[finger].static_tactile, dtype=np.float32)
            m = m.reshape(TAXEL_ROWS, TAXEL_COLS)  # [7, 4] as the sensor orders it
            m = m[::-1] if self.cfg.flip_rows[i] else m
            pads.append(m[:, ::-1] if self.cfg.flip_cols[i] else m)
        return np.stack(pads)  # [F, 7, 4]

    def normalize(self, raw: np.ndarray) -> np.ndarray:
        """Raw counts [F, 7, 4] -> normalized units, unclipped (overload checks need values above 1)."""
        if self.calibration is None:
            raise UserError("the tactile pads have no calibration; run `python cli.py calibrate-tactile "
                            "--robot <robot.yaml>` with nothing touching the pads.")
        return (raw - self.calibration.baseline) / self.calibration.scale

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(obs tactile clipped to [0, 1], unclipped normalized), both float32 [F, 7, 4]."""
        norm = self.normalize(self.read_raw()).astype(np.float32)
        return np.clip(norm, 0.0, 1.0), norm

    def close(self) -> None:
        """Close the serial ports."""
        for sensor in self.sensors.values():
            try:
                sensor.close()
            except Exception:
                pass  # port already gone
        self.sensors.clear()
        self._buffers.clear()
        self._fresh.clear()


# ---------------------------------------------------------------------------------------------
# cameras: two RealSense D455f through pyrealsense2
# ---------------------------------------------------------------------------------------------
@dataclass
class CameraConfig:
    """Two RealSense D455f selected by serial number (`rs-enumerate-devices` lists them).

    width / height / fps: the colour stream requested from the camera; frames are then centre-cropped
    to the model's aspect ratio and resized to `RobotConfig.image_size`.
    """

    external_serial: str = ""
    wrist_serial: str = ""
    width: int = 640
    height: int = 480
    fps: int = 60
    timeout_ms: int = 1000

def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 [h0, w0, C] camera frame -> uint8 [C, Hi, Wi] (size = (Hi, Wi)): centre crop to the target aspect,
    then area-resize."""
    import torch
    import torch.nn.functional as F

    H, W = size
    h0, w0 = img.shape[:2]
    if h0 * W > w0 * H:  # too tall: crop rows
        ch = max(1, round(w0 * H / W))
        img = img[(h0 - ch) // 2:(h0 - ch) // 2 + ch]
    else:  # too wide: crop columns
        cw = max(1, round(h0 * W / H))
        img = img[:, (w0 - cw) // 2:(w0 - cw) // 2 + cw]
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()  # [1, C, h, w] (cropped)
    x = F.interpolate(x, size=(H, W), mode="bilinear", antialias=True, align_corners=False)  # [1, C, Hi, Wi]
    return x[0].round().clamp(0, 255).to(torch.uint8).numpy()


class Cameras:
    """External and wrist D455f through pyrealsense2, selected by serial number; RGB frames resized."""

    def __init__(self, cfg: CameraConfig, image_size: tuple[int, int]):
        self.cfg = cfg
        self.image_size = image_size
        self.pipelines: list[Any] = []

    def connect(self) -> "Cameras":
        """Start a colour stream on each camera."""
        rs = require("pyrealsense2", "pyrealsense2", "reading the RealSense cameras")
        for name, serial in (("external", self.cfg.external_serial), ("wrist", self.cfg.wrist_serial)):
            if not serial:
                raise UserError(f"cameras.{name}_serial is empty in the robot config; set it to the serial number "
                                f"printed by `rs-enumerate-devices`.")
            pipe, conf = rs.pipeline(), rs.config()
            conf.enable_device(serial)
            conf.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8, self.cfg.fps)
            try:
                pipe.start(conf)
            except RuntimeError as e:
                raise HardwareError(f"cameras: cannot start the {name} D455f (serial {serial}) ({e}); check the USB3 "
                                    f"cable and `rs-enumerate-devices`.") from None
            self.pipelines.append((name, serial, pipe))
        return self

    def read(self) -> np.ndarray:
        """uint8 [V, C, Hi, Wi] (external, wrist)."""
        images = []
        for name, serial, pipe in self.pipelines:
            try:
                frames = pipe.wait_for_frames(self.cfg.timeout_ms)
            except RuntimeError as e:
                raise HardwareError(f"cameras: no frame from the {name} D455f (serial {serial}) within "
                                    f"{self.cfg.timeout_ms} ms ({e}); check its USB3 cable.") from None
            images.append(resize_image(np.asanyarray(frames.get_color_frame().get_data()), self.image_size))
        return np.stack(images)

    def close(self) -> None:
        """Stop the streams."""
        for _, _, pipe in self.pipelines:
            try:
                pipe.stop()
            except RuntimeError:
                pass  # never started
        self.pipelines.clear()
