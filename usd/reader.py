"""Read USD into decafsim: meshes of any stage, a head (skin + skull), and decafsim's own recordings.

Any stage (:func:`read_meshes`, :func:`read_head`): every ``UsdGeom.Mesh`` is evaluated at one
time, its polygons fan-triangulated (hole faces dropped), its local-to-world transform applied,
and the result converted into decafsim's frame: metres (points times the stage's
``metersPerUnit``) and Y up (a Z-up stage is rotated by -90 degrees about X, (x, y, z) ->
(x, z, -y), the inverse of what Blender does on import, so a Z-up character facing -Y ends up
facing +Z as in FLAME). Faces keep counter-clockwise outward winding: a ``leftHanded`` mesh or
a mirroring transform has its faces reversed.

decafsim stages (:func:`read_recording`, :func:`read_primvars`): the layout written by
:mod:`decafsim.usd.writer`, read back exactly (float32 arrays, float64 camera matrices,
parameters of their authored types).
"""

import functools

import numpy as np

from ..errors import UsdError
from . import _geometry as geo
from ._stage import VERSION_ATTR, open_stage, params_from_prim, pxr

__all__ = ["read_meshes", "read_head", "read_recording", "read_primvars"]

_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # column vectors: p_y = R p_z


def _time(time):
    p = pxr()
    return p.Usd.TimeCode.EarliestTime() if time is None else p.Usd.TimeCode(float(time))


def _primvar_value(pv, time):
    """A primvar's value at ``time``, flattened through its indices when it is indexed (None: no value)."""
    return pv.ComputeFlattened(time) if pv.IsIndexed() else pv.Get(time)


def _primvar_is_sampled(pv) -> bool:
    """Whether a primvar's values or (when indexed) its indices are time-sampled."""
    return bool(pv.GetAttr().GetNumTimeSamples() or (pv.IsIndexed() and pv.GetIndicesAttr().GetNumTimeSamples()))


def _stage_to_decafsim(stage) -> np.ndarray:
    """[3, 3] matrix (column vectors) from stage units and up axis to metres, Y up."""
    p = pxr()
    scale = float(p.UsdGeom.GetStageMetersPerUnit(stage))
    up = p.UsdGeom.GetStageUpAxis(stage)
    R = _Z_TO_Y if up == p.UsdGeom.Tokens.z else np.eye(3)
    return scale * R


def _mesh_prims(stage):
    p = pxr()
    rng = p.Usd.PrimRange(stage.GetPseudoRoot(), p.Usd.TraverseInstanceProxies(p.Usd.PrimDefaultPredicate))
    return [prim for prim in rng if prim.IsA(p.UsdGeom.Mesh)]


def _read_mesh(path, prim, time, xf_cache, to_decafsim, *, prefer_rest=False):
    """(V float32 [n, 3] [m], F int32 [f, 3]) of one Mesh prim, or None when it has no faces."""
    p = pxr()
    where = f"{path}:{prim.GetPath()}"
    mesh = p.UsdGeom.Mesh(prim)
    points = None
    if prefer_rest:
        rest = p.UsdGeom.PrimvarsAPI(mesh).GetPrimvar("rest")
        if rest and rest.HasAuthoredValue():
            points = _primvar_value(rest, time)
    if points is None:
        points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None or len(counts) == 0:
        return None
    V = np.asarray(points, np.float64).reshape(-1, 3)
    ok, reason = p.UsdGeom.Mesh.ValidateTopology(indices, counts, len(V))
    if not ok:
        raise UsdError(f"{where}: invalid mesh topology: {reason}. Fix the mesh in its DCC and re-export")
    if not np.isfinite(V).all():
        bad = int(np.flatnonzero(~np.isfinite(V).all(axis=1))[0])
        raise UsdError(f"{where}: point {bad} is {V[bad].tolist()} (not finite)")
    counts = np.asarray(counts, np.int64)
    indices = np.asarray(indices, np.int64)
    holes = mesh.GetHoleIndicesAttr().Get(time)
    if holes is not None and len(holes):
        keep = np.ones(len(counts), bool)
        keep[np.asarray(holes, np.int64)[np.asarray(holes) < len(counts)]] = False
        corner_keep = np.repeat(keep, counts)
        counts, indices = counts[keep], indices[corner_keep]
    try:
        F = geo.triangulate(counts, indices, where=where)
    except Exception as exc:  # MeshError from a degenerate polygon
        raise UsdError(str(exc)) from None
    M = np.array(xf_cache.GetLocalToWorldTransform(prim), np.float64)  # row vectors: p' = [p, 1] M
    A = to_decafsim @ M[:3, :3].T
    V = V @ A.T + to_decafsim @ M[3, :3]
    flip = mesh.GetOrientationAttr().Get(time) == p.UsdGeom.Tokens.leftHanded
    if np.linalg.det(M[:3, :3]) < 0:
        flip = not flip
    if flip:
        F = F[:, ::-1]
    return V.astype(np.float32), np.ascontiguousarray(F, np.int32)


