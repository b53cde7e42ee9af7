"""The configuration file: a TOML document validated by pydantic.

The schema is a contract (configs are written by tools outside this repository); the
README documents it. ``load`` reads and checks the structure; ``hobs.core.design.build``
checks the mathematics (shapes, observability, gains, graphs). Every failure is a
``ConfigError`` naming the field, with positions counted from 1 like the agents; the
structure's problems are found all at once (``ConfigProblems`` lists them), while the
mathematics stops at the first, since each check needs the shapes the one before it proved.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from hobs.errors import ConfigError


def _not_bool(value: object) -> object:
    if isinstance(value, bool):
        raise ValueError("must be a number, not true or false")
    return value


Finite = Annotated[float, BeforeValidator(_not_bool), Field(allow_inf_nan=False)]
Matrix = list[list[Finite]]
Vector = list[Finite]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DisturbanceConfig(_Model):
    kind: Literal["cos", "sin", "step", "none"] = "none"
    amplitude: Finite = 0.0
    frequency: Finite = 0.0
    """rad/s, for cos and sin: ``nu = amplitude * cos(frequency * t)``."""
    start: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    """For a step: ``nu = amplitude`` from ``start`` on."""


class NoiseConfig(_Model):
    std: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    seed: int = 0


class SystemConfig(_Model):
    A: Matrix
    x0: Vector | None = None
    b: Vector | None = None
    disturbance: DisturbanceConfig | None = None
    noise: NoiseConfig | None = None


class AgentConfig(_Model):
    C: Matrix
    L: Matrix | None = None
    K: Matrix | None = None
    G: Matrix | None = None
    w0: Vector | None = None
    xhat0: Vector | None = None


class ObserverConfig(_Model):
    T: Positive
    tau: Positive
    q: Annotated[int, Field(ge=1)]
    omega: Positive = 2.0
    h: Positive = 0.001
    rejoin_listen: Annotated[float, Field(ge=0, allow_inf_nan=False)] | Literal["auto"] = "auto"
    """Simulated seconds an agent that joins a running swarm only listens before its z
    enters its neighbours' averages: ``"auto"`` (the default) as long as its local observer
    takes to shrink its error a billionfold, so that its fresh error does not pull the
    converged survivors up; 0 at once, the paper's literal rule."""

    @field_validator("rejoin_listen", mode="before")
    @classmethod
    def _seconds_or_auto(cls, value: object) -> object:
        if value == "auto":
            return value
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f'must be a number of seconds or "auto", not {value!r}')
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"must be a finite number of seconds >= 0, not {value!r}")
        return value


class ScheduleEntry(_Model):
    at: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    neighbors: list[list[int]]


class RandomGraphConfig(_Model):
    seed: int = 0
    switch_every: Positive
    arc_probability: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.3


class GraphConfig(_Model):
    neighbors: list[list[int]] | None = None
    schedule: list[ScheduleEntry] | None = None
    random: RandomGraphConfig | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> GraphConfig:
        given = [k for k in ("neighbors", "schedule", "random") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of graph.neighbors, graph.schedule or graph.random"
                + (f" (found {', '.join(given)})" if given else "")
            )
        return self


class RunConfig(_Model):
    duration: Positive = 30.0


