"""How the operators report a failure: one line in the status bar, the operator
cancelled (the scene as it was)."""

from __future__ import annotations

from ..core.errors import TetraQuadError


def report_failure(operator, what: str, exc: BaseException) -> set[str]:
    """Report a failed operator in one line and return ``{'CANCELLED'}``: the message of
    a TetraQuadError (bad input); for anything else (a bug or a library failure) its
    type and message, with the traceback on the console."""
    if isinstance(exc, TetraQuadError):
        operator.report({"ERROR"}, " ".join(str(exc).split()))
    else:
        import traceback

        traceback.print_exception(exc)
        operator.report({"ERROR"}, f"{what} failed: {type(exc).__name__}: {' '.join(str(exc).split())}"[:400])
    return {"CANCELLED"}
