"""What every fuzz test shares: the example budgets, a time limit, and the property itself.

Two hypothesis profiles, chosen by $IMPCLI_FUZZ_PROFILE:

- ``ci`` (the default): few examples per reader, derandomised, so the suite stays fast and
  a failure reproduces on every run;
- ``long``: the budgets given to `budget` as `long`, random, for a run of 100,000 examples
  and more (docs/reliability.md gives the command and the counts).

The property of every reader: it returns a correct result or raises one `ImpError` whose
message is a single line. Any other exception fails the test, as does an example that runs
past `TIME_LIMIT_S` (a hang).
"""

from __future__ import annotations

import contextlib
import os
import signal
from pathlib import Path
from typing import Any, Callable, Iterator

from hypothesis import HealthCheck, settings

from impcli.errors import ImpError

PROFILE = os.environ.get("IMPCLI_FUZZ_PROFILE", "ci")
if PROFILE not in ("ci", "long"):
    raise RuntimeError(f"IMPCLI_FUZZ_PROFILE must be ci or long, not {PROFILE!r}")

#: Longest one example may take before it counts as a hang.
TIME_LIMIT_S = 20

_SLOW = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
         HealthCheck.function_scoped_fixture]
settings.register_profile("ci", derandomize=True, database=None, deadline=None, suppress_health_check=_SLOW,
                          print_blob=True)
settings.register_profile("long", derandomize=False, database=None, deadline=None, suppress_health_check=_SLOW,
                          print_blob=True)
settings.load_profile(PROFILE)


def budget(ci: int, long: int) -> settings:
    """Settings for one fuzz test: `ci` examples in the ci profile, `long` in the long one."""
    return settings(max_examples=ci if PROFILE == "ci" else long)


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT_S) -> Iterator[None]:
    """Fail (TimeoutError) when the block runs longer than `seconds`: a hang, not a slow example."""

    def expired(signum: int, frame: Any) -> None:
        raise TimeoutError(f"still running after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def result_or_imp_error(read: Callable[[], Any]) -> tuple[Any, ImpError | None]:
    """(what `read` returns, None) or (None, its ImpError), which must be one non-empty line.

    Any other exception propagates and fails the test; so does a hang.
    """
    try:
        with time_limit():
            return read(), None
    except ImpError as exc:
        message = str(exc)
        assert message.strip(), "an ImpError without a message"
        assert "\n" not in message.strip(), f"an ImpError of several lines: {message!r}"
        assert "Traceback" not in message
        return None, exc


class Planted:
    """A pickle bomb: unpickled in full, it would create the file `marker` (a readable proof
    that the pickle ran; the readers must refuse it unrun)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))
