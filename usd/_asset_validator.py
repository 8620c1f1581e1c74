"""NVIDIA's Omniverse asset validator (pip ``omniverse-asset-validator``), optional, behind :func:`asset_validator_issues`.

The package is imported on first use, quietly: at import time it calls
``logging.basicConfig(stream=sys.stdout, level=logging.INFO)``, which would make every later
``logging.info`` of any library print to stdout, and it logs its plugin start-up at INFO. The
import here keeps the root logger as it was (a temporary handler turns ``basicConfig`` into a
no-op) and keeps the validator's own loggers at WARNING.

Findings become (severity, check, where, message) for :class:`decafsim.usd.check.Issue`, the
check named ``assetValidator:<Rule>(<requirement code>)``. The validator's ``IndexedPrimvarChecker``
warnings on the per-vertex primvars decafsim deliberately writes unindexed (see
:data:`UNINDEXED_BY_DESIGN` and docs/usd.md, "Indexed primvars") are reported as ``info`` on a
stage decafsim wrote, with the reason; on any other stage they stay warnings.
"""

import importlib
import logging

from ._stage import VERSION_ATTR

__all__ = ["PACKAGE", "INSTALL_HINT", "load", "unavailable_reason", "asset_validator_issues", "UNINDEXED_BY_DESIGN"]

PACKAGE = "omniverse-asset-validator==1.18.0"
INSTALL_HINT = f"pip install '{PACKAGE}' (Python 3.10-3.12; it is in decafsim's usd extra)"
MODULE = "omni.asset_validator"

# primvars decafsim writes flat on purpose, and why (docs/usd.md, "Indexed primvars")
UNINDEXED_BY_DESIGN = {
    "/World/Head.primvars:contact": "0/1 floats that crate already stores as compressed integers",
    "/World/Head.primvars:displacement": "per-vertex simulation output, kept as one exact vector per vertex",
    "/World/Head.primvars:stiffness": "per-vertex floats, 78 % distinct on the demo, so indexing saved nothing",
}

_SEVERITY = {"ERROR": "error", "FAILURE": "error", "WARNING": "warning", "INFO": "info"}

_STATE = {"module": None, "reason": None, "tried": False}


def _quiet_import():
    """Import the validator without touching the root logger or printing its start-up INFO lines."""
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    own = logging.getLogger(MODULE)
    if own.level == logging.NOTSET:
        own.setLevel(logging.WARNING)
    guard = logging.NullHandler()
    root.addHandler(guard)  # logging.basicConfig() does nothing while the root logger has a handler
    try:
        return importlib.import_module(MODULE)
    finally:
        root.removeHandler(guard)
        for handler in [h for h in root.handlers if h not in handlers]:
            root.removeHandler(handler)
        root.setLevel(level)


def load():
    """The ``omni.asset_validator`` module, or None when it is not installed or fails to import (see :func:`unavailable_reason`)."""
    if not _STATE["tried"]:
        _STATE["tried"] = True
        try:
            _STATE["module"] = _quiet_import()
        except ImportError as exc:
            missing = getattr(exc, "name", None) in ("omni", MODULE)
            _STATE["reason"] = "it is not installed" if missing else f"its import failed ({exc})"
        except Exception as exc:  # noqa: BLE001 - a broken optional validator must not break usd-check
            _STATE["reason"] = f"its import failed ({type(exc).__name__}: {exc})"
    return _STATE["module"]


def unavailable_reason() -> str | None:
    """Why NVIDIA's validator cannot run (one line with the install command), or None when it can."""
    if load() is not None:
        return None
    return f"NVIDIA's asset validator was not run: {_STATE['reason']}; install it with {INSTALL_HINT}"


def _where(at) -> str:
    """A readable location of the validator's ``issue.at`` (a prim/property path, a layer, a stage)."""
    if at is None:
        return ""
    if isinstance(at, (list, tuple)):
        return ",".join(filter(None, (_where(a) for a in at)))
    path = getattr(at, "path", None)
    if path is not None:
        return str(path)
    root = getattr(at, "root_layer", None)
    if root is not None:
        return str(root.identifier)
    identifier = getattr(at, "identifier", None)
    return str(identifier) if identifier is not None else str(at)


def _message(text) -> str:
    """One line: a rule that crashed reports a traceback; keep its first line and the exception."""
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    if len(lines) > 2 and lines[1].startswith("Traceback"):
        lines = [lines[0], lines[-1]]
    return " ".join(" ".join(lines).split())


def asset_validator_issues(stage, path) -> list[tuple[str, str, str, str]]:
    """Run every rule NVIDIA's validator enables by default on an opened stage.

    Args:
        stage: the opened ``Usd.Stage``.
        path: the file, for the ``where`` of each issue.

    Returns:
        list of (severity, check, where, message): ``"error"`` for the validator's FAILURE and
        ERROR, ``"warning"``, ``"info"``.

    Raises:
        MissingDependencyError: the validator is not installed (check :func:`load` first).
    """
    av = load()
    if av is None:
        from ..errors import MissingDependencyError

        raise MissingDependencyError(unavailable_reason())
    world = stage.GetPrimAtPath("/World")
    ours = bool(world) and world.HasAttribute(VERSION_ATTR)
    out = []
    for issue in av.ValidationEngine().validate(stage).issues():
        severity = _SEVERITY.get(getattr(issue.severity, "name", ""), None)
        if severity is None:
            continue  # IssueSeverity.NONE
        rule = issue.rule.__name__ if issue.rule is not None else "engine"
        code = issue.requirement.code if issue.requirement is not None else issue.code
        check = f"assetValidator:{rule}" + (f"({code})" if code else "")
        at = _where(issue.at)
        message = _message(issue.message)
        if ours and rule == "IndexedPrimvarChecker" and severity == "warning" and at in UNINDEXED_BY_DESIGN:
            severity = "info"
            message += f" decafsim writes it unindexed on purpose: {UNINDEXED_BY_DESIGN[at]} (docs/usd.md, Indexed primvars)"
        out.append((severity, check, f"{path}:{at}" if at else str(path), message))
    return out
