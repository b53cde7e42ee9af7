"""``hobs design CONFIG``: the observer design and the paper's constants."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from hobs.cli.common import add_command, analyze_and_warn, fmt, load_design, stdout
from hobs.core.design import Design, format_poles
from hobs.core.theory import Constants
from hobs.report.summary import dumps


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "design",
        "Observer design: L_i, Abar_i, Cbar_i, K_i, poles, and the paper's constants.",
        "hobs design examples/paper.toml --json",
    )
    p.add_argument("config", metavar="CONFIG", help="the TOML config file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    design = load_design(args.config)
    constants = analyze_and_warn(design)
    report = design_report(design, constants)
    if args.json:
        print(dumps(report))
    else:
        show(design, constants)
    return 0


def design_report(design: Design, c: Constants) -> dict[str, Any]:
    """The ``--json`` object."""
    return {
        "name": design.name,
        "n": design.n,
        "m": design.m,
        "T": design.T,
        "tau": design.tau,
        "q": design.q,
        "h": design.h,
        "zeta": c.zeta,
        "rho": c.rho,
        "rho_method": c.rho_method,
        "gamma": c.gamma,
        "q_bound": c.q_bound,
        "q_bound_log10": c.q_bound_log10,
        "q_satisfies_bound": c.q_satisfied,
        "r": c.r,
        "lambda": c.lambda_,
        "omega": c.omega,
        "observer_rate": c.observer_rate,
        "omega_satisfied": c.omega_satisfied,
        "contraction": c.contraction,
        "contraction_method": c.contraction_method,
        "contraction_events": c.contraction_events,
        "event_factor": c.event_factor,
        "certified_rate": c.certified_rate,
        "q_certified_min": c.q_certified_min,
        "g": c.g,
        "notes": c.notes,
        "warnings": [{"kind": kind, "message": text} for kind, text in c.cautions],
        "agents": [
            {
                "id": a.id,
                "n_i": a.n_i,
                "s_i": a.s_i,
                "L": a.L.tolist(),
                "Abar": a.Abar.tolist(),
                "Cbar": a.Cbar.tolist(),
                "K": a.K.tolist(),
                "K_source": a.K_source,
                "observer_poles": [[float(p.real), float(p.imag)] for p in a.poles],
                "rate": a.rate,
            }
            for a in design.agents
        ],
    }


def _matrix(M: np.ndarray) -> str:
    rows = ["[" + "  ".join(f"{v: .4g}" for v in row) + "]" for row in np.atleast_2d(M)]
    return "\n".join(rows)


def show(design: Design, c: Constants) -> None:
    from rich.table import Table

    stdout.print(
        f"[bold]{design.name}[/]: n = {design.n} states, m = {design.m} agents, "
        f"T = {design.T:g} s, tau = {design.tau:g} s, q = {design.q}, h = {design.h:g} s"
    )
    agents = Table(title="Local observers", title_justify="left", show_lines=design.m <= 6)
    for col in ("agent", "n_i", "L_i", "Abar_i", "Cbar_i", "K_i", "poles of Abar_i + K_i Cbar_i"):
        agents.add_column(col)
    small = design.n <= 6 and design.m <= 12
    for a in design.agents:
        agents.add_row(
            str(a.id),
            str(a.n_i),
            _matrix(a.L) if small else f"{a.n_i} x {design.n}",
            _matrix(a.Abar) if small else "",
            _matrix(a.Cbar) if small else "",
            (_matrix(a.K) if small else "") + f"\n({a.K_source})",
            format_poles(a.poles),
        )
    stdout.print(agents)

    paper = Table(title="Theorem 1 (the paper's constants)", title_justify="left")
    paper.add_column("constant")
    paper.add_column("value", justify="right")
    paper.add_column("meaning")
    paper.add_row("zeta", fmt(c.zeta), "largest eigenvalue of (A + A')/2")
    paper.add_row("rho", fmt(c.rho), c.rho_method)
    paper.add_row("gamma", fmt(c.gamma, 10), "1 - (m-1)(1-rho)/m^((m-1)^2), Proposition 1")
    ok = "[green]satisfied[/]" if c.q_satisfied else "[yellow]NOT satisfied[/]"
    paper.add_row(
        "q bound",
        c.q_bound_text if c.q_bound_log10 is not None else fmt(c.q_bound),
        f"q > (1 + zeta T/ln(1/gamma))((m-1)^2+1); q = {c.q}: {ok}",
    )
    paper.add_row("r", str(c.r), "q // ((m-1)^2 + 1)")
    paper.add_row("lambda", fmt(c.lambda_), "guaranteed rate (r/T) ln(1/gamma) - zeta, 1/s")
    okw = "[green]satisfied[/]" if c.omega_satisfied else "[yellow]NOT satisfied[/]"
    paper.add_row("omega", fmt(c.observer_rate), f"slowest local observer rate; eq. (omega): {okw}")
    stdout.print(paper)

    cert = Table(title="Certified for this config's graphs", title_justify="left")
    cert.add_column("quantity")
    cert.add_column("value", justify="right")
    cert.add_column("meaning")
    cert.add_row(
        "contraction", fmt(c.contraction), "||P(F(q)xI)...P(F(1)xI)||, " + c.contraction_method
    )
    cert.add_row(
        "event factor", fmt(c.event_factor), "e^{zeta T} x contraction: bounds ||Omega_j||"
    )
    cert.add_row("certified rate", fmt(c.certified_rate), "-ln(event factor)/T, 1/s")
    cert.add_row(
        "smallest q",
        str(c.q_certified_min) if c.q_certified_min else "-",
        "least q with event factor < 1",
    )
    stdout.print(cert)
    if c.certified_rate is not None:
        rate = min(c.certified_rate, c.observer_rate)
        stdout.print(
            f"The error is certified to decay at rate {rate:.3g}/s "
            f"(min of the certified rate and the local observers' rate); Theorem 1 guarantees "
            f"{fmt(c.lambda_, 3)}/s."
        )
    for note in c.notes:
        stdout.print(f"note: {note}")
    for _, text in c.cautions:
        stdout.print(f"warning: {text}", markup=False)
