"""``python -m safeform`` runs the command line."""

from safeform.cli import _entry

_entry()
