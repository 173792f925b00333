"""The workbench's exceptions: one base, one subclass per kind of bad input.

Every message says what was expected and what arrived, and names the input
(a file, a key, a finger, a time) where there is one.
"""

from __future__ import annotations


class WorkbenchError(Exception):
    """Base of every error the workbench raises on purpose."""


class DegenerateContacts(WorkbenchError):
    """Contacts that cannot fix a pose: < 3, NaN/inf, duplicates, collinear, mismatched shapes."""


class SceneError(WorkbenchError):
    """A scene file that is malformed: unknown key, wrong type, missing file, impossible value."""


class SessionError(WorkbenchError):
    """A recorded session that is malformed: bad header, non-finite value, time going back."""


class KinematicsError(WorkbenchError):
    """A hand model problem: unknown finger or link, unreachable contact."""


class RenderError(WorkbenchError):
    """Offscreen rendering is unavailable (no OpenGL found) or failed."""


class VisionError(WorkbenchError):
    """A camera or marker description that cannot be used (unknown dictionary, bad intrinsics)."""


class OutputError(WorkbenchError):
    """An output path that cannot be written: a file where a folder is expected, and the like."""


class InputNotFound(WorkbenchError, FileNotFoundError):
    """An input file or folder that is not there (also a FileNotFoundError, for callers that
    catch that)."""


class StudyError(WorkbenchError):
    """A study spec or run that cannot go on: unknown axis key, missing scene, no scheduler."""
