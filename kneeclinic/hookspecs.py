"""The hooks a kneeclinic plugin can implement: one per kind, each given a ``register`` callback."""

from __future__ import annotations

import pluggy

hookspec = pluggy.HookspecMarker("kneeclinic")
hookimpl = pluggy.HookimplMarker("kneeclinic")


@hookspec
def register_controllers(register):  # type: ignore[no-untyped-def]
    """Register controllers: ``register(name, factory, description="")``, factory(options, context) -> Controller."""


@hookspec
def register_plants(register):  # type: ignore[no-untyped-def]
    """Register plants: ``register(name, factory, description="")``, factory(options) -> Plant."""


@hookspec
def register_protocol_kinds(register):  # type: ignore[no-untyped-def]
    """Register protocol kinds: ``register(name, factory, description="")``, factory(parameters) -> Reference."""
