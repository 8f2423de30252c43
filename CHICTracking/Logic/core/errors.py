"""The errors users see: one base, :class:`CHICTrackingError`, and a subclass per kind of input.

Every error the logic raises on purpose carries a one-line reason a user can act on. A front end
catches ``CHICTrackingError`` to report any of them; the standard base each subclass also has
(``ValueError`` for bad input, ``RuntimeError`` for a failed operation) keeps callers that catch
those working. The subclasses of the other packages derive from the same base:
``igtl.messages.ProtocolError``, ``dicom.schema.DatabaseError``.
"""
from __future__ import annotations

import re


class CHICTrackingError(Exception):
    """Base of every error CHICTracking raises for input or a state it cannot use."""


class ImageError(CHICTrackingError, ValueError):
    """An input that cannot be used as a tracking image: the one-line ``reason``, the ``source`` it
    names (a path, "data set"; None when the caller knows which image it is) and, for an input over
    one of the input limits (docs/design.md §9), the ``limit`` it is over (bytes or pixels; None for
    any other reason). Its text is "source: reason"."""

    def __init__(self, reason: str, source: str | None = None, limit: int | None = None):
        super().__init__(f"{source}: {reason}" if source else reason)
        self.reason = reason
        self.source = source
        self.limit = limit


class ModelError(CHICTrackingError, ValueError):
    """A fiducial model (name or JSON file) that cannot be used."""


class Refusal(CHICTrackingError):
    """A registration check failed: the slice gives no pose it can defend (the reason says which)."""


class ClassificationError(Refusal, ValueError):
    """No labelling of the spots with the model's tubes fits a plane section."""


class PoseError(CHICTrackingError, ValueError):
    """A matrix that cannot be used as a pose (not a finite 4x4)."""


class ConfigurationError(CHICTrackingError, ValueError):
    """Settings that cannot work: an unknown method, protocol or mode, options that need each other."""


class StateError(CHICTrackingError, RuntimeError):
    """An operation the current state does not allow (e.g. loading a session while tracking live)."""


class ToolError(CHICTrackingError, ValueError):
    """A tool description (the needle guide's tip and axis; name or JSON file) that cannot be used."""


class PlanError(CHICTrackingError, ValueError):
    """A trajectory that cannot be planned: target or entry not finite, or too close to each other."""


def one_line(exc: BaseException, max_chars: int | None = None) -> str:
    """The message of an exception a library raised (pydicom, pynrrd, sqlite3, the OS), as one line
    to put in a reason: blanks and line breaks collapsed, object reprs with their addresses
    ("<_io.BytesIO object at 0x...>", which pydicom quotes) left out, its type's name if it has no
    message; cut to ``max_chars`` where a reason is stored (None: whole, for a caller that reads
    the message)."""
    text = re.sub(r"\s*<[^<>]* at 0x[0-9a-f]+>", "", " ".join(str(exc).split())) or type(exc).__name__
    return text if max_chars is None else text[:max_chars]
