"""`study-server serve`: the participant-facing web app (a viser server).

``StudyApp`` is the viser server, its gate (``web/gate.py``: who may connect, how much they may
send), the session registry and the open link; it makes one ``ClientApp`` (``web/client.py``) per
browser connection, on connect, and drops it on disconnect, and knows which browser shows which
participant (a second window or a reload takes them over). The command line and the process's
start-up are ``web/serve.py``.
"""

from __future__ import annotations

import threading

import viser

from study_server.server.bonus_pool import BonusPool
from study_server.server.open_link import OpenLink
from study_server.server.protocol import Protocol
from study_server.server.registry import RELEASE_AFTER_S, SessionRegistry
from study_server.server.session import Session
from study_server.server.storage import ParticipantStore
from study_server.web.client import ClientApp
from study_server.web.gate import Gate, GateLimits, OriginPolicy
from study_server.web.scene import configure_server

__all__ = ["HUD_WIDTH_PX", "ClientApp", "StudyApp"]

# The control panel (the HUD) is docked beside the play area, never over it: the canvas is the
# rest of the window and the camera fits the world into it (scene.fit_fov).
HUD_WIDTH_PX = 220


class StudyApp:
    """The viser server with one ClientApp per connected browser."""

    def __init__(
        self,
        protocol: Protocol,
        store: ParticipantStore,
        host: str = "127.0.0.1",
        port: int = 8080,
        verbose: bool = False,
        lock_sha256: str | None = None,
        limits: GateLimits | None = None,
        base_url: str | None = None,
        release_after_s: float | None = RELEASE_AFTER_S,
        open_link_per_minute: int = 20,
        open_link_max: int = 1000,
        open_link_per_address: int = 5,
    ):
        self.protocol = protocol
        self.store = store
        self.base_url = base_url
        # The sessions' deferred bonuses are settled in one child process, off this process's
        # GIL (server/bonus_pool.py); it starts with the first settle, or ``start_children``.
        self.bonus_pool = BonusPool()
        self.registry = SessionRegistry(
            store, protocol, lock_sha256=lock_sha256, release_after_s=release_after_s,
            on_release=self._released, bonus_pool=self.bonus_pool,
        )  # fmt: skip
        self.open_link = OpenLink(
            store, protocol, per_minute=open_link_per_minute, max_participants=open_link_max,
            per_address=open_link_per_address,
        )  # fmt: skip
        # Who may connect and how much they may send: web/gate.py.
        self.gate = Gate(limits or GateLimits(), OriginPolicy(host, base_url))
        with self.gate.installed():
            self.server = viser.ViserServer(
                host=host, port=port, label="Lunar Lander", verbose=verbose
            )
        self.gate.bind(self.server)
        configure_server(self.server, HUD_WIDTH_PX, "medium")
        self.clients: dict[int, ClientApp] = {}
        self._owner: dict[str, ClientApp] = {}  # participant id -> the browser showing it
        self.stopping = False
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def url(self, token: str | None = None) -> str:
        base = f"http://{self.server.get_host()}:{self.port}/"
        if self.base_url:
            base = self.base_url.rstrip("/") + "/"
        return base + (f"?p={token}" if token else "")

    # async: viser awaits these in order on its event loop, so a quick reconnect can never see
    # its disconnect handled before its connect.
    async def _connect(self, client: viser.ClientHandle) -> None:
        c = ClientApp(self, client)
        with self._lock:
            self.clients[client.client_id] = c

    async def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            c = self.clients.pop(client.client_id, None)
            if c is not None:
                for pid, owner in list(self._owner.items()):
                    if owner is c:
                        del self._owner[pid]
        if c is not None:
            c.close()

    def claim(self, participant_id: str, client: ClientApp) -> None:
        """``client`` now shows this participant; a window that showed them before lets go."""
        with self._lock:
            old = self._owner.get(participant_id)
            self._owner[participant_id] = client
        if old is not None and old is not client:
            why = "reloaded" if client.reloaded else "taken_over"
            old.post(lambda: old.detach(show_elsewhere=True, abort=why))

    def _released(self, participant_id: str, session: Session, why: str) -> None:
        with self._lock:
            owner = self._owner.pop(participant_id, None)
        if owner is not None:
            owner.post(lambda: owner.let_go(session, follow=why == "recovered"))

    def client_for(self, participant_id: str) -> ClientApp | None:
        with self._lock:
            return self._owner.get(participant_id)

    def stop(self) -> None:
        self.stopping = True
        with self._lock:
            clients = list(self.clients.values())
        for c in clients:
            c.close()
        for c in clients:  # their last events (browser_detached) go in before the logs close
            c.worker.join(timeout=5.0)
        self.server.stop()
        self.registry.close_all()
        self.bonus_pool.close()
