"""The Prometheus endpoint of a serving process (serving/metrics_endpoint.py, server/metrics.py).

A real StudyApp on loopback with its endpoint, a participant's page without a browser
(``clients.ws_participant``: viser's protocol, a scripted pilot) playing through consent, the
practice and a copilot episode, and the endpoint scraped over HTTP as Prometheus does: the loop's
steps and intervals, the participants in play, the fine-tune and the aborted attempt move; the
scrape never holds the participant's code or ID. `serve --workers 2 --metrics-port` is run for real
in tests/test_worker_restart.py (a worker's restart counted by the entry's endpoint).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from helpers import (
    free_port,
    running_app,
    samples,
    scrape,
    smoke_protocol,
    until,
    value,
    wait_for,
)

from study_server.clients.ws_participant import WsParticipant
from study_server.lander.env import OUTCOMES
from study_server.server import metrics
from study_server.server.protocol import load_protocol
from study_server.serving.metrics_endpoint import MetricsEndpoint, MetricsOptions, app_figures
from study_server.web.serve import ServeConfig
from study_server.web.workers import child_args

# Practice episodes of 0.6 s; copilot episodes of 3 s, which the hovering page outlasts, so that
# it closes in the middle of one (with 0.6 s ones too, a loaded machine closed it after the end).
PRACTICE, BLOCK = "alone, no copilot\nepisodes = 2\n", "participant's order\nepisodes = 2\n"
SHORT = {f"{PRACTICE}max_steps = 60": f"{PRACTICE}max_steps = 30",
         f"{BLOCK}max_steps = 60": f"{BLOCK}max_steps = 150"}  # fmt: skip


def p99(s: dict) -> float:
    """histogram_quantile(0.99, ...) of the step intervals, as PromQL computes it."""
    name = "study_server_step_interval_seconds_bucket"
    buckets = sorted((float(dict(k)["le"]), v) for (n, k), v in s.items() if n == name)
    total = buckets[-1][1]
    rank, below, lower = 0.99 * total, 0.0, 0.0
    for upper, count in buckets:
        if count >= rank:
            return lower + (upper - lower) * (rank - below) / max(count - below, 1e-9)
        below, lower = count, upper
    return lower


@pytest.mark.slow  # about 25 s: a session into its copilot block
def test_a_playing_participant_moves_the_scraped_numbers(tmp_path):
    protocol = load_protocol(smoke_protocol(tmp_path, **SHORT))
    port = free_port()
    with running_app(protocol, tmp_path / "data") as app:
        record, token = app.store.create(protocol)
        endpoint = MetricsEndpoint(MetricsOptions(metrics_port=port), "serve", None, "smoke")
        endpoint.add(app_figures(app))
        try:
            before = samples(scrape(port)[1])
            seen: list[str] = []

            async def play() -> None:
                stop = asyncio.Event()
                page = WsParticipant(app.url(), token)
                task = asyncio.create_task(page.run(stop))

                def scraped() -> dict:
                    seen.append(scrape(port)[1])
                    return samples(seen[-1])

                # Into the copilot block: the practice's episodes, then a copilot episode
                # played to its end and its fine-tune.
                await until(lambda: page.playing.is_set(), 120, "a copilot episode")
                s = await asyncio.to_thread(scraped)
                assert value(s, "study_server_participants", phase="playing") == 1
                assert value(s, "study_server_pages") == 1
                await until(lambda: page.counts.episodes_started >= 4, 60, "the next episode")
                # The page closes mid-episode: the attempt is aborted (detached).
                await asyncio.sleep(0.2)
                stop.set()
                await task

            asyncio.run(play())
            # The counters are the process's (as in `serve`): an earlier test's count is there.
            aborted = "study_server_episodes_aborted_total"
            aborts = value(before, aborted, reason="detached")
            wait_for(lambda: value(samples(scrape(port)[1]), aborted, reason="detached") > aborts,
                     30, "the aborted attempt")  # fmt: skip
            status, text = scrape(port)
            after = samples(text)
        finally:
            endpoint.stop()
    assert status == 200

    def moved(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    steps = moved("study_server_steps_total")
    assert steps > 3 * 30, steps  # the practice's two episodes, a copilot one, and more
    assert moved("study_server_step_interval_seconds_count") >= steps - 10
    assert 0.015 < p99(after) < 0.25, p99(after)
    # The practice's two time out (hovered); the copilot episode may end any way.
    assert moved("study_server_episodes_total", outcome="timeout") >= 2
    assert sum(moved("study_server_episodes_total", outcome=o) for o in OUTCOMES) >= 3
    assert moved("study_server_episodes_aborted_total", reason="detached") >= 1
    assert moved("study_server_finetune_seconds_count") >= 1
    assert value(after, "study_server_participants", phase="playing") == 0
    assert value(after, "study_server_process_info", role="serve", host="", protocol="smoke") == 1
    assert value(after, "process_resident_memory_bytes") > 0
    print(f"{steps:.0f} steps, p99 step interval {p99(after) * 1e3:.1f} ms")
    for scraped in (*seen, text):  # neither the code nor the participant's ID, ever
        assert token not in scraped and record.id not in scraped


def test_labels_are_fixed_words_and_other_paths_are_404(tmp_path):
    """A reason or place that is no plain word (from a page, say) becomes ``other``: nothing a
    client sends becomes a label; the endpoint answers its path only."""
    port = free_port()
    endpoint = MetricsEndpoint(MetricsOptions(metrics_port=port, metrics_path="/m"), "serve",
                               "b", "smoke")  # fmt: skip
    try:
        before = samples(scrape(port, "/m")[1])
        metrics.event_written("episode_aborted", {"reason": "P001 <script>"})
        metrics.event_written("error", {"where": "finetune"})
        metrics.event_written("recording_failed", {})
        metrics.event_written("finetune", {"seconds": 0.4})
        after = samples(scrape(port, "/m")[1])
        assert scrape(port, "/metrics")[0] == 404 and scrape(port, "/m?x=1")[0] == 200
    finally:
        endpoint.stop()
    for name, labels in (
        ("study_server_episodes_aborted_total", {"reason": "other"}),
        ("study_server_errors_total", {"where": "finetune"}),
        ("study_server_errors_total", {"where": "recording"}),
        ("study_server_finetune_seconds_count", {}),
    ):
        assert value(after, name, **labels) - value(before, name, **labels) == 1, name
    assert value(after, "study_server_process_info", role="serve", host="b", protocol="smoke")
    with pytest.raises(ValueError, match="must start with /"):
        MetricsOptions(metrics_path="metrics")


def test_each_worker_gets_its_own_metrics_port():
    cfg = ServeConfig(data=Path("d"), port=9000, workers=3, metrics=MetricsOptions(9100))
    for i in range(3):
        args = child_args(cfg, 9001 + i)
        assert args[args.index("--metrics-port") + 1] == str(9101 + i)
    assert "--metrics-port" not in child_args(ServeConfig(data=Path("d"), workers=2), 8081)


def test_a_busy_metrics_port_stops_the_start_in_one_line():
    port = free_port()
    first = MetricsEndpoint(MetricsOptions(metrics_port=port), "serve", None, "smoke")
    try:
        busy = rf"error: --metrics-port {port} on 127.0.0.1: .*in use"
        with pytest.raises(SystemExit, match=busy):
            MetricsEndpoint(MetricsOptions(metrics_port=port), "serve", None, "smoke")
    finally:
        first.stop()
