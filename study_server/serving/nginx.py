"""`study-server deploy-nginx`: the proxy's configuration for a given set of hosts and processes.

One template (``deploy/nginx-study.conf``) filled in by one function: nothing to write by hand
per worker or per host. ``render`` is what the command prints and what the tests install.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

from study_server.paths import PROJECT
from study_server.serving.routes import (
    DEFAULT_HOST_ID,
    Process,
    host_entries,
    parse_host,
    processes,
)

TEMPLATE = PROJECT / "deploy" / "nginx-study.conf"


def locations(procs: list[Process], entries: list[Process] = ()) -> str:
    """Two routes per process: its pages under ``/s/<name>/`` and its websocket at
    ``/s/<name>`` (viser's client drops the trailing slash); both lose the prefix on the way.
    A host's entry gets its path exactly, ``/s/<host>/`` (its answers to the front, on other
    paths, are never routed from outside)."""
    out = [
        f"    location = {e.prefix} {{\n        proxy_pass http://{e.address}/;\n    }}\n"
        for e in entries
    ]
    for p in procs:
        out.append(
            f"    location {p.prefix} {{\n        proxy_pass http://{p.address}/;\n    }}\n"
            f"    location = {p.prefix.rstrip('/')} {{\n"
            f"        proxy_pass http://{p.address}/;\n    }}\n"
        )
    return "".join(out).rstrip("\n")


def fill(template: str, values: dict[str, str]) -> str:
    """``template`` with every ``@NAME@`` replaced; ValueError if one is left over."""
    for name, value in values.items():
        template = template.replace(f"@{name}@", value)
    left = sorted(set(re.findall(r"@[A-Z_]+@", template)))
    if left:
        raise ValueError(f"{TEMPLATE.name}: not filled in: {', '.join(left)}")
    return template


@dataclass
class DeployNginx:
    """Print the nginx configuration for the study's hosts and serving processes (install it
    as /etc/nginx/conf.d/study.conf; docs/deployment.md)."""

    server_name: str
    """The public host name participants open (study.example.org)."""
    public_url: str | None = None
    """The address participants open (= serve --base-url); default https://SERVER_NAME."""
    entry: str = "127.0.0.1:8080"
    """Where `/` goes (links and the open link): `serve` --port on a single host (with or
    without --workers), else `study-server front` on this machine."""
    hosts: tuple[str, ...] = ()
    """The study's hosts, NAME=ADDRESS each (a=10.0.0.2 b=10.0.0.3; NAME is that host's serve
    --host-id, and --entry is then `study-server front`); default one host at the entry's
    address."""
    workers: int = 1
    """serve --workers on each host: its processes listen on the ports after --port."""
    port: int = 8080
    """serve --port on each host."""
    http_listen: str = "80"
    """nginx's plain-http listen (it only redirects to https)."""
    https_listen: str = "443"
    """nginx's https listen."""
    cert: str | None = None
    """Certificate chain (PEM); default Let's Encrypt's for SERVER_NAME."""
    key: str | None = None
    """Its private key (PEM); default Let's Encrypt's for SERVER_NAME."""
    access_log: str = "/var/log/nginx/study.access.log"
    """The study's access log: paths only, never query strings (codes, recruiting IDs)."""
    error_log: str = "/var/log/nginx/study.error.log"
    """The study's error log: critical conditions only (see the template)."""
    out: Path | None = None
    """Write the configuration here instead of printing it."""

    def host_list(self) -> list[tuple[str, str]]:
        if self.hosts:
            return [parse_host(h) for h in self.hosts]
        return [(DEFAULT_HOST_ID, self.entry.rsplit(":", 1)[0])]

    def render(self) -> str:
        hosts, several = self.host_list(), bool(self.hosts)
        procs = processes(hosts, self.workers, self.port, several)
        entries = host_entries(hosts, self.port) if several else []
        live = f"/etc/letsencrypt/live/{self.server_name}"
        return fill(
            TEMPLATE.read_text(encoding="utf-8"),
            {
                "SERVER_NAME": self.server_name,
                "PUBLIC_URL": (self.public_url or f"https://{self.server_name}").rstrip("/"),
                "HTTP_LISTEN": self.http_listen,
                "HTTPS_LISTEN": self.https_listen,
                "CERT": self.cert or f"{live}/fullchain.pem",
                "KEY": self.key or f"{live}/privkey.pem",
                "ACCESS_LOG": self.access_log,
                "ERROR_LOG": self.error_log,
                "ENTRY": self.entry,
                "PROCESSES": locations(procs, entries),
            },
        )

    def run(self) -> None:
        try:
            text = self.render()
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if self.out is None:
            sys.stdout.write(text)
        else:
            self.out.write_text(text, encoding="utf-8")
            print(f"wrote {self.out}; check it with `sudo nginx -t`", flush=True)
