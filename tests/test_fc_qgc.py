"""The simulated flight controller as a ground station (QGroundControl) sees it, in real MAVLink bytes.

QGC's connect sequence played with pymavlink; GLOBAL_POSITION_INT and HOME_POSITION checked against
the origin by pymap3d's inverse (geodetic to ENU); parameters that take effect (COM_OF_LOSS_T moves
the failsafe, COM_OBL_RC_ACT 4 lands at once); hostile PARAM_SET values refused; takeoff and land
flown under the sim clock; the flight manager's events arriving as STATUSTEXT with their severity.
"""

import asyncio
import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from actors.autopilot.actor import AutopilotLink
from actors.autopilot.protocol import AutopilotConfig, CompanionProtocol
from actors.flight_manager.actor import FlightManagerActor
from actors.messages import SEVERITIES, PilotText
from runtime import Actor, Graph, SimClock
from runtime.bytelink import MemoryLink
from sim.flight_controller import FcConfig, SimFlightController
from sim.quadrotor import Quadrotor
from sim.world import World

S = 1_000_000_000
ORIGIN = (47.3977, 8.5456, 488.0)  # lat, lon, alt: any point away from the default
NAMES = ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX", "BAT_LOW_THR", "MIS_TAKEOFF_ALT"]


def gcs_mav() -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
    mav.robust_parsing = True
    return mav


def exchange(fc, quad, frames_in, now_ns=0) -> list:
    """Feed frames, run one update and telemetry, return every message the FC sent."""
    for data in frames_in:
        fc.receive(data, now_ns)
    fc.update(now_ns, quad)
    fc.telemetry(now_ns, quad)
    return mavlink.MAVLink(None).parse_buffer(fc.take_output()) or []


def of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def test_qgc_connect_sequence():
    cfg = FcConfig(origin_lat_deg=ORIGIN[0], origin_lon_deg=ORIGIN[1], origin_alt_m=ORIGIN[2])
    fc = SimFlightController(config=cfg, rng=np.random.default_rng(0))
    quad = Quadrotor(position_m=(12.0, -7.0, 1.5), yaw_rad=0.3, ground_z_m=1.5)
    g = gcs_mav()
    first = exchange(fc, quad, [])  # booted: home is where it stands
    seq = [
        g.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4),
        g.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
        g.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 300, 0, 0, 0, 0, 0, 0),
        g.param_request_list_encode(1, 1),
        g.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
        g.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_FENCE),
        g.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_RALLY),
        g.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0),
        g.param_request_read_encode(1, 1, b"MPC_XY_VEL_MAX", -1),
        g.param_request_read_encode(1, 1, b"", 3),
        g.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1),
        g.param_request_read_encode(1, 1, b"", 99),
    ]
    msgs = exchange(fc, quad, [m.pack(g) for m in seq], 5_000_000)
    # every COMMAND_LONG answered, to the ground station
    acks = of(msgs, "COMMAND_ACK")
    assert [a.command for a in acks] == [512, 512, 512]
    assert acks[0].result == mavlink.MAV_RESULT_ACCEPTED and acks[2].result == mavlink.MAV_RESULT_ACCEPTED
    assert all(a.target_system == 255 and a.target_component == 190 for a in acks)
    assert of(msgs, "AUTOPILOT_VERSION")
    # the whole list, then the two reads (by name, by index); unknown ones unanswered
    values = of(msgs, "PARAM_VALUE")
    listed, reads = values[: len(NAMES)], values[len(NAMES) :]
    assert [v.param_id for v in listed] == NAMES
    assert [v.param_index for v in listed] == list(range(len(NAMES)))
    assert all(v.param_count == len(NAMES) and v.param_type == mavlink.MAV_PARAM_TYPE_REAL32 for v in values)
    assert [(v.param_id, v.param_index) for v in reads] == [("MPC_XY_VEL_MAX", 2), ("BAT_LOW_THR", 3)]
    assert listed[0].param_value == 1.0 and listed[4].param_value == 2.5
    # no mission, fence or rally points
    counts = of(msgs, "MISSION_COUNT")
    assert [(c.count, c.mission_type) for c in counts] == [(0, 0), (0, 1), (0, 2)]
    assert all(c.target_system == 255 and c.target_component == 190 for c in counts)
    # home, at boot and when asked: where the vehicle stands, on the map by the origin
    homes = of(first, "HOME_POSITION") + of(msgs, "HOME_POSITION")
    assert len(homes) == 2
    for h in homes:
        e, n, u = pymap3d.geodetic2enu(h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3, *ORIGIN)
        np.testing.assert_allclose([e, n, u], [12.0, -7.0, 1.5], atol=0.02)  # 1e-7 deg is about 1 cm
        np.testing.assert_allclose([h.x, h.y, h.z], [-7.0, 12.0, -1.5], atol=1e-5)  # local NED
    # the position stream: moved and climbed since, heading 0.3 rad from East = 72.8 deg from North
    quad.px, quad.py, quad.pz, quad.vx, quad.vz, quad.on_ground = 40.0, 25.0, 4.0, 1.2, 0.5, False
    pos = of(exchange(fc, quad, [], 400_000_000), "GLOBAL_POSITION_INT")
    assert len(pos) == 1
    p = pos[0]
    e, n, u = pymap3d.geodetic2enu(p.lat * 1e-7, p.lon * 1e-7, p.alt * 1e-3, *ORIGIN)
    np.testing.assert_allclose([e, n, u], [40.0, 25.0, 4.0], atol=0.02)
    assert p.relative_alt == 2500 and (p.vx, p.vy, p.vz) == (0, 120, -50)
    assert abs(p.hdg - (90 - math.degrees(0.3)) * 100) <= 1


