"""``study-server replay P003 --web``: one recording served over rerun's web viewer, for an
analyst who looks at it from another machine's browser.

Two servers in this process, both rerun's: its gRPC server, bound to ``--host``, holds the
recording (re-sent chunk by chunk from the file) with the project's layout
(``rrd_format.blueprint``) sent first and activated, so every browser that connects, however
late, opens the stored layout and not rerun's automatic grid; and its web viewer (the page, the
JavaScript and the wasm rerun-sdk ships; no data), which rerun binds to every interface. The
printed URL opens the viewer connected to the recording. Both stay up until Ctrl-C.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path
from urllib.parse import quote

from study_server.server.rrd_format import blueprint

WEB_PORT = 9090  # rerun's own defaults
GRPC_PORT = 9876
EVERY_INTERFACE = ("0.0.0.0", "::", "")


def viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """The web viewer's page with the recording's server as its data source."""
    source = f"rerun+http://{_url_host(host)}:{grpc_port}/proxy"
    return f"http://{_url_host(host)}:{web_port}/?url={quote(source, safe='')}"


def _url_host(host: str) -> str:
    # Listening everywhere: the URL names this machine as other machines know it.
    name = socket.getfqdn() if host in EVERY_INTERFACE else host
    return f"[{name}]" if ":" in name else name


def _bind_address(host: str) -> str:
    if host in EVERY_INTERFACE:
        return "0.0.0.0"
    try:
        return socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0][4][0]
    except OSError as e:
        raise SystemExit(f"error: --host {host!r} is no address of this machine: {e}") from None


def _check_free(address: str, port: int, what: str) -> None:
    """A one-line error instead of rerun's panic when a port is taken."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((address, port))
        except OSError as e:
            raise SystemExit(f"error: cannot listen on {address}:{port} ({what}): {e}") from None


def serve(rrd: Path, host: str, web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT):
    """Start both servers for ``rrd``; returns (the URL, the stream that keeps the gRPC server
    up: it stops when the stream is dropped)."""
    import rerun as rr

    address = _bind_address(host)
    _check_free(address, grpc_port, "the recording's server, --grpc-port")
    _check_free("0.0.0.0", web_port, "the web viewer, --port")
    reader = rr.chunk.RrdReader(rrd)
    entries = reader.recordings()
    if not entries:
        raise SystemExit(f"error: {rrd} holds no recording")
    url = viewer_url(host, web_port, grpc_port)
    page = url.split("/?", 1)[0]
    s = rr.RecordingStream(
        application_id=entries[0].application_id, recording_id=entries[0].recording_id
    )
    # The page's origin differs from the gRPC server's (another port): allowed explicitly.
    s.set_sinks(rr.GrpcServerSink(bind_ip=address, port=grpc_port, cors_allow_origin=[page]))
    s.send_blueprint(blueprint(), make_active=True, make_default=True)
    s.send_chunks(reader.stream(store=entries[0]))
    s.flush()
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
    return url, s


def run(rrd: Path, host: str, web_port: int, grpc_port: int) -> int:
    """``replay --web``: serve, print the URL, wait for Ctrl-C."""
    url, stream = serve(rrd, host, web_port, grpc_port)
    print(f"Serving {rrd} with its layout in rerun's web viewer. Open:\n  {url}", flush=True)
    if _bind_address(host).startswith("127."):
        print(
            f"(only this machine can reach it: --host NAME for other machines, or forward "
            f"ports {web_port} and {grpc_port})",
            flush=True,
        )
    print("Ctrl-C stops it.", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        stream.disconnect()
    return 0
