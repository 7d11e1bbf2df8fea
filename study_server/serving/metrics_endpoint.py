"""`serve --metrics-port`: each serving process's Prometheus endpoint (docs/deployment.md,
"Prometheus and Grafana", names every series and gives the PromQL).

Off by default: a lab that runs Prometheus turns it on, on loopback unless told otherwise
(``--metrics-host``; a Prometheus on another machine of the lab's network scrapes the host's
private address, which the firewall opens to it alone). The endpoint has no key, as exporters
have none: it holds no personal data. Its series are the process's counters
(``server/metrics.py``: fixed words as labels, never a code, recruiting ID or participant ID),
what this module reads at each scrape (participants in memory by phase, open pages, the gate's
refusals; on an entry of ``serve --workers``: its workers up and their restarts, and a host's
load as the front sees it), and prometheus-client's own process figures (CPU seconds, resident
memory, open files) and Python's (garbage collections). Nothing is logged per request.

With ``--workers N`` the entry answers at ``--metrics-port`` and worker ``i`` (0-based) at
``--metrics-port + 1 + i``, the same offsets as their ``--port``s: one scrape target per
process, each restarted worker back on its own.
"""

from __future__ import annotations

import http.server
import ipaddress
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    GC_COLLECTOR,
    PLATFORM_COLLECTOR,
    PROCESS_COLLECTOR,
    CollectorRegistry,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, InfoMetricFamily
from prometheus_client.registry import Collector

from study_server.server import metrics
from study_server.server.metrics import PREFIX, label
from study_server.serving.drain import draining

_ERROR_LOG = metrics.ErrorLogCounter()


@dataclass(frozen=True)
class MetricsOptions:
    """`serve`'s Prometheus endpoint (docs/deployment.md, "Prometheus and Grafana")."""

    metrics_port: int | None = None
    """Serve Prometheus metrics on this port (default: none). With --workers N the entry
    answers here and worker i at --metrics-port + 1 + i (as their --port)."""
    metrics_host: str = "127.0.0.1"
    """Address of the metrics endpoint: loopback for a Prometheus on this machine; the host's
    private address for one on the lab's network (open the port to it alone: the endpoint has
    no key, and holds no codes, recruiting IDs or participant IDs)."""
    metrics_path: str = "/metrics"
    """Path of the metrics endpoint (anything else answers 404)."""

    def __post_init__(self) -> None:
        if not self.metrics_path.startswith("/"):
            raise ValueError(f"--metrics-path must start with /, got {self.metrics_path!r}")


class _Read(Collector):
    """Figures read at each scrape by ``read`` (yields metric families)."""

    def __init__(self, read: Callable[[], Iterator[Any]]):
        self._read = read

    def collect(self) -> Iterator[Any]:
        yield from self._read()


class MetricsEndpoint:
    """One process's endpoint: its registry and the HTTP server answering at its path."""

    def __init__(self, opts: MetricsOptions, role: str, host_id: str | None, protocol: str):
        assert opts.metrics_port is not None
        self.opts = opts
        self.registry = CollectorRegistry()
        for c in (*metrics.ALL, PROCESS_COLLECTOR, PLATFORM_COLLECTOR, GC_COLLECTOR):
            self.registry.register(c)
        info = {"role": role, "host": host_id or "", "protocol": label(protocol)}

        def read_info() -> Iterator[Any]:
            yield InfoMetricFamily(f"{PREFIX}_process", "What this process serves", value=info)

        self.registry.register(_Read(read_info))
        try:
            self.httpd = http.server.ThreadingHTTPServer(
                (opts.metrics_host, opts.metrics_port), _handler(self.registry, opts.metrics_path)
            )
        except OSError as e:
            raise SystemExit(
                f"error: --metrics-port {opts.metrics_port} on {opts.metrics_host}: {e.strerror}"
            ) from None
        self.httpd.daemon_threads = True
        threading.Thread(target=self.httpd.serve_forever, name="metrics", daemon=True).start()
        _install_error_counter()

    def add(self, read: Callable[[], Iterator[Any]]) -> None:
        """More figures, read by ``read`` at each scrape."""
        self.registry.register(_Read(read))

    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        shown = f"[{host}]" if ":" in str(host) else host
        return f"http://{shown}:{port}{self.opts.metrics_path}"

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    def announce(self) -> str:
        """The line ``serve`` prints: where to scrape, and a note beyond loopback."""
        line = f"Prometheus metrics: {self.url()}"
        try:
            local = ipaddress.ip_address(self.opts.metrics_host).is_loopback
        except ValueError:
            local = self.opts.metrics_host == "localhost"
        if not local:
            line += " (no key: open this port to your Prometheus alone)"
        return line


