"""Validate a USD stage: OpenUSD's validators, NVIDIA's asset validator, and the checks they miss (usd.md section 9).

:func:`check_stage` runs every validator registered with ``pxr.UsdValidation``, then NVIDIA's
Omniverse asset validator when ``omniverse-asset-validator`` is installed (its default rules;
see :mod:`decafsim.usd._asset_validator`), and then decafsim's own checks, which walk every
time sample (and the default-time value where one is authored beside samples):

- ``topology``: ``UsdGeom.Mesh.ValidateTopology`` of every Mesh at every topology/points sample;
- ``primvar-length``: each primvar (and ``normals``) of a point-based prim has as many
  elements as its interpolation asks (vertex/varying: points, uniform: faces, faceVarying:
  face corners, constant: 1, times ``elementSize``) at every sample of it or of the points,
  and an indexed primvar's indices point into its values;
  for curves and other non-mesh point-based prims only vertex and constant are checked;
- ``extent``: a point-based prim authors ``extent`` and it contains the (finite) points at
  every points sample;
- ``time-codes-per-second``: every layer the stage uses authors the root layer's
  timeCodesPerSecond (a sublayer with another rate is silently retimed by USD);
- ``integer-time-codes``: every time sample, startTimeCode and endTimeCode is an integer
  frame number, and samples lie within [startTimeCode, endTimeCode] (warning).
"""

from dataclasses import dataclass

import numpy as np

from .._optional import require
from . import _asset_validator
from ._stage import open_stage, pxr

__all__ = ["Issue", "check_stage", "asset_validator_unavailable", "CHECKS"]

CHECKS = ("validator", "assetValidator", "composition", "topology", "primvar-length", "extent", "time-codes-per-second",
          "integer-time-codes")
EXTENT_TOLERANCE = 1e-6  # relative to the extent's size, plus the same absolute [stage units]


@dataclass(frozen=True)
class Issue:
    """One finding of :func:`check_stage`.

    Attributes:
        severity: ``"error"``, ``"warning"`` or ``"info"``.
        check: which check found it (one of :data:`CHECKS`; validator issues carry the
            validator's name, e.g. ``"usdGeomValidators:StageMetadataChecker.MissingUpAxisMetadata"``;
            NVIDIA's carry ``assetValidator:`` and the rule, e.g. ``"assetValidator:NormalsValidChecker(VG.028)"``).
        where: file, prim or attribute path and time code.
        message: what is wrong and what to do.
    """

    severity: str
    check: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: [{self.check}] {self.where}: {self.message}"


def _validator_issues(stage, path):
    UsdValidation = require("pxr.UsdValidation")
    registry = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    severity = {
        UsdValidation.ValidationErrorType.Error: "error",
        UsdValidation.ValidationErrorType.Warn: "warning",
        UsdValidation.ValidationErrorType.Info: "info",
    }
    out = []
    for err in ctx.Validate(stage):
        if err.HasNoError():
            continue
        validator = err.GetValidator()
        name = f"{validator.GetMetadata().name}.{err.GetName()}" if validator else err.GetName()
        sites = []
        for site in err.GetSites():
            if site.IsProperty():
                sites.append(str(site.GetProperty().GetPath()))
            elif site.IsPrim():
                sites.append(str(site.GetPrim().GetPath()))
            elif site.GetLayer():
                sites.append(site.GetLayer().identifier)
        where = f"{path}:{','.join(sites)}" if sites else str(path)
        out.append(Issue(severity.get(err.GetType(), "error"), name, where, " ".join(err.GetMessage().split())))
    return out


def _times(*attrs):
    """Union of the time samples of ``attrs``, plus Default when one of them authors a default
    value beside its samples (what a reader at the default time sees); [Default] when none is sampled."""
    p = pxr()
    attrs = [a for a in attrs if a and a.HasAuthoredValue()]
    times = [p.Usd.TimeCode(t) for t in sorted({t for a in attrs for t in a.GetTimeSamples()})]
    default = p.Usd.TimeCode.Default()
    if not times or any(a.GetResolveInfo(default).GetSource() == p.Usd.ResolveInfoSourceDefault for a in attrs):
        times.insert(0, default)
    return times


def _tc(t) -> str:
    return "default" if t.IsDefault() else f"{t.GetValue():g}"


def _expected_length(interp, n_points, n_faces, n_corners):
    p = pxr()
    tk = p.UsdGeom.Tokens
    return {tk.vertex: n_points, tk.varying: n_points, tk.uniform: n_faces, tk.faceVarying: n_corners, tk.constant: 1}.get(interp)


