"""``mission-service run`` with a MAVLink URL beyond loopback and no signing: exit 2 with one
error line that says why and what to set, before any autopilot is looked for (the log lines
before it are the service's start-up)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN
from mission_service.demo import free_port

pytestmark = pytest.mark.timeout(90)


@pytest.mark.parametrize("url", ["udpin:0.0.0.0:{port}", "tcpin:0.0.0.0:{port}"])
def test_run_refuses_an_unsigned_url_listening_beyond_loopback(tmp_path: Path, url: str) -> None:
    config = tmp_path / "run.toml"
    port = free_port()
    config.write_text(
        f'[mission]\nterrain = "{BUNDLED_TERRAIN}"\n'
        f'[mavlink]\nurl = "{url.format(port=port)}"\nconnect_timeout_s = 60\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]\n'
    )
    cmd = [sys.executable, "-m", "mission_service", "run", "--config", str(config)]
    done = subprocess.run(
        [*cmd, "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=80
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("mission-service:")]
    assert len(errors) == 1, done.stderr
    assert "mavlink.url" in errors[0] and "allow_unsigned_remote" in errors[0]
    assert url.format(port=port) in errors[0]
