"""One run format and ``hobs export``: ``hobs simulate --out`` writes the recording a swarm
writes, ``hobs report`` reads it, and every export (MCAP, Parquet, CSV) holds exactly the
recording's rows, checked against SQLite read directly."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np
import pandas
import pytest

from hobs import rundir
from hobs.cli import main
from hobs.node.runtime import supervise
from hobs.protocol.control import FaultRecord
from hobs.recorder import process as recorder
from hobs.recorder.store import COLUMNS, Recording
from hobs.report import channels
from tests.conftest import EXAMPLES, example
from tests.memswarm import MemorySwarm

mcap_reader = pytest.importorskip("mcap.reader")
pq = pytest.importorskip("pyarrow.parquet")

SWITCHING = EXAMPLES / "switching.toml"
DURATION = 6.0


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``hobs simulate switching.toml --out RUN``: a schedule of graphs, most switches
    inside iteration windows."""
    out = tmp_path_factory.mktemp("simulated") / "run"
    assert main(["simulate", str(SWITCHING), "--duration", str(DURATION), "--out", str(out)]) == 0
    return out


async def _record_swarm(out: Path) -> None:
    design = example("switching", run={"duration": DURATION})
    swarm = MemorySwarm(design)
    port = swarm.bus.port(swarm.wire, "recorder", 0)
    settings = recorder.RecorderSettings(out, SWITCHING.read_text())
    swarm.ports["recorder/0"] = port
    swarm.tasks["recorder/0"] = asyncio.ensure_future(
        supervise(port, recorder.run(port, design, settings), beat=False)
    )
    async with asyncio.timeout(30):
        await port.ready_event.wait()
    launcher = swarm.bus.port(swarm.wire, "launcher", 0)
    fault = FaultRecord("kill", "agent/2", "kill agent/2 (pid 4242)", time.time())
    launcher.publish(swarm.wire.keys.fault, fault)
    await swarm.run()


@pytest.fixture(scope="module")
def swarm_run(tmp_path_factory: pytest.TempPathFactory, simulated: Path) -> Path:
    """The same config as a lockstep swarm on the in-memory bus, with its real recorder
    (membership, and a fault from the launcher), in a run directory with the design."""
    out = tmp_path_factory.mktemp("swarm") / "run"
    asyncio.run(_record_swarm(out))
    for name in ("config.toml", "design.npz"):
        (out / name).write_bytes((simulated / name).read_bytes())
    return out


@pytest.fixture(params=["simulated", "swarm_run"])
def run(request: pytest.FixtureRequest) -> Path:
    return request.getfixturevalue(request.param)


def rows(run: Path, table: str, order: str) -> list[tuple]:
    """A table as SQLite gives it (its columns but the checksum), vectors decoded."""
    columns = ", ".join(name for name, _ in COLUMNS[table])
    conn = sqlite3.connect(run / "recording.db")
    try:
        found = conn.execute(f"SELECT {columns} FROM {table} ORDER BY {order}").fetchall()
    finally:
        conn.close()
    return [
        tuple(np.frombuffer(v, "<f8").tolist() if isinstance(v, bytes) else v for v in r)
        for r in found
    ]


def expected_errors(run: Path, E: int) -> list[tuple]:
    """``(j, t, agent, error, relative)`` of every estimate with a true state at its event."""
    truth = {k: x for k, _, x in rows(run, "truth", "k")}
    est = [r for r in rows(run, "estimates", "j, agent") if r[0] * E in truth]
    xhat = np.array([r[3] for r in est])
    x = np.array([truth[r[0] * E] for r in est])
    error = np.linalg.norm(xhat - x, axis=1)
    relative = error / np.linalg.norm(x, axis=1)
    return [
        (j, t, agent, e, r)
        for (j, agent, t, _, _), e, r in zip(est, error.tolist(), relative.tolist(), strict=True)
    ]


# -- one run format ----------------------------------------------------------------------


