"""Counting XLA compilations, to check (and report) that the per-view stages reuse their
compiled programs from view to view."""

from __future__ import annotations

from jax import monitoring

__all__ = ["CompileCounter"]

_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileCounter:
    """Context manager counting the XLA compilations (``jax.jit`` programs and eager operations)
    that run inside its block, and the seconds they took.

    Example::

        with CompileCounter() as c:
            session.process(view)
        print(c.count, c.seconds)
    """

    def __init__(self):
        self.count = 0
        self.seconds = 0.0

    def _on_event(self, name, duration, **kwargs):
        if name == _EVENT:
            self.count += 1
            self.seconds += float(duration)

    def __enter__(self) -> "CompileCounter":
        monitoring.register_event_duration_secs_listener(self._on_event)
        return self

    def __exit__(self, *exc) -> None:
        monitoring.unregister_event_duration_listener(self._on_event)
