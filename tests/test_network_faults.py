"""Injected network faults: what each setting does to a link, and swarms that live with them."""

from __future__ import annotations

import numpy as np
import pytest

from hobs.node.netfaults import NetFaults
from tests.conftest import EXAMPLES
from tests.swarm import swarm_up
from tests.test_resilience import relative
from tests.test_swarm import recorded_vs_simulated


def outcomes(faults: NetFaults, sender: int, n: int = 20_000) -> list[list[float]]:
    return [faults.decide(sender) for _ in range(n)]


def test_drop_delay_jitter_and_duplicate_have_the_configured_statistics() -> None:
    faults = NetFaults({"drop": 0.1, "delay": 0.004, "jitter": 0.001, "duplicate": 0.2}, 1)
    got = outcomes(faults, 2)
    delivered = [d for d in got if d]
    assert abs(1 - len(delivered) / len(got) - 0.1) < 0.01
    assert abs(sum(len(d) == 2 for d in delivered) / len(delivered) - 0.2) < 0.015
    first = np.array([d[0] for d in delivered])
    assert first.min() >= 0.003 and first.max() <= 0.005 and abs(first.mean() - 0.004) < 1e-4
    assert all(d[1] >= d[0] for d in delivered if len(d) == 2)  # a copy never comes first
    assert faults.counts["dropped"] == len(got) - len(delivered)


def test_a_reordered_message_is_overtaken_by_the_next() -> None:
    faults = NetFaults({"delay": 0.002, "reorder": 0.5}, 1)
    late = [d[0] for d in outcomes(faults, 2, 2000) if d[0] > 0.002]
    assert late and min(late) >= 0.004  # held back a whole delay: the next one passes it


def test_link_settings_override_the_default_for_that_link_only() -> None:
    settings = {"drop": 0.0, "links": [{"from": 2, "to": 1, "drop": 1.0}], "seed": 3}
    into_1, into_3 = NetFaults(settings, 1), NetFaults(settings, 3)
    assert all(d == [] for d in outcomes(into_1, 2, 100))  # 2 -> 1 is cut
    assert all(d == [0.0] for d in outcomes(into_1, 3, 100))  # 3 -> 1 is not
    assert all(d == [0.0] for d in outcomes(into_3, 2, 100))  # nor 2 -> 3


def test_the_same_seed_gives_the_same_faults() -> None:
    settings = {"drop": 0.3, "jitter": 0.001, "seed": 7}
    assert outcomes(NetFaults(settings, 2), 1, 500) == outcomes(NetFaults(settings, 2), 1, 500)
    assert outcomes(NetFaults(settings, 2), 1, 500) != outcomes(NetFaults(settings, 3), 1, 500)


def test_a_partition_cuts_agents_but_never_the_plant() -> None:
    faults = NetFaults({}, 1)
    faults.partition([[1, 2], [3, 4]])
    assert faults.decide(2) == [0.0] and faults.decide(3) == [] and faults.decide(0) == [0.0]
    faults.partition(None)
    assert faults.decide(3) == [0.0]


@pytest.mark.timeout(90)
@pytest.mark.parametrize("name", ["paper", "switching"])
def test_realtime_converges_with_ten_percent_drop_and_half_a_slot_of_delay(name, tmp_path):
    """10% of every y and z lost, the rest delayed 1.5 +- 1.2 ms: at speed 2 a slot is
    tau / q / 2 = 5.6 ms of wall time, so the delay stays within half a slot."""
    with swarm_up(
        EXAMPLES / f"{name}.toml",
        tmp_path,
        *("--speed", "2", "--duration", "14"),
        *("--drop", "0.1", "--delay", "0.0015", "--jitter", "0.0012"),
    ) as run:
        assert run.wait(timeout=80) == 0, "".join(run.stderr)
    _t, rel = relative(run.out)
    assert np.all(rel[-1] < 1e-6), rel[-1]
    missing = [run.final_status(f"agent/{i}").missing for i in (1, 2, 3)]
    assert sum(missing) > 100  # the drops did happen, and the averages went on without them


@pytest.mark.exact
@pytest.mark.timeout(90)
def test_duplicated_and_reordered_messages_never_enter_an_average(tmp_path) -> None:
    """Lockstep with 30% of messages duplicated and 30% overtaken: every copy and every
    message that comes after its iteration is turned away, so the run is exactly the
    simulator's."""
    with swarm_up(
        EXAMPLES / "paper.toml",
        tmp_path,
        *("--mode", "lockstep", "--duplicate", "0.3", "--reorder", "0.3"),
        *("--delay", "0.0005", "--jitter", "0.0005"),
    ) as run:
        assert run.wait(timeout=80) == 0, "".join(run.stderr)
    assert recorded_vs_simulated(run.out) < 1e-9
    for agent in (1, 2, 3):
        status = run.final_status(f"agent/{agent}")
        assert status.rejected.get("duplicate", 0) >= 10, status.rejected
        assert status.network_faults["duplicated"] >= 10
        assert status.counts.get("samples_missing", 0) == 0  # overtaken blocks were waited for