Probability = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Seconds = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class LinkFaultConfig(_Model):
    """Faults of one link, sender ``from`` to receiver ``to`` (agent labels, 0 for the plant)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)
    sender: Annotated[int, Field(ge=0, alias="from")]
    receiver: Annotated[int, Field(ge=1, alias="to")]
    drop: Probability | None = None
    delay: Seconds | None = None
    jitter: Seconds | None = None
    duplicate: Probability | None = None
    reorder: Probability | None = None


class NetworkConfig(_Model):
    """Injected network faults, applied where messages are received (off by default)."""

    drop: Probability = 0.0
    delay: Seconds = 0.0
    jitter: Seconds = 0.0
    duplicate: Probability = 0.0
    reorder: Probability = 0.0
    seed: int = 0
    links: list[LinkFaultConfig] = []


FAULT_ACTIONS = (
    "kill",
    "restart",
    "stop",
    "cont",
    "kill_router",
    "restart_router",
    "stop_router",
    "cont_router",
    "kill_plant",
    "restart_plant",
    "kill_topology",
    "restart_topology",
    "kill_recorder",
    "restart_recorder",
    "partition",
    "cut_host",
    "topology",
)
RouterId = Annotated[int, BeforeValidator(_not_bool), Field(ge=0)]


def _given(value: object) -> bool:
    """Whether a fault's action field is set (``kill_router = 0`` is, ``kill_plant = false``
    is not)."""
    return value is not None and value is not False


class FaultConfig(_Model):
    """One scripted fault at simulated time ``at``: exactly one action.

    ``topology`` is a runtime command to the topology controller, as ``hobs topology
    set|remove|add`` sends it: on ``agent``, with ``neighbors`` (set only), taking effect at
    ``effective`` (its ``--at``; default: the first window the controller can still change),
    ``force`` as its ``--force``.

    ``cut_host`` names a host of the deployment (``--deploy``) started in a network
    namespace: its link is down from ``at`` to ``until``, as a pulled cable (the launcher
    does it, as root)."""

    at: Seconds
    kill: int | None = None
    restart: int | None = None
    stop: int | None = None
    cont: int | None = None
    kill_router: RouterId | None = None
    restart_router: RouterId | None = None
    stop_router: RouterId | None = None
    cont_router: RouterId | None = None
    kill_plant: bool = False
    restart_plant: bool = False
    kill_topology: bool = False
    restart_topology: bool = False
    kill_recorder: bool = False
    restart_recorder: bool = False
    partition: list[list[int]] | None = None
    cut_host: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")] | None = None
    until: Seconds | None = None
    topology: Literal["set", "remove", "add"] | None = None
    agent: int | None = None
    neighbors: list[int] | None = None
    effective: Seconds | None = None
    force: bool = False

    @model_validator(mode="after")
    def _one_action(self) -> FaultConfig:
        given = [a for a in FAULT_ACTIONS if _given(getattr(self, a))]
        if len(given) != 1:
            raise ValueError(
                "give exactly one action: kill, restart, stop, cont (= agent), kill_router, "
                "restart_router, stop_router, cont_router (= router id), kill_plant, "
                "restart_plant, kill_topology, restart_topology, kill_recorder, "
                "restart_recorder (= true), partition, cut_host (= a host's name) or topology "
                "(= set, remove or add)" + (f" (found {', '.join(given)})" if given else "")
            )
        for lasting, what in (("partition", "a partition"), ("cut_host", "a cut")):
            if getattr(self, lasting) is not None and (self.until is None or self.until <= self.at):
                raise ValueError(f"{what} needs until, later than at")
        wrong = self._command_problems()
        if wrong:  # each under its own field, as pydantic's own errors are
            raise ValidationError.from_exception_data(
                type(self).__name__,
                [
                    InitErrorDetails(type=error, loc=(name,), input=getattr(self, name))
                    for name, error in wrong
                ],
            )
        return self

    def _command_problems(self) -> list[tuple[str, PydanticCustomError]]:
        """What is wrong with the fields of a ``topology`` command, field by field: the
        ones it needs missing, the ones only it takes given to another action."""
        op = self.topology
        wrong: list[tuple[str, PydanticCustomError]] = []

        def missing(name: str, what: str) -> None:
            wrong.append((name, PydanticCustomError("missing", f"required with {what}")))

        def bad(name: str, reason: str) -> None:
            wrong.append((name, PydanticCustomError("value_error", reason)))

        if op is None:
            for name, why in (
                ("agent", "a command about that agent"),
                ("neighbors", "the new N_i"),
                ("effective", "when the command takes effect"),
                ("force", "apply even if not strongly connected"),
            ):
                if _given(getattr(self, name)):
                    bad(name, f"only with topology ({why})")
            return wrong
        if self.agent is None:
            missing("agent", f"topology = '{op}' (the agent it is about)")
        if op == "set" and self.neighbors is None:
            missing("neighbors", "topology = 'set' (the new N_i)")
        if op != "set" and self.neighbors is not None:
            bad("neighbors", "only with topology = 'set'")
        if self.effective is not None and not self.effective > self.at:
            bad("effective", f"must be later than at = {self.at:g} s, not {self.effective:g} s")
        return wrong

    @property
    def action(self) -> str:
        return next(a for a in FAULT_ACTIONS if _given(getattr(self, a)))


NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class Config(_Model):
    name: Annotated[str, Field(pattern=NAME.pattern)]
    system: SystemConfig
    agents: Annotated[list[AgentConfig], Field(min_length=1)]
    observer: ObserverConfig
    graph: GraphConfig
    run: RunConfig = RunConfig()
    network: NetworkConfig = NetworkConfig()
    faults: list[FaultConfig] = []


def load(path: str | Path, **overrides: object) -> Config:
    """Read and validate a config file; ``overrides`` replace top-level tables' fields.

    ``load(p, run={"duration": 5})`` is ``p`` with ``run.duration = 5``.
    """
    path = Path(path)
    try:
        text = path.read_text()
        if len(text) > PRESCAN_CHARS:
            _refuse_a_large_plant(text)
        data = tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(str(path), "no such file") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "is a directory, not a config file") from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "is not a text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    data.setdefault("name", re.sub(r"[^A-Za-z0-9_-]", "-", path.stem)[:64] or "swarm")
    for table, fields in overrides.items():
        if isinstance(fields, dict):
            data[table] = {**data.get(table, {}), **fields}
        else:
            data[table] = fields
    return parse(data, str(path))


PRESCAN_CHARS = 1 << 20
"""A config this long is first looked at for the size of ``system.A``: reading it costs
tomllib about 2 s per million numbers, so a plant too large to design is refused before."""


def _refuse_a_large_plant(text: str) -> None:
    """Raise if the first row of ``system.A`` has more entries than ``MAX_STATES``.

    A look at the text, not a parse: when it finds nothing, the full checks decide.
    """
    from hobs.core.design import MAX_STATES, too_many_states

    start = re.search(r"(?m)^[ \t]*(?:system\.)?A[ \t]*=[ \t]*\[\s*\[", text)
    if start is None:
        return
    end = text.find("]", start.end())
    row = re.sub(r"#[^\n]*", "", text[start.end() : end if end >= 0 else len(text)])
    n = sum(1 for entry in row.split(",") if entry.strip())
    if n > MAX_STATES:
        raise ConfigError("system.A", too_many_states(n))


def parse(data: dict, source: str = "the config") -> Config:
    """Validate a config already read into a dict; ``source`` names it in a list of problems."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise problems(exc, source) from None


