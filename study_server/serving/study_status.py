"""`study-server status`: every serving process and host of the study in one table, from their
Prometheus endpoints (``serve --metrics-port``; docs/deployment.md, "One table for the whole
study").

Given each host's entry endpoint (``a=10.0.0.2:9100``, or a single ``serve``'s), it scrapes it,
finds the entry's workers there (``study_server_worker_up{worker="i"}``: worker ``i`` answers at
the entry's port + 1 + i), scrapes them all twice ``--interval-s`` apart and prints one row per
process, one per host (its totals, its places as the front counts them, whether it drains) and
one for the study: participants in session and playing, open pages, the loop rate of a playing
session (50 Hz: on time) and the p99 step interval over the interval, aborts and errors since
the process started, restarts, CPU and memory. A process that does not answer is a row saying
so. It reads what Prometheus would (no code, no ID is there), so it runs anywhere the endpoints
are reachable (the analyst's machine over an ssh tunnel, the front); the participant-level view
is the monitor's (``serve --monitor-port``, ``study-server monitor``: serving/monitor_all.py).
"""

from __future__ import annotations

import http.client
import time
from dataclasses import dataclass

from prometheus_client.parser import text_string_to_metric_families

from study_server.serving.routes import host_ports

Samples = dict[tuple[str, tuple], float]
TIMEOUT_S = 3.0


def scrape(address: str, path: str = "/metrics") -> Samples | None:
    """(name, sorted labels) -> value of one endpoint, or None when it does not answer."""
    host, _, port = address.rpartition(":")
    try:
        conn = http.client.HTTPConnection(host.strip("[]"), int(port), timeout=TIMEOUT_S)
        try:
            conn.request("GET", path)
            resp = conn.getresponse()
            text = resp.read().decode("utf-8", "replace")
        finally:
            conn.close()
        if resp.status != 200:
            return None
        return {
            (s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text)
            for s in family.samples
        }
    except (OSError, ValueError, http.client.HTTPException):
        return None


def total(s: Samples, name: str, **match: str) -> float:
    """The sum of ``name``'s samples whose labels include ``match``."""
    want = set(match.items())
    return sum(v for (n, labels), v in s.items() if n == name and want <= set(labels))


def p99_between(a: Samples, b: Samples) -> float | None:
    """histogram_quantile(0.99) of the step intervals observed between two scrapes (seconds)."""
    name = "study_server_step_interval_seconds_bucket"
    buckets = sorted(
        (float(dict(labels)["le"]), v - a.get((n, labels), 0.0))
        for (n, labels), v in b.items()
        if n == name
    )
    if not buckets or buckets[-1][1] <= 0:
        return None
    rank, below, lower = 0.99 * buckets[-1][1], 0.0, 0.0
    for upper, count in buckets:
        if count >= rank:
            if upper == float("inf"):
                return lower
            return lower + (upper - lower) * (rank - below) / max(count - below, 1e-9)
        below, lower = count, upper
    return lower


@dataclass
class Row:
    host: str
    process: str  # its endpoint's address
    role: str = "-"
    up: bool = False
    participants: float = 0
    playing: float = 0
    pages: float = 0
    hz: float | None = None  # loop rate of a playing session (steps per second)
    p99_ms: float | None = None
    aborts: float = 0
    errors: float = 0
    restarts: float = 0
    cpu: float | None = None  # cores
    rss_mb: float = 0
    places: str = ""  # a host's row: live/capacity (draining)


def process_row(host: str, address: str, a: Samples | None, b: Samples | None, dt: float) -> Row:
    row = Row(host, address)
    if a is None or b is None:
        return row
    row.up = True
    info = [dict(labels) for (n, labels) in b if n == "study_server_process_info"]
    row.role = info[0].get("role", "-") if info else "-"
    row.participants = total(b, "study_server_participants")
    row.playing = total(b, "study_server_participants", phase="playing")
    row.pages = total(b, "study_server_pages")
    # Steps over the time they took: the loop rate of a session while it plays, however many
    # played when (the same as PromQL's rate(_count) / rate(_sum)).
    name = "study_server_step_interval_seconds"
    steps = total(b, f"{name}_count") - total(a, f"{name}_count")
    spent = total(b, f"{name}_sum") - total(a, f"{name}_sum")
    if steps > 0 and spent > 0:
        row.hz = steps / spent
    p99 = p99_between(a, b)
    row.p99_ms = None if p99 is None else p99 * 1e3
    row.aborts = total(b, "study_server_episodes_aborted_total")
    row.errors = total(b, "study_server_errors_total") + total(b, "study_server_log_errors_total")
    row.restarts = total(b, "study_server_worker_restarts_total")
    cpu = total(b, "process_cpu_seconds_total") - total(a, "process_cpu_seconds_total")
    row.cpu = cpu / dt if dt > 0 else None
    row.rss_mb = total(b, "process_resident_memory_bytes") / 1e6
    if ("study_server_host_capacity", ()) in b:
        row.places = f"{total(b, 'study_server_host_live'):.0f}/" + (
            f"{total(b, 'study_server_host_capacity'):.0f}"
        )
        if total(b, "study_server_host_draining"):
            row.places += " draining"
    return row


