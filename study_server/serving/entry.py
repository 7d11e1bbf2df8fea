"""What the entry of ``serve --workers N`` says, checks and answers, for one host or several."""

from __future__ import annotations

import socket
from dataclasses import dataclass
from typing import Any

from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.serving.host import HostLoad, answer
from study_server.serving.routes import PREFIX
from study_server.serving.shard import mark_host


def busy_ports(host: str, ports: list[int]) -> None:
    """SystemExit naming the first of ``ports`` on ``host`` that something else holds: nginx's
    configuration routes each worker's path to its port, so a worker may not move to another."""
    for port in ports:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host.strip("[]"), port))
            except OSError as e:
                raise SystemExit(
                    f"error: port {port} on {host} is taken ({e.strerror}): worker ports are "
                    "--port + 1 ... --port + --workers, as `deploy-nginx` wrote them; free it "
                    "or choose another --port (and write the nginx configuration again)"
                ) from None


def mark_shard(cfg: Any) -> None:
    """A host of several (``--host-id``): its data folder marked as its shard, or SystemExit."""
    if cfg.shard.host_id is None:
        return
    try:
        mark_host(cfg.data, cfg.shard.host_id)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


@dataclass
class HostAnswers:
    """What the entry tells the front (serving/host.py): its load and whom it holds."""

    load: HostLoad
    id_param: str | None  # the open link's recruiting-ID parameter (None: no open link)

    def answer(self, path: str, query: str) -> tuple[int, bytes]:
        return answer(path, query, self.load, self.id_param)


def host_answers(cfg: Any, store: ParticipantStore) -> HostAnswers | None:
    if cfg.shard.host_id is None:
        return None
    protocol = load_protocol(cfg.protocol, allow_outside=cfg.allow_outside_paths)
    rec = protocol.recruitment
    load = HostLoad(store, cfg.shard.host_id, cfg.shard.max_concurrent)
    return HostAnswers(load, rec.id_param if rec is not None else None)


def entry_links(cfg: Any) -> str:
    """The lines naming the study's one address and its open link (``cfg``: a ServeConfig),
    whatever the number of workers: the platform gets one link. A host of several names its
    own path for the links `participant new` makes on it; the open link is the front's."""
    from study_server.web.serve import open_link_url

    base = (cfg.base_url or f"http://{cfg.host}:{cfg.port}").rstrip("/") + "/"
    host_id = cfg.shard.host_id
    own = f"{base}{PREFIX.strip('/')}/{host_id}/" if host_id else base
    lines = f"Open {own}?p=<token> (`participant new --base-url {own}` on this host).\n"
    protocol = load_protocol(cfg.protocol, allow_outside=cfg.allow_outside_paths)
    if (rec := protocol.recruitment) is not None:
        lines += f"Open link for {rec.platform}: {open_link_url(base, protocol.name, rec)}\n"
    return lines
