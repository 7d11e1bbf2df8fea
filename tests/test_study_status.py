"""`study-server status` (serving/study_status.py): every process and host in one table, from
their real Prometheus endpoints scraped over HTTP. (The whole of `serve --workers 2`, an entry
and its workers found from it, with a restart: tests/test_worker_restart.py.)"""

from __future__ import annotations

import threading
import time

import pytest
from helpers import free_port

from study_server.server import metrics
from study_server.serving.metrics_endpoint import MetricsEndpoint, MetricsOptions
from study_server.serving.study_status import StatusConfig, p99_between, scrape, table


def test_two_hosts_one_table_with_the_loop_measured_between_scrapes():
    ports = [free_port(), free_port()]
    endpoints = [MetricsEndpoint(MetricsOptions(p), "serve", h, "smoke") for p, h in
                 zip(ports, "ab", strict=True)]  # fmt: skip
    stop = threading.Event()

    def loop() -> None:  # steps of 25 ms: what the table must report
        while not stop.is_set():
            metrics.step(0.025, False)
            time.sleep(0.005)

    player = threading.Thread(target=loop, daemon=True)
    try:
        before = scrape(f"127.0.0.1:{ports[0]}")
        player.start()
        time.sleep(0.5)
        after = scrape(f"127.0.0.1:{ports[0]}")
        assert before is not None and after is not None
        assert 22.0 < p99_between(before, after) * 1e3 <= 25.0  # in the (23, 25] ms bucket
        dead = free_port()  # a host that does not answer is a row saying so
        cfg = StatusConfig(hosts=(f"a=127.0.0.1:{ports[0]}", f"b=127.0.0.1:{ports[1]}",
                                  f"c=127.0.0.1:{dead}"), interval_s=0.5)  # fmt: skip
        rows = cfg.rows()
    finally:
        stop.set()
        player.join(5)
        for e in endpoints:
            e.stop()
    assert [(r.host, r.role, r.up) for r in rows] == [
        ("a", "serve", True), ("b", "serve", True), ("c", "-", False), ("study", "total", False)
    ]  # fmt: skip
    assert 22.0 < rows[0].p99_ms <= 25.0 and rows[0].cpu is not None and rows[0].rss_mb > 0
    assert rows[0].hz == pytest.approx(40.0)  # steps over the time they took: 1 / 25 ms
    text = table(rows)
    assert text.splitlines()[0].startswith("| host | process | role | up | in session |")
    assert f"| c | 127.0.0.1:{dead} | - | NO |" in text
    with pytest.raises(SystemExit, match="give NAME=ADDRESS:METRICS_PORT"):
        StatusConfig(hosts=("a=127.0.0.1",)).rows()