def test_parameters_take_effect():
    """COM_OF_LOSS_T set to 3 s moves the offboard-loss failsafe from 1 s to 3 s after the last setpoint;
    COM_OBL_RC_ACT 4 lands at once instead of holding first."""

    def loss(params: dict[str, float]) -> tuple[float, str, list]:
        fc = SimFlightController(rng=np.random.default_rng(0))
        quad = Quadrotor()
        g = gcs_mav()
        sets = [g.param_set_encode(1, 1, k.encode(), v, 9).pack(g) for k, v in params.items()]
        echoed = of(exchange(fc, quad, sets), "PARAM_VALUE")
        t = 0
        for _ in range(20):  # 2 s of setpoints at 10 Hz, then offboard and arm
            t += S // 10
            exchange(
                fc, quad, [g.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.1).pack(g)], t
            )
        last = t
        exchange(fc, quad, [g.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(g),
                            g.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(g)], t)  # fmt: skip
        assert fc.mode == "offboard" and fc.armed
        while fc.mode == "offboard":
            t += 10_000_000
            exchange(fc, quad, [], t)
        return (t - last) / S, fc.mode, echoed

    dt, mode, _ = loss({})
    assert 1.0 < dt <= 1.01 and mode == "hold"
    dt, mode, echoed = loss({"COM_OF_LOSS_T": 3.0})
    assert [(e.param_id, e.param_value) for e in echoed] == [("COM_OF_LOSS_T", 3.0)]
    assert 3.0 < dt <= 3.01 and mode == "hold"
    dt, mode, _ = loss({"COM_OBL_RC_ACT": 4.0})
    assert 1.0 < dt <= 1.01 and mode == "land"


