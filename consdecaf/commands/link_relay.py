"""``consdecaf link-relay``: the MQTT link's range filter, as its own process.

    consdecaf link-relay --link mqtt://broker.local --range 3 --loss 0.1 --latency 0.05

Subscribes PREFIX/tx/+ and forwards each packet to PREFIX/rx/<id> of every drone within range
(see docs/bridge.md for the topics and payload).
"""

from __future__ import annotations

import argparse

from .fly import add_link_key_arguments


def register(sub) -> None:
    p = sub.add_parser("link-relay", help="forward MQTT link packets only to drones within range",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--link", required=True, metavar="URL", help="mqtt://[USER:PASS@]HOST[:PORT][/PREFIX]")
    p.add_argument("--mqtt-username", default=None)
    p.add_argument("--mqtt-password", default=None)
    p.add_argument("--mqtt-tls-ca", default=None, metavar="FILE")
    p.add_argument("--mqtt-tls-cert", default=None, metavar="FILE")
    p.add_argument("--mqtt-tls-key", default=None, metavar="FILE")
    p.add_argument("--mqtt-tls-insecure", action="store_true")
    p.add_argument("--range", type=float, default=3.0, help="delta_obs, m (default 3)")
    p.add_argument("--loss", type=float, default=0.0, help="packet loss probability")
    p.add_argument("--latency", type=float, default=0.0, help="one-way latency, vehicle s")
    p.add_argument("--jitter", type=float, default=0.0, help="latency std-dev, vehicle s")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicle seconds per wall second")
    p.add_argument("--seed", type=int, default=None)
    add_link_key_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import asyncio

    from consdecaf.cli import CliError
    from bridge.link import ChannelModel, LinkError
    from bridge.link.mqtt import BrokerConfig
    from bridge.link.auth import parse_link_key
    from bridge.link.relay import Relay

    try:
        key = parse_link_key(args.link_key, args.link_key_file)
        channel = ChannelModel(args.range, args.loss, args.latency, args.jitter, args.speedup, args.seed)
        config = BrokerConfig.from_url(args.link, args.mqtt_username, args.mqtt_password, args.mqtt_tls_ca,
                                       args.mqtt_tls_cert, args.mqtt_tls_key, args.mqtt_tls_insecure)
    except (ValueError, LinkError) as exc:
        raise CliError(str(exc)) from None
    print(f"link-relay: {config.describe()}/{config.prefix}, range {args.range:g} m, "
          f"{'packets signed (HMAC-SHA256, --link-key)' if key else 'unauthenticated: no --link-key'}", flush=True)
    try:
        asyncio.run(Relay(config, channel, key=key, log=lambda line: print(line, flush=True)).run())
    except LinkError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:   # the relay's last counts line is printed on the way out
        pass
    return 0
