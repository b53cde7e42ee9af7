"""The recording when the disk fails: nothing lost silently, a clear status, exit status 74;
unreadable recordings reported in one line; files replaced atomically."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import errno
import json
import logging
import os
import re
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import hobs
from hobs import cli
from hobs.errors import RecordingError
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.node.runtime import EXIT_CANNOT_WRITE, read_final_status, reserve, write_final_status
from hobs.node.session import endpoint, free_ports
from hobs.protocol.control import RecorderStatus
from hobs.protocol.keys import Keys
from hobs.protocol.messages import Truth, Wire
from hobs.recorder import process as recorder
from hobs.recorder.store import Recording, Store, recent_faults, vector
from hobs.report.warnings import recorder_warnings
from tests.memswarm import until

ROOT = Path(__file__).resolve().parent.parent
SWARM = "demo"
N = 4
REASON = "database or disk is full"


# -- a recorder in this process, on the in-memory bus -----------------------------------


def status_of(shell: recorder.Recorder) -> RecorderStatus:
    return shell.status(shell.port.common_status())


async def started(
    out: Path, before: RecorderStatus | None = None
) -> tuple[Port, recorder.Recorder, asyncio.Task]:
    port = MemoryBus().port(Wire(SWARM, N, [1, 1, 1], q=5, events=10), "recorder", 0)
    design = SimpleNamespace(name=SWARM, m=3, n=N, duration=30.0)
    settings = recorder.RecorderSettings(out, "name = 'demo'\n", before=before)
    shell = recorder.Recorder(port, design, settings)
    task = asyncio.create_task(shell.run())
    async with asyncio.timeout(5):
        while status_of(shell).written < 8:  # the meta rows and its own arrival (membership)
            await asyncio.sleep(0.01)
    return port, shell, task


def feed(shell: recorder.Recorder, ks: range) -> None:
    for k in ks:
        shell.on_truth(Truth(k, k * 0.01, np.full(N, float(k))))


def recorded_truth(db: Path) -> list[tuple[int, float, list[float]]]:
    with contextlib.closing(sqlite3.connect(db)) as conn:
        rows = conn.execute("SELECT k, t, x FROM truth ORDER BY rowid").fetchall()
    return [(k, t, np.frombuffer(x, "<f8").tolist()) for k, t, x in rows]


def test_a_full_disk_keeps_the_batch_and_the_retry_writes_it_in_order(disk) -> None:
    store = Store(disk.path / "recording.db")
    for k in range(10):
        store.add("truth", (k, k * 0.01, vector(np.zeros(N))))
    store.flush()
    disk.fill()
    for k in range(10, 3000):
        store.add("truth", (k, k * 0.01, vector(np.full(N, float(k)))))
    store.add("truth", (5, 0.05, vector(np.full(N, 1.0))))  # replaced twice: the last one stays
    store.add("membership", (1.0, 0.0, "agent", 1, 1))
    for attempt in (1, 2):
        with pytest.raises(sqlite3.OperationalError, match=REASON):
            store.flush()
        assert (store.write_errors, store.last_error, len(store)) == (attempt, REASON, 2992)
    store.add("truth", (5, 0.05, vector(np.full(N, 2.0))))
    store.add("membership", (2.0, 0.0, "agent", 1, 0))
    assert store.degraded and store.lost == 0
    disk.free()
    assert store.flush() == 2994
    assert not store.degraded and len(store) == 0 and store.written == 10 + 2994
    store.close()
    rows = {k: (t, x) for k, t, x in recorded_truth(disk.path / "recording.db")}
    assert sorted(rows) == list(range(3000))
    assert rows[5] == (0.05, [2.0] * N) and rows[2999] == (2999 * 0.01, [2999.0] * N)
    with contextlib.closing(sqlite3.connect(disk.path / "recording.db")) as conn:
        assert conn.execute("SELECT wall, alive FROM membership ORDER BY rowid").fetchall() == [
            (1.0, 1),
            (2.0, 0),
        ]


def test_the_recorder_holds_rows_while_the_disk_is_full_says_so_and_catches_up(
    disk, caplog
) -> None:
    caplog.set_level(logging.INFO, logger="hobs")
    db = disk.path / "run" / "recording.db"

    async def scenario() -> None:
        port, shell, task = await started(disk.path / "run")
        feed(shell, range(20))
        await asyncio.sleep(0.3)
        status = status_of(shell)
        assert status.written == 8 + 20 and not status.degraded
        assert (status.write_errors, status.last_write_error, status.unwritten) == (
            0,
            None,
            0,
        )
        disk.fill()
        feed(shell, range(20, 2520))
        await asyncio.sleep(1.2)  # at least two retries
        status = status_of(shell)
        assert status.degraded and status.write_errors >= 2
        assert status.last_write_error == REASON
        assert status.unwritten == status.pending == 2500 and status.lost == 0
        assert status.written == 28 and status.path == str(db)
        disk.free()
        await asyncio.sleep(2.0)
        status = status_of(shell)
        assert not status.degraded and status.unwritten == 0 and status.lost == 0
        assert status.written == 28 + 2500
        port.stop()
        await task
        assert status_of(shell).after_close == 0

    asyncio.run(scenario())
    assert [k for k, _, _ in recorded_truth(db)] == list(range(2520))
    assert all(x == [float(k)] * N for k, _, x in recorded_truth(db))
    failed = [r.getMessage() for r in caplog.records if "cannot write" in r.getMessage()]
    assert failed == [f"cannot write {db}: {REASON}; holding 2000 rows in memory and retrying"]
    recovered = [r.getMessage() for r in caplog.records if " again after " in r.getMessage()]
    assert len(recovered) == 1
    assert recovered[0].startswith(f"writing {db} again after ") and f"({REASON})" in recovered[0]
    assert recovered[0].endswith(": 2500 rows written")


def test_writes_failing_for_too_long_end_the_recorder_with_exit_status_74(
    disk, monkeypatch
) -> None:
    monkeypatch.setattr(recorder, "GIVE_UP_AFTER", 0.6)
    db = disk.path / "run" / "recording.db"

    async def scenario() -> None:
        _, shell, task = await started(disk.path / "run")
        disk.fill()
        feed(shell, range(2500))
        with pytest.raises(recorder.CannotWrite) as failure:
            await asyncio.wait_for(task, timeout=5)
        assert str(failure.value) == f"cannot write {db}: {REASON}; 2500 rows not written"
        assert status_of(shell).unwritten == 2500

    asyncio.run(scenario())
    assert EXIT_CANNOT_WRITE == 74


def test_more_rows_than_the_bound_end_the_recorder_and_count_the_lost(disk, monkeypatch) -> None:
    monkeypatch.setattr(recorder, "MAX_UNWRITTEN", 2200)
    db = disk.path / "run" / "recording.db"

    async def scenario() -> None:
        _, shell, task = await started(disk.path / "run")
        disk.fill()
        feed(shell, range(2300))
        status = status_of(shell)
        assert (status.unwritten, status.lost) == (2200, 100)
        with pytest.raises(recorder.CannotWrite) as failure:
            await asyncio.wait_for(task, timeout=5)
        assert str(failure.value) == f"cannot write {db}: {REASON}; 2300 rows not written"

    asyncio.run(scenario())


def test_on_stop_the_last_flush_writes_what_was_held(disk) -> None:
    db = disk.path / "run" / "recording.db"

    async def scenario() -> None:
        port, shell, task = await started(disk.path / "run")
        disk.fill()
        feed(shell, range(2500))
        await asyncio.sleep(0.1)
        assert status_of(shell).degraded
        disk.free()
        port.stop()
        await task

    asyncio.run(scenario())
    assert len(recorded_truth(db)) == 2500


def test_on_stop_with_the_disk_still_full_the_unwritten_rows_are_counted(disk) -> None:
    db = disk.path / "run" / "recording.db"

    async def scenario() -> None:
        port, shell, task = await started(disk.path / "run")
        disk.fill()
        feed(shell, range(2500))
        await asyncio.sleep(0.1)
        port.stop()
        with pytest.raises(recorder.CannotWrite) as failure:
            await task
        assert str(failure.value) == f"cannot write {db}: {REASON}; 2500 rows not written"

    asyncio.run(scenario())


def test_stopped_on_a_full_disk_the_recorder_leaves_its_account_there_all_the_same(
    disk,
) -> None:
    """A 30 s lockstep run on a 450 KiB tmpfs ended before the recorder's 5 s of retries: its
    log said "9727 rows not written", but its final status could not be written on the full
    disk, the launcher had nothing to go by, and the summary said only that the recording
    stops at t = 2 s. The status is written into space set aside at the start, closed, with
    the rows not written; the summary says so with the count."""
    out = disk.path / "run"
    path = out / "logs" / "recorder-0.status.json"
    spare = reserve(path)

    async def scenario() -> recorder.Recorder:
        port, shell, task = await started(out)
        disk.fill()
        feed(shell, range(2500))
        await until(lambda: status_of(shell).degraded)
        port.stop()
        with pytest.raises(recorder.CannotWrite):
            await task
        assert os.statvfs(disk.path).f_bavail == 0  # still full
        write_final_status(port, path, spare)
        return shell

    shell = asyncio.run(scenario())
    final = read_final_status(path)
    assert isinstance(final, RecorderStatus)
    assert (final.closed, final.unwritten, final.lost, final.last_write_error) == (
        True,
        2500,
        0,
        REASON,
    )
    assert final.pid == os.getpid() and final.written == status_of(shell).written
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no reserve left
    assert recorder_warnings(dataclasses.asdict(final)) == [
        {
            "kind": "recorder_failed",
            "t": None,
            "message": f"the recorder could not write everything: {final.write_errors} writes "
            f"failed (the last: {REASON}), 2500 rows were not written; the recording is "
            "incomplete",
        }
    ]


def test_without_space_set_aside_a_full_disk_has_no_room_for_the_final_status(disk) -> None:
    """What the reserve is for: the same status, written on the full disk without it."""
    out = disk.path / "run"
    path = out / "logs" / "recorder-0.status.json"
    path.parent.mkdir(parents=True)

    async def scenario() -> None:
        port, _, task = await started(out)
        disk.fill()
        port.stop()
        await task
        assert os.statvfs(disk.path).f_bavail == 0
        write_final_status(port, path)

    asyncio.run(scenario())
    assert not path.exists()


@pytest.mark.exact
def test_a_run_on_a_disk_that_fills_says_how_many_rows_were_not_written(big_disk, tmp_path) -> None:
    """Before, a lockstep run that ended before the recorder's 5 s of retries ran out
    exited 0 or 1, printed "wrote .../recording.db" and warned only that the recording
    stops early. Whether the recorder gives up first (the run is stopped) or the run ends
    first (the last write fails), the rows not written are a recorder_failed warning with
    the count, from the recorder's final status, the error line says how many, and the
    exit status is 74: the recording is incomplete."""
    from tests.swarm import swarm_up

    out = big_disk.path / "run"
    db = out / "recording.db"
    paper = ROOT / "examples" / "paper.toml"
    with swarm_up(paper, tmp_path, "--mode", "lockstep", "--json", out=out) as run:
        run.wait_ready()
        deadline = time.monotonic() + 30
        while not recorded(db, "truth"):
            assert time.monotonic() < deadline, "nothing recorded"
            time.sleep(0.05)
        big_disk.fill()
        code = run.wait(timeout=90)
    stderr = "".join(run.stderr)
    assert code == 74, stderr
    assert "Traceback" not in stderr
    final = run.final_status("recorder/0")  # left on the full disk
    big_disk.free()
    assert isinstance(final, RecorderStatus) and final.closed
    missing = final.unwritten + final.lost
    assert missing > 0
    said = [line for line in stderr.splitlines() if line.startswith("hobs: error: cannot write")]
    assert len(said) == 1, stderr
    assert re.fullmatch(
        rf"hobs: error: cannot write {re.escape(str(db))}: {REASON}; {missing} rows not "
        r"written(; the run was stopped at t = \S+ s)?",
        said[0],
    ), said[0]
    warnings = json.loads(run.stdout)["warnings"]
    assert {
        "kind": "recorder_failed",
        "t": None,
        "message": f"the recorder could not write everything: {final.write_errors} writes "
        f"failed (the last: {REASON}), {final.unwritten} rows were not written; the recording "
        "is incomplete",
    } in warnings, warnings


def test_a_disk_freed_in_time_is_degraded_for_so_long_and_nothing_lost(disk) -> None:
    """Filled mid-run and freed 2-3 s later, every row was written, yet the summary warned
    `recorder_failed: ... the recording is incomplete`. The final status says how long the
    writes failed, and the summary that nothing was lost (``recorder_degraded``)."""
    db = disk.path / "run" / "recording.db"

    async def scenario() -> tuple[RecorderStatus, float]:
        port, shell, task = await started(disk.path / "run")
        disk.fill()
        filled = time.monotonic()
        feed(shell, range(2500))
        await until(lambda: status_of(shell).write_errors >= 2)
        disk.free()
        await until(lambda: not status_of(shell).degraded)
        spell = time.monotonic() - filled
        feed(shell, range(2500, 2600))
        port.stop()
        await task
        return status_of(shell), spell

    final, spell = asyncio.run(scenario())
    assert [k for k, _, _ in recorded_truth(db)] == list(range(2600))
    assert final.closed and (final.unwritten, final.lost) == (0, 0) and final.write_errors >= 2
    assert 0 < final.degraded_s <= spell  # from the first failure to the write that went through
    assert recorder_warnings(dataclasses.asdict(final)) == [
        {
            "kind": "recorder_degraded",
            "t": None,
            "message": f"writes to the recording failed for {final.degraded_s:.3g} s "
            f"({final.write_errors} failed attempts, the last: {REASON}): the recorder held "
            "the rows in memory and wrote every one of them once the disk took them again: "
            "nothing was lost",
        }
    ]


def test_a_recorder_started_again_goes_on_from_the_account_of_the_one_before(disk) -> None:
    """A recorder cut off under load after a spell of failing writes was started again, and
    the run's account was the new process's alone: no write error, no recorder_degraded.
    The new one goes on from the final status its predecessor left (``previous_account``)."""
    from hobs.cli.process_cmds import previous_account
    from hobs.deploy.member import final_status_file

    out = disk.path / "run"
    path = final_status_file(out, "recorder", 0)
    path.parent.mkdir(parents=True)
    assert previous_account(out) is None  # the first one

    async def first() -> RecorderStatus:
        port, shell, task = await started(out)
        disk.fill()
        feed(shell, range(2500))
        await until(lambda: status_of(shell).write_errors >= 1)
        disk.free()
        await until(lambda: not status_of(shell).degraded)
        port.stop()
        await task
        write_final_status(port, path)
        return status_of(shell)

    async def second(before: RecorderStatus) -> RecorderStatus:
        port, shell, task = await started(out, before)
        feed(shell, range(2500, 2510))
        port.stop()
        await task
        return status_of(shell)

    one = asyncio.run(first())
    before = previous_account(out)
    assert before is not None and before.closed and before.degraded_s == one.degraded_s > 0
    two = asyncio.run(second(before))
    assert [k for k, _, _ in recorded_truth(out / "recording.db")] == list(range(2510))
    assert (two.write_errors, two.last_write_error, two.degraded_s) == (
        one.write_errors,
        REASON,
        one.degraded_s,
    )
    assert two.written == one.written + 8 + 10  # its meta rows, its own arrival, the truth
    assert [w["kind"] for w in recorder_warnings(dataclasses.asdict(two))] == ["recorder_degraded"]


def test_messages_after_close_are_ignored_and_counted(tmp_path) -> None:
    errors: list[dict] = []

    async def scenario() -> None:
        asyncio.get_running_loop().set_exception_handler(lambda loop, ctx: errors.append(ctx))
        port, shell, task = await started(tmp_path / "run")
        feed(shell, range(3))
        port.stop()
        await task
        feed(shell, range(3, 5))
        shell.on_alive("agent", 1, True)
        await asyncio.sleep(0.3)
        assert status_of(shell).after_close == 3

    asyncio.run(scenario())
    assert errors == []
    assert len(recorded_truth(tmp_path / "run" / "recording.db")) == 3


def hobs_record(out: Path, registry: Path, port: int) -> subprocess.Popen:
    """``hobs record`` alone, listening on ``port`` and connected to itself."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hobs",
            "record",
            str(ROOT / "examples" / "paper.toml"),
            "--out",
            str(out),
            "--swarm",
            SWARM,
            "--listen",
            endpoint(port),
            "--connect",
            endpoint(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "HOBS_RUNTIME_DIR": str(registry)},
    )


