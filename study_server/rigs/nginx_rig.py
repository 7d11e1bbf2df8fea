"""nginx in front on this machine, for the tests and the ``hosts`` bench: Debian's nginx in the
foreground with what `study-server deploy-nginx` writes, a throw-away certificate (openssl),
and everything it writes in one folder.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from study_server.serving.nginx import DeployNginx

NGINX = Path("/usr/sbin/nginx")


def nginx_missing() -> str | None:
    """Why the proxy cannot run here, or None."""
    if not NGINX.exists():
        return (
            f"{NGINX} not found: `make test` installs it (scripts/ensure-nginx.sh, as root), "
            "or apt-get install nginx"
        )
    if shutil.which("openssl") is None:
        return "the openssl command is not installed (apt-get install openssl)"
    return None


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Something accepts connections on ``host``:``port``."""
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def wait_listening(
    checks: list[tuple[int, str]],
    procs: list[subprocess.Popen],
    timeout_s: float,
    log: Path | None = None,
) -> None:
    """Return once every ``(port, address)`` of ``checks`` accepts connections; a process of
    ``procs`` that exits first, or ``timeout_s`` passing, raises, with ``log``'s text if given
    (several servers start at once: each takes seconds of imports)."""
    deadline = time.monotonic() + timeout_s
    while not all(listening(port, address) for port, address in checks):
        exited = [p.args for p in procs if p.poll() is not None]
        if exited or time.monotonic() > deadline:
            why = (f"exited before listening: {exited[0]}" if exited
                   else f"not listening within {timeout_s:.0f} s: {checks}")  # fmt: skip
            raise RuntimeError(why + ("" if log is None else f"\n{log.read_text()}"))
        time.sleep(0.25)


def site(folder: Path, https: int, plain: int, cert: Path, key: Path, **options) -> str:
    """What `study-server deploy-nginx` writes for a front on loopback ``https``/``plain``,
    its two logs in ``folder``."""
    return DeployNginx(
        server_name="127.0.0.1",
        public_url=f"https://127.0.0.1:{https}",
        http_listen=f"127.0.0.1:{plain}",
        https_listen=f"127.0.0.1:{https}",
        cert=str(cert),
        key=str(key),
        access_log=str(folder / "access.log"),
        error_log=str(folder / "study-error.log"),
        **options,
    ).render()


def self_signed_certificate(folder: Path, ip: str = "127.0.0.1") -> tuple[Path, Path]:
    """(cert, key) of a two-day certificate for ``ip`` (and localhost), by openssl."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-keyout", str(key), "-out", str(cert), "-subj", f"/CN={ip}",
         "-addext", f"subjectAltName=IP:{ip},DNS:localhost"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


@contextlib.contextmanager
def running_nginx(
    prefix: Path, site: str, ports: tuple[int, ...], host: str = "127.0.0.1"
) -> Iterator[subprocess.Popen]:
    """nginx in the foreground with ``site`` (the filled-in template) in its http block,
    listening on ``host``'s ``ports``, and everything it writes under ``prefix``; stopped on
    exit. RuntimeError if its configuration is refused or it does not listen within 30 s.

    Its stop is graceful (its log gets every connection), so it waits for open websockets:
    enter it before the servers behind it, which then close them first (stopped first, it waited
    its 30 s for the pages' websockets and was killed)."""
    (prefix / "study.conf").write_text(site)
    # A root master hands requests to workers of the ``user`` directive (default "nobody"),
    # which could not enter a private temporary folder.
    user = f"user {pwd.getpwuid(os.geteuid()).pw_name};" if os.geteuid() == 0 else ""
    temp = "\n".join(
        f"    {kind}_temp_path {prefix / kind};"
        for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    conf = prefix / "nginx.conf"
    conf.write_text(
        f"{user}\ndaemon off;\nworker_processes 1;\npid {prefix / 'nginx.pid'};\n"
        f"error_log {prefix / 'error.log'} info;\nevents {{ worker_connections 1024; }}\n"
        f"http {{\n{temp}\n    include {prefix / 'study.conf'};\n}}\n"
    )
    cmd = [str(NGINX), "-p", str(prefix), "-c", str(conf), "-e", str(prefix / "error.log")]
    check = subprocess.run([*cmd, "-t"], capture_output=True, text=True, timeout=30)
    if check.returncode != 0:
        raise RuntimeError(f"nginx refused its configuration: {check.stderr}")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while not all(listening(p, host) for p in ports):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"nginx did not listen: {(prefix / 'error.log').read_text()}")
            time.sleep(0.05)
        yield proc
    finally:
        proc.send_signal(signal.SIGQUIT)  # graceful: open connections are closed and logged
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
