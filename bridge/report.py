"""What a person sees of a flight: the live progress line, the summary table, the plot."""

from __future__ import annotations

import math


class progress_printer:
    """Callable for :class:`bridge.fleet.Fleet`: one line, rewritten in place on a terminal,
    else printed once per vehicle second."""

    def __init__(self, stream):
        self.stream = stream
        self.tty = stream.isatty()
        self.last = -math.inf

    def __call__(self, s: dict) -> None:
        line = (f"t={s['t_rel']:6.1f}s  drones {s['alive']}  HD {s['hd']:5.2f} m  "
                f"to destination {s['distance']:5.2f} m")
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif s["t_rel"] - self.last >= 1.0:
            self.last = s["t_rel"]
            self.stream.write(line + "\n")
            self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def print_summary(summary: dict, stream) -> None:
    """The summary table; rows whose numbers the summary does not hold (an observer has no
    decision latencies) are left out."""
    rows = [("formed", "formed"), ("time to form (s)", "time_to_form_s"), ("final HD (m)", "final_hd_m"),
            ("collisions", "collisions"), ("min separation (m)", "min_separation_m"),
            ("closest pair", "closest_pair"),
            ("distance to destination (m)", "distance_to_destination_m"), ("arrived", "arrived"),
            ("drones start / end", "drones_start"), ("flight time (s)", "flight_time_s"),
            ("decision latency p50 / p99 (ms)", "latency_p50_ms"), ("missed deadlines", "missed_deadlines"),
            ("late decisions braked", "late_decisions_braked"), ("failsafes", "failsafes"),
            ("neighbour packet age p50 / p95 (ms)", "packet_age_p50_ms")]
    stream.write("\nsummary\n")
    for label, key in rows:
        if key not in summary:
            continue
        if label.startswith("drones"):
            value = f"{summary['drones_start']} / {summary['drones_end']}"
        elif label.startswith("decision"):
            value = f"{_fmt(summary.get('latency_p50_ms'))} / {_fmt(summary.get('latency_p99_ms'))}"
        elif label == "failsafes":
            fs = summary.get("failsafes") or []
            value = ", ".join(f"drone {f['drone']} {f['reason']}" for f in fs) if fs else "none"
        elif label == "closest pair":
            pair = summary[key]
            value = "-" if pair is None else f"drones {pair['drones'][0]} and {pair['drones'][1]} at t={pair['t']:.1f}s"
        elif label.startswith("neighbour"):
            value = f"{_fmt(summary.get('packet_age_p50_ms'))} / {_fmt(summary.get('packet_age_p95_ms'))}"
        else:
            value = _fmt(summary.get(key))
        stream.write(f"  {label:<34} {value}\n")
    for d in summary.get("dropouts", []):
        stream.write(f"  drop-out t={d['t']:.1f}s drone {d['drone']} ({d['reason']}) -> {d['alive_after']} drones, "
                     f"re-formed after {_fmt(d['recovery_s'])} s\n")
    rejected = summary.get("link_rejected") or {}
    for where in ("relay", "drones", "observer"):
        counts = rejected.get(where) or {}
        if any(counts.values()):
            stream.write(f"  link packets rejected by the {where:<8}  "
                         + ", ".join(f"{k} {v}" for k, v in counts.items() if v) + "\n")
    stream.flush()


def write_plot(record, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    arr = record.arrays()
    t, pos, hd = arr["t"], arr["positions"], arr["hd"]
    if len(t) == 0:
        return
    t = t - t[0]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.5))
    for i in range(pos.shape[1]):
        ax.plot(pos[:, i, 0], pos[:, i, 1], lw=1, label=f"drone {i}")
    snaps = sorted(set([0, len(t) - 1] + [int(np.searchsorted(t, d["t"] - arr["t"][0])) - 1
                                          for d in record.drops]))
    for k in snaps:
        if 0 <= k < len(t):
            live = ~np.isnan(pos[k, :, 0])
            ax.scatter(pos[k, live, 0], pos[k, live, 1], s=25, color="k", zorder=3)
            ax.annotate(f"{t[k]:.0f}s", pos[k, live, :2].mean(axis=0), fontsize=8)
    ax.scatter(*record.destination, marker="*", s=200, color="red", zorder=4, label="destination")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("paths and formation snapshots")
    ax.legend(fontsize=7, loc="best")
    bx.plot(t, hd, label="HD to the current shape")
    bx.axhline(record.formed_tol, color="g", ls=":", label="formed tolerance")
    for d in record.drops:
        bx.axvline(d["t"] - arr["t"][0], color="r", ls="--", lw=0.8)
    bx.set_xlabel("flight time (s)")
    bx.set_ylabel("Hausdorff distance (m)")
    bx.set_title("formation error (red: drop-outs)")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
