"""``spider-hil lab`` verbs (``lab check``)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``lab`` (with ``lab check``) to the ``spider-hil`` parser."""
    lab = sub.add_parser("lab", help="lab workflow for the real drone (lab check)",
                         description="Lab workflow for the real Rolling Spider; see "
                                     "docs/lab-guide.md.")
    lsub = lab.add_subparsers(dest="lab_verb", metavar="LAB_VERB")
    c = lsub.add_parser("check", help="pre-flight link and sensor check of the drone",
                        description="Reachability, clock offset, RTT/loss over a TIMESYNC "
                                    "burst, sensor stream and sanity, battery. Sends "
                                    "HEARTBEAT and TIMESYNC only (never arms).")
    c.add_argument("--drone", required=True, metavar="HOST:PORT",
                   help="the relay's address (real drone: 192.168.1.1:14560)")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--sign", metavar="KEYFILE", help="MAVLink 2 signing key (64 hex chars)")
    g.add_argument("--unsigned", action="store_true", help="unsigned link (plant only)")
    c.add_argument("--duration", type=float, default=10.0, metavar="S",
                   help="burst duration (s, default 10)")
    c.add_argument("--rate", type=float, default=200.0, metavar="HZ",
                   help="burst rate (Hz, default 200)")
    c.add_argument("--max-rtt-ms", type=float, default=30.0)
    c.add_argument("--max-loss-pct", type=float, default=5.0)
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    c.set_defaults(func=_check)
    lab.set_defaults(func=lambda args: (lab.print_help(), 2)[1])


def _check(args) -> int:
    from bridge.tools.lab.check import run_check
    from spider_hil.cli import UserError
    from spider_link.keys import KeyFileError, load_key
    from spider_link.udp import parse_hostport

    try:
        host, port = parse_hostport(args.drone)
    except ValueError as exc:
        raise UserError(f"--drone: {exc}") from None
    if port == 0:
        raise UserError("--drone: port 0 is not a drone's port")
    if not 0.1 <= args.duration <= 600:
        raise UserError("--duration must be 0.1..600 s")
    if not 1 <= args.rate <= 1000:
        raise UserError("--rate must be 1..1000 Hz")
    if args.sign is None and not args.unsigned:
        raise UserError("give --sign KEYFILE (the drone's key) or --unsigned (plant only)")
    key = None
    if args.sign is not None:
        try:
            key = load_key(args.sign)
        except KeyFileError as exc:
            raise UserError(str(exc)) from None
    rep = run_check(host, port, key, duration_s=args.duration, rate_hz=args.rate,
                    max_rtt_ms=args.max_rtt_ms, max_loss_pct=args.max_loss_pct)
    print(json.dumps(rep.as_dict(), indent=2) if args.json else rep.text())
    return 0 if rep.ok else 1
