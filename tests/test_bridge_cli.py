"""Bad input to ``consdecaf fly`` / ``agent`` / ``link-relay``: one clear line each, exit code 2."""

from __future__ import annotations

import socket

from bridge_helpers import Broker, consdecaf, free_port, free_udp_block, tiny_policy

ORIGIN = "47.397742,8.545594,488"   # sitl_sim's (PX4 SITL's) default origin


def _one_line_error(r, *words):
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_fly_non_policy_file(tmp_path):
    bad = tmp_path / "notes.pt"
    bad.write_text("not a policy")
    _one_line_error(consdecaf("fly", "--policy", bad, "--connect", "udpin:0.0.0.0:1"), "not a", "policy")


def test_fly_unreachable_endpoint(tmp_path):
    port = free_udp_block(1)
    r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", f"udpin:127.0.0.1:{port}",
                  "--connect-timeout", 1, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "no MAVLink heartbeat", str(port))


def test_fly_port_in_use(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        port = s.getsockname()[1]
        r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", f"udpin:0.0.0.0:{port}",
                      "--connect-timeout", 1, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "cannot listen", str(port))


def test_fly_bad_url(tmp_path):
    r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", "tcp:nowhere",
                  "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "bad connection URL", "udpin:HOST:PORT", "tcp:HOST:PORT", "tcpin:HOST:PORT", "DEVICE[,BAUD]")


def test_fly_tcp_nobody_listening(tmp_path):
    port = free_port()
    r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", f"tcp:127.0.0.1:{port}",
                  "--connect-timeout", 1, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "no MAVLink heartbeat", str(port), "cannot connect")


def test_velocity_setpoints_need_the_pymavlink_backend(tmp_path):
    for command in (("fly", "--realtime"), ("agent", "--id", 0)):
        r = consdecaf(*command, "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", "udpin:0.0.0.0:1",
                      "--backend", "mavsdk", "--setpoint", "velocity")
        _one_line_error(r, "--setpoint velocity needs --backend pymavlink")


def test_neighbour_timeout_must_be_positive(tmp_path):
    for command in (("fly",), ("agent", "--id", 0, "--connect", "udpin:0.0.0.0:1")):
        _one_line_error(consdecaf(*command, "--neighbour-timeout", 0), "--neighbour-timeout must be > 0")


def test_velocity_lead_must_be_positive(tmp_path):
    for command in (("fly",), ("agent", "--id", 0, "--connect", "udpin:0.0.0.0:1")):
        _one_line_error(consdecaf(*command, "--velocity-lead", 0), "--velocity-lead must be > 0")


