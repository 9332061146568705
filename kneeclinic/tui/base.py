"""Helpers every screen uses: the typed app, form inputs, and numbers read from them."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from textual.dom import DOMNode
from textual.widgets import Input

if TYPE_CHECKING:
    from kneeclinic.tui.app import KneeClinicApp


def app_of(node: DOMNode) -> KneeClinicApp:
    """The running :class:`~kneeclinic.tui.app.KneeClinicApp` (typed)."""
    from kneeclinic.tui.app import KneeClinicApp

    app = node.app
    assert isinstance(app, KneeClinicApp)
    return app


class FormInput(Input):
    """An Input whose cursor blinks only when the app allows it (snapshot tests switch it off)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("compact", True)
        super().__init__(*args, **kwargs)

    def on_mount(self) -> None:
        self.cursor_blink = app_of(self).cursor_blink_enabled


def read_number(field: Input, name: str, *, minimum: float | None = None, integer: bool = False) -> float:
    """The field's value as a number, or a ValueError naming the field."""
    text = field.value.strip()
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a {'whole ' if integer else ''}number") from None
    if minimum is not None and value < minimum:
        raise ValueError(f"{name}: {value:g} must be at least {minimum:g}")
    return value
