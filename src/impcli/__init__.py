"""impcli: feature matching and two-view geometry with IMP / EIMP."""

from __future__ import annotations

from .errors import ImpError

__version__ = "0.1.0"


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
