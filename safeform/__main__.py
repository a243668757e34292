"""``python -m safeform`` runs the command line."""

from safeform.cli import _entry

if __name__ == "__main__":  # not when a spawned worker process imports it (safeform.present.figure_jobs)
    _entry()