def read_meshes(path, *, time: float | None = None) -> dict:
    """Every Mesh of a stage as triangles in decafsim's frame (metres, Y up, world space).

    Args:
        path: a ``.usda``, ``.usdc``, ``.usd`` or ``.usdz`` file.
        time: time code to evaluate; None: the earliest (the default value where authored,
            else the first time sample).

    Returns:
        dict prim path (str) -> (V float32 [vertex_count, 3] [m], F int32 [face_count, 3]),
        in traversal order. Meshes without faces are skipped; instance proxies are included.

    Raises:
        UsdError: the file is missing or corrupt, or a mesh has invalid topology or
            non-finite points (the message names the file and prim).
    """
    p = pxr()
    stage = open_stage(path)
    t = _time(time)
    xf_cache = p.UsdGeom.XformCache(t)
    conv = _stage_to_decafsim(stage)
    out = {}
    for prim in _mesh_prims(stage):
        mesh = _read_mesh(path, prim, t, xf_cache, conv)
        if mesh is not None:
            out[str(prim.GetPath())] = mesh
    return out


def _pick(path, prims, key: str, role: str):
    """The prim named (or at path) ``key`` among ``prims``."""
    if key.startswith("/"):
        found = [q for q in prims if str(q.GetPath()) == key]
    else:
        found = [q for q in prims if q.GetName().lower() == key.lower()]
    if len(found) == 1:
        return found[0]
    names = ", ".join(str(q.GetPath()) for q in prims) or "none"
    if not found:
        raise UsdError(f"{path}: no Mesh prim {'at' if key.startswith('/') else 'named'} '{key}' for the {role}; meshes: {names}")
    raise UsdError(f"{path}: {len(found)} Mesh prims are named '{key}' ({', '.join(str(q.GetPath()) for q in found)}): pass the {role} by path")


def read_head(path, *, skin: str | None = None, skull: str | None = None, time: float | None = None, prefer_rest: bool = True):
    """The head skin (and skull) meshes of a stage, in decafsim's frame (metres, Y up).

    Args:
        path: a USD file.
        skin: prim path (``"/World/Head"``) or prim name (case-insensitive, ``"Head"``) of the
            skin mesh; None: the Mesh named ``Head`` or ``Skin``, else the only Mesh of the stage.
        skull: prim path or name of the skull mesh; None: the Mesh named ``Skull`` if there is one.
        time: time code to evaluate; None: the earliest.
        prefer_rest: read a mesh's ``primvars:rest`` (the undeformed pose decafsim and Houdini
            author) instead of its points when it has one.

    Returns:
        (skin_V float32 [n, 3] [m], skin_F int32 [f, 3], skull_V float32 [m, 3] or None,
        skull_F int32 [g, 3] or None).

    Raises:
        UsdError: no or ambiguous skin/skull prim (the message lists the meshes), no faces,
            or any error of :func:`read_meshes`.
    """
    p = pxr()
    stage = open_stage(path)
    prims = _mesh_prims(stage)
    if skin is None:
        named = [q for q in prims if q.GetName().lower() in ("head", "skin")]
        if len(named) == 1:
            skin_prim = named[0]
        elif len(prims) == 1:
            skin_prim = prims[0]
        else:
            names = ", ".join(str(q.GetPath()) for q in prims) or "none"
            raise UsdError(f"{path}: cannot tell which Mesh is the head skin (meshes: {names}): pass skin='/path/to/mesh'")
    else:
        skin_prim = _pick(path, prims, skin, "skin")
    if skull is None:
        named = [q for q in prims if q.GetName().lower() == "skull" and q != skin_prim]
        skull_prim = named[0] if len(named) == 1 else None
    else:
        skull_prim = _pick(path, prims, skull, "skull")
    t = _time(time)
    xf_cache = p.UsdGeom.XformCache(t)
    conv = _stage_to_decafsim(stage)
    result = []
    for prim in (skin_prim, skull_prim):
        if prim is None:
            result += [None, None]
            continue
        mesh = _read_mesh(path, prim, t, xf_cache, conv, prefer_rest=prefer_rest)
        if mesh is None:
            raise UsdError(f"{path}:{prim.GetPath()} has no faces (or no points) at time {t}")
        result += list(mesh)
    return tuple(result)


