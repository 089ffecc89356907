"""Finding weight files: an explicit path, an environment variable, the repository, a user cache.

Weights are looked up, never downloaded: some (SuperPoint's) may not be redistributed, and the
tool must work without a network.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import ImpError
from .io.text import user_path


def weights_dir() -> Path:
    """The `weights/` folder shipped with the code.

    In a source checkout (editable install) it sits at the repository root, two levels above
    this package; in an installed wheel there is no repository, so it is the package's own
    `weights/` folder.
    """
    package = Path(__file__).resolve().parent
    repository = package.parents[1]
    if (repository / "pyproject.toml").is_file():
        return repository / "weights"
    return package / "weights"


def cache_dir() -> Path:
    """The per-user cache folder, `$XDG_CACHE_HOME/impcli` or `~/.cache/impcli`."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    # The XDG spec says a relative value must be ignored.
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "impcli"


def _existing_file(candidate: Path, filename: str) -> Path | None:
    """`candidate` if it is a file, or `candidate/filename` if it is a folder holding one."""
    if candidate.is_dir():
        candidate = candidate / filename
    return candidate if candidate.is_file() else None


def resolve_weights(
    filename: str,
    explicit: str | os.PathLike[str] | None = None,
    env_var: str | None = None,
    hint: str | None = None,
) -> Path:
    """Locate a weight file and return its path.

    Order: `explicit` (a file, or a folder holding `filename`), then the environment variable
    `env_var`, then `weights_dir()/filename`, then `cache_dir()/filename`. A path the user
    named (option or variable) must exist: silently falling back to another file would hide
    a typo. Raises ImpError naming every place looked, followed by `hint` when given.
    """
    if explicit is not None and str(explicit) != "":
        found = _existing_file(user_path(explicit), filename)
        if found is None:
            raise ImpError(f"weights file not found: {explicit} (given explicitly)")
        return found.resolve()

    env_value = os.environ.get(env_var, "") if env_var else ""
    if env_value:
        found = _existing_file(user_path(env_value), filename)
        if found is None:
            raise ImpError(f"weights file not found: {env_value} (from ${env_var})")
        return found.resolve()

    searched = [weights_dir() / filename, cache_dir() / filename]
    for candidate in searched:
        if candidate.is_file():
            return candidate.resolve()

    places = ["an explicit path (none given)"]
    if env_var:
        places.append(f"${env_var} (not set)")
    places += [str(p) for p in searched]
    message = f"weights file {filename} not found; looked in: " + "; ".join(places) + "."
    if hint:
        message += " " + hint
    raise ImpError(message)