class ConfigProblems(ConfigError):
    """Several problems found at once: ``problems`` holds each ``(field, reason)``, the first
    of them is ``field`` and ``reason``. Its text lists them one a line under a heading."""

    def __init__(self, found: list[tuple[str, str]], source: str) -> None:
        super().__init__(*found[0])
        self.problems = tuple(found)
        self.source = source

    def __str__(self) -> str:
        lines = [f"  {field}: {reason}" for field, reason in self.problems]
        return "\n".join([f"{len(self.problems)} problems in {self.source}:", *lines])


_MESSAGES = {
    "extra_forbidden": "unknown field (check its spelling against the README's config format)",
    "missing": "required field is missing",
}


def problems(exc: ValidationError, source: str = "the config") -> ConfigError:
    """Every problem pydantic found, as one ``ConfigError`` (a ``ConfigProblems`` for more than one).

    A misspelt key is named with the field it is closest to, and the "missing" error it
    causes for that field is left out; misspellings come first."""
    errors = exc.errors(include_url=False)
    missing = {tuple(e["loc"]) for e in errors if e["type"] == "missing"}
    found: list[tuple[str, str]] = []
    for err in sorted(errors, key=lambda e: e["type"] != "extra_forbidden"):
        loc = tuple(err["loc"])
        reason = _reason(err)
        if err["type"] == "extra_forbidden" and isinstance(loc[-1], str):
            guess = difflib.get_close_matches(loc[-1], _keys_at(loc[:-1]), n=1)
            if guess:
                reason = f"unknown field (did you mean {guess[0]!r}?)"
                missing.discard((*loc[:-1], guess[0]))
        elif err["type"] == "missing" and loc not in missing:
            continue  # a misspelling of it was named
        problem = (format_location(loc) or "config", reason)
        if problem not in found:
            found.append(problem)
    return ConfigError(*found[0]) if len(found) == 1 else ConfigProblems(found, source)


def _reason(err: dict) -> str:
    reason = _MESSAGES.get(err["type"], err["msg"])
    if err["type"] == "missing" and err["msg"].startswith("required with"):
        reason = err["msg"]  # required only together with another field: which
    if err["type"] == "string_pattern_mismatch" and tuple(err["loc"]) == ("name",):
        reason = "must be 1 to 64 letters, digits, '-' or '_' (it names the swarm's Zenoh keys)"
    return reason.removeprefix("Value error, ")


def _keys_at(loc: tuple) -> list[str]:
    """The keys the table at ``loc`` may hold (``("faults", 0)`` -> a fault's keys)."""
    model: type[BaseModel] | None = Config
    for part in loc:
        if isinstance(part, int):
            continue
        fields = {f.alias or name: f for name, f in model.model_fields.items()}
        model = _model_in(fields[part].annotation) if part in fields else None
        if model is None:
            return []
    return [f.alias or name for name, f in model.model_fields.items()]


def _model_in(annotation: object) -> type[BaseModel] | None:
    """The table type inside ``annotation`` (``list[AgentConfig] | None`` -> ``AgentConfig``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        if (model := _model_in(arg)) is not None:
            return model
    return None


def format_location(loc: tuple) -> str:
    """``('agents', 1, 'C', 0, 2)`` -> ``agents[2].C[1][3]``: positions count from 1."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part + 1}]"
        elif isinstance(part, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", part):
            out += ("." if out else "") + part
    return out


def json_schema() -> dict:
    """The config format as a JSON Schema, for editors that check TOML against one.

    ``name`` is not required there: ``load`` names a config without one after its file."""
    schema = Config.model_json_schema()
    schema["required"] = [key for key in schema["required"] if key != "name"]
    schema["properties"]["name"]["description"] = (
        "the swarm's name, in its Zenoh keys (default: the file's name)"
    )
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **schema,
        "title": "hobs config",
        "description": "A hobs config file (TOML): the plant, the agents' outputs, the "
        "observer's timing, the neighbour graph, and optionally the run, network faults and "
        "scripted faults. Checked by pydantic (hobs/config.py); `hobs design` checks the "
        "mathematics.",
    }