# ----------------------------------------------------------------------------- decafsim stages


def _decafsim_stage(path):
    p = pxr()
    stage = open_stage(path)
    world = stage.GetPrimAtPath("/World")
    if not world or not world.HasAttribute(VERSION_ATTR):
        raise UsdError(f"{path} was not written by decafsim (no /World.{VERSION_ATTR}): use read_meshes for other stages")
    head = stage.GetPrimAtPath("/World/Head")
    if not head or not head.IsA(p.UsdGeom.Mesh):
        raise UsdError(f"{path}: /World/Head is missing or not a Mesh; the decafsim stage is incomplete")
    return stage, world, p.UsdGeom.Mesh(head)


def _frame_times(path, stage, attr):
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    if start != int(start) or end != int(end) or end < start:
        raise UsdError(f"{path}: start/end time codes {start}/{end} are not an integer frame range")
    times = [float(t) for t in range(int(start), int(end) + 1)]
    samples = attr.GetTimeSamples()
    if list(samples) != times:
        raise UsdError(
            f"{path}: {attr.GetPath()} has {len(samples)} time samples, expected one at every frame "
            f"{int(start)}..{int(end)}; the file is incomplete or was edited"
        )
    return times


def _stack(get, times, dtype, where):
    """``get(time)`` (an attribute's ``Get``, or a primvar flattened) at every time, stacked into one array."""
    values = []
    for t in times:
        v = get(t)
        if v is None:
            raise UsdError(f"{where}: no value at time {t}")
        values.append(np.asarray(v, dtype))
    try:
        return np.stack(values)
    except ValueError:
        raise UsdError(f"{where}: the samples have different lengths {sorted({len(v) for v in values})}") from None


def _faces(path, mesh):
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int32)
    if counts.size == 0 or np.any(counts != 3):
        raise UsdError(f"{path}:{mesh.GetPath()}: decafsim writes triangles only; found faces of {sorted(set(counts.tolist()))} vertices")
    return indices.reshape(-1, 3)


def read_primvars(path, *, prim: str = "/World/Head") -> dict:
    """Every primvar of one prim of a decafsim stage, stacked over frames.

    Args:
        path: a stage written by decafsim.
        prim: prim path.

    Returns:
        dict primvar name -> numpy array: time-sampled ones [frame_count, ...] (one entry per
        frame from startTimeCode to endTimeCode), static ones [...] at default time. Indexed
        primvars (``displayColor``) come back flattened, one value per element. Float
        types come back as float32 (e.g. ``displacement`` [frame_count, vertex_count, 3] [m],
        ``contact`` [frame_count, vertex_count] in {0, 1}, ``stiffness`` [vertex_count]).

    Raises:
        UsdError: not a decafsim stage, no such prim, or a primvar is missing frames.
    """
    p = pxr()
    stage, _, head = _decafsim_stage(path)
    target = stage.GetPrimAtPath(prim)
    if not target:
        raise UsdError(f"{path}: no prim at {prim}")
    times = _frame_times(path, stage, head.GetPointsAttr())
    out = {}
    for pv in p.UsdGeom.PrimvarsAPI(target).GetPrimvars():
        attr = pv.GetAttr()
        if not attr.HasAuthoredValue():
            continue
        where = f"{path}:{attr.GetPath()}"
        if _primvar_is_sampled(pv):
            out[pv.GetPrimvarName()] = _stack(functools.partial(_primvar_value, pv), times, None, where)
        else:
            out[pv.GetPrimvarName()] = np.asarray(_primvar_value(pv, p.Usd.TimeCode.Default()))
    return out


