"""The MAVLink mission protocol of every drone, for flight plans, geofences and rally points.

Follows https://mavlink.io/en/services/mission.html (the vehicle's side):

* Upload: MISSION_COUNT → the vehicle asks for each item in order with MISSION_REQUEST_INT
  (MISSION_REQUEST once the client has sent a legacy MISSION_ITEM) and takes MISSION_ITEM_INT or
  MISSION_ITEM; an item out of sequence is dropped and the expected one asked for again; an item
  the vehicle cannot fly ends the upload with MISSION_ACK and the error (UNSUPPORTED,
  UNSUPPORTED_FRAME, INVALID_PARAM…), leaving the stored plan as it was; the last item is
  answered with MISSION_ACK ACCEPTED and replaces the plan at once (atomic). A request not
  answered within 250 ms is sent again, 5 times at most, then the upload is cancelled
  (MISSION_ACK OPERATION_CANCELLED and a STATUSTEXT). These timeouts are wall-clock time: they
  belong to the link, whatever the simulator's speed-up. MISSION_COUNT 0 clears the plan.
* Download: MISSION_REQUEST_LIST → MISSION_COUNT; each MISSION_REQUEST_INT / MISSION_REQUEST is
  answered with the stored item (as MISSION_ITEM_INT / MISSION_ITEM); the client's MISSION_ACK
  ends it. Downloads keep no state: any stored item can be asked for at any time.
* MISSION_CLEAR_ALL (one type, or MAV_MISSION_TYPE_ALL) → MISSION_ACK ACCEPTED.
* MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT → MISSION_CURRENT, or a STATUSTEXT if
  there is no such item. MISSION_CURRENT is also streamed; MISSION_ITEM_REACHED is sent as the
  vehicle flies (``sitl_sim.navigator``).

Plans are kept per drone and type as the items came (:class:`Item`); what the navigator and the
fence need is converted to world ENU metres when an upload completes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .. import fence, frames
from ..navigator import MISSION_COMMANDS, POSITIONS, NavItem

MISSION, FENCE, RALLY = (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                         mavlink.MAV_MISSION_TYPE_RALLY)
TYPES = (MISSION, FENCE, RALLY)
NAMES = {MISSION: "mission", FENCE: "fence", RALLY: "rally"}
COMMANDS = {MISSION: MISSION_COMMANDS,
            FENCE: fence.ZONE_ITEMS | {mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT},
            RALLY: {mavlink.MAV_CMD_NAV_RALLY_POINT}}
AMSL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}
RELATIVE_FRAMES = {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
TERRAIN_FRAMES = {mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
GLOBAL_FRAMES = AMSL_FRAMES | RELATIVE_FRAMES | TERRAIN_FRAMES
FRAMES = GLOBAL_FRAMES | {mavlink.MAV_FRAME_MISSION}
MAX_ITEMS = 1000           # per plan; a larger MISSION_COUNT gets MAV_MISSION_NO_SPACE
ITEM_TIMEOUT_S = 0.25      # the spec's timeout for mission items
RETRIES = 5                # the spec's maximum retries


@dataclass(frozen=True)
class Item:
    """One plan item as MISSION_ITEM_INT carries it: x, y in degE7 for global frames."""

    frame: int
    command: int
    autocontinue: int
    params: tuple               # param1..4
    x: int
    y: int
    z: float

    @classmethod
    def from_message(cls, msg) -> "Item":
        """From MISSION_ITEM_INT, or a legacy MISSION_ITEM (x, y in degrees for global frames)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1.0
            x = int(round(x * scale)) if math.isfinite(x) else 0
            y = int(round(y * scale)) if math.isfinite(y) else 0
        return cls(int(msg.frame), int(msg.command), int(msg.autocontinue),
                   (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)),
                   int(x), int(y), float(msg.z))

    def message(self, seq: int, target: tuple, mission_type: int, current: bool, legacy: bool):
        p = self.params
        if legacy:
            scale = 1e-7 if self.frame in GLOBAL_FRAMES else 1.0
            return mavlink.MAVLink_mission_item_message(
                target[0], target[1], seq, self.frame, self.command, int(current), self.autocontinue, *p,
                self.x * scale, self.y * scale, self.z, mission_type)
        return mavlink.MAVLink_mission_item_int_message(
            target[0], target[1], seq, self.frame, self.command, int(current), self.autocontinue, *p,
            self.x, self.y, self.z, mission_type)

    def check(self, mission_type: int) -> int:
        """MAV_MISSION_ACCEPTED, or why the vehicle cannot take this item."""
        if self.command not in COMMANDS[mission_type]:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if self.frame not in FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if self.frame in GLOBAL_FRAMES:
            if abs(self.x) > 90 * 10 ** 7:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            if abs(self.y) > 180 * 10 ** 7:
                return mavlink.MAV_MISSION_INVALID_PARAM6_Y
        return mavlink.MAV_MISSION_ACCEPTED

    def heading(self) -> float:
        """ENU yaw (rad) from a position item's param4 (degrees, NED heading); NaN if none."""
        if self.command in POSITIONS and math.isfinite(self.params[3]):
            return float(frames.yaw_ned_to_enu(math.radians(self.params[3])))
        return math.nan

    def position(self, origin, home: np.ndarray) -> np.ndarray:
        """World ENU metres (3,), NaN where unset: lat/lon 0/0 or a NaN altitude, no global frame."""
        if self.frame not in GLOBAL_FRAMES:
            return np.full(3, np.nan)
        z = self.z
        if self.frame in AMSL_FRAMES:
            amsl = z
        elif self.frame in RELATIVE_FRAMES:
            amsl = origin.alt + home[2] + z
        else:
            amsl = origin.alt + z               # above the (flat) ground at world z = 0
        if self.x == 0 and self.y == 0:
            enu = np.array([np.nan, np.nan, amsl - origin.alt])
        else:
            enu = np.asarray(origin.to_enu(self.x * 1e-7, self.y * 1e-7, amsl if math.isfinite(amsl)
                                           else origin.alt), float).copy()
        if not math.isfinite(z):
            enu[2] = np.nan
        return enu


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple
    items: list
    deadline: float
    retries: int = 0


