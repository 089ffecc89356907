"""impcli: feature matching and two-view geometry with IMP / EIMP."""

from __future__ import annotations

__version__ = "0.1.0"


class ImpError(Exception):
    """An error whose message is meant for the user: one clear line, no traceback."""


def __getattr__(name: str):
    # Lazy, so `import impcli` (and `imp --version`) stays fast and free of torch.
    if name == "Matcher":
        from .pipeline.matcher import Matcher

        return Matcher
    if name == "MatchResult":
        from .pipeline.result import MatchResult

        return MatchResult
    raise AttributeError(name)


__all__ = ["ImpError", "Matcher", "MatchResult", "__version__"]
