"""The Prefect API server a process starts for its flows: loopback only, answers before the flow,
reused by later flows, gone when the process exits, and gone when it is killed."""

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

from flows.prefect_api import FlowAPIServer, flow_api_server, stop_flow_api_server
from flows.procs import pid_alive

ROOT = Path(__file__).resolve().parents[2]


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while pid_alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.2)
    return True


def test_process_server_binds_loopback_points_prefect_at_it_and_is_reused(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    api = flow_api_server(tmp_path / "prefect")
    try:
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
        assert flow_api_server(tmp_path / "prefect") is api  # later flows of the process reuse it
        other = flow_api_server(tmp_path / "elsewhere")  # another PREFECT_HOME: another server
        assert other is not api and other.home == tmp_path / "elsewhere"
        assert _gone(api.proc.pid, 15), "the server of the previous PREFECT_HOME was not stopped"
    finally:
        stop_flow_api_server()
    assert _gone(other.proc.pid, 15)


def test_an_existing_api_url_is_used_as_is(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    assert flow_api_server() is None


def test_a_launch_leaves_no_server_behind(tmp_path):
    code = ("from flows.prefect_api import flow_api_server; s = flow_api_server(); "
            "print(s.proc.pid, flush=True)\nwith s.ready(): pass")
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")}
    env["COMBOU_HOME"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert _gone(int(out.stdout.split()[0]), 15), "the server outlived the process that started it"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_launch_server_dies_with_a_killed_launcher(tmp_path):
    code = ("import sys, time; from flows.prefect_api import FlowAPIServer; "
            f"s = FlowAPIServer({str(tmp_path)!r}); print(s.proc.pid, flush=True); time.sleep(600)")
    launcher = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    server_pid = int(launcher.stdout.readline())
    assert psutil.pid_exists(server_pid)
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(10)
    assert _gone(server_pid, 20), "the API server outlived the launcher killed by SIGKILL"


def test_a_server_that_keeps_exiting_is_respawned_then_reported(tmp_path, monkeypatch):
    from flows import prefect_api as servers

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


def _rows(db: Path, table: str) -> int:
    import sqlite3

    with sqlite3.connect(db) as con:
        return con.execute(f"SELECT count(*) FROM {table}").fetchone()[0]


def test_a_fresh_home_makes_the_template_and_the_next_fresh_home_starts_from_it(tmp_path, monkeypatch):
    from flows import prefect_template

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("COMBOU_CACHE_DIR", str(tmp_path / "cache"))
    first = FlowAPIServer(tmp_path / "a")
    try:
        assert first.database == "fresh" and not prefect_template.template_path().exists()
        with first.ready():
            pass
    finally:
        first.stop()
    tpl = prefect_template.template_path()
    assert tpl.parent == tmp_path / "cache" and _rows(tpl, "alembic_version") == 1
    assert _rows(tpl, "block_type") > 0 and _rows(tpl, "flow_run") == 0
    assert sorted(p.name for p in tpl.parent.iterdir()) == [tpl.name]  # no temporary files left

    second = FlowAPIServer(tmp_path / "b")
    try:
        assert second.database == "seeded" and (tmp_path / "b" / "prefect.db").exists()
        with second.ready():
            from prefect import flow

            @flow
            def add(a: int, b: int) -> int:
                return a + b

            assert add(2, 3) == 5  # a flow runs against the seeded database
    finally:
        second.stop()
    assert _rows(tmp_path / "b" / "prefect.db", "flow_run") == 1
    assert _rows(tpl, "flow_run") == 0  # the template is never written by a seeded home


def test_seeding_never_replaces_a_database_and_ignores_a_broken_template(tmp_path, monkeypatch):
    from flows import prefect_template

    monkeypatch.setenv("COMBOU_CACHE_DIR", str(tmp_path / "cache"))
    home = tmp_path / "home"
    home.mkdir()
    assert prefect_template.seed(home) == "fresh"  # no template yet
    tpl = prefect_template.template_path()
    tpl.parent.mkdir()
    tpl.write_bytes(b"not a sqlite database")
    assert prefect_template.seed(home) == "fresh" and sorted(home.iterdir()) == []
    (home / "prefect.db").write_bytes(b"theirs")
    assert prefect_template.seed(home) == "existing" and (home / "prefect.db").read_bytes() == b"theirs"
    monkeypatch.setenv("PREFECT_API_DATABASE_CONNECTION_URL", "postgresql+asyncpg://db/prefect")
    assert prefect_template.seed(tmp_path / "elsewhere") == "existing"  # not the default sqlite database