def _geometry_issues(stage, path):
    p = pxr()
    out = []
    rng = p.Usd.PrimRange(stage.GetPseudoRoot(), p.Usd.TraverseInstanceProxies(p.Usd.PrimDefaultPredicate))
    for prim in rng:
        if not prim.IsA(p.UsdGeom.PointBased):
            continue
        pb = p.UsdGeom.PointBased(prim)
        is_mesh = prim.IsA(p.UsdGeom.Mesh)
        tk = p.UsdGeom.Tokens
        checked_interps = (tk.vertex, tk.varying, tk.constant) if prim.IsA(p.UsdGeom.Points) else (tk.vertex, tk.constant)
        mesh = p.UsdGeom.Mesh(prim) if is_mesh else None
        points_attr = pb.GetPointsAttr()
        where = f"{path}:{prim.GetPath()}"
        counts_attr = mesh.GetFaceVertexCountsAttr() if is_mesh else None
        indices_attr = mesh.GetFaceVertexIndicesAttr() if is_mesh else None

        # the default time is compared only where the points have a value there: points that are
        # only time-sampled (usual in DCC exports) leave nothing at the default time to compare with
        default = p.Usd.TimeCode.Default()
        points_sampled_only = bool(points_attr.GetNumTimeSamples()) and (
            points_attr.GetResolveInfo(default).GetSource() != p.Usd.ResolveInfoSourceDefault)

        def times(*attrs):
            return [t for t in _times(points_attr, *attrs) if not (t.IsDefault() and points_sampled_only)]

        def sizes(t):
            pts = points_attr.Get(t)
            n = 0 if pts is None else len(pts)
            if not is_mesh:
                return n, None, None
            counts = counts_attr.Get(t)
            return n, 0 if counts is None else len(counts), 0 if counts is None else int(np.sum(counts))

        # topology ------------------------------------------------------------------
        if is_mesh:
            for t in times(counts_attr, indices_attr):
                pts, counts, indices = points_attr.Get(t), counts_attr.Get(t), indices_attr.Get(t)
                if counts is None or indices is None:
                    continue
                ok, reason = p.UsdGeom.Mesh.ValidateTopology(indices, counts, 0 if pts is None else len(pts))
                if not ok:
                    out.append(Issue("error", "topology", f"{where} at time {_tc(t)}", f"{reason}; fix faceVertexIndices/Counts"))
                    break
        # primvar lengths --------------------------------------------------------------
        pvs = [(pv.GetPrimvarName(), pv.GetAttr(), pv.GetInterpolation(), pv.GetElementSize(), pv) for pv in p.UsdGeom.PrimvarsAPI(prim).GetPrimvars()]
        normals = pb.GetNormalsAttr()
        if normals.HasAuthoredValue():
            pvs.append(("normals", normals, pb.GetNormalsInterpolation(), 1, None))
        for name, attr, interp, element_size, pv in pvs:
            if not attr.HasAuthoredValue():
                continue
            if not is_mesh and interp not in checked_interps:
                continue  # e.g. a curve's uniform/varying counts depend on its curve topology
            indices_attr_pv = pv.GetIndicesAttr() if pv is not None and pv.IsIndexed() else None
            for t in times(attr, indices_attr_pv):
                # the indices attribute itself: Primvar.GetIndices gives [] where it has no value
                value = indices_attr_pv.Get(t) if indices_attr_pv is not None else attr.Get(t)
                if value is None or not hasattr(value, "__len__"):
                    continue
                if indices_attr_pv is not None and len(value):
                    values = attr.Get(t)
                    count = 0 if values is None else len(values) // max(int(element_size), 1)
                    idx = np.asarray(value)
                    if idx.min() < 0 or idx.max() >= count:
                        bad = int(np.flatnonzero((idx < 0) | (idx >= count))[0])
                        out.append(Issue(
                            "error", "primvar-length", f"{path}:{attr.GetPath()} at time {_tc(t)}",
                            f"{name} index {bad} is {int(idx[bad])} but there are {count} values; "
                            "author the values and indices of each sample together",
                        ))
                        break
                n, nf, nc = sizes(t)
                expected = _expected_length(interp, n, nf, nc)
                if expected is None:
                    continue
                expected *= max(int(element_size), 1)
                if len(value) != expected:
                    what = "indices" if indices_attr_pv is not None else "values"
                    out.append(Issue(
                        "error", "primvar-length", f"{path}:{attr.GetPath()} at time {_tc(t)}",
                        f"{name} ({interp}) has {len(value)} {what}, expected {expected} "
                        f"({n} points{'' if nf is None else f', {nf} faces, {nc} face corners'}); "
                        "resize it with the points in every sample",
                    ))
                    break
        # extent -----------------------------------------------------------------------
        extent_attr = pb.GetExtentAttr()
        if points_attr.HasAuthoredValue() and not extent_attr.HasAuthoredValue():
            out.append(Issue("error", "extent", where, "points are authored but extent is not; author extent at every points sample"))
            continue
        for t in _times(points_attr):
            pts = points_attr.Get(t)
            if pts is None or len(pts) == 0:
                continue
            P = np.asarray(pts, np.float64)
            if not np.isfinite(P).all():
                bad = int(np.flatnonzero(~np.isfinite(P).all(axis=1))[0])
                out.append(Issue("error", "extent", f"{where} at time {_tc(t)}", f"point {bad} is {P[bad].tolist()} (not finite)"))
                break
            ext = extent_attr.Get(t)
            if ext is None or len(ext) != 2:
                out.append(Issue("error", "extent", f"{where} at time {_tc(t)}", "extent has no value here; author it with the points"))
                break
            E = np.asarray(ext, np.float64)
            tol = EXTENT_TOLERANCE * (1.0 + float(np.abs(E).max()))
            lo_bad = P < E[0] - tol
            hi_bad = P > E[1] + tol
            if lo_bad.any() or hi_bad.any():
                v = int(np.flatnonzero((lo_bad | hi_bad).any(axis=1))[0])
                out.append(Issue(
                    "error", "extent", f"{where} at time {_tc(t)}",
                    f"extent {E.tolist()} does not contain point {v} = {P[v].tolist()}; recompute extent from the points of this sample",
                ))
                break
    return out


