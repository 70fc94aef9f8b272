"""The ground station's MQTT session: every vehicle's topics in, operator commands out.

One `GroundLink` keeps one aiomqtt client connected (re-connecting with back-off), folds what it
receives into a `GroundView`, and sends commands in the vehicles' schema (`actors/telemetry/commands.py`):
``{"vehicle_id", "action", "token", "request_id"}`` on ``canopy/<vehicle>/cmd``, QoS 1 and never
retained (a retained command would be handed to the vehicle again on every reconnect). Each command
gets a fresh request id, so `wait_ack` finds its own answer on ``canopy/<vehicle>/cmd/ack`` among
those other stations' commands receive.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt

from actors.telemetry.commands import ACTIONS
from canopy.ground.secrets import TOKEN_ENV
from canopy.ground.view import GroundView

SUBSCRIPTION = "canopy/+/#"
# what the vehicle side accepts as an id; anything else (an MQTT wildcard, a slash) names no vehicle
VEHICLE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class LoginRefused(Exception):
    """The broker refused the username or password: retrying will not help."""


class LinkDown(Exception):
    """No connection to the broker right now."""


@dataclass(frozen=True)
class Broker:
    host: str
    port: int
    username: str | None = None
    password: str | None = None
    tls: bool = False
    ca_file: Path | None = None

    def client(self) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.host,
            self.port,
            identifier=f"canopy-ground-{os.getpid()}-{uuid.uuid4().hex[:6]}",
            username=self.username,
            password=self.password,
            tls_params=aiomqtt.TLSParameters(ca_certs=str(self.ca_file) if self.ca_file else None)
            if self.tls
            else None,
            timeout=5,
        )

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


def command_payload(vehicle_id: str, action: str, token: str, request_id: str) -> bytes:
    return json.dumps(
        {"vehicle_id": vehicle_id, "action": action, "token": token, "request_id": request_id}
    ).encode()


def _login_refused(exc: aiomqtt.MqttError) -> bool:
    text = str(exc).lower()
    return "authori" in text or "password" in text or "bad user" in text


class GroundLink:
    """`run()` connects and receives until cancelled; `send` a command, then `wait_ack` for its answer."""

    def __init__(
        self,
        broker: Broker,
        view: GroundView,
        token: str | None = None,
        subscription: str = SUBSCRIPTION,
        on_update: Callable[[str | None], None] | None = None,
        on_link: Callable[[bool, str], None] | None = None,
        retry: bool = True,
    ) -> None:
        self.broker = broker
        self.view = view
        self.token = token
        self.subscription = subscription
        self.on_update = on_update or (lambda kind: None)
        self.on_link = on_link or (lambda up, text: None)
        self.retry = retry
        self.connected = asyncio.Event()
        self.last_error = ""
        self._client: aiomqtt.Client | None = None
        self._pending: dict[str, asyncio.Future] = {}

    async def run(self) -> None:
        """Stay connected until cancelled. Raises `LoginRefused` at once, and, without `retry`, the
        first `aiomqtt.MqttError`."""
        delay = 0.5
        while True:
            try:
                async with self.broker.client() as client:
                    await client.subscribe(self.subscription, qos=1)
                    self._client = client
                    self.connected.set()
                    delay = 0.5
                    self.on_link(True, f"connected to {self.broker}")
                    async for msg in client.messages:
                        payload = msg.payload if isinstance(msg.payload, bytes | bytearray) else b""
                        self._received(str(msg.topic), bytes(payload))
            except aiomqtt.MqttError as exc:
                self._client = None
                self.connected.clear()
                self.last_error = str(exc)
                if isinstance(exc, aiomqtt.MqttCodeError) and _login_refused(exc):
                    raise LoginRefused(f"broker {self.broker} refused the login: {exc}") from None
                if not self.retry:
                    raise
                self.on_link(False, f"broker {self.broker}: {exc}; retrying in {delay:.1f} s")
            finally:
                self._client = None
                self.connected.clear()
            await asyncio.sleep(delay)
            delay = min(2 * delay, 10.0)

    def _received(self, topic: str, payload: bytes) -> None:
        kind = self.view.update(topic, payload)
        if kind == "cmd/ack":
            ack = self.view.vehicles[topic.split("/")[1]].last_ack or {}
            fut = self._pending.get(str(ack.get("request_id", "")))
            if fut is not None and not fut.done():
                fut.set_result(ack)
        self.on_update(kind)

    async def send(self, vehicle_id: str, action: str) -> str:
        """Publish `action` for `vehicle_id` with the token; its request id (to `wait_ack` on).

        ValueError for an unknown action or vehicle id, or with no token; `LinkDown` when not connected.
        """
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}; expected one of {', '.join(ACTIONS)}")
        if not VEHICLE_ID.match(vehicle_id):
            raise ValueError(f"vehicle id {vehicle_id!r}: expected 1 to 64 of A-Z a-z 0-9 _ -")
        if not self.token:
            raise ValueError(f"no command token: set {TOKEN_ENV} or pass --token-file FILE")
        client = self._client
        if client is None:
            raise LinkDown(
                f"not connected to the broker {self.broker}"
                + (f" ({self.last_error})" if self.last_error else "")
            )
        request_id = f"ground-{uuid.uuid4().hex[:16]}"
        self._pending[request_id] = asyncio.get_running_loop().create_future()
        try:
            await client.publish(
                f"canopy/{vehicle_id}/cmd",
                command_payload(vehicle_id, action, self.token, request_id),
                qos=1,
                retain=False,
            )
        except aiomqtt.MqttError as exc:
            self._pending.pop(request_id, None)
            raise LinkDown(f"broker {self.broker}: {exc}") from None
        return request_id

    async def wait_ack(self, request_id: str, timeout_s: float) -> dict[str, Any] | None:
        """The vehicle's acknowledgement of `request_id`, or None if none came within `timeout_s`."""
        fut = self._pending.get(request_id)
        if fut is None:
            return None
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout_s)
        except asyncio.TimeoutError:
            return None
        finally:
            self._pending.pop(request_id, None)


async def cancel(task: asyncio.Task) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError, Exception):
        await task