def ended(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, list[str]]:
    """Its exit status and its ERROR lines, after checking it printed no traceback."""
    try:
        _, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert "Traceback" not in stderr, stderr
    proc.stderr_text = stderr
    return proc.returncode, [
        line.split(" ERROR ", 1)[1] for line in stderr.splitlines() if " ERROR " in line
    ]


def test_a_recorder_started_on_a_full_disk_exits_74_with_one_line(disk, tmp_path) -> None:
    disk.fill()
    out = disk.path / "run"
    code, errors = ended(hobs_record(out, tmp_path / "registry", free_ports(1)[0]))
    assert code == EXIT_CANNOT_WRITE == 74
    assert errors == [f"cannot create {out / 'recording.db'}: {REASON}"]


def test_a_recorder_stopped_while_the_disk_is_full_exits_74_naming_the_rows(disk, tmp_path) -> None:
    from hobs.node.bridge import Link
    from hobs.node.session import config

    db = disk.path / "run" / "recording.db"
    port, mine = free_ports(2)
    proc = hobs_record(db.parent, tmp_path / "registry", port)
    wire, keys = Wire(SWARM, N, [1, 1, 1], q=45, events=30), Keys(SWARM)

    async def publish() -> None:
        async with Link(config([endpoint(mine)], [endpoint(port)])) as link:
            deadline = asyncio.get_running_loop().time() + 30
            while not recorded(db, "truth"):  # until a route to the recorder is up
                assert asyncio.get_running_loop().time() < deadline, "the recorder hears nothing"
                link.put(keys.truth, wire.truth(0, 0.0, np.ones(N)))
                await asyncio.sleep(0.2)
            await asyncio.sleep(0.5)  # the last probes are written too
            disk.fill()
            for k in range(1, 2501):
                link.put(keys.truth, wire.truth(k, k * 0.01, np.ones(N)))
            await asyncio.sleep(1.0)

    try:
        asyncio.run(publish())
        proc.send_signal(signal.SIGTERM)
    finally:
        code, errors = ended(proc, timeout=30)
    assert code == 74, proc.stderr_text
    assert errors == [f"cannot write {db}: {REASON}; 2500 rows not written"]


