"""Shared fixtures: the example configs and their designs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from hobs import config
from hobs.core.design import Design, build

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("HOBS_CI"):
    settings.load_profile("ci")  # the landing gate draws the same examples every time


def example(name: str, **overrides: object) -> Design:
    return build(config.load(EXAMPLES / f"{name}.toml", **overrides))


@pytest.fixture(scope="session")
def paper() -> Design:
    return example("paper")