def test_hostile_param_values_are_refused():
    fc = SimFlightController(rng=np.random.default_rng(0))
    quad = Quadrotor()
    g = gcs_mav()
    hostile = [
        ("COM_OF_LOSS_T", math.nan, 9),
        ("COM_OF_LOSS_T", math.inf, 9),
        ("MPC_XY_VEL_MAX", -math.inf, 9),
        ("BAT_LOW_THR", 3e38, 9),
        ("BAT_LOW_THR", -0.2, 9),
        ("COM_OBL_RC_ACT", 6.0, 9),  # terminate: not flown here
        ("COM_OBL_RC_ACT", 4.5, 9),
        ("MIS_TAKEOFF_ALT", 5.0, mavlink.MAV_PARAM_TYPE_INT32),
    ]
    before = [fc.param[n] for n in NAMES]
    msgs = exchange(fc, quad, [g.param_set_encode(1, 1, n.encode(), v, t).pack(g) for n, v, t in hostile])
    assert [fc.param[n] for n in NAMES] == before
    assert fc.counters.params_refused == len(hostile)
    echoed = of(msgs, "PARAM_VALUE")  # each answered with the value kept
    assert [(e.param_id, e.param_value) for e in echoed] == [(n, fc.param[n]) for n, _, _ in hostile]
    texts = [t.text for t in of(msgs, "STATUSTEXT")]
    assert len(texts) == len(hostile) and all("refused" in t for t in texts), texts
    assert all(t.severity == mavlink.MAV_SEVERITY_WARNING for t in of(msgs, "STATUSTEXT"))
    # an unknown name is not answered; the controller goes on answering
    junk = exchange(fc, quad, [g.param_set_encode(1, 1, b"\xff\x00junk", 1.0, 9).pack(g)], 1)
    assert not of(junk, "PARAM_VALUE")
    ok = of(
        exchange(fc, quad, [g.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 5.0, 9).pack(g)], 2), "PARAM_VALUE"
    )
    assert [(e.param_id, e.param_value) for e in ok] == [("MPC_XY_VEL_MAX", 5.0)]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.tuples(
                st.just("set"), st.sampled_from(NAMES + ["X", ""]), st.floats(width=32), st.integers(0, 255)
            ),
            st.tuples(st.just("read"), st.binary(max_size=16), st.integers(-32768, 32767)),
            st.tuples(st.just("text"), st.binary(max_size=50), st.integers(0, 65535), st.integers(0, 255)),
            st.tuples(st.just("mission"), st.integers(0, 255)),
            st.tuples(
                st.just("cmd"),
                st.sampled_from([21, 22, 176, 400, 511, 512, 520]),
                st.lists(st.floats(width=32), min_size=7, max_size=7),
            ),
        ),
        max_size=12,
    )
)
def test_fuzzed_qgc_messages_never_break_it(ops):
    """Arbitrary values in the new messages: no exception, parameters stay finite and in their limits."""
    fc = SimFlightController(rng=np.random.default_rng(0))
    quad = Quadrotor()
    g = gcs_mav()
    frames_in = []
    for op in ops:
        if op[0] == "set":
            frames_in.append(g.param_set_encode(1, 1, op[1].encode(), op[2], op[3]).pack(g))
        elif op[0] == "read":
            frames_in.append(g.param_request_read_encode(1, 1, op[1], op[2]).pack(g))
        elif op[0] == "text":
            frames_in.append(g.statustext_encode(3, op[1], op[2], op[3]).pack(g))
        elif op[0] == "mission":
            frames_in.append(g.mission_request_list_encode(1, 1, op[1]).pack(g))
        else:
            frames_in.append(g.command_long_encode(1, 1, op[1], 0, *op[2]).pack(g))
    exchange(fc, quad, frames_in, S)
    exchange(fc, quad, [], 2 * S)
    for n in NAMES:
        assert not fc.param.check(n, fc.param[n])
    assert all(isinstance(t[3], str) for t in fc.pilot_texts)


class Gcs(Actor):
    """A ground station script over the link: tries a takeoff disarmed, arms, takes off, lands."""

    def __init__(self, name, link, on_done):
        super().__init__(name)
        self.link, self.on_done = link, on_done
        self.mav = gcs_mav()
        self.log: dict[str, list] = {"acks": [], "alt": [], "landed": [], "texts": [], "armed": []}

    def command(self, cmd, *p):
        p = list(p) + [math.nan] * (7 - len(p))
        self.link.write(self.mav.command_long_encode(1, 1, cmd, 0, *p).pack(self.mav))

    async def wait(self, seconds):
        end = self.clock.now_ns() + int(seconds * S)
        while self.clock.now_ns() < end:
            await self.clock.sleep(S // 20)
            t = self.clock.now_ns()
            for m in self.mav.parse_buffer(self.link.read_nowait()) or []:
                kind = m.get_type()
                if kind == "COMMAND_ACK":
                    self.log["acks"].append((m.command, m.result))
                elif kind == "GLOBAL_POSITION_INT":
                    self.log["alt"].append((t, m.relative_alt / 1000))
                elif kind == "EXTENDED_SYS_STATE":
                    self.log["landed"].append(m.landed_state)
                elif kind == "STATUSTEXT":
                    self.log["texts"].append((m.severity, m.text))
                elif kind == "HEARTBEAT":
                    self.log["armed"].append(bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))

    async def run(self):
        await self.wait(0.5)
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF)
        await self.wait(0.5)
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        await self.wait(0.5)
        self.t_takeoff = self.clock.now_ns()
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF)
        await self.wait(10.0)
        self.t_land = self.clock.now_ns()
        self.command(mavlink.MAV_CMD_NAV_LAND)
        await self.wait(10.0)
        self.on_done()


