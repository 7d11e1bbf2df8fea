"""What the entry of ``serve --workers N`` says and checks, the same for one host or several."""

from __future__ import annotations

import socket
from typing import Any

from study_server.server.protocol import load_protocol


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


def entry_links(cfg: Any, host_id: str) -> str:
    """The lines naming the study's one address and its open link (``cfg``: a ServeConfig),
    whatever the number of workers: the platform gets one link."""
    from study_server.web.serve import open_link_url

    base = (cfg.base_url or f"http://{cfg.host}:{cfg.port}").rstrip("/") + "/"
    lines = f"Open {base}?p=<token> (the link `study-server participant new` prints).\n"
    protocol = load_protocol(cfg.protocol, allow_outside=cfg.allow_outside_paths)
    if (rec := protocol.recruitment) is not None:
        lines += f"Open link for {rec.platform}: {open_link_url(base, protocol.name, rec)}\n"
    return lines
