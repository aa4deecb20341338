"""The Prefect API server a launch starts for its flows: loopback only, answers before the flow, gone
after the launch, and gone when the launching process is killed."""

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

from flows.servers import FlowAPIServer, flow_api_server

ROOT = Path(__file__).resolve().parents[2]


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
            return True
        time.sleep(0.2)
    return False


def test_launch_server_binds_loopback_points_prefect_at_it_and_stops(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with flow_api_server(tmp_path / "prefect") as api:
        assert isinstance(api, FlowAPIServer) and api.url.startswith("http://127.0.0.1:")
        with api.ready():
            from prefect.settings import PREFECT_API_URL

            assert PREFECT_API_URL.value() == api.url == os.environ["PREFECT_API_URL"]
            with urllib.request.urlopen(f"{api.url}/health", timeout=5) as r:
                assert r.read() == b"true"
            listening = {c.laddr.ip for c in psutil.Process(api.proc.pid).net_connections("tcp")
                         if c.status == psutil.CONN_LISTEN}
            assert listening == {"127.0.0.1"}
        assert "PREFECT_API_URL" not in os.environ
        pid = api.proc.pid
    assert _gone(pid, 15), "the launch's API server outlived its block"


def test_an_existing_api_url_is_used_as_is(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    with flow_api_server() as api:
        assert api is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_launch_server_dies_with_a_killed_launcher(tmp_path):
    code = ("import sys, time; from flows.servers import FlowAPIServer; "
            f"s = FlowAPIServer({str(tmp_path)!r}); print(s.proc.pid, flush=True); time.sleep(600)")
    launcher = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    server_pid = int(launcher.stdout.readline())
    assert psutil.pid_exists(server_pid)
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(10)
    assert _gone(server_pid, 20), "the API server outlived the launcher killed by SIGKILL"


def test_a_server_that_keeps_exiting_is_respawned_then_reported(tmp_path, monkeypatch):
    from flows import servers

    monkeypatch.setattr(servers.sys, "executable", "/bin/false")  # every spawn exits at once, code 1
    api = FlowAPIServer(tmp_path)
    pids = {api.proc.pid}
    real_spawn = api._spawn

    def spawn():
        real_spawn()
        pids.add(api.proc.pid)

    api._spawn = spawn
    with pytest.raises(servers.ServerError, match=r"^the Prefect API server exited with code 1; see .*api-server.log$"):
        api.wait_healthy(30)
    assert len(pids) == 3  # started three times in all, on fresh ports
