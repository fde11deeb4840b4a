"""User mistakes: the one exception type the CLI prints on one line, and the wrapper that
turns a library's refusal of the user's input into one; and fault injection for the tests
(:func:`fault_point`)."""

from __future__ import annotations

import collections
import contextlib
import os
import signal

KILL_AT = "MI_NERF_KILL_AT"
ALLOCATION_MESSAGES = ("out of memory", "jit_malloc", "invalid size", "size too large", "cannot allocate",
                       "bad_alloc", "exceeds")


class UserError(Exception):
    """Bad input or environment that the user can fix; the message says what and how.

    The command-line interface catches this, prints ``error: <message>`` and exits with
    status 2, with no traceback (``--debug`` prints the traceback, and so the library error
    a :func:`library_errors` block raised it from). Anything else escaping is a bug in mi_nerf.
    """


def first_line(error: BaseException) -> str:
    """The first non-empty line of an exception's message (library messages can be long)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def innermost(error: BaseException) -> BaseException:
    """The error at the end of ``error``'s chain of causes: Dr.Jit re-raises a failure inside
    a custom operation as 'error while performing a custom differentiable operation'."""
    while error.__cause__ is not None or (error.__context__ is not None and not error.__suppress_context__):
        error = error.__cause__ or error.__context__
    return error


def is_allocation_failure(error: BaseException) -> bool:
    """Whether a library error says an allocation or a kernel's size failed (ALLOCATION_MESSAGES)."""
    message = str(innermost(error)).lower() + " " + str(error).lower()
    return isinstance(error, MemoryError) or any(part in message for part in ALLOCATION_MESSAGES)


@contextlib.contextmanager
def library_errors(what: str, advice: str, allocations_only: bool = False):
    """Turn a RuntimeError or MemoryError that Mitsuba or Dr.Jit raises inside the block into
    ``UserError("<what>: <the library's innermost first line>; <advice>")``, chained to it.

    ``allocations_only``: only failures :func:`is_allocation_failure` recognises (a block
    whose other errors would be bugs); the others propagate unchanged.
    """
    try:
        yield
    except (RuntimeError, MemoryError) as error:
        if allocations_only and not is_allocation_failure(error):
            raise
        raise UserError(f"{what}: {first_line(innermost(error))}; {advice}") from error


_points_reached: collections.Counter = collections.Counter()


def fault_point(name: str) -> None:
    """Fault injection for the tests: a process SIGKILLs itself at point ``name``.

    ``MI_NERF_KILL_AT=NAME`` (or ``NAME:N``) kills the process, with SIGKILL and nothing
    cleaned up, the first (or N-th) time it reaches point NAME. The points:

    - ``write``: inside every atomic write (mi_nerf.data.files.atomic_path), after the
      temporary file is complete and before it is renamed onto the target;
    - ``swap``: in mi_nerf.data.files.replace_directory, after the old folder is moved aside
      and before the new one takes its place;
    - ``view``: after each view generate, render and eval write;
    - ``step``: after each training step (its hooks run);
    - ``frame``: after each frame of ``render --path``.

    Without the variable a point costs one environment look-up.
    """
    wanted = os.environ.get(KILL_AT)
    if not wanted:
        return
    target, _, count = wanted.partition(":")
    if target != name:
        return
    _points_reached[name] += 1
    if _points_reached[name] == int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
