"""The signal a command got, for code that must not take a signal's exception for an error.

The handlers (installed by the command line) record SIGINT / SIGTERM here before raising,
because the exception can be swallowed (raised inside a finaliser, printed as "Exception
ignored") or wrapped (drjit turns one raised inside ``mi.render`` into a RuntimeError).
"""

from __future__ import annotations

SIGNALLED: list[int] = []


def interrupt_in(exc: BaseException | None) -> BaseException | None:
    """The KeyboardInterrupt in ``exc``'s chain of causes and contexts, if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def stopped_by_signal(exc: BaseException) -> bool:
    """Whether ``exc`` is, or follows, a signal's interrupt: re-raise it, do not record it
    as a failed case or seed."""
    return bool(SIGNALLED) or interrupt_in(exc) is not None
