"""A small test-only companion that flies the simulated vehicle over MAVLink bytes.

It is deliberately simple and independent of the real autopilot link: heartbeats at 1 Hz,
SET_ATTITUDE_TARGET (type_mask 128) at 50 Hz with an altitude PID on the thrust (its hover guess is
deliberately wrong, the integrator finds the real one) and a proportional leveller on the rates.
It republishes what it hears as messages, so the run's trace digest covers the flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from actors import frames
from actors.autopilot import px4
from actors.messages import FlightControllerState, ImuSample, RateThrustSetpoint
from runtime import Actor, Output
from runtime.bytelink import ByteLink


@dataclass
class Plan:
    prestream_s: float = 1.0  # setpoints before asking for offboard; 0 asks at once
    climb_to_m: float = 2.0
    climb_rate_mps: float = 0.5
    hold_s: float = 6.5
    descend_rate_mps: float = 0.4
    stop_streaming_after_hold: bool = False  # then the flight controller's failsafe must land
    give_up_s: float = 60.0
    hover_guess: float = 0.37  # normalised thrust the script starts from (the truth is ~0.405)


@dataclass
class Log:
    acks: list[tuple[int, int, int]] = field(default_factory=list)  # (t, command, result)
    heartbeats: list[tuple[int, int, int]] = field(default_factory=list)  # (t, base_mode, custom_mode)
    altitude: list[tuple[int, float, float]] = field(default_factory=list)  # (t, z up, vz up)
    thrust: list[tuple[int, float]] = field(default_factory=list)  # (t, normalised)
    imu_up: list[tuple[int, float]] = field(default_factory=list)  # (t, specific force on FLU up)
    attitude: list[tuple[int, float, float, float]] = field(default_factory=list)
    phases: list[tuple[int, str]] = field(default_factory=list)
    refused: list[tuple[int, int]] = field(default_factory=list)  # (t, result) of refused offboard requests
    sys_status: list[tuple[int, float, int]] = field(default_factory=list)  # (t, volts, percent)


class ScriptedCompanion(Actor):
    fc_state = Output(FlightControllerState)
    imu = Output(ImuSample)
    setpoints = Output(RateThrustSetpoint)

    def __init__(
        self, name: str, link: ByteLink, plan: Plan | None = None, rate_hz: float = 50.0, on_done=None
    ) -> None:
        super().__init__(name)
        self.on_done = on_done  # called when the script ends (e.g. Graph.request_stop)
        self.link = link
        self.plan = plan or Plan()
        self.period_ns = int(1e9 / rate_hz)
        self.log = Log()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.mav.robust_parsing = True
        self.z = self.vz = 0.0
        self.roll = self.pitch = 0.0
        self.armed = False
        self.custom_mode = 0
        self.integral = 0.0

    # -- io -------------------------------------------------------------------------------
    def send(self, msg) -> None:
        self.link.write(msg.pack(self.mav))

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))

    async def poll(self) -> None:
        now = self.clock.now_ns()
        for msg in self.mav.parse_buffer(self.link.read_nowait()) or []:
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = msg.custom_mode
                self.log.heartbeats.append((now, msg.base_mode, msg.custom_mode))
            elif kind == "COMMAND_ACK":
                self.log.acks.append((now, msg.command, msg.result))
            elif kind == "LOCAL_POSITION_NED":
                self.z, self.vz = -msg.z, -msg.vz
                self.log.altitude.append((now, self.z, self.vz))
            elif kind == "ATTITUDE":
                self.roll, self.pitch = msg.roll, msg.pitch
                self.log.attitude.append((now, msg.roll, msg.pitch, msg.yaw))
            elif kind == "HIGHRES_IMU":
                acc = frames.frd_to_flu([msg.xacc, msg.yacc, msg.zacc])
                gyro = frames.frd_to_flu([msg.xgyro, msg.ygyro, msg.zgyro])
                self.log.imu_up.append((now, float(acc[2])))
                await self.imu.send(ImuSample(now, acc, gyro))
            elif kind == "SYS_STATUS":
                self.log.sys_status.append((now, msg.voltage_battery / 1000, msg.battery_remaining))
                mode = px4.mode_name(self.custom_mode)
                state = FlightControllerState(
                    now, self.armed, mode, msg.voltage_battery / 1000, msg.battery_remaining / 100
                )
                await self.fc_state.send(state)

    def last_ack(self, cmd: int) -> int | None:
        for _, c, r in reversed(self.log.acks):
            if c == cmd:
                return r
        return None

    async def setpoint(self, thrust: float, rates_frd=(0.0, 0.0, 0.0)) -> None:
        thrust = min(1.0, max(0.0, thrust))
        self.send(self.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], *rates_frd, thrust))
        self.log.thrust.append((self.clock.now_ns(), thrust))
        await self.setpoints.send(
            RateThrustSetpoint(self.clock.now_ns(), thrust, frames.frd_to_flu(rates_frd))
        )

    async def fly_to(self, z_sp: float, vz_sp: float, dt: float) -> None:
        """One step of the altitude PID and the leveller."""
        g, p = 9.81, self.plan
        err = z_sp - self.z
        self.integral = min(3.0, max(-3.0, self.integral + err * dt))
        acc = 3.0 * err + 3.0 * (vz_sp - self.vz) + 1.5 * self.integral
        tilt = max(0.5, math.cos(self.roll) * math.cos(self.pitch))
        thrust = p.hover_guess * (1.0 + acc / g) / tilt
        await self.setpoint(thrust, (-4.0 * self.roll, -4.0 * self.pitch, 0.0))

    def phase(self, name: str) -> None:
        self.log.phases.append((self.clock.now_ns(), name))

    # -- the script -----------------------------------------------------------------------------
    async def run(self) -> None:
        clock, p = self.clock, self.plan
        start = clock.now_ns()
        dt = self.period_ns / 1e9
        next_hb = start
        state = "prestream" if p.prestream_s > 0 else "ask_offboard"
        t_state = start
        z_sp = 0.0
        streaming = True
        self.phase(state)
        while clock.now_ns() - start < p.give_up_s * 1e9:
            now = clock.now_ns()
            await self.poll()
            if now >= next_hb:
                self.send(self.mav.heartbeat_encode(18, 8, 0, 0, mavlink.MAV_STATE_ACTIVE))
                next_hb += 1_000_000_000
            since = (now - t_state) / 1e9
            new = state
            if state == "prestream":
                if since >= (p.prestream_s if not self.log.refused else max(1.0, p.prestream_s)):
                    new = "ask_offboard"
            elif state == "ask_offboard":
                self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD)
                new = "wait_offboard"
            elif state == "wait_offboard":
                r = self.last_ack(mavlink.MAV_CMD_DO_SET_MODE)
                if r == mavlink.MAV_RESULT_ACCEPTED:
                    self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    new = "wait_arm"
                elif r is not None:  # refused: pre-stream, then ask again
                    self.log.refused.append((now, r))
                    self.log.acks = [a for a in self.log.acks if a[1] != mavlink.MAV_CMD_DO_SET_MODE]
                    new = "prestream"
            elif state == "wait_arm":
                if self.last_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_ACCEPTED:
                    new = "climb"
            elif state == "climb":
                z_sp = min(p.climb_to_m, z_sp + p.climb_rate_mps * dt)
                if z_sp >= p.climb_to_m and abs(self.z - p.climb_to_m) < 0.03 and abs(self.vz) < 0.05:
                    new = "hold"
            elif state == "hold":
                if since >= p.hold_s:
                    if p.stop_streaming_after_hold:
                        streaming = False
                        new = "silent"
                    else:
                        new = "descend"
            elif state == "descend":
                z_sp = max(-0.3, z_sp - p.descend_rate_mps * dt)
                if self.z < 0.02 and abs(self.vz) < 0.05:
                    new = "landed"
            elif state in ("landed", "silent") and not self.armed and since > 0.5:
                self.phase("done")
                if self.on_done is not None:
                    self.on_done()
                return
            if new != state:
                state, t_state = new, now
                self.phase(state)
            if streaming:
                if state in ("climb", "hold", "descend"):
                    vz_sp = {"climb": p.climb_rate_mps if z_sp < p.climb_to_m else 0.0, "hold": 0.0}.get(
                        state, -p.descend_rate_mps
                    )
                    await self.fly_to(z_sp, vz_sp, dt)
                else:
                    await self.setpoint(0.0)
            self.waiting = True
            try:
                await clock.sleep(self.period_ns)
            finally:
                self.waiting = False
        self.phase("gave up")


def window(samples, t0_ns: int, t1_ns: int, col: int = 1) -> np.ndarray:
    return np.array([s[col] for s in samples if t0_ns <= s[0] < t1_ns])