def test_takeoff_and_land_under_the_sim_clock():
    clock = SimClock()
    fc_end, gcs_end = MemoryLink.pair(clock, ("fc", "gcs"))
    g = Graph("qgc")
    world = g.add(World("world", fc_end))
    gcs = g.add(Gcs("gcs", gcs_end, g.request_stop))
    asyncio.run(g.run(clock, seed=0, duration_s=40.0))
    log = gcs.log
    assert log["acks"] == [(22, mavlink.MAV_RESULT_DENIED), (400, 0), (22, 0), (21, 0)]
    assert (mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed") in log["texts"]
    texts = [t for _, t in log["texts"]]
    assert texts.index("Takeoff to 2.5 m") < texts.index("Takeoff complete") < texts.index("mode land")
    assert texts[-1] == "disarmed after landing"
    alt = np.array([a for t, a in log["alt"] if gcs.t_takeoff + 6 * S < t < gcs.t_land])
    assert len(alt) > 10 and np.all(np.abs(alt - 2.5) < 0.05)  # climbed to MIS_TAKEOFF_ALT and holds
    climb = np.array([a for t, a in log["alt"] if gcs.t_takeoff < t < gcs.t_land])
    assert climb.max() < 2.5 + 0.2  # no overshoot to speak of
    landed = [s for i, s in enumerate(log["landed"]) if i == 0 or s != log["landed"][i - 1]]
    assert landed == [1, 3, 2, 4, 1], landed  # on ground, takeoff, in air, landing, on ground
    assert not log["armed"][-1] and not world.collided
    assert abs(log["alt"][-1][1]) < 0.05


def test_pilot_text_encoder_to_the_flight_controller():
    """The autopilot link's STATUSTEXT, short and chunked, decoded by the FC with its severity."""
    proto = CompanionProtocol(AutopilotConfig())
    fc = SimFlightController(rng=np.random.default_rng(0))
    long = "return: outside the geofence at [12.31, -4.02, 3.5] after 41 s of mission"
    exact = "x" * 100  # two whole chunks: an empty third one ends it
    for i, (text, sev) in enumerate([("mission: at mission height", "info"), (long, "warning"),
                                     (exact, "critical"), ("é" * 30, "notice")]):  # fmt: skip
        fc.receive(proto.status_text(PilotText(i, text, sev)), i)
    got = [(sev, text) for _, _, sev, text in fc.pilot_texts]
    assert got[:3] == [(6, "mission: at mission height"), (4, long), (2, exact)]
    assert got[3][0] == 5 and len(got) == 4
    assert all(comp == 191 for _, comp, _, _ in fc.pilot_texts)
    with pytest.raises(ValueError, match="severity"):
        proto.status_text(PilotText(0, "x", "loud"))
    assert SEVERITIES.index("debug") == mavlink.MAV_SEVERITY_DEBUG
    assert SEVERITIES.index("emergency") == mavlink.MAV_SEVERITY_EMERGENCY


def test_flight_manager_events_reach_the_flight_controller():
    """Real actors over the in-memory link: the flight manager's preflight warning and a failsafe noted
    on the ground arrive at the simulated flight controller as STATUSTEXT, warning severity."""
    clock = SimClock()
    fc_end, comp_end = MemoryLink.pair(clock, ("fc", "companion"))
    g = Graph("texts")
    world = g.add(World("world", fc_end))
    g.add(AutopilotLink("autopilot", AutopilotConfig(url="memory"), comp_end))
    manager = g.add(FlightManagerActor("manager", [[5.0, 0.0, 2.0]], 2.0))
    g.connect("manager.pilot_text", "autopilot.pilot_text", policy="drop_oldest", capacity=16)
    g.connect("manager.request", "autopilot.request", policy="block", capacity=8)
    g.connect("autopilot.state", "manager.fc_state", policy="drop_oldest", capacity=16, feedback=True)
    manager.failsafe("estimate stale")
    asyncio.run(g.run(clock, seed=0, duration_s=2.0))
    got = [(sev, text) for _, comp, sev, text in world.fc.pilot_texts if comp == 191]
    assert (mavlink.MAV_SEVERITY_WARNING, "estimate stale (in preflight)") in got, got
    assert any(sev == mavlink.MAV_SEVERITY_WARNING and text.startswith("waiting: no state estimate")
               for sev, text in got), got  # fmt: skip
