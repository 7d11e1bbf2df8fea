"""serving/routes.py and `deploy-nginx`: every process's path and address, from one command."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from study_server.serving.nginx import DeployNginx
from study_server.serving.routes import Process, parse_host, process_prefix, processes


def test_processes_of_hosts_are_named_by_host_and_number():
    procs = processes([("a", "10.0.0.2"), ("b", "fd00::3")], workers=2, port=8080)
    assert procs == [
        Process("a1", "10.0.0.2:8081"),
        Process("a2", "10.0.0.2:8082"),
        Process("b1", "[fd00::3]:8081"),
        Process("b2", "[fd00::3]:8082"),
    ]
    # One process per host: it is serve's --port itself.
    assert processes([("a", "10.0.0.2")], 1, 8080) == [Process("a1", "10.0.0.2:8080")]
    assert process_prefix("b", 1) == "/s/b2/" == procs[3].prefix


def test_bad_host_lists_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="NAME=ADDRESS"):
        parse_host("10.0.0.2")
    with pytest.raises(ValueError, match="one lower-case letter"):
        parse_host("A1=10.0.0.2")
    with pytest.raises(ValueError, match="a name of its own"):
        processes([("a", "10.0.0.2"), ("a", "10.0.0.3")], 1, 8080)
    with pytest.raises(ValueError, match="--workers must be >= 1"):
        processes([("a", "10.0.0.2")], 0, 8080)


def test_deploy_nginx_writes_a_route_per_process_and_no_placeholder():
    text = DeployNginx(server_name="study.example.org", hosts=("a=10.0.0.2", "b=10.0.0.3"),
                       workers=3, entry="127.0.0.1:8070").render()  # fmt: skip
    assert not re.search(r"@[A-Z_]+@", text)  # every placeholder filled in
    for host, address in (("a", "10.0.0.2"), ("b", "10.0.0.3")):
        for n in (1, 2, 3):
            # The page's path and the websocket's (no trailing slash), prefix stripped.
            route = f"proxy_pass http://{address}:{8080 + n}/;"
            assert f"location /s/{host}{n}/ {{\n        {route}" in text
            assert f"location = /s/{host}{n} {{\n        {route}" in text
    assert "proxy_pass http://127.0.0.1:8070;" in text
    assert "/etc/letsencrypt/live/study.example.org/fullchain.pem" in text
    assert "error_log /var/log/nginx/study.error.log crit;" in text


@pytest.mark.slow
def test_deploy_nginx_refuses_a_bad_host_in_one_line(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "study_server.cli", "deploy-nginx", "--server-name", "x.org",
         "--hosts", "a=10.0.0.2", "a=10.0.0.3"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode != 0
    assert out.stderr.strip() == "error: --hosts: every host needs a name of its own"
