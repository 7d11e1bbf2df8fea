"""Every use of viser's internals, in one module: what each reads, and why no public API does it.

viser is pinned exactly (``viser==1.1.1`` in pyproject.toml) because the app needs things its
public API does not offer; each is a function here, and nothing else in the project touches a
private attribute of viser or the wire format of its websocket. Upgrading viser means checking
each of these against the new version (importing this module with another version fails).

- ``run_js``: run JavaScript in one client's page. viser 1.1.1 has no key-event API, no per-client
  script and no way to send a page anything but GUI and scene state; the key bridge, the page
  chrome, the survey's scales and the completion redirect all need it. It queues viser's own
  ``RunJavascriptMessage`` on the client's connection (``ClientHandle._websock_connection``).
- ``gui_uuid``: the uuid of a GUI element (``handle._impl.uuid``). The page writes its own
  messages into a hidden text input as viser's ``GuiUpdateMessage`` for that uuid.
- ``queue_pose``: move a scene node without viser's setters, whose ``np.allclose`` per value was
  most of a frame's drawing (web/scene.py; tests/test_scene.py compares the two paths): it sets
  the node's ``_impl`` pose and queues ``SetPositionMessage`` / ``SetOrientationMessage`` through
  ``_impl.api._queue_scene_message`` as the setters do.
- ``websockets_serve_wrapped``: viser builds its websockets server inside
  ``WebsockServer._background_worker`` (``viser/infra/_infra.py``) with ``max_size=50 MiB`` and
  its own ``process_request``, taking neither from its caller. For the few milliseconds
  ``ViserServer()`` takes to start it, ``websockets.asyncio.server.serve`` is replaced by a
  wrapper that may change those arguments (a lock keeps two servers from swapping at once); it
  fails loudly if viser did not call it.
- ``wrap_receive``: viser's ``_message_consumer`` awaits ``connection.recv()`` for every message
  of a connection, so a replacement ``recv`` set on the connection at its handshake sees every
  frame before viser decodes it (the gate meters and checks them there).
- ``live_connection``: the raw websockets connection of a client id
  (``ViserServer._websock_server._live_connections``), to close it from the app.
- ``decode_page_message``: viser's wire format from the page to the server, a msgpack map with a
  ``"type"`` naming a ``viser._messages`` class and that class's fields (``Message.deserialize``
  builds the class from it without checking a field); ``messages`` is that module, for the
  bench's page client, which speaks the wire like viser's page.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import viser
import websockets.asyncio.server as ws_server
from viser import _messages as messages  # the wire's message classes

VISER_VERSION = "1.1.1"
if viser.__version__ != VISER_VERSION:  # every function below was checked against this one
    raise ImportError(
        f"study_server.web needs viser {VISER_VERSION} exactly (it relies on its internals: "
        f"study_server/web/viser_internals.py), found {viser.__version__}"
    )

__all__ = [
    "VISER_VERSION",
    "decode_page_message",
    "gui_uuid",
    "live_connection",
    "messages",
    "queue_pose",
    "run_js",
    "websockets_serve_wrapped",
    "wrap_receive",
]

_SERVE_LOCK = threading.Lock()


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in this one client's page."""
    client._websock_connection.queue_message(messages.RunJavascriptMessage(source=source))
    client.flush()


def gui_uuid(handle: Any) -> str:
    """The uuid viser's page names a GUI element by (the target of its ``GuiUpdateMessage``)."""
    return handle._impl.uuid


def queue_pose(
    node: Any,
    position: tuple[float, float, float] | None,
    wxyz: tuple[float, float, float, float] | None,
) -> None:
    """``node.position = position`` and ``node.wxyz = wxyz`` (None: unchanged) as viser's setters
    do them, without their comparison with the pose already sent."""
    impl = node._impl
    if position is not None:
        impl.position[:] = position
        impl.api._queue_scene_message(messages.SetPositionMessage(impl.name, position))
    if wxyz is not None:
        impl.wxyz[:] = wxyz
        impl.api._queue_scene_message(messages.SetOrientationMessage(impl.name, wxyz))


@contextlib.contextmanager
def websockets_serve_wrapped(adjust: Callable[[dict[str, Any]], None]) -> Iterator[None]:
    """Wrap the body (``viser.ViserServer(...)``): the websockets server it starts is built with
    the keyword arguments ``adjust`` made of viser's (it changes the dict in place)."""
    original = ws_server.serve
    called = 0

    def serve(handler: Any, *args: Any, **kwargs: Any) -> Any:
        nonlocal called
        called += 1
        adjust(kwargs)
        return original(handler, *args, **kwargs)

    with _SERVE_LOCK:
        ws_server.serve = serve  # type: ignore[misc,assignment]
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]
    if not called:
        raise RuntimeError(
            "viser did not build its server through websockets.asyncio.server.serve: the "
            "gate is not installed (viser is pinned; see study_server/web/viser_internals.py)"
        )


def wrap_receive(connection: Any, wrap: Callable[[Callable], Callable]) -> None:
    """Give ``connection`` (a websockets ServerConnection viser will consume) the ``recv`` that
    ``wrap`` makes of its own."""
    connection.recv = wrap(connection.recv)


def live_connection(server: viser.ViserServer, client_id: int) -> Any:
    """The websockets connection of ``client_id`` (None once it is gone)."""
    return server._websock_server._live_connections.get(client_id)


def decode_page_message(raw: object) -> dict[str, Any] | None:
    """The map one page frame holds (``"type"`` and the message's fields), or None when the frame
    is not one (text, not msgpack, not a map, no type)."""
    if not isinstance(raw, bytes):
        return None
    try:
        data = msgspec.msgpack.decode(raw)
    except (msgspec.DecodeError, RecursionError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("type"), str):
        return None
    return data