class MissionProtocol:
    """Plans and transfers of every drone of the simulator ``sim``; answers on its endpoints."""

    MESSAGES = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_INT", "MISSION_REQUEST",
                "MISSION_REQUEST_LIST", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT")

    def __init__(self, sim):
        self.sim = sim
        self.plans = [{t: [] for t in TYPES} for _ in range(sim.n)]
        self.uploads: list[_Upload | None] = [None] * sim.n
        self.legacy = [False] * sim.n          # the client sent MISSION_ITEM: ask with MISSION_REQUEST
        self.last_done: list[tuple | None] = [None] * sim.n   # (partner, type, count) of the last upload
        self.clock = time.monotonic

    def handle(self, i: int, msg) -> None:
        getattr(self, "_on_" + msg.get_type().lower())(i, msg)

    # -- sending -----------------------------------------------------------------------------------
    def _send(self, i: int, msg) -> None:
        self.sim.endpoints[i].send(msg)

    def _ack(self, i: int, partner: tuple, mission_type: int, result: int) -> None:
        self._send(i, mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type))

    def _request(self, i: int, up: _Upload) -> None:
        seq = len(up.items)
        kind = mavlink.MAVLink_mission_request_message if self.legacy[i] else mavlink.MAVLink_mission_request_int_message
        self._send(i, kind(up.partner[0], up.partner[1], seq, up.mission_type))
        up.deadline = self.clock() + ITEM_TIMEOUT_S

    # -- upload ------------------------------------------------------------------------------------
    def _on_mission_count(self, i: int, msg) -> None:
        partner, mtype = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type
        if mtype not in TYPES:
            self._ack(i, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        busy = self.uploads[i]
        if busy is not None and busy.partner != partner:
            self._ack(i, partner, mtype, mavlink.MAV_MISSION_DENIED)    # another client is uploading
            return
        if msg.count > MAX_ITEMS:
            self._ack(i, partner, mtype, mavlink.MAV_MISSION_NO_SPACE)
            return
        self.uploads[i] = None
        if msg.count == 0:
            self._commit(i, mtype, [])
            self._ack(i, partner, mtype, mavlink.MAV_MISSION_ACCEPTED)
            return
        up = _Upload(mtype, msg.count, partner, [], 0.0)
        self.uploads[i] = up
        self._request(i, up)

    def _on_mission_item_int(self, i: int, msg) -> None:
        self._item(i, msg)

    def _on_mission_item(self, i: int, msg) -> None:
        self.legacy[i] = True
        self._item(i, msg)

    def _item(self, i: int, msg) -> None:
        partner, up = (msg.get_srcSystem(), msg.get_srcComponent()), self.uploads[i]
        if up is None or up.partner != partner or up.mission_type != msg.mission_type:
            if self.last_done[i] == (partner, msg.mission_type, msg.seq + 1):
                self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_ACCEPTED)   # our ACK was lost
            elif up is None:
                self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_ERROR)     # no upload going on
            return
        if msg.seq != len(up.items):
            self._request(i, up)                  # out of sequence: drop it, ask for the expected one
            return
        item = Item.from_message(msg)
        result = item.check(up.mission_type)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.uploads[i] = None
            self._ack(i, partner, up.mission_type, result)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request(i, up)
            return
        self.uploads[i] = None
        try:
            self._commit(i, up.mission_type, up.items)
        except ValueError as exc:                 # a fence polygon that does not close
            self.sim.streams.statustext(self.sim.endpoints[i], f"Fence rejected: {exc}")
            self._ack(i, partner, up.mission_type, mavlink.MAV_MISSION_INVALID_PARAM1)
            return
        self.last_done[i] = (partner, up.mission_type, up.count)
        self._ack(i, partner, up.mission_type, mavlink.MAV_MISSION_ACCEPTED)

    def tick(self) -> None:
        """Re-send requests whose answer is late; cancel an upload after ``RETRIES``."""
        now = self.clock()
        for i, up in enumerate(self.uploads):
            if up is None or now < up.deadline:
                continue
            up.retries += 1
            if up.retries > RETRIES:
                self.uploads[i] = None
                self._ack(i, up.partner, up.mission_type, mavlink.MAV_MISSION_OPERATION_CANCELLED)
                self.sim.streams.statustext(self.sim.endpoints[i],
                                            f"{NAMES[up.mission_type].capitalize()} upload timed out at item "
                                            f"{len(up.items)}")
            else:
                self._request(i, up)

    # -- download, clear, current ------------------------------------------------------------------
    def _on_mission_request_list(self, i: int, msg) -> None:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type not in TYPES:
            self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        count = len(self.plans[i][msg.mission_type])
        self._send(i, mavlink.MAVLink_mission_count_message(partner[0], partner[1], count, msg.mission_type))

    def _on_mission_request_int(self, i: int, msg, legacy: bool = False) -> None:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        plan = self.plans[i].get(msg.mission_type)
        if plan is None:
            self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_UNSUPPORTED)
        elif not 0 <= msg.seq < len(plan):
            self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        else:
            current = msg.mission_type == MISSION and msg.seq == self.sim.autopilot.nav.state(i)[0]
            self._send(i, plan[msg.seq].message(msg.seq, partner, msg.mission_type, current, legacy))

    def _on_mission_request(self, i: int, msg) -> None:
        self._on_mission_request_int(i, msg, legacy=True)

    def _on_mission_ack(self, i: int, msg) -> None:
        up = self.uploads[i]
        if up is not None and up.partner == (msg.get_srcSystem(), msg.get_srcComponent()) \
                and msg.type != mavlink.MAV_MISSION_ACCEPTED:
            self.uploads[i] = None                # the client cancelled its upload
        # otherwise: the end of a download, which keeps no state

    def _on_mission_clear_all(self, i: int, msg) -> None:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        types = TYPES if msg.mission_type == mavlink.MAV_MISSION_TYPE_ALL else (msg.mission_type,)
        if not set(types) <= set(TYPES):
            self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        for t in types:
            self._commit(i, t, [])
        self._ack(i, partner, msg.mission_type, mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_set_current(self, i: int, msg) -> None:
        self.set_current(i, msg.seq)

    def set_current(self, i: int, seq: int) -> bool:
        """MISSION_SET_CURRENT: MISSION_CURRENT on success, else a STATUSTEXT (the spec's answers)."""
        if self.sim.autopilot.nav.set_current(i, int(seq), self.sim.physics.pos):
            self.send_current(i)
            return True
        self.sim.streams.statustext(self.sim.endpoints[i], f"Mission: no item {seq} to set current")
        return False

    def send_current(self, i: int) -> None:
        self._send(i, mavlink.MAVLink_mission_current_message(*self.sim.autopilot.nav.state(i)))

    # -- plans → navigator and fence ---------------------------------------------------------------
    def _commit(self, i: int, mission_type: int, items: list) -> None:
        """Replace a plan; raises ValueError (nothing changed) on a fence that does not close.
        ArduPilot flavour: a mission's item 0 becomes the home position, as ArduCopter stores it."""
        sim = self.sim
        ap, home = sim.autopilot, sim.homes[i]
        if mission_type == MISSION and ap.ardupilot and items:
            lat, lon, alt = sim.origin.to_geodetic(home[None, :])
            items = [Item(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 1, (0.0,) * 4,
                          int(round(float(lat[0]) * 1e7)), int(round(float(lon[0]) * 1e7)), float(alt[0]))] + items[1:]
        where = [it.position(sim.origin, home) for it in items]
        if mission_type == FENCE:
            ap.zones[i] = fence.zones_from_items([(it.command, it.params[0], p[0], p[1])
                                                  for it, p in zip(items, where)])
        elif mission_type == RALLY:
            ap.nav.rally[i] = np.array([p for p in where if np.isfinite(p[:2]).all()]).reshape(-1, 3)
        else:
            ap.nav.load(i, [NavItem(k, it.command, it.params, tuple(p), it.heading()) for k, (it, p) in
                            enumerate(zip(items, where))], sim.physics.pos)
        self.plans[i][mission_type] = list(items)
