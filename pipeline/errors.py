"""The one error type a stage raises for bad input: which file, which stage, what was wrong."""

from __future__ import annotations


class BakeError(Exception):
    """A mesh that cannot be baked. ``str()`` reads ``<file>: <stage>: <problem>``.

    Stages raise it for anything a user can act on (unreadable file, NaN coordinates, a flat
    mesh, a budget exceeded); the workflow records it in the summary and goes on.
    """

    def __init__(self, path: object, stage: str, problem: str, hint: str = ""):
        self.path = str(path)
        self.stage = stage
        self.problem = problem
        self.hint = hint
        msg = f"{self.path}: {stage}: {problem}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)
