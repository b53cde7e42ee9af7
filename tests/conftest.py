"""Shared fixtures: the example configs and their designs."""

from __future__ import annotations

from pathlib import Path

import pytest

from hobs import config
from hobs.core.design import Design, build

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def example(name: str, **overrides: object) -> Design:
    return build(config.load(EXAMPLES / f"{name}.toml", **overrides))


@pytest.fixture(scope="session")
def paper() -> Design:
    return example("paper")
