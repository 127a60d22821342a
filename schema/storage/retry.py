"""How a remote read rides out a flaky network: every transport error is retried with backoff inside a time budget,
each retry is said in one line on stderr, and a read that still fails is one RemoteError line.

A cut body, a reset connection, a timeout, a 5xx or 429 answer are all the same to a reader: the bytes did not
arrive, and trying again may help. A missing file (404) or a missing package does not get better, so it fails at
once. Two settings, read from the environment when a backend is made (so they reach DataLoader workers and every
tool alike; SERVING.md, "Retries and timeouts"):

- `SP_RETRY_BUDGET_S` (default 60): how long a read keeps retrying after its first failure. Backoff doubles from
  0.5 s up to 8 s; the last try starts when the budget is spent. 0: no retries.
- `SP_READ_TIMEOUT_S` (default 30): the longest a connection may stay silent (connecting, or between two pieces
  of a body) before that try counts as failed. A server that stalls after its headers costs at most this per try.

A try in flight when the budget runs out is finished, so the worst case for one read is the budget plus one read
timeout.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from smartpretrain.schema.storage.base import RemoteError, RemoteFileNotFound

T = TypeVar("T")

RETRY_BUDGET_ENV = "SP_RETRY_BUDGET_S"
READ_TIMEOUT_ENV = "SP_READ_TIMEOUT_S"
DEFAULT_RETRY_BUDGET_S = 60.0
DEFAULT_READ_TIMEOUT_S = 30.0
FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 8.0


def env_seconds(name: str, default: float, *, positive: bool = False) -> float:
    """A duration from the environment variable `name` (unset or empty: `default`); a RemoteError naming the
    variable when it is not a number of seconds (>= 0, or > 0 where `positive`)."""
    text = os.environ.get(name, "").strip()
    if not text:
        return default
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 if positive else value >= 0) or value == float("inf"):
        raise RemoteError(f"{name}={text!r}: give a number of seconds ({'> 0' if positive else '>= 0'})")
    return value


@dataclass(frozen=True)
class RetryPolicy:
    """How long and how often a read is tried again (module docstring); `max_retries` caps the count too."""

    budget_s: float = DEFAULT_RETRY_BUDGET_S
    backoff_s: float = FIRST_BACKOFF_S
    max_backoff_s: float = MAX_BACKOFF_S
    max_retries: int | None = None

    @classmethod
    def from_env(cls, budget_s: float | None = None, backoff_s: float = FIRST_BACKOFF_S,
                 max_retries: int | None = None) -> RetryPolicy:
        """The policy `SP_RETRY_BUDGET_S` asks for (an explicit `budget_s` wins)."""
        budget = env_seconds(RETRY_BUDGET_ENV, DEFAULT_RETRY_BUDGET_S) if budget_s is None else float(budget_s)
        return cls(budget, backoff_s, max(MAX_BACKOFF_S, backoff_s), max_retries)


def warn(line: str) -> None:
    """One line on stderr, as it happens (no progress bar needed: a stall must be visible under `-q` too)."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def with_retries(url: str, attempt: Callable[[], T], policy: RetryPolicy,
                 transient: tuple[type[BaseException], ...], describe: Callable[[BaseException], str],
                 say: Callable[[str], None] | None = None) -> T:
    """`attempt()` until it succeeds, retrying the `transient` errors as `policy` allows; `describe` puts an error
    in words. A RemoteError from `attempt` (a missing file, a missing package) fails at once."""
    say = say or warn
    first_failure: float | None = None
    tries = 0
    while True:
        tries += 1
        try:
            return attempt()
        except RemoteError:
            raise
        except FileNotFoundError as exc:
            raise RemoteFileNotFound(f"{url}: not found") from exc
        except transient as exc:
            now = time.monotonic()
            first_failure = now if first_failure is None else first_failure
            left = first_failure + policy.budget_s - now
            if left <= 0 or (policy.max_retries is not None and tries > policy.max_retries):
                raise RemoteError(f"{url}: {describe(exc)}; gave up after {tries} tr{'y' if tries == 1 else 'ies'} "
                                  f"in {now - first_failure:.1f} s (retry budget {policy.budget_s:g} s, "
                                  f"{RETRY_BUDGET_ENV})") from exc
            delay = min(policy.backoff_s * 2 ** (tries - 1), policy.max_backoff_s, left)
            say(f"warning: {url}: {describe(exc)}; try {tries + 1} in {delay:.1f} s ({left:.0f} s of the "
                f"{policy.budget_s:g} s retry budget left)")
            time.sleep(delay)
