"""How a session is named to a person: the same words from ``daqd`` (the journal, its
errors) and from ``daqctl``. Light on purpose: every command imports it."""

from __future__ import annotations

__all__ = ["session_label"]


def session_label(session_id: str, name: str | None) -> str:
    """``ID (name)``, or the id alone when the session was given no name of its own (its
    name is then its id: ``X (X)`` says nothing twice)."""
    return session_id if not name or name == session_id else f"{session_id} ({name})"
