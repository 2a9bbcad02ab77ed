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
"""
from __future__ import annotations

import json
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
        if self.watchdog_hz <= 0 or self.connect_timeout_s <= 0:
            raise ValueError("arm.watchdog_hz and arm.connect_timeout_s must be positive")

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

    def __init__(self, cfg: GripperConfig, host: str):
        self.cfg = cfg
        self.host = host
        self.address = f"{host}:{cfg.port}"
        self._sock: socket.socket | None = None
        self._last_pos: int | None = None

    def connect(self) -> "Gripper":
        """Open the socket (bounded by timeout_s)."""
        try:
            self._sock = socket.create_connection((self.host, self.cfg.port), timeout=self.cfg.timeout_s)
        except OSError as e:
            raise HardwareError(f"gripper: cannot reach the Robotiq URCap at {self.address} within "
                                f"{self.cfg.timeout_s:g} s ({e}); check that the URCap is installed and the IP.") from None
        self._sock.settimeout(self.cfg.timeout_s)
        return self

    def _drain(self) -> None:
        """Drop bytes that arrived unasked (the protocol is strict request/response)."""
        while self._sock is not None and select.select([self._sock], [], [], 0)[0]:
            if not self._sock.recv(4096):
                raise HardwareError(f"gripper: the URCap at {self.address} closed the connection; check the "
                                    f"controller and rerun.")

    def _exchange(self, line: str) -> str:
        """Send one request line, return the reply without its line ending."""
        if self._sock is None:
            raise RuntimeError("Gripper used before connect()")
        deadline = time.monotonic() + self.cfg.timeout_s
        try:
            self._drain()
            self._sock.sendall((line + "\n").encode("ascii"))
            buf = b""
            while True:
                if b"\n" in buf:
                    return buf.split(b"\n", 1)[0].decode("ascii", "replace").strip()
                # The URCap answers each request in one segment; some versions omit the newline.
                if re.fullmatch(rb"ack|[A-Z]{3} -?\d+", buf.strip()):
                    return buf.decode("ascii").strip()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise socket.timeout
                self._sock.settimeout(left)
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

    def opening(self) -> float:
        """Measured opening, normalized like the simulator's state (0 open .. 1 closed)."""
        pos = self.get("POS")
        c = (pos - self.cfg.pos_open) / (self.cfg.pos_closed - self.cfg.pos_open)
        return min(max(c, 0.0), 1.0)

    def status(self) -> dict[str, int]:
        """Registers worth printing: STA, OBJ, FLT, POS."""
        return {name: self.get(name) for name in ("STA", "OBJ", "FLT", "POS")}

    def close(self) -> None:
        """Close the socket; the gripper keeps whatever it holds."""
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
    with the hub's finger ids. update_period_ms: the sensor's autosend period (faster than the
    60 Hz control period, so every step sees a fresh frame). stale_after_s: no new packet for this
    long is a lost pad. full_scale_counts: raw counts above baseline that map to the simulator's
    1.0 (sim.SimConfig.taxel_full_scale = 2 N on one taxel). overload checks use the unclipped
    normalized value. flip_rows / flip_cols (left, right): mirror a pad's map so that row 0 is at the
    palm end and column 0 at the finger's -x side, the simulator's layout, whatever way it is mounted.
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
    calibration_file: str = "calibration/tactile.json"
    calibration_frames: int = 120

    def __post_init__(self) -> None:
        if not 0 <= self.update_period_ms <= 255:
            raise ValueError(f"tactile.update_period_ms={self.update_period_ms} must be in [0, 255]")
        if self.full_scale_counts <= 0 or self.calibration_frames < 1:
            raise ValueError("tactile.full_scale_counts and tactile.calibration_frames must be positive")
        if (self.left_port, self.left_finger) == (self.right_port, self.right_finger):
            raise ValueError("tactile left and right pads are the same port and finger id")