def test_report_of_a_simulation_gives_what_simulate_printed(simulated: Path, capsys) -> None:
    assert main(["simulate", str(SWITCHING), "--duration", str(DURATION), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert main(["report", str(simulated), "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)
    assert reported["final_relative_error"] == printed["final_relative_error"]
    assert reported["per_agent_error"] == printed["per_agent_error"]
    assert (reported["source"], reported["mode"], reported["warnings"]) == (
        "simulator",
        "simulator",
        [],
    )
    assert reported["recorded"] == {
        "truth": len(rows(simulated, "truth", "k")),
        "estimates": int(DURATION) * 3,
        "graph": len(Recording(simulated).graph),
        "membership": 0,
        "faults": 0,
    }
    assert main(["report", str(simulated)]) == 0
    assert capsys.readouterr().out.startswith(
        f"switching (simulator): {int(DURATION)} events; final relative error "
    )


def test_a_run_too_short_for_a_rate_says_why_there_is_none(tmp_path: Path, capsys) -> None:
    out = tmp_path / "short"
    assert main(["simulate", str(SWITCHING), "--duration", "2", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.endswith("empirical rate - (fewer than 3 events with a decaying error)"), first


TWO_STATES = """
name = "two"
[system]
A = [[0, 1], [-1, 0]]
x0 = [1, 0]
[[agents]]
C = [[1, 0]]
[[agents]]
C = [[0, 1]]
[observer]
T = 1.0
tau = 0.5
q = 20
omega = 2.0
h = 0.01
[graph]
neighbors = [[1, 2], [1, 2]]
[run]
duration = 10.0
"""


def test_a_plant_of_two_states_simulates_and_draws_its_last_component(tmp_path: Path) -> None:
    """The figures' component defaulted to 3 and was checked even without --plot: every
    plant of fewer than three states was refused (hobs: error: --component: 3 is not a
    state component (1..2))."""
    config = tmp_path / "two.toml"
    config.write_text(TWO_STATES)
    out = tmp_path / "run"
    assert main(["simulate", str(config), "--out", str(out), "--plot"]) == 0
    assert (out / "summary.json").exists() and list(out.glob("*.png"))
    assert main(["simulate", str(config), "--component", "3"]) == 2


def test_a_run_without_its_design_file_is_read_for_the_duration_it_ran(tmp_path, capsys) -> None:
    """Rebuilt from config.toml alone, a 5 s run of a 30 s config lost every member at 5 s
    and stopped at 5 s of 30, in the summary; the recording now says how long it ran."""
    out = tmp_path / "run"
    assert (
        main(["simulate", str(EXAMPLES / "paper.toml"), "--duration", "5", "--out", str(out)]) == 0
    )
    (out / "design.npz").unlink()
    capsys.readouterr()
    assert main(["report", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (len(summary["event_times"]), summary["duration"], summary["warnings"]) == (5, 5.0, [])
    with sqlite3.connect(out / "recording.db") as db:
        db.execute("DELETE FROM meta WHERE key = 'duration'")
    assert main(["report", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: {out / 'design.npz'}: missing, and the recording does not say how long "
        "the run was: its design cannot be rebuilt from config.toml alone\n"
    )


def test_a_simulation_records_what_a_lockstep_swarm_records(
    simulated: Path, swarm_run: Path
) -> None:
    """The same truth instants, events, agents and graph versions; the numbers agree to
    rounding (the swarm reproduces the simulator)."""
    sim, swarm = Recording(simulated), Recording(swarm_run)
    assert sim.meta["mode"] == "simulator" and swarm.meta["mode"] == "lockstep"
    assert sim.meta["config"] == swarm.meta["config"] == SWITCHING.read_text()
    assert sim.truth_k.tolist() == swarm.truth_k.tolist()
    assert sim.truth_t.tolist() == swarm.truth_t.tolist()
    assert np.allclose(sim.truth_x, swarm.truth_x, rtol=1e-12, atol=1e-12)
    assert [r[:3] for r in sim.estimates] == [r[:3] for r in swarm.estimates]
    for a, b in zip(sim.estimates, swarm.estimates, strict=True):
        assert np.allclose(np.frombuffer(a[3]), np.frombuffer(b[3]), rtol=1e-9, atol=1e-9)
    assert len(sim.graph) > 1
    assert sim.graph == [dict(g, reason="config") for g in swarm.graph]
    assert set(sim.estimate_wall) == {None} and None not in swarm.estimate_wall
    assert (len(sim.membership), len(sim.faults)) == (0, 0)
    assert len(swarm.membership) > 0 and len(swarm.faults) == 1


def test_a_forced_simulation_replaces_the_recording(tmp_path: Path) -> None:
    """A shorter run over a longer one: no row of the old recording stays."""
    out = tmp_path / "run"
    assert main(["simulate", str(SWITCHING), "--duration", "4", "--out", str(out)]) == 0
    assert main(["simulate", str(SWITCHING), "--duration", "2", "--out", str(out), "--force"]) == 0
    rec = Recording(out)
    assert max(j for j, *_ in rec.estimates) == 2
    assert rec.truth_t[-1] == 2.0
    # no temporary file is left; the lock stays, released when its holder exits
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [rundir.LOCK]


# -- MCAP --------------------------------------------------------------------------------


def given(message: dict) -> dict:
    """A message as a channel carries it: NULL fields left out."""
    return {k: v for k, v in message.items() if v is not None}


def foxglove_fields(schema: dict, where: str) -> None:
    """Raise where Foxglove's JSON Schema reader (``parseJsonSchema`` of foxglove/mcap's
    TypeScript support library) would: an object's fields must each have one type among
    boolean, string, number, integer, object, array; an array's items one of those but
    array."""
    assert schema["type"] == "object", where
    for name, field in schema["properties"].items():
        kind = field["type"]
        assert kind in ("boolean", "string", "number", "integer", "object", "array"), (
            f"{where}.{name}: {kind}"
        )
        if kind == "object":
            foxglove_fields(field, f"{where}.{name}")
        if kind == "array":
            item = field["items"]["type"]
            assert item in ("boolean", "string", "number", "integer", "object"), (
                f"{where}.{name}[]: {item}"
            )
            if item == "object":
                foxglove_fields(field["items"], f"{where}.{name}[]")


@pytest.mark.parametrize("name", sorted(channels.SCHEMAS))
def test_every_schema_is_one_foxglove_reads(name: str) -> None:
    foxglove_fields(channels.SCHEMAS[name], name)


def read_mcap(path: Path) -> tuple[dict, dict[str, list[tuple[int, int, dict]]], dict]:
    """The file's channels (topic -> (schema name, encodings, schema)), every channel's
    messages ``(log_time, publish_time, decoded)`` in file order, and its metadata."""
    with path.open("rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        schemas = summary.schemas
        described = {
            c.topic: (
                schemas[c.schema_id].name,
                c.message_encoding,
                schemas[c.schema_id].encoding,
                json.loads(schemas[c.schema_id].data),
            )
            for c in summary.channels.values()
        }
        found: dict[str, list] = {topic: [] for topic in described}
        order = []
        for _, channel, message in reader.iter_messages(log_time_order=False):
            found[channel.topic].append(
                (message.log_time, message.publish_time, json.loads(message.data))
            )
            order.append(message.log_time)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert order == sorted(order)  # written in log-time order
    return described, found, metadata


def test_the_mcap_file_holds_every_row_of_the_recording(run: Path, capsys) -> None:
    out = run.parent / f"{run.name}.mcap"
    assert main(["export", str(run), "--format", "mcap", "--out", str(out)]) == 0
    described, found, metadata = read_mcap(out)
    design = example("switching")
    agents = [a.id for a in design.agents]
    topics = channels.topics(agents)
    assert {t: d[0] for t, d in described.items()} == topics
    for schema, encoding, schema_encoding, body in described.values():
        assert (encoding, schema_encoding) == ("json", "jsonschema")
        assert body == channels.SCHEMAS[schema]
    assert metadata["hobs"] == dict(rows(run, "meta", "key"))

    def at(t: float | None) -> int:
        return round(t * 1e9) if t is not None else 0

    expected: dict[str, list[dict]] = {t: [] for t in topics}
    times: dict[str, list[int]] = {t: [] for t in topics}
    for k, t, x in rows(run, "truth", "k"):
        expected["/truth"].append({"k": k, "t": t, "x": x})
        times["/truth"].append(at(t))
    for j, agent, t, x, wall in rows(run, "estimates", "j, agent"):
        message = {"j": j, "agent": agent, "t": t, "x": x}
        expected[f"/agent/{agent}/estimate"].append(given(message | {"wall": wall}))
        times[f"/agent/{agent}/estimate"].append(at(t))
    for j, t, agent, error, relative in expected_errors(run, design.event_samples):
        expected[f"/agent/{agent}/error"].append(
            {"j": j, "agent": agent, "t": t, "error": error, "relative": relative}
        )
        times[f"/agent/{agent}/error"].append(at(t))
    for version, t, neighbors, absent, reason in rows(run, "graph", "version"):
        expected["/graph"].append(
            {
                "version": version,
                "at": t,
                "neighbors": [
                    {"agent": i, "neighbors": n}
                    for i, n in enumerate(json.loads(neighbors), start=1)
                ],
                "absent": json.loads(absent),
                "reason": reason,
            }
        )
        times["/graph"].append(at(t))
    for wall, t, kind, detail in rows(run, "faults", "wall"):
        expected["/faults"].append(given({"wall": wall, "t": t, "kind": kind, "detail": detail}))
        times["/faults"].append(at(t))
    for wall, t, role, ident, alive in rows(run, "membership", "wall"):
        expected["/membership"].append(
            given({"wall": wall, "t": t, "role": role, "id": ident, "alive": bool(alive)})
        )
        times["/membership"].append(at(t))

    for topic in topics:
        assert len(found[topic]) == len(expected[topic]), topic
        # by log time; rows of one instant in the recording's order
        ordered = sorted(zip(times[topic], expected[topic], strict=True), key=lambda p: p[0])
        assert [(lt, m) for lt, _, m in found[topic]] == ordered, topic
        assert all(lt == pt for lt, pt, _ in found[topic])
    assert len(found["/truth"]) > 1000 and len(found["/graph"]) > 1
    assert all(len(found[channels.error(i)]) == DURATION for i in agents)
    lines = capsys.readouterr().out.splitlines()
    total = sum(len(v) for v in expected.values())
    assert lines[0] == f"wrote {out}: {len(topics)} channels, {total} messages"
    assert lines[1].split() == ["/truth", str(len(expected["/truth"]))]


# -- tables ------------------------------------------------------------------------------


def read_tables(fmt: str, where: Path) -> dict[str, pandas.DataFrame]:
    if fmt == "parquet":
        return {p.stem: pq.read_table(p).to_pandas() for p in where.glob("*.parquet")}
    return {
        p.stem: pandas.read_csv(p, keep_default_na=False, na_values=[""])
        for p in where.glob("*.csv")
    }


def records(frame: pandas.DataFrame) -> list[tuple]:
    """Rows as Python values, NaN as None (an empty CSV cell, a Parquet null)."""
    return [
        tuple(None if isinstance(v, float) and np.isnan(v) else v for v in row)
        for row in frame.astype(object).itertuples(index=False)
    ]


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_the_tables_read_back_as_the_recording(run: Path, fmt: str, capsys) -> None:
    out = run.parent / f"{run.name}-{fmt}"
    assert main(["export", str(run), "--format", fmt, "--out", str(out)]) == 0
    found = read_tables(fmt, out)
    assert set(found) == {"meta", "truth", "estimates", "graph", "membership", "faults", "errors"}
    n = 4
    xs = [f"x{c}" for c in range(1, n + 1)]
    assert list(found["truth"].columns) == ["k", "t", *xs]
    assert list(found["estimates"].columns) == ["j", "agent", "t", "wall", *xs]
    for column in ("t", *xs):
        assert found["truth"][column].dtype == np.float64
    flat = [(k, t, *x) for k, t, x in rows(run, "truth", "k")]
    assert records(found["truth"]) == flat
    estimates = [(j, a, t, wall, *x) for j, a, t, x, wall in rows(run, "estimates", "j, agent")]
    assert records(found["estimates"]) == estimates
    assert records(found["graph"]) == rows(run, "graph", "version")
    assert records(found["membership"]) == rows(run, "membership", "wall")
    assert records(found["faults"]) == rows(run, "faults", "wall")
    assert dict(records(found["meta"])) == dict(rows(run, "meta", "key"))
    assert list(found["errors"].columns) == ["j", "t", "agent", "error", "relative"]
    assert records(found["errors"]) == expected_errors(run, example("switching").event_samples)
    printed = capsys.readouterr().out.splitlines()
    assert f"wrote {out / f'truth.{fmt}'} ({len(flat)} rows)" in printed
    assert len(printed) == 7


def test_run_tables_are_the_exported_tables(simulated: Path) -> None:
    import hobs

    run = hobs.open_run(simulated)
    tables = run.tables()
    truth = tables["truth"]
    assert truth[["x1", "x2", "x3", "x4"]].to_numpy().tolist() == [
        x for _, _, x in rows(simulated, "truth", "k")
    ]
    assert tables["estimates"]["wall"].isna().all()
    errors = tables["errors"].pivot(index="j", columns="agent", values="relative")
    assert np.allclose(errors.to_numpy(), run.errors(), rtol=1e-14, atol=0)
    fresh = hobs.simulate(SWITCHING, duration=DURATION).tables()  # recorded on the fly
    assert fresh["truth"].equals(truth) and fresh["graph"].equals(tables["graph"])
    assert fresh["meta"].set_index("key").loc["mode", "value"] == "simulator"


# -- refusals ----------------------------------------------------------------------------


def test_an_export_is_not_written_over_unless_forced(simulated: Path, capsys) -> None:
    target = simulated / "recording.mcap"
    assert main(["export", str(simulated), "--format", "mcap"]) == 0
    target.write_bytes(b"mine")
    capsys.readouterr()
    assert main(["export", str(simulated), "--format", "mcap"]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: --out: {target} exists; give another file, or --force to replace it\n"
    )
    assert target.read_bytes() == b"mine"
    csv = simulated / "csv"
    assert main(["export", str(simulated), "--format", "csv"]) == 0
    (csv / "graph.csv").write_text("mine")
    capsys.readouterr()
    assert main(["export", str(simulated), "--format", "csv"]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: --out: {csv} holds an export (meta.csv, truth.csv, estimates.csv, "
        "graph.csv, membership.csv, faults.csv, errors.csv); give another directory, or "
        "--force to replace it\n"
    )
    assert (csv / "graph.csv").read_text() == "mine"
    assert main(["export", str(simulated), "--format", "mcap", "--force"]) == 0
    assert main(["export", str(simulated), "--format", "csv", "--force"]) == 0
    assert target.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert (csv / "graph.csv").read_text().startswith("version,at,neighbors,absent,reason\n")


@pytest.mark.parametrize(("fmt", "module"), [("parquet", "pyarrow"), ("mcap", "mcap")])
def test_a_missing_library_is_one_line(
    simulated: Path, tmp_path: Path, fmt: str, module: str, monkeypatch, capsys
) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    out = tmp_path / "out"
    assert main(["export", str(simulated), "--format", fmt, "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: --format {fmt} needs {module}: pip install 'hobs[export]'\n"
    )
    assert not out.exists()
    assert (
        main(["export", str(simulated), "--format", "csv", "--out", str(out)]) == 0
    )  # needs neither


def test_a_directory_without_a_recording_is_refused(tmp_path: Path, capsys) -> None:
    assert main(["export", str(tmp_path), "--format", "csv"]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: {tmp_path}: no recording.db here (is it a run directory?)\n"
    )