def recorded(db: Path, table: str) -> bool:
    uri = f"file:{db}?mode=ro"
    with (
        contextlib.suppress(sqlite3.Error),
        contextlib.closing(sqlite3.connect(uri, uri=True)) as conn,
    ):
        return bool(conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])
    return False


# -- reading a recording back ------------------------------------------------------------


def a_recording(run: Path) -> Path:
    run.mkdir(parents=True, exist_ok=True)
    store = Store(run / "recording.db")
    store.add("meta", ("swarm", SWARM))
    for k in range(3000):
        store.add("truth", (k, k * 0.01, vector(np.full(N, float(k)))))
    for j in range(1, 30):
        for agent in (1, 2, 3):
            store.add("estimates", (j, agent, float(j), vector(np.zeros(N)), 0.0))
    store.add("faults", (1.0, 0.5, "kill", "agent/2"))
    store.close()
    (run / "config.toml").write_text((ROOT / "examples" / "paper.toml").read_text())
    return run / "recording.db"


def report(run: Path, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = cli.main(["report", str(run)])
    return code, capsys.readouterr().err


def test_a_corrupt_recording_is_one_line_and_exit_status_2(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    db = a_recording(run)
    db.write_bytes(np.random.default_rng(1).bytes(64 * 1024))
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording (file is not a database)\n",
    )
    assert recent_faults(run) == []


def test_a_truncated_recording_is_one_line_and_exit_status_2(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    db = a_recording(run)
    assert len(Recording(run).truth_k) == 3000
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2])
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording "
        "(database disk image is malformed: truncated or corrupt)\n",
    )
    assert recent_faults(run) == []


