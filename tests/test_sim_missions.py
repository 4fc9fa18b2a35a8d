"""Missions, fences, rally points, RTL, reposition and orbit, parameters and ground-station
telemetry of the simulator, through pymavlink (its mission helpers and mavwp).

The simulator is stepped by the test (``Stepped``), so every duration here is vehicle time; the
mission protocol's own retry timeouts are wall-clock time (a property of the link).
"""

import math

import numpy as np
import pytest
from pymavlink import mavwp
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator
from sitl_sim import fence
from sitl_sim.mavlink.mission import RETRIES

from sim_helpers import Stepped

MISSION, FENCE, RALLY = 0, 1, 2


QGC_WPL = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1
1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t3.0\t1
2\t0\t3\t16\t1.5\t0.3\t0\t0\t47.3977870\t8.5455940\t3.0\t1
3\t0\t3\t16\t0\t0.3\t0\t90\t47.3977870\t8.5456600\t2.5\t1
4\t0\t3\t20\t0\t0\t0\t0\t0\t0\t0\t1
"""


def test_mavwp_upload_download_clear_round_trip(stepped, tmp_path):
    """A QGC WPL file through pymavlink's mavwp loader: the vehicle asks with MISSION_REQUEST_INT,
    takes the loader's legacy MISSION_ITEMs, acknowledges, and gives back the same items — as
    MISSION_ITEM_INT and, to a legacy MISSION_REQUEST, as MISSION_ITEM."""
    c = stepped()
    path = tmp_path / "mission.txt"
    path.write_text(QGC_WPL)
    wp = mavwp.MAVWPLoader(target_system=1, target_component=1)
    assert wp.load(str(path)) == 5
    c.drain()
    c.m.waypoint_count_send(wp.count())
    kinds = []
    while True:
        msg = c.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        assert msg is not None
        if msg.get_type() == "MISSION_ACK":
            break
        kinds.append(msg.get_type())
        c.m.mav.send(wp.wp(msg.seq))
    assert msg.type == mavlink.MAV_MISSION_ACCEPTED and msg.mission_type == MISSION
    assert kinds[0] == "MISSION_REQUEST_INT" and set(kinds[1:]) == {"MISSION_REQUEST"} and len(kinds) == 5
    back = c.download()
    assert [b.command for b in back] == [wp.wp(k).command for k in range(5)]
    for k, b in enumerate(back):
        w = wp.wp(k)
        assert (b.frame, b.param1, b.param2, b.param4, b.z) == pytest.approx((w.frame, w.param1, w.param2,
                                                                            w.param4, w.z))
        sent = [float(np.float32(v)) for v in (w.x, w.y)]           # MISSION_ITEM carries float32 degrees
        assert (b.x, b.y) == (round(sent[0] * 1e7), round(sent[1] * 1e7))
    c.m.waypoint_request_send(2)                                       # legacy download request
    legacy = c.recv("MISSION_ITEM", lambda it: it.seq == 2)
    assert legacy.x == pytest.approx(47.397787, abs=1e-5) and legacy.y == pytest.approx(8.545594, abs=1e-5)
    c.drain()
    c.m.waypoint_clear_all_send()
    assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    assert c.download() == []


def test_every_plan_type_is_listed_and_fence_and_rally_round_trip(stepped):
    c = stepped()
    for t in (MISSION, FENCE, RALLY):                                  # QGroundControl's plan sync
        assert c.download(t) == []
    circle = c.item(0, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0.0, 0.0, p=(6.0, 0, 0, 0), mission_type=FENCE)
    square = [c.item(k + 1, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, e, n, p=(4, 0, 0, 0),
                     mission_type=FENCE) for k, (e, n) in enumerate([(2, 2), (3, 2), (3, 3), (2, 3)])]
    assert c.upload([circle] + square, FENCE)[0] == mavlink.MAV_MISSION_ACCEPTED
    rally = [c.item(0, mavlink.MAV_CMD_NAV_RALLY_POINT, 4.0, -1.0, alt=3.0, mission_type=RALLY)]
    assert c.upload(rally, RALLY)[0] == mavlink.MAV_MISSION_ACCEPTED
    assert [i.command for i in c.download(FENCE)] == [mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION] + \
        [mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION] * 4
    assert [(i.x, i.y) for i in c.download(RALLY)] == [(rally[0].x, rally[0].y)]
    assert c.download(MISSION) == []                                   # types are kept apart
    zones = c.sim.autopilot.zones[0]
    assert zones.allows((0.0, 0.0), False) and not zones.allows((2.5, 2.5), False)
    assert not zones.allows((6.5, 0.0), False)
    assert np.allclose(c.sim.autopilot.nav.rally[0][0], [4.0, -1.0, 3.0], atol=0.01)
    c.drain()
    c.m.mav.mission_clear_all_send(1, 1, mavlink.MAV_MISSION_TYPE_ALL)
    assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    assert c.download(FENCE) == [] and c.download(RALLY) == [] and not c.sim.autopilot.zones[0]


def test_bad_uploads_are_refused_and_leave_the_plan(stepped):
    c = stepped()
    good = [c.item(0, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 3.0, 2.0)]
    assert c.upload(good)[0] == mavlink.MAV_MISSION_ACCEPTED
    jump = [c.item(0, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 1.0, 2.0), c.item(1, mavlink.MAV_CMD_DO_JUMP, p=(0, 3, 0, 0))]
    assert c.upload(jump)[0] == mavlink.MAV_MISSION_UNSUPPORTED
    local = [c.item(0, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 1.0, 2.0, frame=mavlink.MAV_FRAME_LOCAL_NED)]
    assert c.upload(local)[0] == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    open_polygon = [c.item(k, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, e, 0.0, p=(4, 0, 0, 0),
                           mission_type=FENCE) for k, e in enumerate([0, 1, 2])]
    assert c.upload(open_polygon, FENCE)[0] == mavlink.MAV_MISSION_INVALID_PARAM1
    assert [(i.x, i.y) for i in c.download()] == [(good[0].x, good[0].y)]
    c.drain()
    c.m.mav.mission_count_send(1, 1, 3, 7)                             # no such mission type
    assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED


def test_upload_re_requests_out_of_order_items_and_gives_up_on_silence(stepped):
    c = stepped()
    items = [c.item(k, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, float(k), 2.0) for k in range(3)]
    c.drain()
    c.m.mav.mission_count_send(1, 1, 3, MISSION)
    assert c.recv("MISSION_REQUEST_INT").seq == 0
    c.m.mav.send(items[0])
    assert c.recv("MISSION_REQUEST_INT").seq == 1
    c.m.mav.send(items[2])                                             # out of sequence: dropped
    assert c.recv("MISSION_REQUEST_INT").seq == 1
    # Now say nothing: the request comes again RETRIES times, then the upload is cancelled.
    seen, ack = [], None
    for _ in range(4000):
        msg = c.recv(["MISSION_REQUEST_INT", "MISSION_ACK", "STATUSTEXT"], within=0.05)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            ack = msg
            break
        if msg.get_type() == "MISSION_REQUEST_INT":
            seen.append(msg.seq)
    assert ack is not None and ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert seen == [1] * RETRIES
    assert c.download() == []                                          # nothing half-written


def _fly_mission(c, items, start):
    """Upload, start, step until the mission is done; returns (track, [(seq reached, track index)])."""
    assert c.upload(items)[0] == mavlink.MAV_MISSION_ACCEPTED
    start()
    track, reached = [], []
    for _ in range(1500):
        c.step(0.05)
        rot = c.sim.physics.rot[0]
        track.append(np.append(c.sim.physics.pos[0], math.atan2(rot[1, 0], rot[0, 0])))   # x, y, z, ENU yaw
        while (r := c.m.recv_match(type="MISSION_ITEM_REACHED", blocking=False)) is not None:
            reached.append((r.seq, len(track) - 1))
        if not c.sim.state()["armed"][0]:
            break
    return np.array(track), reached


@pytest.mark.parametrize("autopilot", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
def test_a_mission_takes_off_reaches_each_waypoint_and_lands(stepped, autopilot):
    c = stepped(autopilot=autopilot)
    wps = [(0.0, 4.0, 3.0), (3.0, 4.0, 2.5)]
    items = [c.item(0, mavlink.MAV_CMD_NAV_TAKEOFF, alt=3.0),      # ArduPilot: item 0 is home, not flown
             c.item(1, mavlink.MAV_CMD_NAV_TAKEOFF, alt=3.0),
             c.item(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, p=(1, 1.5, -1, 0), frame=mavlink.MAV_FRAME_MISSION),
             *[c.item(3 + k, mavlink.MAV_CMD_NAV_WAYPOINT, e, n, a, p=(1.0, 0.2, 0, yaw))
               for k, ((e, n, a), yaw) in enumerate(zip(wps, [math.nan, 90.0]))],
             c.item(5, mavlink.MAV_CMD_NAV_LAND, 3.0, 5.0)]
    assert c.sim.autopilot.arm(0, c.sim.physics.pos) == mavlink.MAV_RESULT_ACCEPTED

    def start():
        assert c.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == mavlink.MAV_RESULT_ACCEPTED
        assert c.sim.state()["mode"][0] == ("AUTO" if autopilot == "ardupilot" else "AUTO.MISSION")

    track, reached = _fly_mission(c, items, start)
    for e, n, a in wps:
        assert np.linalg.norm(track[:, :3] - [e, n, a], axis=1).min() < 0.3   # the 0.2 m radius, + one tick
    first = 1 if autopilot == "ardupilot" else 0
    assert [seq for seq, _ in reached] == list(range(first, 6))
    at_last = dict(reached)[4] + 16                               # 0.8 s into its 1 s hold
    assert abs(track[at_last, 3]) < 0.05                          # param4 90° (NED heading): facing east
    hor = np.hypot(*np.diff(track[:, :2], axis=0).T) / 0.05
    assert hor.max() < 1.5 + 0.2                                         # DO_CHANGE_SPEED 1.5 m/s
    assert np.hypot(*(track[-1, :2] - [3.0, 5.0])) < 0.3 and c.sim.state()["landed"][0]
    cur = c.recv("MISSION_CURRENT", within=2.0)
    assert cur.mission_state == mavlink.MISSION_STATE_COMPLETE and cur.seq == 5


def test_mission_mode_needs_a_mission_and_set_current_is_checked(stepped):
    c = stepped()
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4) == mavlink.MAV_RESULT_DENIED   # PX4: no mission
    text = c.recv("STATUSTEXT", lambda t: "mission" in t.text.lower())
    assert text is not None
    items = [c.item(k, mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, float(k), 2.0) for k in range(3)]
    assert c.upload(items)[0] == mavlink.MAV_MISSION_ACCEPTED
    c.drain()
    c.m.waypoint_set_current_send(2)
    assert c.recv("MISSION_CURRENT", lambda m: m.seq == 2) is not None
    c.drain()
    c.m.waypoint_set_current_send(9)
    assert c.recv("STATUSTEXT", lambda t: "no item 9" in t.text) is not None
    assert c.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 7) == mavlink.MAV_RESULT_DENIED
    assert c.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c.sim.autopilot.nav.state(0)[:2] == (1, 3)


@pytest.mark.parametrize("autopilot,params,expected", [
    ("px4", {"RTL_RETURN_ALT": 4.0}, 4.0),                 # cone 45° at 6 m would allow 6 m
    pytest.param("px4", {"RTL_RETURN_ALT": 30.0}, 6.0, marks=pytest.mark.slow),   # the cone: 6 m / tan 45°
    pytest.param("ardupilot", {"RTL_ALT": 450.0, "RTL_LOIT_TIME": 1000.0}, 4.5, marks=pytest.mark.slow),
])
def test_rtl_climbs_to_its_return_altitude_returns_home_and_lands(stepped, autopilot, params, expected):
    c = stepped(autopilot=autopilot, params=params)
    c.take_off(2.0)
    lat, lon = c.latlon(0.0, 6.0)
    home_amsl = c.origin.alt
    if autopilot == "ardupilot":        # ArduPilot reads a relative frame as relative to home
        r = c.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, 2.0,
                      frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=int(lat * 1e7), y=int(lon * 1e7))
    else:                               # PX4 reads param7 as AMSL (MAVSDK's goto_location)
        r = c.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, home_amsl + 2.0,
                      frame=mavlink.MAV_FRAME_GLOBAL_INT, x=int(lat * 1e7), y=int(lon * 1e7))
    assert r == mavlink.MAV_RESULT_ACCEPTED
    c.step(8.0)
    assert np.allclose(c.sim.physics.pos[0], [0.0, 6.0, 2.0], atol=0.1)
    assert c.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_ACCEPTED
    assert c.sim.state()["mode"][0] == ("RTL" if autopilot == "ardupilot" else "AUTO.RTL")
    track = []
    for _ in range(1000):
        c.step(0.05)
        track.append(c.sim.physics.pos[0].copy())
        if not c.sim.state()["armed"][0]:
            break
    track = np.array(track)
    top = track[:, 2].max()
    assert expected - 0.15 < top < expected + 0.3
    k = int(np.argmax(track[:, 2] > expected - 0.15))
    assert np.hypot(*(track[k, :2] - [0.0, 6.0])) < 0.3            # it climbed before it left
    assert np.hypot(*track[-1, :2]) < 0.15 and c.sim.state()["landed"][0]


@pytest.mark.slow
def test_rtl_goes_to_the_closest_rally_point(stepped):
    c = stepped()
    rally = [c.item(0, mavlink.MAV_CMD_NAV_RALLY_POINT, 5.0, 5.0, alt=3.0, mission_type=RALLY)]
    assert c.upload(rally, RALLY)[0] == mavlink.MAV_MISSION_ACCEPTED
    c.take_off(2.0)
    ap = c.sim.autopilot
    assert ap.reposition(0, np.array([4.0, 4.0, 2.0]), math.nan, math.nan, True, c.sim.physics.pos) == 0
    c.step(8.0)
    assert ap.return_to_launch(0, c.sim.physics.pos) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(800):
        c.step(0.05)
        if not c.sim.state()["armed"][0]:
            break
    assert np.hypot(*(c.sim.physics.pos[0, :2] - [5.0, 5.0])) < 0.15 and c.sim.state()["landed"][0]


def test_orbit_circles_its_centre_for_the_angle_asked_then_holds(stepped):
    c = stepped()
    c.take_off(2.0)
    lat, lon = c.latlon(0.0, 3.0)
    r = c.command(mavlink.MAV_CMD_DO_ORBIT, 1.0, 1.0, 0, 2 * math.pi, 0, 0, c.origin.alt + 2.0,
                  frame=mavlink.MAV_FRAME_GLOBAL_INT, x=int(lat * 1e7), y=int(lon * 1e7))
    assert r == mavlink.MAV_RESULT_ACCEPTED and c.sim.state()["mode"][0] == "ORBIT"
    radii, facing, t0 = [], [], c.sim.time
    while c.sim.state()["mode"][0] == "ORBIT" and c.sim.time - t0 < 20:
        c.step(0.05)
        p, rot = c.sim.physics.pos[0], c.sim.physics.rot[0]
        if c.sim.time - t0 > 3.0:                                    # on the circle by now
            radii.append(np.hypot(p[0], p[1] - 3.0))
            to_centre = math.atan2(3.0 - p[1], -p[0])
            facing.append(abs((math.atan2(rot[1, 0], rot[0, 0]) - to_centre + math.pi) % (2 * math.pi) - math.pi))
    assert abs(np.median(radii) - 1.0) < 0.1 and max(radii) < 1.3
    # Yaw behaviour 0, front to the centre: behind by yaw rate / MC_YAW_P (1 / 2.8 rad), no feed-forward.
    assert np.median(facing) < 0.45
    assert c.sim.state()["mode"][0] == "AUTO.LOITER"                 # one turn, then Hold
    assert c.sim.time - t0 < 2 * math.pi / 1.0 + 4.0                 # one turn at 1 m/s, not more
    ardu = Stepped(autopilot="ardupilot")
    try:
        assert ardu.command(mavlink.MAV_CMD_DO_ORBIT, 2.0, 1.0, 0, 0) == mavlink.MAV_RESULT_UNSUPPORTED
    finally:
        ardu.close()


@pytest.mark.slow
def test_an_uploaded_fence_circle_sends_the_drone_home(stepped):
    """PX4 GF_ACTION 3 (Return) on a 4 m inclusion circle, flown out of in OFFBOARD."""
    c = stepped(params={"GF_ACTION": 3.0})
    zone = [c.item(0, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0.0, 0.0, p=(4.0, 0, 0, 0), mission_type=FENCE)]
    assert c.upload(zone, FENCE)[0] == mavlink.MAV_MISSION_ACCEPTED
    c.take_off(2.0)
    ap = c.sim.autopilot
    ap.setpoint(0, (np.nan,) * 3, (1.0, 0.0, 0.0), (np.nan,) * 3, None)
    assert ap.set_mode(0, ap.modes.encode(5), c.sim.physics.pos) == mavlink.MAV_RESULT_ACCEPTED
    c.drain()
    far = 0.0
    for _ in range(400):
        if c.sim.state()["mode"][0] == "OFFBOARD":
            ap.setpoint(0, (np.nan,) * 3, (1.0, 0.0, 0.0), (np.nan,) * 3, None)
        c.step(0.05)
        far = max(far, np.hypot(*c.sim.physics.pos[0, :2]))
        if not c.sim.state()["armed"][0]:
            break
    assert ap.fence_breaches[0] == 1 and 4.0 < far < 5.0
    texts = []
    while (t := c.m.recv_match(type="STATUSTEXT", blocking=False)) is not None:
        texts.append(t.text)
    assert "Geofence breach: AUTO.RTL" in texts and "Flight mode AUTO.RTL" in texts
    assert np.hypot(*c.sim.physics.pos[0, :2]) < 0.15 and c.sim.state()["landed"][0]


def test_fence_zones_union_for_px4_intersection_for_ardupilot():
    c5004, c5003 = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
    v5001 = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    zones = fence.zones_from_items([(c5004, 2.0, 0.0, 0.0), (c5004, 2.0, 3.0, 0.0), (c5003, 0.5, 3.0, 0.0)])
    assert zones.allows((0.0, 0.0), False) and not zones.allows((0.0, 0.0), True)
    assert zones.allows((1.5, 0.0), True) and not zones.allows((3.0, 0.2), False)
    tri = fence.zones_from_items([(v5001, 3, 0.0, 0.0), (v5001, 3, 4.0, 0.0), (v5001, 3, 0.0, 4.0)])
    assert tri.allows((1.0, 1.0), False) and not tri.allows((3.0, 3.0), False)
    with pytest.raises(ValueError):
        fence.zones_from_items([(v5001, 3, 0.0, 0.0), (v5001, 4, 4.0, 0.0), (v5001, 3, 0.0, 4.0)])


def test_every_parameter_request_is_answered(stepped):
    """PX4 (mavlink_parameters.cpp) and ArduPilot 4.7 answer an unknown name or index with
    PARAM_ERROR; a value the vehicle refuses gets PARAM_ERROR and the value it kept."""
    c = stepped()
    c.drain()
    c.m.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    err = c.recv("PARAM_ERROR", within=1.0)
    assert err.param_id == "NO_SUCH_PARAM" and err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert (err.target_system, err.target_component) == (255, 0)
    c.m.mav.param_request_read_send(1, 1, b"", 5000)
    err = c.recv("PARAM_ERROR", within=1.0)
    assert err.param_index == 5000 and err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    c.m.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv("PARAM_ERROR", within=1.0).error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    c.m.mav.param_set_send(1, 1, b"RTL_RETURN_ALT", math.inf, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv("PARAM_ERROR", within=1.0).error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert c.recv("PARAM_VALUE", lambda v: v.param_id == "RTL_RETURN_ALT", within=1.0).param_value == 60.0


def test_integer_parameters_travel_as_each_autopilot_encodes_them(stepped):
    """Integer parameters have their own MAVLink type, as on the real autopilots: PX4 puts the
    integer's bytes into PARAM_VALUE's float field (PARAM_ENCODE_BYTEWISE), ArduPilot the value
    cast to float (PARAM_ENCODE_C_CAST); AUTOPILOT_VERSION says which. A PARAM_SET with the
    integer type is read the same way; one with REAL32 (pymavlink scripts, MAVProxy) as the number."""
    import struct

    def as_int(value):
        return struct.unpack("<i", struct.pack("<f", value))[0]

    def as_float(number):
        return struct.unpack("<f", struct.pack("<i", number))[0]

    def value(c, name):
        c.drain()
        c.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        return c.recv("PARAM_VALUE", lambda v: v.param_id == name, within=1.0)

    def capabilities(c):
        c.drain()
        c.m.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        return c.recv("AUTOPILOT_VERSION", within=1.0).capabilities

    px4 = stepped()
    gf = value(px4, "GF_ACTION")
    assert gf.param_type == mavlink.MAV_PARAM_TYPE_INT32 and as_int(gf.param_value) == 2
    assert value(px4, "MIS_TAKEOFF_ALT").param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert capabilities(px4) & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    px4.m.mav.param_set_send(1, 1, b"GF_ACTION", as_float(3), mavlink.MAV_PARAM_TYPE_INT32)
    echo = px4.recv("PARAM_VALUE", lambda v: v.param_id == "GF_ACTION", within=1.0)
    assert as_int(echo.param_value) == 3 and px4.sim.params["GF_ACTION"] == 3
    px4.m.mav.param_set_send(1, 1, b"GF_ACTION", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert px4.recv("PARAM_VALUE", lambda v: v.param_id == "GF_ACTION", within=1.0) is not None
    assert px4.sim.params["GF_ACTION"] == 5

    ap = stepped(autopilot="ardupilot")
    rtl = value(ap, "RTL_ALT")
    assert rtl.param_type == mavlink.MAV_PARAM_TYPE_INT32 and rtl.param_value == 1500.0
    assert value(ap, "FENCE_ACTION").param_type == mavlink.MAV_PARAM_TYPE_INT8
    assert value(ap, "GUID_TIMEOUT").param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert capabilities(ap) & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    ap.m.mav.param_set_send(1, 1, b"RTL_ALT", 2000.0, mavlink.MAV_PARAM_TYPE_INT32)
    assert ap.recv("PARAM_VALUE", lambda v: v.param_id == "RTL_ALT", within=1.0).param_value == 2000.0
    ap.m.mav.param_set_send(1, 1, b"FENCE_ACTION", 300.0, mavlink.MAV_PARAM_TYPE_INT8)   # beyond an int8
    assert ap.recv("PARAM_ERROR", within=1.0).error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert ap.sim.params["FENCE_ACTION"] == 1.0


def test_ardupilot_refuses_to_arm_before_its_ekf_has_a_position(stepped):
    """As ArduCopter SITL after boot: lat/lon 0 and no 3D fix, GUIDED accepted, arming FAILED
    with "Arm: Need Position Estimate" (CRITICAL) until the estimator has a position."""
    c = stepped(autopilot="ardupilot", ekf_delay_s=3.0, booted=False)
    gpi = c.recv("GLOBAL_POSITION_INT", within=1.0)
    assert (gpi.lat, gpi.lon) == (0, 0)
    assert c.recv("GPS_RAW_INT", within=1.0).fix_type == mavlink.GPS_FIX_TYPE_NO_FIX
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == mavlink.MAV_RESULT_ACCEPTED   # GUIDED
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
    text = c.recv("STATUSTEXT", within=1.0)
    assert text.text == "Arm: Need Position Estimate" and text.severity == mavlink.MAV_SEVERITY_CRITICAL
    c.step(3.0)
    c.drain()
    gpi = c.recv("GLOBAL_POSITION_INT", within=1.0)
    assert gpi.lat != 0 and gpi.lon != 0
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    with pytest.raises(ValueError, match="ekf_delay_s"):
        Simulator(num_drones=1, speedup=0, ekf_delay_s=-1.0)


def test_statustext_on_mode_changes_and_failsafes(stepped):
    c = stepped()
    c.take_off(2.0)
    c.drain()
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3) == mavlink.MAV_RESULT_ACCEPTED   # Hold again: no text
    c.m.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0,
                                               0.5, 0, 0, 0, 0, 0, 0, 0)
    c.step(0.1)
    assert c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_ACCEPTED
    texts = []
    for _ in range(3):
        t = c.recv("STATUSTEXT", within=3.0)                             # no more setpoints: failsafe
        texts.append((t.severity, t.text))
    assert texts == [(mavlink.MAV_SEVERITY_INFO, "Flight mode OFFBOARD"),
                     (mavlink.MAV_SEVERITY_WARNING, "Failsafe: no offboard setpoint for 1 s, Hold"),
                     (mavlink.MAV_SEVERITY_INFO, "Flight mode AUTO.LOITER")]


def test_ground_station_telemetry_and_capabilities(stepped):
    c = stepped()
    c.take_off(2.0)
    c.drain()
    hud = c.recv("VFR_HUD")
    alt = c.recv("ALTITUDE")
    assert hud.alt == pytest.approx(c.origin.alt + 2.0, abs=0.2) and hud.heading == 0 and 20 < hud.throttle < 80
    assert alt.altitude_relative == pytest.approx(2.0, abs=0.1) and alt.altitude_local == pytest.approx(2.0, abs=0.1)
    assert alt.altitude_amsl == pytest.approx(hud.alt, abs=0.1)
    assert c.recv("MISSION_CURRENT").mission_state == mavlink.MISSION_STATE_NO_MISSION
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    caps = c.recv("AUTOPILOT_VERSION").capabilities
    for bit in ("MISSION_INT", "MISSION_FLOAT", "MISSION_FENCE", "MISSION_RALLY", "COMMAND_INT",
                "SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "PARAM_FLOAT", "MAVLINK2"):
        assert caps & getattr(mavlink, "MAV_PROTOCOL_CAPABILITY_" + bit), bit
    for bit in ("FTP", "SET_POSITION_TARGET_GLOBAL_INT", "TERRAIN", "FLIGHT_TERMINATION"):
        assert not caps & getattr(mavlink, "MAV_PROTOCOL_CAPABILITY_" + bit), bit
