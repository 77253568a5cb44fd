"""services.launcher without starting a stack: host counts, free ports, bounded waits, REST reads, `up`'s args."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from services.launcher import Stack, StackConfig, add_up_command, free_port, hosts_needed


def test_a_host_capacity_starts_enough_hosts_for_the_largest_fleet() -> None:
    assert hosts_needed(65, 2, 0) == 2  # no limit: as asked
    assert hosts_needed(65, 2, 1) == 66  # one process per vehicle, plus a spare
    assert hosts_needed(65, 2, 40) == 3
    assert hosts_needed(10, 8, 5) == 8  # never fewer than asked


def test_free_port_can_be_bound() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", free_port()))


def test_wait_for_returns_once_the_files_exist_and_fails_on_a_dead_process_or_the_timeout(tmp_path: Path) -> None:
    stack = Stack(StackConfig(deployment="unit", log_dir=str(tmp_path / "logs")))
    (tmp_path / "run.json").write_text("{}")
    stack.wait_for(tmp_path / "run.json", timeout_s=0.0)
    with pytest.raises(RuntimeError, match=r"stack unit failed \(no .*never after 0.3 s\); logs in .*logs"):
        stack.wait_for(tmp_path / "run.json", tmp_path / "never", timeout_s=0.3)
    stack.procs["pt"] = subprocess.Popen([sys.executable, "-c", "pass"])
    stack.procs["pt"].wait()
    with pytest.raises(RuntimeError, match=r"process\(es\) exited: pt"):
        stack.wait_for(tmp_path / "never")  # long timeout: the dead process ends the wait


def test_rest_reads_json_from_the_orchestrator_port() -> None:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = json.dumps([{"path": self.path}]).encode()
            self.send_response(200)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args) -> None:  # quiet
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        stack = Stack(StackConfig(port=server.server_address[1]))
        assert stack.rest("/api/v1/tasks") == [{"path": "/api/v1/tasks"}]
    finally:
        server.shutdown()
        server.server_close()


def test_the_up_command_parses_its_options() -> None:
    parser = argparse.ArgumentParser()
    add_up_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["up", "--clock", "realtime", "--speed", "2", "--method", "dt-k1"])
    assert (args.clock, args.speed, args.method.k, args.vehicle_hosts, args.port) == ("realtime", 2.0, 1, 2, 8080)
    assert callable(args.fn)
    assert parser.parse_args(["up"]).method.name == "online"  # REST triggers only
    for bad in ("dt-kx", "offline"):  # a usage error, before anything starts
        with pytest.raises(SystemExit):
            parser.parse_args(["up", "--method", bad])


def test_a_stack_draws_credentials_for_each_role_unless_insecure() -> None:
    stack = Stack(StackConfig(deployment="unit"))
    pt, host = stack.credentials("pt"), stack.credentials("host")
    assert (pt.user, host.user) == ("pt", "host") and pt.password != host.password and len(pt.password) >= 24
    assert stack.credentials("pt") == pt  # one password a role for the whole run
    assert [Stack.role_of(n) for n in ("pt", "rsu", "twin", "orchestrator", "host0", "host-late")] == \
        ["pt", "rsu", "twin", "orchestrator", "host", "host"]
    with pytest.raises(ValueError, match="role 'root'"):
        stack.credentials("root")
    assert Stack(StackConfig(insecure=True)).credentials("pt") is None
    parser = argparse.ArgumentParser()
    add_up_command(parser.add_subparsers(dest="command"))
    assert parser.parse_args(["up", "--insecure"]).insecure and not parser.parse_args(["up"]).insecure
