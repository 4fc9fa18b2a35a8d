"""What a flight's summary says about re-forming after a drop-out (bridge.record.FlightRecord)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bridge.record import FlightRecord
from consdecaf.formations import formation

TOL = 0.15
RECORDED = Path(__file__).resolve().parent.parent / "docs" / "results" / "fly_recovery"


def record(n, hold=1.0):
    return FlightRecord(n, (0.0, 10.0), formed_tol=TOL, arrive_tol=0.5, delta_safe=0.3, recovery_hold_s=hold)


def test_recovery_counts_from_after_the_drop_not_the_formed_sample_before_it():
    """Six drones in formation; at t = 3 s the fleet samples (still formed) and drops drone 5, as
    Fleet.run does; the five left are 0.3-0.9 m off their shape and close in over 3 s."""
    rec = record(6)
    dt, slots6 = 0.1, formation(6).numpy()
    five = formation(5).numpy()
    start = slots6[:5]   # the five left, where they were in the 6-drone shape
    in_swarm = np.ones(6, bool)
    for k in range(31):                                 # t = 0.0 .. 3.0: formed
        rec.sample(k * dt, np.c_[slots6, np.full(6, 2.0)], in_swarm)
    rec.drop(3.0, 5, "dropped")
    in_swarm[5] = False
    for k in range(1, 71):                              # t = 3.1 .. 10.0: converging for 3 s, then formed
        a = min(1.0, k / 30)
        xy = np.vstack([(1 - a) * start + a * five, slots6[5:]])
        rec.sample(3.0 + k * dt, np.c_[xy, np.full(6, 2.0)], in_swarm)
    after = [(t, hd) for t, hd in zip(rec.t, rec.hd) if t > 3.0]
    assert after[0][1] > 0.3                            # the jump right after the drop-out
    back = next(t for t, hd in after if hd < TOL)       # HD falls steadily: under tol = re-formed
    (d,) = rec.summary()["dropouts"]
    assert d["recovery_s"] == pytest.approx(back - 3.0, abs=1e-6) and d["recovery_s"] > 1.0
    assert d["alive_after"] == 5


def _trace(rec, hd, dt=0.1, drops=()):
    rec.t = [round(k * dt, 6) for k in range(len(hd))]
    rec.hd = list(hd)
    rec.dist, rec.alive = [1.0] * len(hd), [rec.n] * len(hd)
    for t in drops:
        rec.drop(t, 0, "dropped")


def test_a_dip_shorter_than_the_hold_is_not_a_recovery():
    rec = record(6, hold=1.0)
    #           formed, drop at 1.0 | jump | dip 0.5 s | up again | under from 3.0 on
    hd = [0.05] * 11 + [0.8] * 5 + [0.1] * 5 + [0.5] * 4 + [0.1] * 20
    _trace(rec, hd, drops=[1.0])
    assert rec.recovery(1.0) == pytest.approx(2.5 - 1.0)
    assert rec.summary()["dropouts"][0]["recovery_s"] == 1.5
    assert record(6, hold=0.3).recovery(1.0) is None            # (no samples in that one)
    short = record(6, hold=0.3)
    _trace(short, hd, drops=[1.0])
    assert short.recovery(1.0) == pytest.approx(1.6 - 1.0)      # a shorter hold takes the dip


def test_no_recovery_is_none_also_when_the_hold_is_cut_short():
    rec = record(6)
    _trace(rec, [0.05] * 11 + [0.8] * 20, drops=[1.0])
    assert rec.summary()["dropouts"][0]["recovery_s"] is None   # never under tolerance again
    rec = record(6)
    _trace(rec, [0.05] * 11 + [0.8] * 10 + [0.1] * 5, drops=[1.0])
    assert rec.recovery(1.0) is None                            # under for 0.4 s when the flight ends
    rec = record(6)                                             # ... or when the next drop-out comes
    _trace(rec, [0.05] * 11 + [0.8] * 10 + [0.1] * 5 + [0.9] * 5 + [0.1] * 15, drops=[1.0, 2.5])
    first, second = rec.summary()["dropouts"]
    assert first["recovery_s"] is None and second["recovery_s"] == pytest.approx(3.1 - 2.5)
    rec = record(6)
    _trace(rec, [0.05] * 11 + [math.nan] * 20, drops=[1.0])    # one drone left: no formation
    assert rec.recovery(1.0) is None


def old_recovery(rec, td, end=math.inf):
    """The measure summary.json used before: the first sample at or after the drop-out under tol."""
    return next((t - td for t, hd in zip(rec.t, rec.hd) if td <= t < end and hd < TOL), None)


@pytest.mark.skipif(not (RECORDED / "trajectory.npz").exists(), reason="no recorded flight")
def test_recorded_flight_recoveries_start_after_each_drop_out():
    """A real ``consdecaf fly`` (docs/results/fly_recovery): its trajectory replayed into a record
    gives the HD the flight recorded, and for every drop-out a recovery that starts strictly after
    it with the HD under tolerance for the whole hold from then on — where the old measure said
    0.0 s for a drop-out after which the HD jumped."""
    import json

    arr = np.load(RECORDED / "trajectory.npz")
    summary = json.loads((RECORDED / "summary.json").read_text())
    n = arr["positions"].shape[1]
    rec = record(n)
    t0 = float(arr["t"][0])
    drops = [(t0 + d["t"], d["drone"]) for d in summary["dropouts"]]
    for t, pos in zip(arr["t"], arr["positions"]):
        rec.sample(float(t), np.nan_to_num(pos), np.isfinite(pos[:, 0]))
        for td, k in drops:
            if abs(t - td) < 5e-3:
                rec.drop(float(t), k, "dropped")
    np.testing.assert_allclose(rec.hd, arr["hd"], atol=1e-4, equal_nan=True)
    got = rec.summary()["dropouts"]
    assert len(got) == len(drops) >= 1
    assert [d["recovery_s"] for d in got] == [d["recovery_s"] for d in summary["dropouts"]]
    t, hd = np.array(rec.t), np.array(rec.hd)
    for k, (d, (td, _)) in enumerate(zip(got, drops)):
        if d["recovery_s"] is None:
            continue
        assert d["recovery_s"] > 0
        k0 = int(np.argmin(abs(t - (td + d["recovery_s"]))))     # the sample it starts at (s rounded to 0.01)
        assert t[k0] > td and hd[k0 - 1] >= TOL                  # a run under tolerance starts there ...
        k1 = int(np.nonzero(t >= t[k0] + 1.0 - 1e-9)[0][0])
        assert (hd[k0:k1 + 1] < TOL).all()                       # ... and lasts the hold
    olds = [old_recovery(rec, td, drops[k + 1][0] if k + 1 < len(drops) else math.inf)
            for k, (td, _) in enumerate(drops)]
    jumped = [k for k, (td, _) in enumerate(drops) if hd[t > td][0] >= TOL]
    assert any(olds[k] == 0.0 and got[k]["recovery_s"] != 0.0 for k in jumped), (olds, got)


def test_the_flight_record_scores_the_mission_shape():
    grid = formation(12, shape="grid").numpy() + np.array([0.0, 10.0])
    xyz = np.c_[grid, np.full(12, 2.0)]
    on = FlightRecord(12, (0.0, 10.0), formed_tol=TOL, arrive_tol=0.5, delta_safe=0.3, shape="grid")
    off = FlightRecord(12, (0.0, 10.0), formed_tol=TOL, arrive_tol=0.5, delta_safe=0.3)  # the 12-ring
    assert on.sample(0.0, xyz, np.ones(12, bool))["hd"] < 1e-5
    assert off.sample(0.0, xyz, np.ones(12, bool))["hd"] > 0.5
