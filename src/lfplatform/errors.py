"""The one base class of user-facing errors.

A :class:`UserError` is a mistake in what the user asked for or handed in: a config value, an override, a
checkpoint, a data file. Every module raises its own subclass (``ConfigValueError``, ``DataConfigError``,
``McapFormatError``, ...); the ``lfplatform`` command catches them once (``lfplatform.cli.main``), prints the
message as one line ``lfplatform <command>: error: <message>`` and exits with code 2; ``--verbose`` prints the
traceback first. Anything else is a bug and ends in a traceback.

A message says what is wrong and how to fix it, in one line.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import traceback

USER_ERROR_EXIT_CODE = 2
VERBOSE_ENV = "LFPLATFORM_VERBOSE"  # set by ``--verbose``; inherited by DDP ranks and the study's runs


def print_traceback_if_verbose() -> None:
    """The traceback of the exception being handled, on stderr, when ``--verbose`` (or ``LFPLATFORM_VERBOSE=1``)
    asked for it; the caller prints its one-line message after it."""
    if os.environ.get(VERBOSE_ENV) == "1":
        traceback.print_exc()


def finite_real(value: object) -> float:
    """``value`` as a float if it is a finite real number (not a bool), else NaN, which fails every comparison:
    a config check ``if not finite_real(x) >= 0`` refuses strings, NaN and infinities alike."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        return math.nan
    return float(value)


class UserError(Exception):
    """A mistake in what the user asked for or gave; printed as one line, exit code 2."""


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be used: unreadable, not an lfplatform checkpoint, or holding code."""


# Lines of omegaconf/Hydra messages that repeat what the first line says.
_NOISE = re.compile(r"^\s*(full_key|object_type|reference_type|value|msg)\s*[:=]")
# A DataLoader worker re-raises its exception with the worker's traceback in the message.
_WORKER_TRACEBACK = "Original Traceback (most recent call last):"


def one_line(message: str) -> str:
    """A message as one line: a worker's traceback reduced to its last line, the noise lines of omegaconf
    messages dropped, the remaining lines joined with ``; ``."""
    text = str(message)
    if _WORKER_TRACEBACK in text:
        last = [line for line in text.split(_WORKER_TRACEBACK, 1)[1].splitlines() if line.strip()]
        text = last[-1] if last else text
        # "package.module.SomeError: the message" -> "the message"
        text = re.sub(r"^[A-Za-z_][\w.]*(Error|Exception): ", "", text.strip())
    lines = [line.strip() for line in text.splitlines() if line.strip() and not _NOISE.match(line)]
    return "; ".join(lines).replace(".;", ";")


def near_keys(config, key: str) -> tuple[str, str, str]:
    """For a dotted ``key`` missing from ``config`` (an omegaconf DictConfig): (the deepest existing section,
    the first missing part, a hint naming the near matches or the section's keys). The section is "" when
    ``key`` continues below a value rather than a section."""
    import difflib

    from omegaconf import DictConfig

    parts = key.split(".")
    node, depth = config, 0
    while depth < len(parts) - 1 and isinstance(node, DictConfig) and parts[depth] in node:
        node, depth = node[parts[depth]], depth + 1
    where = ".".join(parts[:depth]) or "the config"
    if not isinstance(node, DictConfig):
        return "", parts[depth], ""
    keys = sorted(str(k) for k in node.keys())
    near = difflib.get_close_matches(parts[depth], keys, n=3, cutoff=0.6)
    if near:
        hint = f"did you mean {', '.join('.'.join(parts[:depth] + [n]) for n in near)}?"
    else:
        hint = f"its keys are {', '.join(keys[:12])}{', ...' if len(keys) > 12 else ''}"
    return where, parts[depth], hint