def _read_camera(prim):
    from ..sim.recording import Camera

    K = np.array(prim.GetAttribute("decafsim:intrinsics").Get(), np.float64)
    E = np.array(prim.GetAttribute("decafsim:worldToCamera").Get(), np.float64)
    width = int(prim.GetAttribute("decafsim:imageWidth").Get())
    height = int(prim.GetAttribute("decafsim:imageHeight").Get())
    return Camera(K=K, world_to_camera=E, width=width, height=height)


def read_recording(path):
    """Read a stage written by :func:`decafsim.usd.write_recording` back into a Recording.

    Args:
        path: the root file written (``demo.usda`` of a split layout, or the single file).

    Returns:
        :class:`decafsim.sim.recording.Recording` with the frames, contact labels, stiffness,
        undeformed pose, hand, skull, camera (K and OpenCV extrinsics exactly as written),
        ``start_frame``, ``fps`` and ``params`` of the writer; float32 arrays equal bit for
        bit to what was written.

    Raises:
        UsdError: missing or corrupt file, a stage decafsim did not write, or missing frames.
    """
    from ..sim.recording import Recording

    p = pxr()
    stage, world, head = _decafsim_stage(path)
    points = head.GetPointsAttr()
    times = _frame_times(path, stage, points)
    where = f"{path}:/World/Head"
    V = _stack(points.Get, times, np.float32, where + ".points")
    n = V.shape[1]
    F = _faces(path, head)
    pvs = p.UsdGeom.PrimvarsAPI(head)
    contact_pv, stiff_pv, rest_pv = (pvs.GetPrimvar(k) for k in ("contact", "stiffness", "rest"))
    for name, pv in (("contact", contact_pv), ("stiffness", stiff_pv), ("rest", rest_pv)):
        if not pv or not pv.HasAuthoredValue():
            raise UsdError(f"{where}: primvars:{name} is missing; the decafsim stage is incomplete")
    contact = _stack(functools.partial(_primvar_value, contact_pv), times, np.float32, where + ".primvars:contact") > 0.5
    stiffness = np.asarray(_primvar_value(stiff_pv, p.Usd.TimeCode.Default()), np.float32)
    if _primvar_is_sampled(rest_pv):
        rest = _stack(functools.partial(_primvar_value, rest_pv), times, np.float32, where + ".primvars:rest")
    else:
        rest = np.asarray(_primvar_value(rest_pv, p.Usd.TimeCode.Default()), np.float32)
    kwargs = {}
    hand = stage.GetPrimAtPath("/World/Hand")
    if hand:
        hand_mesh = p.UsdGeom.Mesh(hand)
        kwargs["hand_vertices"] = _stack(hand_mesh.GetPointsAttr().Get, times, np.float32, f"{path}:/World/Hand.points")
        kwargs["hand_faces"] = _faces(path, hand_mesh)
    skull = stage.GetPrimAtPath("/World/Skull")
    if skull:
        skull_mesh = p.UsdGeom.Mesh(skull)
        kwargs["skull_vertices"] = np.asarray(skull_mesh.GetPointsAttr().Get(), np.float32)
        kwargs["skull_faces"] = _faces(path, skull_mesh)
    cam = stage.GetPrimAtPath("/World/Camera")
    if cam:
        kwargs["camera"] = _read_camera(cam)
    if V.shape[1] != stiffness.shape[0]:
        raise UsdError(f"{where}: {n} points but {stiffness.shape[0]} stiffness values")
    return Recording(
        fps=float(stage.GetTimeCodesPerSecond()),
        head_faces=F,
        head_rest=rest,
        head_vertices=V,
        head_contact=contact,
        stiffness=stiffness,
        start_frame=int(times[0]),
        params=params_from_prim(world),
        **kwargs,
    )