def test_a_database_without_the_tables_or_rows_of_a_recording_says_so(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    db = a_recording(run)
    with contextlib.closing(sqlite3.connect(db)) as conn, conn:
        conn.execute("DROP TABLE graph")
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording (no table graph: not a hobs recording)\n",
    )
    db.unlink()
    Store(db).close()
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording (no meta rows: the recorder never wrote a batch)\n",
    )


def test_a_recording_with_an_estimate_that_is_not_finite_is_refused(tmp_path, capsys) -> None:
    """No agent sends one and the recorder takes none: a NaN estimate in the file, with
    its checksum, was put there by something else. Before, hobs report left it out of the
    errors and said nothing."""
    run = tmp_path / "run"
    db = a_recording(run)
    j, agent = 1, 1
    store = Store(db)
    store.add("estimates", (j, agent, float(j), np.full(N, np.nan).tobytes(), 0.0))
    store.close()
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording (agent {agent}'s estimate of event {j} "
        "is not finite)\n",
    )


def simulated(run: Path) -> Path:
    """``hobs simulate --out RUN`` of a 10 s paper run: a recording in the swarm's format."""
    paper = ROOT / "examples" / "paper.toml"
    assert cli.main(["simulate", str(paper), "--duration", "10", "--out", str(run)]) == 0
    assert not (run / "recording.db-wal").exists()  # every row is in the file itself
    return run / "recording.db"


