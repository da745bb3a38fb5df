"""The signing edges (adapters/message_auth.py): the thread-safe verifier, the signer's persisted
sequence (across processes and clock steps), and the rate-limited rejection log."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from mission_service.adapters.message_auth import (
    Authenticator,
    RejectionLog,
    SeqFile,
    Verified,
    default_seq_file,
    sign_for_sending,
)
from mission_service.core.signed import Rejection, sign_message
from mission_service.errors import InputError

KEY = b"s" * 32
NOW = 1_700_000_000.0
COMMAND_KEY = "fleet/vehicles/uav1/command"


def _command(seq: int, sender: str = "op", **body: object) -> bytes:
    message = {"command": "hold", **body}
    signed = sign_message(
        message, operation="get", key_expr=COMMAND_KEY, key=KEY, sender=sender, seq=seq, stamp=NOW
    )
    return json.dumps(signed).encode()


def test_authenticator_returns_the_command_and_refuses_replays() -> None:
    auth = Authenticator(KEY)
    got = auth.check("get", COMMAND_KEY, _command(3), NOW)
    assert isinstance(got, Verified)
    assert got.body == {"command": "hold"} and got.signature.seq == 3
    for raw, reason in (
        (_command(3), "replay"),
        (_command(2), "replay"),
        (b'{"command": "hold"}', "hmac"),
        (b"not json", "not_json"),
    ):
        refused = auth.check("get", COMMAND_KEY, raw, NOW)
        assert isinstance(refused, Rejection) and refused.reason == reason
    assert isinstance(auth.check("get", COMMAND_KEY, _command(4), NOW), Verified)
    wrong_key = auth.check("get", "fleet/vehicles/uav2/command", _command(5), NOW)
    assert isinstance(wrong_key, Rejection) and wrong_key.reason == "hmac"


def test_nothing_unauthenticated_moves_the_replay_memory() -> None:
    auth = Authenticator(KEY, max_senders=1)
    forged = json.loads(_command(10**15, sender="intruder"))
    forged["hmac"] = "0" * 64
    refused = auth.check("get", COMMAND_KEY, json.dumps(forged).encode(), NOW)
    assert isinstance(refused, Rejection) and refused.reason == "hmac"
    assert isinstance(auth.check("get", COMMAND_KEY, _command(1), NOW), Verified)  # slot free
    extra = auth.check("get", COMMAND_KEY, _command(1, extra=1), NOW, exact_fields=frozenset())
    assert isinstance(extra, Rejection) and extra.reason == "schema"
    assert isinstance(auth.check("get", COMMAND_KEY, _command(2), NOW), Verified)  # seq 1 only


def test_authenticator_is_thread_safe() -> None:
    auth = Authenticator(KEY)
    messages = [_command(seq) for seq in range(1, 2001)]
    accepted: list[int] = []
    lock = threading.Lock()

    def verify(part: list[bytes]) -> None:
        for raw in part:
            got = auth.check("get", COMMAND_KEY, raw, NOW)
            if isinstance(got, Verified):
                with lock:
                    accepted.append(got.signature.seq)

    # every thread sends the whole sequence: each seq is accepted at most once
    threads = [threading.Thread(target=verify, args=(messages,)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(accepted) == len(set(accepted)) and 2000 in accepted


def test_seq_file_rises_across_restarts_and_clock_steps_back(tmp_path: Path) -> None:
    path = tmp_path / "state" / "seq"
    clock = [NOW]
    first = SeqFile(path, lambda: clock[0]).next()
    assert first == int(NOW * 1e6)
    assert path.read_text().strip() == str(first)
    assert path.stat().st_mode & 0o777 == 0o600 and path.parent.stat().st_mode & 0o777 == 0o700
    clock[0] = NOW - 3600.0  # the clock stepped back an hour; a new process
    assert SeqFile(path, lambda: clock[0]).next() == first + 1
    clock[0] = NOW + 1.0
    assert SeqFile(path, lambda: clock[0]).next() == int((NOW + 1.0) * 1e6)


def test_seq_file_is_unique_across_concurrent_processes(tmp_path: Path) -> None:
    path = tmp_path / "seq"
    script = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from mission_service.adapters.message_auth import SeqFile\n"
        "f = SeqFile(Path(sys.argv[1]), lambda: 1.0)\n"  # a frozen clock: only the file counts
        "print(' '.join(str(f.next()) for _ in range(100)))\n"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True
        )
        for _ in range(4)
    ]
    seqs = [int(v) for p in procs for v in p.communicate(timeout=60)[0].split()]
    assert sorted(seqs) == list(range(1_000_000, 1_000_400))


def test_a_seq_file_that_is_not_a_number_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "seq"
    path.write_text("hello\n")
    with pytest.raises(InputError, match=r"seq_file .*seq: does not hold a sequence number"):
        SeqFile(path).next()
    with pytest.raises(InputError, match="cannot open"):
        SeqFile(tmp_path / "seq" / "below-a-file").next()


def test_default_seq_file_follows_xdg_state_home() -> None:
    assert default_seq_file({"XDG_STATE_HOME": "/s"}) == Path("/s/mission-service/seq")
    assert default_seq_file({"HOME": "/h"}) == Path("/h/.local/state/mission-service/seq")
    with pytest.raises(InputError, match="seq_file"):
        default_seq_file({})


def test_sign_for_sending_names_what_cannot_be_signed() -> None:
    with pytest.raises(InputError, match="sender"):
        sign_for_sending(
            {}, operation="get", key_expr=COMMAND_KEY, key=KEY, sender="a b", seq_source=lambda: 1
        )
    with pytest.raises(InputError, match="NaN"):
        sign_for_sending(
            {"x": float("nan")},
            operation="put",
            key_expr=COMMAND_KEY,
            key=KEY,
            sender="op",
            seq_source=lambda: 1,
        )


def test_rejection_log_counts_everything_and_logs_at_its_rate(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = [0.0]
    rejections = RejectionLog(
        logging.getLogger("test.rejections"), "report", lines_per_s=2.0, burst=3,
        clock=lambda: clock[0],
    )  # fmt: skip
    with caplog.at_level(logging.WARNING, logger="test.rejections"):
        for k in range(1000):  # 1,000 rejections in one second
            clock[0] = k / 1000.0
            rejections.note(Rejection("hmac" if k % 2 else "stale", "x"), "p/threats/a\nb")
    assert rejections.counts() == {"hmac": 500, "stale": 500}
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3 + int(2.0 * 0.999)  # the burst, then 2 a second over 0.999 s
    assert rejections.unlogged_total == 1000 - len(lines)
    assert "more rejections not logged" in lines[3]
    assert all("\n" not in line for line in lines)  # the key is quoted, never a raw line break
