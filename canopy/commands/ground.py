"""`canopy ground`: the ground station. Watch every vehicle and send it commands.

    canopy ground --broker HOST[:PORT]                 # the terminal UI: s start, p pause, r resume,
                                                       # h return, l land (return and land ask first)
    canopy ground --broker HOST --once --json v.json   # print the table once a vehicle is seen, exit
    canopy ground --broker HOST --duration 30          # a live table for 30 s (also when not a terminal)
    canopy ground send land --vehicle ID --broker HOST # one command; prints the vehicle's answer

Secrets are never arguments: the command token comes from --token-file FILE or CANOPY_COMMAND_TOKEN,
the broker password from --password-file FILE or CANOPY_MQTT_PASSWORD. A secret file must be readable
by its owner only (chmod 600). `send` exits 0 when the vehicle accepts, 1 when it refuses (the reason
is printed) or does not answer within --timeout. The views exit 1 if no vehicle was seen; every mode
exits 2 for a bad address, bad credentials or an unsafe secret file.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import sys
import time
from pathlib import Path

from actors.telemetry.commands import ACTIONS
from canopy.errors import JobFailed, UsageError, check_output_file
from canopy.options import positive_float


class _SecretArgument(argparse.Action):
    """A secret given on the command line: refused (exit 2) with where it belongs instead."""

    def __init__(self, option_strings, dest, where: str = "", **kw) -> None:
        self.where = where
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.error(  # exit 2
            f"{option_string}: secrets are not taken as arguments (they would show in ps and the shell's "
            f"history); use {self.where}"
        )


def _connection_options(p: argparse.ArgumentParser, suppress: bool) -> None:
    """Broker and secret options; `suppress` (for `send`) keeps values given before the subcommand."""
    kw = {"default": argparse.SUPPRESS} if suppress else {}
    p.add_argument("--broker", metavar="HOST[:PORT]", help="MQTT broker (port 1883, 8883 with --tls)", **kw)
    p.add_argument("--username", help="broker username", **kw)
    p.add_argument(
        "--password-file",
        type=Path,
        metavar="FILE",
        help="file holding the broker password, mode 0600 (default: the CANOPY_MQTT_PASSWORD variable)",
        **kw,
    )
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="file holding the vehicles' command token, mode 0600 (default: CANOPY_COMMAND_TOKEN)",
        **kw,
    )
    p.add_argument("--tls", action="store_true", help="connect with TLS", **kw)
    p.add_argument(
        "--ca", type=Path, metavar="FILE", help="CA certificate for --tls (default: the system's)", **kw
    )
    p.add_argument("--password", action=_SecretArgument, where="--password-file FILE or CANOPY_MQTT_PASSWORD")
    p.add_argument("--token", action=_SecretArgument, where="--token-file FILE or CANOPY_COMMAND_TOKEN")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ground",
        help="the ground station: watch vehicles over MQTT and send them commands",
        description=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _connection_options(p, suppress=False)
    p.add_argument("--vehicle", action="append", metavar="ID", help="show only these vehicles")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--once", action="store_true", help="print the table once a vehicle is seen, then exit")
    mode.add_argument(
        "--duration", type=positive_float, metavar="S", help="a live table for S seconds, then exit"
    )
    p.add_argument(
        "--timeout", type=positive_float, default=10.0, metavar="S", help="--once: give up after S seconds"
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the final view as JSON")
    p.set_defaults(func=main)
    gsub = p.add_subparsers(dest="ground_command", metavar="send")
    send = gsub.add_parser(
        "send",
        help="send one command to one vehicle and print its acknowledgement",
        description="Send ACTION to the vehicle with the command token and wait for its acknowledgement. "
        "Exit 0 accepted, 1 refused (the vehicle's reason is printed) or no answer, 2 bad usage.",
    )
    send.add_argument("action", choices=ACTIONS, help="the command")
    send.add_argument("--vehicle", dest="target", required=True, metavar="ID", help="the vehicle's id")
    send.add_argument(
        "--timeout",
        dest="ack_timeout",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="wait S s for the answer",
    )
    send.add_argument("--json", dest="ack_json", type=Path, metavar="PATH", help="write the ack as JSON")
    _connection_options(send, suppress=True)
    send.set_defaults(func=main_send)


# --------------------------------------------------------------------------- options


def _broker(args: argparse.Namespace):
    from actors.telemetry.mqtt import parse_broker
    from canopy.ground.link import Broker
    from canopy.ground.secrets import PASSWORD_ENV, secret

    if not getattr(args, "broker", None):
        raise UsageError("--broker HOST[:PORT]: required")
    try:
        host, port = parse_broker(args.broker, 8883 if args.tls else 1883)
    except ValueError as exc:
        raise UsageError(f"--broker: {exc}") from None
    if args.ca is not None and not args.ca.is_file():
        raise UsageError(f"--ca {args.ca}: no such file")
    password = secret(args.password_file, "--password-file", PASSWORD_ENV)
    if password is not None and args.username is None:
        raise UsageError("--password-file / CANOPY_MQTT_PASSWORD: a password needs --username")
    username = args.username
    return Broker(host, port, username, password if username is not None else None, args.tls, args.ca)


def _token(args: argparse.Namespace) -> str | None:
    from canopy.ground.secrets import TOKEN_ENV, secret

    return secret(args.token_file, "--token-file", TOKEN_ENV)


def _positive(value: float | None, option: str) -> None:
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise UsageError(f"{option} {value}: expected a positive number of seconds")


# --------------------------------------------------------------------------- send


async def _send(broker, token: str, vehicle_id: str, action: str, timeout_s: float) -> dict:
    from canopy.ground.link import GroundLink, LinkDown, LoginRefused, cancel
    from canopy.ground.view import GroundView

    view = GroundView({vehicle_id})
    link = GroundLink(broker, view, token, subscription=f"canopy/{vehicle_id}/#", retry=False)
    task = asyncio.create_task(link.run())
    try:
        connected = asyncio.create_task(link.connected.wait())
        await asyncio.wait({task, connected}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        connected.cancel()
        if task.done():
            exc = task.exception()
            if isinstance(exc, LoginRefused):
                raise UsageError(str(exc))
            raise JobFailed(f"cannot reach the broker {broker}: {exc}")
        if not link.connected.is_set():
            raise JobFailed(f"cannot reach the broker {broker} within {timeout_s:g} s")
        begun = time.monotonic()
        try:
            request_id = await link.send(vehicle_id, action)
        except LinkDown as exc:
            raise JobFailed(str(exc)) from None
        ack = await link.wait_ack(request_id, max(0.1, timeout_s - (time.monotonic() - begun)))
        v = view.vehicles.get(vehicle_id)
        return {"request_id": request_id, "ack": ack, "status": v.status if v else "?"}
    finally:
        await cancel(task)


def main_send(args: argparse.Namespace) -> int:
    from canopy.ground.link import VEHICLE_ID
    from canopy.ground.secrets import TOKEN_ENV
    from canopy.ground.view import ack_text

    _positive(args.ack_timeout, "--timeout")
    if not VEHICLE_ID.match(args.target):
        raise UsageError(f"--vehicle {args.target!r}: expected 1 to 64 of A-Z a-z 0-9 _ -")
    if args.ack_json is not None:
        check_output_file(args.ack_json, "--json")
    broker = _broker(args)
    token = _token(args)
    if token is None:
        raise UsageError(f"no command token: set {TOKEN_ENV} or pass --token-file FILE (mode 0600)")
    result = asyncio.run(_send(broker, token, args.target, args.action, args.ack_timeout))
    ack = result["ack"]
    if args.ack_json is not None:
        args.ack_json.write_text(json.dumps({"vehicle_id": args.target, "action": args.action, **result}))
    if ack is None:
        raise JobFailed(
            f"{args.target}: no acknowledgement of {args.action} within {args.ack_timeout:g} s "
            f"(vehicle status: {result['status']})"
        )
    print(f"{args.target}: {ack_text(ack)} (request {result['request_id']})")
    if not ack.get("accepted"):
        return 1
    return 0


# --------------------------------------------------------------------------- the views


async def _watch(broker, args: argparse.Namespace, view, console) -> None:
    """The rich table: once (`--once`), for `--duration` seconds, or until Ctrl-C."""
    from rich.live import Live

    from canopy.ground.link import GroundLink, LoginRefused, cancel

    first_seen: list[float] = []

    def on_update(kind: str | None) -> None:
        if kind is not None and not first_seen:
            first_seen.append(time.monotonic())
        if live is not None:
            live.update(view.table())

    def on_link(up: bool, text: str) -> None:
        if not up:
            console.log(text)

    bounded = args.once or args.duration is not None
    link = GroundLink(broker, view, on_update=on_update, on_link=on_link, retry=not bounded)
    live = None if args.once else Live(view.table(), console=console, refresh_per_second=4)
    limit = args.timeout if args.once else (args.duration if args.duration is not None else math.inf)
    start = time.monotonic()
    if live is not None:
        live.start()
    task = asyncio.create_task(link.run())
    try:
        while not task.done():
            end = start + limit
            if args.once and first_seen:
                end = min(end, first_seen[0] + 0.5)  # let the other retained messages land
            if time.monotonic() >= end:
                return
            await asyncio.wait({task}, timeout=min(0.1, end - time.monotonic()))
        exc = task.exception()
        if isinstance(exc, LoginRefused):
            raise UsageError(str(exc))
        raise JobFailed(f"cannot reach the broker {broker}: {exc}")
    finally:
        await cancel(task)
        if live is not None:
            live.stop()


def main(args: argparse.Namespace) -> int:
    from rich.console import Console

    from canopy.ground.view import GroundView

    _positive(args.duration, "--duration")
    _positive(args.timeout, "--timeout")
    if args.json is not None:
        check_output_file(args.json, "--json")
    broker = _broker(args)
    token = _token(args)
    only = set(args.vehicle) if args.vehicle else None
    bounded = args.once or args.duration is not None
    app = None
    if not bounded and sys.stdin.isatty() and sys.stdout.isatty():
        try:
            from canopy.ground.tui import GroundApp
        except ImportError:  # the `ground` extra is not installed: the plain live table still works
            print(
                "canopy ground: the terminal UI needs textual (pip install 'canopy[ground]'); "
                "showing the live table, which sends no commands",
                file=sys.stderr,
            )
        else:
            app = GroundApp(broker, token, only)
    if app is not None:
        app.run()
        view = app.view
    else:
        console = Console() if sys.stdout.isatty() else Console(width=200)  # logs and CI: no wrapping
        view = GroundView(only)
        with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C ends a live view normally
            asyncio.run(_watch(broker, args, view, console))
        if bounded:
            console.print(view.table())
    if args.json is not None:
        args.json.write_text(json.dumps(view.as_json(), indent=2))
    if not view.vehicles and bounded:
        raise JobFailed(f"no vehicle seen on {args.broker}")
    return 0
