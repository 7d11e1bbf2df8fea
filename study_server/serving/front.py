"""`study-server front`: where each participant goes in a study served from several hosts.

It runs beside nginx on the front machine and answers nginx's ``/`` (the platform's open link
and any link without a host path); nginx does the rest of the routing (``deploy-nginx``). For
each arrival it asks every host's entry (serving/host.py) at once:

- a link's code (``?p=``) or a recruiting ID a host already holds goes back to that host
  (``/s/<host>/?...``), whichever host the front would pick now: at once when their session has
  begun there (a participant in session always gets back in); a personal link not yet opened
  (``participant new``) only when that host has a free place and does not drain, else it waits
  as below, as the open link does;
- a recruiting ID that is new goes to the host with the most free places (``--max-concurrent``
  minus its participants; none on a host that drains, ``study-server drain``), and the front
  remembers that host for it for ``REMEMBER_S`` so a second tab opened before the participant
  exists lands on the same host;
- when no host has a free place, the arrival waits on a page that says so and asks again every
  ``--retry-s``; a place that frees starts them; after ``--max-wait-s`` the page gives the
  platform's screened-out code (the protocol's ``[recruitment]``), or asks them to return the
  study on the platform when there is none.

A host that does not answer within ``ASK_TIMEOUT_S`` is left out (its participants' own links
reach it through nginx all the same). The recruiting ID is kept only in memory, as a keyed hash,
and nothing is logged with a query string.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import hmac
import html
import http.client
import http.server
import json
import logging
import secrets
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from study_server.paths import STUDY_PROTOCOL
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.recruitment import STUDY_PARAM
from study_server.serving.host import LOAD_PATH, WHERE_PATH
from study_server.serving.routes import PREFIX, parse_host
from study_server.web.stop_signal import StopSignal

log = logging.getLogger(__name__)

ASK_TIMEOUT_S = 3.0
REMEMBER_S = 600.0
WAIT_PARAM = "_waiting_since"  # the waiting page's own parameter (never passed to a host)


@dataclass(frozen=True)
class HostRef:
    name: str
    address: str  # host:port of its serve entry


def ask(host: HostRef, path: str, query: str = "") -> tuple[int, dict] | None:
    """(status, JSON) of the host's answer, or None when it does not answer."""
    name, _, port = host.address.rpartition(":")
    try:
        conn = http.client.HTTPConnection(name.strip("[]"), int(port), timeout=ASK_TIMEOUT_S)
        try:
            conn.request("GET", path + (f"?{query}" if query else ""))
            resp = conn.getresponse()
            return resp.status, json.loads(resp.read() or b"{}")
        finally:
            conn.close()
    except (OSError, ValueError, http.client.HTTPException):
        return None


class Front:
    """The assignment of arrivals to hosts (thread-safe)."""

    def __init__(self, hosts: list[HostRef], id_param: str | None, max_wait_s: float):
        self.hosts, self.id_param, self.max_wait_s = hosts, id_param, max_wait_s
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(4, 2 * len(hosts)))
        self._key = secrets.token_bytes(32)  # the remembered IDs' hashes mean nothing after
        self._given: dict[bytes, tuple[str, float]] = {}  # hashed ID -> (host, when)
        self._lock = threading.Lock()

    def _all(
        self, path: str, query: str = "", names: list[str] | None = None
    ) -> dict[str, tuple[int, dict] | None]:
        asked = [h for h in self.hosts if names is None or h.name in names]
        futures = {h.name: self._pool.submit(ask, h, path, query) for h in asked}
        return {name: f.result() for name, f in futures.items()}

    def _hashed(self, rid: str) -> bytes:
        return hmac.new(self._key, rid.encode("utf-8", "replace"), hashlib.sha256).digest()

    def place(self, params: dict[str, str], query: str) -> str | None:
        """The host for this arrival, or None: it waits (no host it may go to has a place)."""
        rid = params.get(self.id_param or "", "") if STUDY_PARAM in params else ""
        token = params.get("p", "")
        if token or rid:
            for name, got in self._all(WHERE_PATH, query).items():
                if got is not None and got[0] == 200:
                    if got[1].get("started", True):  # in session: always back in
                        return name
                    return self._choose(self._hashed(f"p:{token}" if token else rid), [name])
        if not rid:  # a code no host knows, or no code: the first host's page asks for it
            return self.hosts[0].name
        return self._choose(self._hashed(rid), [h.name for h in self.hosts])

    def _choose(self, key: bytes, names: list[str]) -> str | None:
        """Of ``names``, the host with the most free places for the arrival ``key`` (the one
        it was given already, if so), or None when none has one."""
        with self._lock:
            now = time.monotonic()
            self._given = {k: v for k, v in self._given.items() if now - v[1] < REMEMBER_S}
            if key in self._given:
                return self._given[key][0]
        loads = self._all(LOAD_PATH, names=names)
        free = {  # a draining host (serving/drain.py) takes nobody new
            name: got[1]["capacity"] - got[1]["live"]
            for name, got in loads.items()
            if got is not None and got[0] == 200 and not got[1].get("draining")
        }
        with self._lock:
            if key in self._given:  # another tab of theirs was placed meanwhile
                return self._given[key][0]
            # Arrivals the front sent on since the hosts counted count too (their pages may
            # not have reached the host yet).
            for host, at in self._given.values():
                if host in free and time.monotonic() - at < 2.0:
                    free[host] -= 1
            best = max(free, key=lambda n: (free[n], -ord(n[0])), default=None)
            if best is None or free[best] <= 0:
                return None
            self._given[key] = (best, time.monotonic())
            return best