def _install_error_counter() -> None:
    root = logging.getLogger()
    if _ERROR_LOG not in root.handlers:
        root.addHandler(_ERROR_LOG)


def _handler(registry: CollectorRegistry, path: str) -> type[http.server.BaseHTTPRequestHandler]:
    class Metrics(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            if self.path.split("?", 1)[0] != path:
                self.send_error(404)
                return
            body = generate_latest(registry)
            self.send_response(200)
            self.send_header("Content-Type", CONTENT_TYPE_LATEST)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:
            pass  # a scrape every 15 s is no news

    return Metrics


def start(opts: MetricsOptions, role: str, data: Any, protocol: str) -> MetricsEndpoint | None:
    """The endpoint ``opts`` asks for (None: none), for a process serving ``data`` (its host
    id read from the folder's mark, serving/shard.py)."""
    if opts.metrics_port is None:
        return None
    from study_server.serving.shard import host_of

    try:
        host_id = host_of(data)
    except ValueError:
        host_id = None  # serve refuses such a folder itself, with the reason
    return MetricsEndpoint(opts, role, host_id, protocol)


def app_figures(app: Any) -> Callable[[], Iterator[Any]]:
    """What a serving process (``app``: a ``web.app.StudyApp``) has at the moment."""

    def read() -> Iterator[Any]:
        phases = GaugeMetricFamily(
            f"{PREFIX}_participants", "Participants' sessions in memory, by phase", labels=["phase"]
        )
        counts: dict[str, int] = {}
        for session in app.registry.live():
            phase = str(session.view().phase)
            counts[phase] = counts.get(phase, 0) + 1
        for phase, n in sorted(counts.items()):
            phases.add_metric([label(phase)], n)
        yield phases
        pages = "Participant pages connected (websockets)"
        yield GaugeMetricFamily(f"{PREFIX}_pages", pages, value=len(app.clients))
        why = "Websockets and messages the gate refused, by kind (web/gate.py)"
        refused = CounterMetricFamily(f"{PREFIX}_refused", why, labels=["kind"])
        for kind, n in sorted(dict(app.gate.refused).items()):
            refused.add_metric([label(kind)], n)
        yield refused

    return read


def entry_figures(workers: list[Any], load: Any | None) -> Callable[[], Iterator[Any]]:
    """What the entry of ``serve --workers`` has: its workers (``web.workers.Worker``) and, on
    a host of several, its load (``serving.host.HostLoad``)."""

    def read() -> Iterator[Any]:
        up = GaugeMetricFamily(
            f"{PREFIX}_worker_up", "1 while the worker process runs", labels=["worker"]
        )
        restarts = CounterMetricFamily(
            f"{PREFIX}_worker_restarts", "Restarts of the worker after it died", labels=["worker"]
        )
        for w in workers:
            up.add_metric([str(w.index)], 1 if w.proc.poll() is None else 0)
            restarts.add_metric([str(w.index)], len(w.restarts))
        yield up
        yield restarts
        if load is not None:
            taken = "Places taken on this host, as the front counts them"
            yield GaugeMetricFamily(f"{PREFIX}_host_live", taken, value=load.live())
            most = "This host's --max-concurrent"
            yield GaugeMetricFamily(f"{PREFIX}_host_capacity", most, value=load.capacity)
            drains = "1 while the host drains (study-server drain): no new arrival"
            yield GaugeMetricFamily(
                f"{PREFIX}_host_draining", drains, value=int(draining(load.store.root))
            )

    return read