def test_fly_negative_origin_parses(tmp_path):
    """``--origin -35.36,...`` (ArduPilot SITL's Canberra home) is a value, not an unknown option:
    the run gets as far as waiting for the vehicle."""
    r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", f"udpin:127.0.0.1:{free_udp_block(1)}",
                  "--origin", "-35.363262,149.165237,584", "--connect-timeout", 1, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "no MAVLink heartbeat")
    r = consdecaf("agent", "--id", 0, "--policy", tiny_policy(tmp_path / "p.pt"), "--origin", "-35.36,-149.16,584",
                  "--connect", f"udpin:127.0.0.1:{free_udp_block(1)}", "--connect-timeout", 1)
    _one_line_error(r, "no MAVLink heartbeat")
    r = consdecaf("fly", "--force", "--policy", tiny_policy(tmp_path / "p.pt"), "--connect", "udpin:127.0.0.1:1",
                  "--origin", "-95,1,2", "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "origin must be 'lat,lon,alt'")


def test_fleet_size_outside_the_trained_range(tmp_path):
    """The bundled student was distilled for 5 to 8 drones: 3 are refused, by --drones or --connect."""
    r = consdecaf("fly", "--drones", 3, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "--drones asks for 3 drones", "trained for 5 to 8")
    urls = ",".join(f"udpin:0.0.0.0:{14540 + i}" for i in range(9))
    # checked before the free-running speed check, which a loaded machine may fail
    r = consdecaf("fly", "--connect", urls, "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "--connect names 9 drones", "trained for 5 to 8")


def test_fly_overlapping_port_ranges_and_an_unknown_shape(tmp_path):
    """64 drones given PX4's ports would bind 14580.. and talk to 14540..14603: refused (by default
    their vehicles bind after the client ports instead, ``tests/test_cli.py``)."""
    r = consdecaf("fly", "--policy", "classical", "--drones", 64, "--base-port", 14580, "--out", tmp_path / "o",
                  "--quiet")
    _one_line_error(r, "which overlap", "--base-port 14604")
    r = consdecaf("bench", "fly", "--drones", "8,64", "--base-port", 16580)
    _one_line_error(r, "which overlap", "--base-port 16604")
    r = consdecaf("fly", "--policy", "classical", "--shape", "star", "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "unknown formation shape 'star'")


def test_fly_negative_guard(tmp_path):
    r = consdecaf("fly", "--policy", tiny_policy(tmp_path / "p.pt"), "--guard", "-1", "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "--guard must be a distance >= 0")


def test_agent_broker_refuses_password(tmp_path):
    broker = Broker(tmp_path, user="drone", password="right").start()
    try:
        r = consdecaf("agent", "--id", 0, "--connect", f"udpin:0.0.0.0:{free_udp_block(1)}",
                      "--policy", tiny_policy(tmp_path / "p.pt"), "--link", broker.url, "--origin", ORIGIN,
                      "--mqtt-username", "drone", "--mqtt-password", "wrong")
    finally:
        broker.stop()
    _one_line_error(r, "refused", "password")


def test_agent_on_the_mqtt_link_needs_the_swarm_origin_and_a_link_for_its_roll_call(tmp_path):
    """Without --origin each agent would put the swarm's frame at its own home (every drone at
    0, 0); --swarm waits for drones that only the MQTT link can announce."""
    policy = tiny_policy(tmp_path / "p.pt")
    r = consdecaf("agent", "--id", 0, "--connect", "udpin:0.0.0.0:1", "--policy", policy, "--link", "mqtt://127.0.0.1:1")
    _one_line_error(r, "needs --origin", "the same for every drone")
    r = consdecaf("agent", "--id", 0, "--connect", "udpin:0.0.0.0:1", "--policy", policy, "--swarm", 8)
    _one_line_error(r, "--swarm 8 waits for the other drones", "mqtt://")
    r = consdecaf("agent", "--id", 0, "--connect", "udpin:0.0.0.0:1", "--policy", policy, "--drop-at", 90)
    _one_line_error(r, "--drop-at must lie between 0 and --duration (60)")


def test_observe_needs_the_swarm_origin_and_says_which_drones_it_never_heard(tmp_path):
    r = consdecaf("observe", "--drones", 3, "--out", tmp_path / "o")
    _one_line_error(r, "--origin LAT,LON,ALT is required", "the agents")
    port = free_udp_block(1)
    r = consdecaf("observe", "--drones", 3, "--mavlink", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--wait", 1,
                  "--out", tmp_path / "o", "--quiet")
    _one_line_error(r, "no heartbeat and position from drone(s) 0, 1, 2", f"udpin:127.0.0.1:{port}", "within 1 s")


def test_link_relay_no_broker():
    _one_line_error(consdecaf("link-relay", "--link", f"mqtt://127.0.0.1:{free_port()}"), "refused the connection")


def test_simulator_command_takes_homes_whose_first_x_is_negative():
    """`consdecaf fly --seed 2` put a home at negative x first, and argparse read it as an option."""
    import argparse

    from bridge.sim_process import SimProcess
    from sitl_sim.cli import add_arguments

    homes = [(-1.25, 0.5), (0.75, -1.0)]
    proc = SimProcess(2, 1.0, homes=homes)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(proc.cmd[3:])  # after "python -m sitl_sim"
    assert [tuple(h[:2]) for h in args.homes] == homes
    assert args.gcs_port is None          # fly's simulator sends nothing to a ground station's 14550