def _layer_rate(layer):
    """Effective timeCodesPerSecond of one layer (what USD uses to retime it) and whether it is authored."""
    if layer.HasTimeCodesPerSecond():
        return layer.timeCodesPerSecond, True
    if layer.HasFramesPerSecond():
        return layer.framesPerSecond, False
    return 24.0, False


def _time_issues(stage, path):
    out = []
    root = stage.GetRootLayer()
    root_rate, _ = _layer_rate(root)
    session = stage.GetSessionLayer()
    for layer in stage.GetUsedLayers():
        if layer == session:
            continue
        rate, authored = _layer_rate(layer)
        sampled = bool(layer.ListAllTimeSamples())
        if rate != root_rate:
            severity = "error" if sampled else "warning"
            out.append(Issue(
                severity, "time-codes-per-second", layer.identifier,
                f"timeCodesPerSecond is {rate:g}{'' if authored else ' (not authored: fallback)'} but the root layer "
                f"{root.identifier} has {root_rate:g}; USD retimes this layer's samples by {root_rate / rate:g}x. "
                "Author the same timeCodesPerSecond on every layer",
            ))
        elif sampled and not authored:
            out.append(Issue("warning", "time-codes-per-second", layer.identifier,
                             "layer has time samples but does not author timeCodesPerSecond; author it (Omniverse rule UN.005)"))
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    for name, value in (("startTimeCode", start), ("endTimeCode", end)):
        if value != int(value):
            out.append(Issue("error", "integer-time-codes", f"{path}", f"{name} is {value:g}, not an integer frame number"))
    has_range = root.HasStartTimeCode() and root.HasEndTimeCode()
    p = pxr()
    rng = p.Usd.PrimRange(stage.GetPseudoRoot(), p.Usd.TraverseInstanceProxies(p.Usd.PrimAllPrimsPredicate))
    for prim in rng:
        for attr in prim.GetAttributes():
            times = attr.GetTimeSamples()
            if not times:
                continue
            T = np.asarray(times, np.float64)
            frac = T[T != np.round(T)]
            if frac.size:
                out.append(Issue(
                    "error", "integer-time-codes", f"{path}:{attr.GetPath()}",
                    f"{frac.size} of {T.size} time samples are not integer frame codes (first {frac[0]:g}); "
                    "derive time codes from an integer frame counter, never from accumulated float time",
                ))
            if has_range and (T.min() < start or T.max() > end):
                out.append(Issue(
                    "warning", "integer-time-codes", f"{path}:{attr.GetPath()}",
                    f"time samples span [{T.min():g}, {T.max():g}], outside the stage's [{start:g}, {end:g}]",
                ))
    return out


def asset_validator_unavailable() -> str | None:
    """Why NVIDIA's asset validator cannot run here (one line naming the install command), or None when it can."""
    return _asset_validator.unavailable_reason()


def check_stage(path, *, validators: bool = True, asset_validator: bool | None = None) -> list:
    """Check a USD file; returns the issues found (empty when clean).

    Args:
        path: a ``.usda``, ``.usdc``, ``.usd`` or ``.usdz`` file.
        validators: also run every ``pxr.UsdValidation`` validator (composition errors,
            stage metadata, usdz packaging, ...) and NVIDIA's asset validator. Without them,
            composition errors are reported by decafsim's own ``composition`` check.
        asset_validator: NVIDIA's asset validator (``omniverse-asset-validator``): None runs it
            when it is installed (see :func:`asset_validator_unavailable`), True requires it,
            False skips it. Ignored when ``validators`` is False.

    Returns:
        list of :class:`Issue`, errors first.

    Raises:
        UsdError: the file is missing, a folder, unreadable or not valid USD.
        MissingDependencyError: ``asset_validator=True`` and the validator cannot be imported.
    """
    if validators and asset_validator and _asset_validator.load() is None:
        from ..errors import MissingDependencyError

        raise MissingDependencyError(asset_validator_unavailable())
    stage = open_stage(path, require_composition=False)
    issues = []
    if validators:
        issues += _validator_issues(stage, path)
        if asset_validator is not False and _asset_validator.load() is not None:
            issues += [Issue(*found) for found in _asset_validator.asset_validator_issues(stage, path)]
    else:
        issues += [Issue("error", "composition", str(path), " ".join(str(e).split())) for e in stage.GetCompositionErrors()]
    issues += _geometry_issues(stage, path)
    issues += _time_issues(stage, path)
    order = {"error": 0, "warning": 1, "info": 2}
    return sorted(issues, key=lambda i: order.get(i.severity, 3))
