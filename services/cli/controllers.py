"""``swarm controllers``: every estimator (controller) and control law installed, built in or from a plugin package."""

from __future__ import annotations

import argparse

NAME = "controllers"
HELP = "list the controllers (estimators) and control laws installed: built in, or from plugin packages"
DESCRIPTION = (
    "The names --controller and a scenario's or lab file's `law` take: the paper's (basic, motion, bayesian, ukf; "
    "rendezvous, formation, pursuit) and every installed package's entry points in the groups "
    "bayesian_rendezvous.estimators and bayesian_rendezvous.laws, with where each comes from and whether it has the "
    "batched form (one call for many robots: fast in swarm experiment and agent hosts) or only the per-robot one."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    from agents.core import plugins

    from .common import CLIError

    rows = []
    for entry in [*plugins.estimators().values(), *plugins.laws().values()]:
        try:
            form = "batched" if plugins.has_batched_form(entry) else "per-robot"
        except Exception as exc:  # a plugin that cannot be imported: said, the others still listed
            form = f"cannot be loaded: {type(exc).__name__}: {exc}"
        rows.append(("controller" if entry.kind == "estimator" else "law", entry.name, form, entry.source))
    if not rows:
        raise CLIError("nothing installed")
    width = max(len(r[1]) for r in rows)
    for kind, name, form, source in rows:
        print(f"{kind:10s}  {name:{width}s}  {form:9s}  {source}")
    return 0