def flip_bit(db: Path, j: int, agent: int) -> None:
    """Flip one bit of agent ``agent``'s estimate of event ``j`` where it lies in the file,
    as a bit rots on disk: SQLite keeps no checksum and does not notice."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
        (x,) = conn.execute(
            "SELECT x FROM estimates WHERE j = ? AND agent = ?", (j, agent)
        ).fetchone()
    data = bytearray(db.read_bytes())
    at = data.find(x)
    assert at >= 0 and data.find(x, at + 1) < 0
    data[at + 6] ^= 1 << 6  # a high bit of the first component's mantissa
    db.write_bytes(bytes(data))


def test_a_flipped_bit_in_a_recorded_estimate_is_refused_in_one_line(tmp_path, capsys) -> None:
    """SQLite keeps no checksums: one bit flipped in agent 1's estimate of the last event,
    and hobs report gave a final relative error of 4.7 instead of 3.4e-14, with no
    warning. Every row carries a checksum that report, export and open_run verify: one
    line naming the table and the row, exit status 2 from the command line."""
    run = tmp_path / "run"
    db = simulated(run)
    flip_bit(db, 10, 1)
    line = (
        f"{db}: not a readable recording (estimates row j = 10, agent = 1 does not match its "
        "checksum: it was changed after it was written, by a flipped bit or an edit)"
    )
    assert report(run, capsys) == (2, f"hobs: error: {line}\n")
    assert cli.main(["export", str(run), "--format", "csv"]) == 2
    assert capsys.readouterr().err == f"hobs: error: {line}\n"
    assert not (run / "csv").exists()
    with pytest.raises(RecordingError) as refused:
        hobs.open_run(run)
    assert str(refused.value) == line


def test_an_edited_row_of_a_table_without_a_key_is_named_by_its_rowid(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    db = a_recording(run)
    with contextlib.closing(sqlite3.connect(db)) as conn, conn:
        conn.execute("UPDATE faults SET detail = 'agent/3' WHERE kind = 'kill'")
    assert report(run, capsys) == (
        2,
        f"hobs: error: {db}: not a readable recording (faults row 1 (by rowid) does not match "
        "its checksum: it was changed after it was written, by a flipped bit or an edit)\n",
    )


def test_every_row_a_store_writes_reads_back_verified() -> None:
    """No false alarm: values SQLite gives back otherwise than they went in (an int in a
    real column, NaN, -0.0) are checksummed as they come back."""
    from hobs.recorder.store import COLUMNS, sealed

    rows = {
        "meta": [("name", "é ∞ demo"), ("none", None)],
        "truth": [(0, 0, vector(np.zeros(N))), (1, -0.0, vector(np.full(N, -0.0)))],
        "estimates": [(1, 2, 1.0, vector(np.ones(N)), None), (2, 2, 2, vector(np.ones(N)), 1.5)],
        "graph": [(1, 0.0, "[[1, 2], [2]]", None, "config"), (2, 3, "[]", "[2]", None)],
        "membership": [(1.5, None, "agent", 2, 1), (2, float("nan"), "plant", 0, 0)],
        "faults": [(3.0, -0.0, "kill", None), (4.0, 1e300, "graph", "x" * 1000)],
    }
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "recording.db")
        for table, found in rows.items():
            for row in found:
                store.add(table, row)
        store.close()
        rec = Recording(tmp)
        with contextlib.closing(sqlite3.connect(Path(tmp) / "recording.db")) as conn:
            for table, found in rows.items():
                columns = ", ".join(name for name, _ in COLUMNS[table])
                back = conn.execute(f"SELECT {columns} FROM {table} ORDER BY rowid").fetchall()
                assert back == [sealed(table, row)[:-1] for row in found], table
    assert rec.unverified == [] and rec.membership[1][1] is None  # NaN: NULL, as SQLite keeps it


def test_a_recording_without_checksums_is_read_with_a_warning(tmp_path, capsys) -> None:
    """A recording an older hobs wrote has no crc column: report, export and open_run read
    it as it is and say that it cannot be verified; a recorder does not append to it."""
    run = tmp_path / "run"
    db = simulated(run)
    with contextlib.closing(sqlite3.connect(db)) as conn, conn:
        for table in ("meta", "truth", "estimates", "graph", "membership", "faults"):
            conn.execute(f"ALTER TABLE {table} DROP COLUMN crc")
    said = (
        "the recording cannot be verified: none of its tables has checksums (an older hobs "
        "wrote it), so a row changed after it was written, by a flipped bit or an edit, is read "
        "as it is"
    )
    warned = {"kind": "unverified", "t": None, "message": said}
    capsys.readouterr()
    assert cli.main(["report", str(run), "--json"]) == 0
    assert warned in json.loads(capsys.readouterr().out)["warnings"]
    assert cli.main(["export", str(run), "--format", "csv"]) == 0
    assert capsys.readouterr().err == f"warning: {said}\n"
    assert warned in hobs.open_run(run).summary["warnings"]
    assert len(Recording(run).estimates) == 30

    async def append() -> None:
        port = MemoryBus().port(Wire(SWARM, N, [1, 1, 1], q=5, events=10), "recorder", 0)
        design = SimpleNamespace(name=SWARM, m=3, n=N, duration=30.0)
        recorder.Recorder(port, design, recorder.RecorderSettings(run, ""))

    with pytest.raises(recorder.CannotWrite) as refused:
        asyncio.run(append())
    assert str(refused.value) == (
        f"cannot open {db}: written by an older hobs, without checksums: hobs appends only to "
        "a recording with them"
    )


def test_write_atomic_replaces_the_file_or_leaves_it_untouched(disk) -> None:
    from hobs.files import write_atomic

    path = disk.path / "summary.json"
    write_atomic(path, "old\n")
    assert path.read_text() == "old\n"
    write_atomic(path, b"new\n")
    assert path.read_bytes() == b"new\n"
    disk.fill()
    with pytest.raises(OSError) as failure:
        write_atomic(path, "x" * 100_000)
    assert failure.value.errno == errno.ENOSPC
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in disk.path.iterdir()) == ["filler", "summary.json"]