@dataclass
class TactileCalibration:
    """Per-taxel baseline and scale: normalized = (raw - baseline) / scale, arrays [F, 7, 4] (left, right)."""

    baseline: np.ndarray
    scale: np.ndarray
    noise_std: np.ndarray
    pads: dict[str, Any]
    frames: int
    created: str

    def save(self, path: str | Path) -> None:
        """Write as JSON (atomic)."""
        d = {"format": "foretac-tactile-calibration", "version": 1, "created": self.created, "frames": self.frames,
             "pads": self.pads, "baseline": self.baseline.tolist(), "scale": self.scale.tolist(),
             "noise_std": self.noise_std.tolist()}
        atomic_write_text(path, json.dumps(d, indent=1))

    @classmethod
    def load(cls, path: str | Path, cfg: TactileConfig) -> "TactileCalibration":
        """Read and check a calibration file; a missing or foreign one is a UserError saying to calibrate."""
        p = Path(path)
        todo = "run `python cli.py calibrate-tactile --robot <robot.yaml>` with nothing touching the pads"
        if not p.is_file():
            raise UserError(f"no tactile calibration at '{p}'; {todo}.")
        try:
            d = json.loads(p.read_text())
            cal = cls(baseline=np.asarray(d["baseline"], dtype=np.float32), scale=np.asarray(d["scale"], dtype=np.float32),
                      noise_std=np.asarray(d["noise_std"], dtype=np.float32), pads=d["pads"], frames=int(d["frames"]),
                      created=str(d["created"]))
        except (ValueError, KeyError, TypeError) as e:
            raise UserError(f"tactile calibration '{p}' is unreadable ({e}); {todo}.") from None
        shape = (2, TAXEL_ROWS, TAXEL_COLS)
        if cal.baseline.shape != shape or cal.scale.shape != shape or not (cal.scale > 0).all():
            raise UserError(f"tactile calibration '{p}' does not hold two positive 7x4 maps; {todo}.")
        if cal.pads != pad_ids(cfg):
            raise UserError(f"tactile calibration '{p}' was recorded for pads {cal.pads}, not {pad_ids(cfg)}; {todo}.")
        return cal


def pad_ids(cfg: TactileConfig) -> dict[str, Any]:
    """The ports and finger ids of both pads, as a calibration file records them."""
    return {"left": [cfg.left_port, cfg.left_finger], "right": [cfg.right_port, cfg.right_finger]}


class TactilePads:
    """Left and right TSF-85 pads through pyrobotiqtactile; raw counts -> simulator units via a calibration.

    One RobotiqTactileSensor per serial port (a master hub carries both fingers). A read takes the
    newest decoded frame; a port that delivers no new packet for stale_after_s is a lost pad.
    """

    def __init__(self, cfg: TactileConfig, calibration: TactileCalibration | None = None):
        self.cfg = cfg
        self.calibration = calibration
        self.sensors: dict[str, Any] = {}
        self._seen: dict[str, tuple[int, float]] = {}  # port -> (packet count, time it last grew)

    def connect(self) -> "TactilePads":
        """Open each port, start autosend, wait for the first packet (bounded by connect_timeout_s)."""
        tactile = require("pyrobotiqtactile", "pyrobotiqtactile", "reading the TSF-85 tactile pads")
        require("serial", "pyserial", "reading the TSF-85 tactile pads")
        for port in dict.fromkeys([self.cfg.left_port, self.cfg.right_port]):
            sensor = tactile.RobotiqTactileSensor(port=port, timeout=self.cfg.read_timeout_s)
            try:
                sensor.connect()
                sensor.configure(update_period_ms=self.cfg.update_period_ms, synchronous=True)
            except Exception as e:  # serial.SerialException, OSError, pyrobotiqtactile errors
                raise HardwareError(f"tactile: cannot open the TSF-85 on {port} ({e}); check the USB cable, the port "
                                    f"in the robot config and its permissions (dialout group).") from None
            self.sensors[port] = sensor
            deadline = time.monotonic() + self.cfg.connect_timeout_s
            while sensor.parser.packet_count == 0:
                if time.monotonic() > deadline:
                    raise HardwareError(f"tactile: no data from the TSF-85 on {port} within "
                                        f"{self.cfg.connect_timeout_s:g} s; check the cable and the port.")
                sensor.read_frame(timeout=self.cfg.read_timeout_s)
            self._seen[port] = (sensor.parser.packet_count, time.monotonic())
        return self

    def read_raw(self) -> np.ndarray:
        """Raw static pressure counts [F, 7, 4] (left, right)."""
        frames = {}
        for port, sensor in self.sensors.items():
            try:
                frames[port] = sensor.read_frame(timeout=self.cfg.read_timeout_s).pressure
            except Exception as e:  # serial errors when the USB link drops
                raise HardwareError(f"tactile: lost the TSF-85 on {port} ({e}); check the USB cable and rerun.") from None
            count, since = self._seen[port]
            now = time.monotonic()
            if sensor.parser.packet_count > count:
                self._seen[port] = (sensor.parser.packet_count, now)
            elif now - since > self.cfg.stale_after_s:
                raise HardwareError(f"tactile: the TSF-85 on {port} sent nothing for {now - since:.2f} s; "
                                    f"check the USB cable and rerun.")
        pads = []
        for i, (port, finger) in enumerate(((self.cfg.left_port, self.cfg.left_finger),
                                            (self.cfg.right_port, self.cfg.right_finger))):
            m = frames[port][finger]  # [7, 4] as the sensor orders it
            m = m[::-1] if self.cfg.flip_rows[i] else m
            pads.append(m[:, ::-1] if self.cfg.flip_cols[i] else m)
        return np.stack(pads).astype(np.float32)  # [F, 7, 4]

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