def waiting_page(query: str, since: float, retry_s: float) -> bytes:
    again = urllib.parse.urlencode(
        {**dict(urllib.parse.parse_qsl(query)), WAIT_PARAM: f"{since:.0f}"}
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<meta http-equiv='refresh' content='{retry_s:.0f};url=/?{html.escape(again)}'>"
        "<title>Please wait</title></head><body style='font-family:sans-serif;max-width:36em;"
        "margin:4em auto'><h1>Every place in the study is taken right now</h1>"
        "<p>Please keep this page open: it checks every few seconds and starts the study as "
        "soon as a place frees.</p></body></html>"
    ).encode()


def gave_up_page(code_url: str | None, code: str | None) -> bytes:
    if code_url:
        shown, link = html.escape(code or ""), html.escape(code_url)
        what = (f"<p>Please use this code on the platform: <b>{shown}</b>, or "
                f"<a href='{link}'>go back to the platform</a>.</p>")  # fmt: skip
    else:
        what = "<p>Please return the study on the platform; you will not be penalised.</p>"
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>Study full</title></head>"
        "<body style='font-family:sans-serif;max-width:36em;margin:4em auto'>"
        f"<h1>No place became free in time</h1>{what}</body></html>"
    ).encode()


def _handler(front: Front, retry_s: float, spec: Any) -> type[http.server.BaseHTTPRequestHandler]:
    class Entry(http.server.BaseHTTPRequestHandler):
        def _send(self, status: int, body: bytes = b"", location: str | None = None) -> None:
            self.send_response(status)
            if location is not None:
                self.send_header("Location", location)
            self.send_header("Cache-Control", "no-store")
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            url = urllib.parse.urlsplit(self.path)
            if url.path != "/":
                self._send(404)
                return
            pairs = [(k, v) for k, v in urllib.parse.parse_qsl(url.query) if k != WAIT_PARAM]
            params = {k: v[:200] for k, v in pairs}
            query = urllib.parse.urlencode(pairs)
            host = front.place(params, query)
            if host is not None:
                self._send(302, location=f"{PREFIX}{host}/" + (f"?{query}" if query else ""))
                return
            try:
                since = float(dict(urllib.parse.parse_qsl(url.query)).get(WAIT_PARAM, ""))
            except ValueError:
                since = time.time()
            since = min(since, time.time())
            if time.time() - since > front.max_wait_s:
                url_ = spec.url("screened_out") if spec is not None else None
                self._send(200, gave_up_page(url_, spec.code("screened_out") if spec else None))
                return
            self._send(200, waiting_page(query, since, retry_s))

        def log_message(self, format: str, *args: Any) -> None:
            pass  # a query string holds codes and recruiting IDs: never logged

    return Entry


@dataclass
class FrontConfig:
    """Send each arrival to its host, in a study served from several hosts (run beside nginx on
    the front machine; docs/deployment.md)."""

    hosts: tuple[str, ...]
    """The hosts, NAME=ADDRESS:PORT each: their `serve --host-id NAME --port PORT` entry."""
    protocol: Path = STUDY_PROTOCOL
    """The study's protocol (its [recruitment] table names the open link's ID parameter and
    the screened-out code given after the longest wait)."""
    host: str = "127.0.0.1"
    """Address to listen on (nginx's `deploy-nginx --entry`)."""
    port: int = 8070
    """Port to listen on."""
    max_wait_s: float = 600.0
    """Longest an arrival waits for a free place; then they get the platform's code."""
    retry_s: float = 5.0
    """How often the waiting page asks again."""
    allow_outside_paths: bool = False
    """Let the protocol's files lie anywhere (as serve's option)."""

    def run(self) -> None:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
        try:
            refs = []
            for spec in self.hosts:
                name, address = parse_host(spec)
                if ":" not in address.rsplit("]", 1)[-1]:
                    raise ValueError(f"--hosts {spec!r}: give NAME=ADDRESS:PORT")
                refs.append(HostRef(name, address))
            if not refs:
                raise ValueError("--hosts: name at least one host")
            protocol = load_protocol(self.protocol, allow_outside=self.allow_outside_paths)
        except (ValueError, ProtocolError) as e:
            raise SystemExit(f"error: {e}") from None
        if not (self.max_wait_s > 0 and self.retry_s > 0):
            raise SystemExit("error: --max-wait-s and --retry-s must be > 0")
        rec = protocol.recruitment
        front = Front(refs, rec.id_param if rec is not None else None, self.max_wait_s)
        stop = StopSignal()
        httpd = http.server.ThreadingHTTPServer(
            (self.host, self.port), _handler(front, self.retry_s, rec)
        )
        threading.Thread(target=httpd.serve_forever, name="front", daemon=True).start()
        print(f"study-server front: {len(refs)} hosts ({', '.join(h.name for h in refs)}), "
              f"listening on {self.host}:{self.port}. Ctrl-C stops.", flush=True)  # fmt: skip
        try:
            stop.wait()
        finally:
            httpd.shutdown()
            httpd.server_close()
