"""Bench section ``hosts``: N participants' pages through the nginx front across hosts, against
a direct connection, side by side in one run.

Two hosts are made as network namespaces on this machine (``netns_hosts.py``: each its own
address and its own ``study-server serve --host-id``, one serving process, on its own data
folder, with the ``server`` section's bench protocol); ``study-server front`` and Debian's nginx
(TLS with a throw-away certificate, the configuration ``deploy-nginx`` writes) run in this
namespace, as on the front machine. The same N pages (``clients.ws_participant``: viser's
protocol, a scripted pilot at 50 Hz, in one process of their own in this namespace) play, each
time with N new participants:

- ``direct, 1 host``: straight to host a's serving process (http, its own port: no front);
- ``front, 1 host``: their links through nginx and the front (https), all on host a;
- ``front, 2 hosts``: through the front, half of them on each host.

Per run, from the server's side: the rate and the step interval (p99) of every participant,
each host's CPU (per cent of one core, its serve and every child) and peak RSS, the front's CPU
(nginx and ``study-server front``), and the round trip server -> page -> server that the
server measures with its pings during play (``episode_end``'s ``rtt_median_ms``): the front
run's less the direct run's is the routing's added latency. From the pages' side, the interval
between two frames received. Both hosts share this machine's cores (and the front and the pages
share them too): two hosts here measure the routing, not the capacity that a second machine
adds. Options, as ``--extra`` key value pairs: ``hosts_n 4``, ``hosts_seconds 30``.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.bench import Row
from study_server.bench.load import (
    P99_GOAL_MS,
    SERVER_START_S,
    ProcessSampler,
    free_port,
    step_times,
    stop_process,
)
from study_server.bench.server import bench_protocol
from study_server.event_log import Kind
from study_server.rigs.netns_hosts import Host, netns_missing, network_hosts
from study_server.rigs.nginx_rig import (
    nginx_missing,
    running_nginx,
    self_signed_certificate,
    site,
    wait_listening,
)
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore

RUNS = (("direct, 1 host", 1, False), ("front, 1 host", 1, True), ("front, 2 hosts", 2, True))
# Longest for every page to play: a serving process's first copilot may wait for the C++ pass
# its warm-up builds (minutes on a loaded machine, once per code version).
PAGES_START_S = 900.0
SETTLE_S = 8.0  # after a run: its sessions released (serve --release-after-s 5)


@dataclass
class Served:
    """One host: its namespace, data folder and serve process (and its sampler)."""

    name: str
    host: Host
    store: ParticipantStore
    proc: subprocess.Popen
    sampler: ProcessSampler | None = None


def one_run(hosts: list[Served], front: list[ProcessSampler], urls: str, cafile: str | None,
            n: int, protocol, seconds: float) -> dict:  # fmt: skip
    """N new participants (round robin over ``hosts``) playing through ``urls``: the figures."""
    tokens, whose = [], []
    for i in range(n):
        served = hosts[i % len(hosts)]
        record, token = served.store.create(protocol)
        tokens.append(token)
        whose.append((served, record.id))
    cmd = [sys.executable, "-m", "study_server.clients.ws_participant", "--url", urls,
           "--seconds", str(seconds), "--timeout", str(PAGES_START_S),
           *(f"--token={t}" for t in tokens)]  # fmt: skip
    if cafile:
        cmd += ["--cafile", cafile]
    client = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    cpu0: dict[str, float] = {}
    t_start = t_end = None
    counts: list[dict] = []
    assert client.stdout is not None
    for line in client.stdout:
        msg = json.loads(line)
        if "all_playing" in msg:
            t_start = float(msg["all_playing"])
            for s in hosts:
                assert s.sampler is not None
                cpu0[s.name] = s.sampler.cpu_seconds()
                s.sampler.peak_rss = 0  # the peak while everyone plays
            cpu0["front"] = sum(f.cpu_seconds() for f in front)
        elif "end" in msg:
            t_end, counts = float(msg["end"]), msg["participants"]
    cpu1 = {s.name: s.sampler.cpu_seconds() for s in hosts if s.sampler is not None}
    cpu1["front"] = sum(f.cpu_seconds() for f in front)
    if client.wait(30) != 0 or t_start is None or t_end is None:
        raise RuntimeError(f"the pages failed (exit {client.returncode})")
    load = os.getloadavg()[0]
    # The episodes the pages' end cut off are on disk once their sessions let them go (their
    # steps set aside as aborted): then this run's steps are all there, and the next run starts
    # without them.
    time.sleep(SETTLE_S)
    span = t_end - t_start
    intervals: dict[str, list[np.ndarray]] = {s.name: [] for s in hosts}
    rtt: list[float] = []
    for served, pid in whose:
        pdir = served.store.dir(pid)
        for ts in step_times(pdir):
            ts = ts[(ts >= t_start) & (ts <= t_end)]
            if len(ts) > 25:
                intervals[served.name].append(np.diff(ts))
        rtt += [float(e["rtt_median_ms"]) for e in read_events(pdir)
                if e.get("type") == Kind.EPISODE_END and e.get("rtt_median_ms") is not None
                and t_start <= float(e["t"]) <= t_end]  # fmt: skip
    return {
        "intervals": {k: np.concatenate(v) if v else np.zeros(0) for k, v in intervals.items()},
        "cpu": {k: 100.0 * (cpu1[k] - cpu0[k]) / span for k in cpu1},
        "rss": {s.name: s.sampler.peak_rss / 2**20 for s in hosts if s.sampler is not None},
        "rtt": np.asarray(rtt),
        "gaps": np.asarray([g for c in counts for g in c["frame_gaps_ms"]]),
        "load": load,
    }


def rows_for(run: str, r: dict) -> list[Row]:
    out = []
    every = np.concatenate(list(r["intervals"].values())) * 1e3
    if len(every) == 0:
        return [Row("hosts", f"rate, {run}", "Hz", float("nan"), None, "no steps in the window")]
    per_host = "; ".join(
        f"host {k} p99 {np.percentile(v * 1e3, 99):.1f} ms" for k, v in r["intervals"].items()
        if len(v)
    )  # fmt: skip
    over = 100.0 * float((every > P99_GOAL_MS).mean())
    out.append(Row("hosts", f"rate, {run}", "Hz", len(every) / float(every.sum() / 1e3), None,
                   f"{len(every)} intervals"))  # fmt: skip
    out.append(
        Row(
            "hosts",
            f"step interval, {run}",
            "ms",
            float(np.median(every)),
            float(np.percentile(every, 99)),
            f"{over:.1f} % > 25 ms; {per_host}",
        )
    )
    for k in r["rss"]:
        out.append(Row("hosts", f"host {k} CPU, {run}", "% of a core", r["cpu"][k], None,
                       f"load average {r['load']:.1f} on {os.cpu_count()} cores"))  # fmt: skip
        out.append(Row("hosts", f"host {k} RSS, {run}", "MB", r["rss"][k], None, "peak in play"))
    if "front" in r["cpu"] and run.startswith("front"):
        out.append(Row("hosts", f"front CPU, {run}", "% of a core", r["cpu"]["front"], None,
                       "nginx (TLS) and study-server front"))  # fmt: skip
    rtt = r["rtt"]
    if len(rtt):
        out.append(Row("hosts", f"round trip, {run}", "ms", float(np.median(rtt)),
                       float(np.percentile(rtt, 99)),
                       f"server -> page -> server, {len(rtt)} episodes' medians"))  # fmt: skip
    if len(r["gaps"]):
        out.append(
            Row(
                "hosts",
                f"page frame interval, {run}",
                "ms",
                float(np.median(r["gaps"])),
                float(np.percentile(r["gaps"], 99)),
                "between frames the pages received",
            )
        )
    return out


def measure(cfg) -> list[Row]:
    why = nginx_missing() or netns_missing()
    if why is not None:
        return [Row("hosts", "not measured", "", float("nan"), None, why)]
    n = int(cfg.extra.get("hosts_n", 4))
    seconds = float(cfg.extra.get("hosts_seconds", 10.0 if cfg.quick else 30.0))
    rows: list[Row] = []
    results: dict[str, dict] = {}
    with (
        tempfile.TemporaryDirectory(prefix="bench-hosts-") as d,
        network_hosts(2) as netns,
        contextlib.ExitStack() as stack,
    ):
        tmp = Path(d)
        protocol_path = bench_protocol(tmp)
        protocol = load_protocol(protocol_path, allow_outside=True)
        port, front_port, https, plain = (free_port() for _ in range(4))
        cert, key = self_signed_certificate(tmp)
        public = f"https://127.0.0.1:{https}"
        served: list[Served] = []
        for name, host in zip("ab", netns, strict=True):
            data = tmp / f"data-{name}"
            argv = [sys.executable, "-m", "study_server.cli", "serve", "--protocol",
                    str(protocol_path), "--allow-outside-paths", "--data", str(data),
                    "--host", host.address, "--port", str(port), "--base-url", public,
                    "--host-id", name, "--trusted-proxy", host.gateway,
                    "--max-concurrent", str(4 * n), "--release-after-s", "5"]  # fmt: skip
            log = stack.enter_context(open(tmp / f"serve-{name}.log", "wb"))
            proc = host.popen(argv, stdout=log, stderr=subprocess.STDOUT)
            stack.callback(stop_process, proc)
            served.append(Served(name, host, ParticipantStore(data), proc))
        entries = [f"{s.name}={s.host.address}:{port}" for s in served]
        front_log = stack.enter_context(open(tmp / "front.log", "wb"))
        front = subprocess.Popen(
            [sys.executable, "-m", "study_server.cli", "front", "--port", str(front_port),
             "--protocol", str(protocol_path), "--allow-outside-paths", "--hosts", *entries],
            stdout=front_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        stack.callback(stop_process, front)
        checks = [(port + 1, s.host.address) for s in served] + [(front_port, "127.0.0.1")]
        wait_listening(checks, [s.proc for s in served] + [front], SERVER_START_S)
        names = tuple(f"{x.name}={x.host.address}" for x in served)
        conf = site(tmp, https, plain, cert, key, entry=f"127.0.0.1:{front_port}", hosts=names,
                    port=port)  # fmt: skip
        nginx = stack.enter_context(running_nginx(tmp, conf, (https,)))
        for s in served:
            s.sampler = ProcessSampler(s.proc.pid)
            stack.callback(s.sampler.close)
        fronts = [ProcessSampler(front.pid), ProcessSampler(nginx.pid)]
        for f in fronts:
            stack.callback(f.close)
        for run, k, through_front in RUNS:
            urls = f"{public}/" if through_front else f"http://{served[0].host.address}:{port + 1}/"
            results[run] = one_run(served[:k], fronts, urls, str(cert) if through_front else None,
                                   n, protocol, seconds)  # fmt: skip
            rows += rows_for(run, results[run])
    direct, front_rtt = results[RUNS[0][0]]["rtt"], results[RUNS[1][0]]["rtt"]
    if len(direct) and len(front_rtt):
        added = float(np.median(front_rtt) - np.median(direct))
        rows.append(
            Row(
                "hosts",
                "routing's added round trip",
                "ms",
                added,
                None,
                f"front, 1 host less direct (medians); {n} participants each run",
            )
        )
    return rows
