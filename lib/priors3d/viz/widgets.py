"""Sliders that never stall a headless run.

``ipywidgets.interact`` draws its widgets and calls the function through widget messages. A kernel
that papermill, nbval or CI drives has no front end to answer them, and a notebook cell can then
wait forever (it happened in CI with notebook 01). :func:`interact` is the one place notebooks go
through: in a live JupyterLab it is ``ipywidgets.interact``; anywhere else it calls the function once
with each control's current value.
"""

from __future__ import annotations

from collections.abc import Callable

from .scenes import is_live_jupyter

__all__ = ["interact"]


def _control_values(controls: dict) -> dict:
    """Each control's current value: a widget's or ``ipywidgets.fixed``'s ``.value``, else the object."""
    return {name: getattr(control, "value", control) for name, control in controls.items()}


def interact(function: Callable, *, draw_headless: bool = True, **controls):
    """``ipywidgets.interact(function, **controls)`` in a live JupyterLab; elsewhere one plain call.

    Args:
        function: what the controls drive; called with one keyword per control.
        draw_headless: when not live, call ``function`` once with the controls' values (True) or do
            nothing (False: the cell above already drew the same figure).
        **controls: ipywidgets (sliders, dropdowns), ``ipywidgets.fixed`` or plain values.
    Returns:
        The interactive widget when live; otherwise what ``function`` returned (None if not called).
    """
    if not callable(function):
        raise TypeError(f"function must be callable, got {type(function).__name__}")
    if is_live_jupyter():
        import ipywidgets

        return ipywidgets.interact(function, **controls)
    return function(**_control_values(controls)) if draw_headless else None