def workers_of(s: Samples | None) -> list[int]:
    """The worker indexes an entry's scrape names."""
    if s is None:
        return []
    return sorted(
        {int(dict(labels)["worker"]) for (n, labels) in s if n == "study_server_worker_up"}
    )


def summed(host: str, rows: list[Row]) -> Row:
    """A host's (or the study's) row: the sum of its processes'."""
    out = Row(host, "all", role="total", up=all(r.up for r in rows))
    for r in rows:
        out.participants += r.participants
        out.playing += r.playing
        out.pages += r.pages
        out.aborts += r.aborts
        out.errors += r.errors
        out.restarts += r.restarts
        out.rss_mb += r.rss_mb
        out.places = out.places or r.places
    out.cpu = sum(r.cpu or 0 for r in rows)
    rates = [r.hz for r in rows if r.hz is not None]
    out.hz = min(rates) if rates else None  # the slowest process's: what someone plays at
    p99s = [r.p99_ms for r in rows if r.p99_ms is not None]
    out.p99_ms = max(p99s) if p99s else None  # the worst process's: what someone plays at
    return out


COLUMNS = ("host", "process", "role", "up", "in session", "playing", "pages", "loop Hz",
           "p99 ms", "aborts", "errors", "restarts", "CPU", "MB", "places")  # fmt: skip


def cells(r: Row) -> list[str]:
    def num(v: float | None, fmt: str = ".0f") -> str:
        return "" if v is None else format(v, fmt)

    return [r.host, r.process, r.role, "yes" if r.up else "NO", num(r.participants),
            num(r.playing), num(r.pages), num(r.hz, ".1f"), num(r.p99_ms, ".1f"), num(r.aborts),
            num(r.errors), num(r.restarts), num(r.cpu, ".2f"), num(r.rss_mb), r.places]  # fmt: skip


def table(rows: list[Row]) -> str:
    lines = [f"| {' | '.join(COLUMNS)} |", "|" + "---|" * len(COLUMNS)]
    lines += [f"| {' | '.join(cells(r))} |" for r in rows]
    return "\n".join(lines)


@dataclass
class StatusConfig:
    """Print every serving process and host of the study in one table, from their Prometheus
    endpoints (serve --metrics-port; docs/deployment.md)."""

    hosts: tuple[str, ...]
    """Each host's entry endpoint, NAME=ADDRESS:PORT (its serve --metrics-host and
    --metrics-port; a single serve's own); the workers are found from it."""
    interval_s: float = 2.0
    """The loop rate, p99 step interval and CPU are measured over this."""
    path: str = "/metrics"
    """serve --metrics-path."""
    watch: bool = False
    """Print the table again after each interval until Ctrl-C."""

    def rows(self) -> list[Row]:
        entries = host_ports(self.hosts, "METRICS_PORT")
        targets = []  # (host, address)
        for name, address in entries:
            targets.append((name, address))
            base, _, port = address.rpartition(":")
            found = workers_of(scrape(address, self.path))  # each at the entry's port + 1 + i
            targets += [(name, f"{base}:{int(port) + 1 + i}") for i in found]
        t0 = time.monotonic()
        first = [scrape(a, self.path) for _, a in targets]
        time.sleep(max(0.0, self.interval_s - (time.monotonic() - t0)))
        dt = time.monotonic() - t0
        second = [scrape(a, self.path) for _, a in targets]
        procs = [
            process_row(h, a, s1, s2, dt)
            for (h, a), s1, s2 in zip(targets, first, second, strict=True)
        ]
        out = []
        for name, _ in entries:
            mine = [r for r in procs if r.host == name]
            out += mine + ([summed(name, mine)] if len(mine) > 1 else [])
        if len(entries) > 1:
            out.append(summed("study", procs))
        return out

    def run(self) -> None:
        while True:
            print(table(self.rows()), flush=True)
            if not self.watch:
                return
            print(flush=True)
