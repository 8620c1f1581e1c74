"""Scene description for the XPBD soft-tissue solver: SceneBuilder -> Model, State, Control.

Newton-shaped (builder -> static model -> double-buffered states + control)::

    builder = SceneBuilder()
    builder.add_head(head, stiffness=smap, pinned=head.regions["neck"])   # or add_head(V, F, ...)
    builder.add_hand(hand)                # a hand model, or add_hand(capsule_count=C, smooth=...)
    builder.replicate(64)                 # 64 independent copies (batched scenes)
    model = builder.finalize(device="cuda:0")
    state_a, state_b, control = model.state(), model.state(), model.control()

Units are SI (metres, seconds, kilograms); frame as FLAME (Y up, face along +Z).
Compliance alpha [m/N] of a stretch constraint (Eq. 17) and [1/(N m)] of a bending
constraint (Eq. 18, C in radians) maps from the SSD stiffness s in [0, 1] (paper Sec. 4.2)
log-linearly, ``alpha = alpha_stiff^s * alpha_soft^(1 - s) / stiffness_scale``: s = 1 is the
stiffest tissue. ``stiffness_scale`` [scene_count] multiplies all stiffness of a scene.
See docs/solver.md for how to drive the hand and the pins across frames.
"""

import math

import numpy as np
import warp as wp

from ..geometry.coloring import balance_colours, color_constraints, color_order
from ..kernels import mesh_clearance as kmc
from ..errors import MeshError, SceneError, ShapeError, StiffnessError
from ..geometry.topology import bend_quads, unique_edges
from .control import Control, check_contact, hand_spec

__all__ = ["SceneBuilder", "Model", "State", "Control"]

COLOUR_LANES = 256
"""Element colours are balanced for this many threads side by side (:func:`~decafsim.geometry.coloring.balance_colours`):
the CUDA block kernel's threads per scene (``decafsim.solvers.xpbd.launch.CUDA_BLOCK_DIM`` is this value); multiples of it fill
128-thread blocks as well. Default head: 73 -> 59 rounds of 256 elements per iteration."""



def _dihedral_np(P1, P2, P3, P4):
    """Signed dihedral angles [rad] of hinges, the formula of kernels/xpbd_bend.py (float64)."""
    e = P2 - P1
    na = np.cross(e, P3 - P1)
    nb = np.cross(P1 - P2, P4 - P2)
    el = np.linalg.norm(e, axis=1)
    s = np.einsum("ij,ij->i", np.cross(na, nb), e) / np.maximum(el, 1e-30)
    return np.arctan2(s, np.einsum("ij,ij->i", na, nb))


def _per_vertex(value, n, name, *, default):
    """Broadcast ``value`` (None, scalar or [n]) to float64 [n]."""
    if value is None:
        value = default
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ShapeError(f"{name} must be a scalar or have shape [{n}] (one per vertex), got {a.shape}")
    return a.copy()


def _log_range(rng, name):
    try:
        stiff, soft = (float(x) for x in rng)
    except (TypeError, ValueError):
        raise SceneError(f"{name} must be a pair (alpha_stiff, alpha_soft), got {rng!r}") from None
    if not (0.0 < stiff <= soft < math.inf):
        raise SceneError(f"{name} needs 0 < alpha_stiff <= alpha_soft < inf, got ({stiff}, {soft}); s = 1 maps to alpha_stiff")
    return math.log(stiff), math.log(soft)


class SceneBuilder:
    """Collects heads, hands and mesh colliders of one scene, then replicates and finalizes it.

    Args:
        gravity: acceleration [m/s^2], default zero (the skin is held by pins and tracking;
            pass (0, -9.81, 0) for sag).
    """

    def __init__(self, *, gravity=(0.0, 0.0, 0.0)):
        self.gravity = tuple(float(g) for g in gravity)
        self._heads = []
        self._hands = []
        self._meshes = []
        self._vertex_count = 0
        self._capsule_count = 0
        self._replicas = None
        self._volumetric = None

    def _check_open(self, what):
        if self._replicas is not None:
            raise SceneError(f"{what} after replicate(): add everything of one scene first, then replicate")

    def add_head(
        self,
        V,
        F=None,
        *,
        stiffness=None,
        pinned=None,
        mass=1.0e-4,
        stretch_compliance_range=(1.0e-4, 1.0e-1),
        bend_compliance_range=(1.0e1, 1.0e4),
        track_weight=None,
        track_compliance=1.0e-3,
        volumetric=False,
        skull_V=None,
        skull_F=None,
        volumetric_options=None,
    ) -> int:
        """Add a soft head (any triangle mesh) to the scene; returns its index.

        Args:
            V: rest vertices [m], float [n, 3], or a head asset (anything with ``V`` and ``F``, e.g.
                :func:`decafsim.assets.default_head`; F is then left out and, with ``volumetric``, its
                ``skull_V`` / ``skull_F`` are the skull unless given). F: triangles, int [f, 3]
                (counter-clockwise).
            stiffness: None (uniform s = 1), a :class:`decafsim.stiffness.StiffnessMap` of this
                mesh, or per-vertex s [n] in [0, 1]. Edges and hinges take the mean of their
                vertices (as the map defines edge_stiffness / bend_stiffness).
            pinned: bool [n] of kinematic vertices (neck, skull-attached): they follow
                ``Control.pin_target`` and are not moved by constraints.
            mass: per-vertex mass [kg], scalar or [n], > 0.
            stretch_compliance_range: (alpha at s = 1, alpha at s = 0) [m/N] of Eq. 17.
            bend_compliance_range: (alpha at s = 1, alpha at s = 0) [1/(N m)] of Eq. 18.
            track_weight: default tracking weight (Eq. 20) per vertex, None (off), scalar or [n] >= 0.
            track_compliance: tracking compliance [m/N] at weight 1 (alpha = track_compliance / weight).
            volumetric: simulate the tissue between this skin and the skull (``skull_V``,
                ``skull_F``) as tetrahedra instead of a shell (:mod:`decafsim.sim.volumetric`): the
                scene then holds this one head and its hands, ``finalize`` returns a
                :class:`decafsim.sim.volumetric.ModelVolumetric` and :class:`SolverXPBD` builds a
                :class:`decafsim.sim.volumetric.SolverVolumetric` for it. ``volumetric_options``:
                keywords of ``VolumetricHead.from_surface`` (youngs_modulus [Pa], poisson_ratio,
                density [kg/m^3], edge_length [m], ...). Tracking and mesh colliders do not apply.
        """
        self._check_open("add_head")
        if F is None:
            if not (hasattr(V, "V") and hasattr(V, "F")):
                raise ShapeError(f"add_head: F is missing; pass (V, F) or a head asset with V and F, got {type(V).__name__}")
            head = V
            V, F = head.V, head.F
            if skull_V is None and skull_F is None and volumetric:
                skull_V, skull_F = getattr(head, "skull_V", None), getattr(head, "skull_F", None)
        if volumetric:
            return self._add_volumetric_head(V, F, skull_V, skull_F, stiffness=stiffness, pinned=pinned,
                                             options=volumetric_options or {})
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
            raise ShapeError(f"V must have shape [vertex_count > 0, 3], got {V.shape}")
        bad = np.flatnonzero(~np.isfinite(V).all(axis=1))
        if bad.size:
            raise MeshError(f"V has non-finite coordinates at vertex indices {bad[:5].tolist()}; clean the mesh")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or not np.issubdtype(F.dtype, np.integer):
            raise ShapeError(f"F must be integer with shape [face_count > 0, 3], got {F.shape} {F.dtype}")
        n = len(V)
        if F.min() < 0 or F.max() >= n:
            f = int(np.flatnonzero((F < 0).any(axis=1) | (F >= n).any(axis=1))[0])
            raise MeshError(f"face {f} = {F[f].tolist()} indexes outside [0, {n}); fix F")
        F = F.astype(np.int64)
        edges = unique_edges(F).astype(np.int64)
        bends = bend_quads(F).astype(np.int64)
        l0 = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
        zero = np.flatnonzero(l0 < 1.0e-9)
        if zero.size:
            e = edges[zero[0]]
            raise MeshError(f"edge {int(zero[0])} ({int(e[0])}, {int(e[1])}) has zero rest length; weld duplicate vertices")

        if stiffness is None:
            s = np.ones(n)
        elif hasattr(stiffness, "stiffness") and hasattr(stiffness, "validate"):
            stiffness.validate(vertex_count=n, F=F)
            s = np.asarray(stiffness.stiffness, dtype=np.float64)
        else:
            s = _per_vertex(stiffness, n, "stiffness", default=1.0)
        if not np.all(np.isfinite(s)) or s.min() < 0.0 or s.max() > 1.0:
            bad = np.flatnonzero(~((s >= 0.0) & (s <= 1.0)))
            raise StiffnessError(f"stiffness must lie in [0, 1]; vertex indices {bad[:5].tolist()} have {s[bad[:5]].tolist()}")

        if pinned is None:
            pin = np.zeros(n, bool)
        else:
            pin = np.asarray(pinned)
            if pin.shape != (n,):
                raise ShapeError(f"pinned must be a bool mask of shape [{n}], got {pin.shape}")
            pin = pin.astype(bool)
        m = _per_vertex(mass, n, "mass", default=1.0e-4)
        if not np.all(np.isfinite(m)) or m.min() <= 0.0:
            raise SceneError(f"mass must be finite and > 0 [kg]; vertex {int(np.argmin(m))} has {m.min()}")
        tw = _per_vertex(track_weight, n, "track_weight", default=0.0)
        if not np.all(np.isfinite(tw)) or tw.min() < 0.0:
            raise SceneError(f"track_weight must be finite and >= 0; vertex {int(np.argmin(tw))} has {tw.min()}")
        if not (track_compliance > 0.0 and math.isfinite(track_compliance)):
            raise SceneError(f"track_compliance must be finite and > 0 [m/N], got {track_compliance}")

        theta0 = _dihedral_np(V[bends[:, 0]], V[bends[:, 1]], V[bends[:, 2]], V[bends[:, 3]]) if len(bends) else np.zeros(0)
        self._heads.append(
            dict(
                V=V, F=F, edges=edges, bends=bends, l0=l0, theta0=theta0, stiffness=s, pinned=pin, mass=m,
                track_weight=tw, track_compliance=float(track_compliance), offset=self._vertex_count,
                stretch_log=_log_range(stretch_compliance_range, "stretch_compliance_range"),
                bend_log=_log_range(bend_compliance_range, "bend_compliance_range"),
            )
        )
        self._vertex_count += n
        return len(self._heads) - 1

    def _add_volumetric_head(self, V, F, skull_V, skull_F, *, stiffness, pinned, options):
        from .volumetric import VolumetricHead

        if self._heads or self._volumetric is not None:
            raise SceneError("a volumetric head must be the only head of its scene (use replicate() for a batch)")
        if skull_V is None or skull_F is None:
            raise SceneError("add_head(volumetric=True) needs skull_V and skull_F: the tissue lies between skin and skull")
        self._volumetric = VolumetricHead.from_surface(V, F, skull_V, skull_F, stiffness=stiffness, pinned=pinned,
                                                       **options)
        return 0

    def add_hand(self, capsule_count, *, friction_static=0.5, friction_kinetic=0.5, smooth=None, thickness=0.0) -> int:
        """Add a kinematic hand of ``capsule_count`` tapered capsules (analytic SDF); returns its index.

        Args:
            capsule_count: number of capsules (bones), their poses come from ``Control.set_hand``; or a
                hand model (anything with ``capsule_count`` and ``sdf_smooth``, e.g.
                :func:`decafsim.assets.default_hand`), whose count and soft-minimum width are used.
            friction_static, friction_kinetic: Coulomb coefficients mu_s, mu_k >= 0 (paper: 0.5, 0.5).
            smooth: soft-min width k [m] of the capsule union (> 0); None: the hand model's
                ``sdf_smooth``, or 1 mm for a bare count.
            thickness: extra contact offset [m] (C = phi - thickness), >= 0.

        Raises :class:`~decafsim.errors.SceneError` for a number out of its range or not finite.
        """
        self._check_open("add_hand")
        hand = hand_spec(capsule_count, friction_static, friction_kinetic, smooth, thickness, start=self._capsule_count)
        self._hands.append(hand)
        self._capsule_count += hand["count"]
        return len(self._hands) - 1

    def add_mesh_collider(self, V, F, *, thickness=0.0, friction_static=0.5, friction_kinetic=0.5, max_distance=1.0e-2):
        """Add a static closed triangle mesh the head vertices collide with (wp.Mesh queries).

        All mesh colliders are merged into one wp.Mesh in world space, shared by every
        replicated scene. Vertices deeper than ``max_distance`` [m] inside are not found.
        ``thickness`` [m] and the Coulomb coefficients must be finite and >= 0, ``max_distance`` > 0.
        """
        self._check_open("add_mesh_collider")
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise ShapeError(f"mesh collider needs V [n, 3] and F [f, 3], got {V.shape} and {F.shape}")
        if F.min() < 0 or F.max() >= len(V):
            raise MeshError(f"mesh collider F indexes outside [0, {len(V)})")
        if not np.isfinite(V).all():
            raise MeshError("mesh collider V holds non-finite values")
        check_contact("add_mesh_collider", friction_static, friction_kinetic, thickness)
        if not (np.isfinite(max_distance) and max_distance > 0.0):
            raise SceneError(f"add_mesh_collider: max_distance must be finite and > 0 [m], got {max_distance}")
        self._meshes.append(dict(V=V, F=F.astype(np.int64), thickness=float(thickness), mu_s=float(friction_static),
                                 mu_k=float(friction_kinetic), max_dist=float(max_distance)))

    def replicate(self, count: int):
        """Make ``count`` independent copies of the scene built so far (batched simulation)."""
        if int(count) < 1:
            raise SceneError(f"replicate count must be >= 1, got {count}")
        if self._replicas is not None:
            raise SceneError("replicate() was already called")
        self._replicas = int(count)

    def finalize(self, device=None, *, requires_grad: bool = False) -> "Model":
        """Build the static :class:`Model` on ``device``; ``requires_grad`` makes it differentiable."""
        if self._volumetric is not None:
            return self._finalize_volumetric(device, requires_grad)
        if not self._heads:
            raise SceneError("the scene has no head: call add_head first")
        return Model(self, wp.get_device(device), bool(requires_grad))

    def _finalize_volumetric(self, device, requires_grad):
        from .volumetric import VolumetricBuilder

        if self._meshes:
            raise SceneError("mesh colliders are not supported with a volumetric head (its skull nodes are the bone)")
        vb = VolumetricBuilder(gravity=self.gravity)
        vb.add_head(self._volumetric)
        for h in self._hands:
            vb.add_hand(h["count"], friction_static=h["mu_s"], friction_kinetic=h["mu_k"], smooth=h["smooth"],
                        thickness=h["thickness"])
        if self._replicas is not None:
            vb.replicate(self._replicas)
        return vb.finalize(device, requires_grad=requires_grad)


class Model:
    """Static arrays of a (batched) scene. Built by :meth:`SceneBuilder.finalize`.

    Attributes (N = vertex_count = scene_count * scene_vertex_count, M = element_count):
        rest_q: rest positions [m], vec3 [N]. inv_mass: [1/kg] [N] (0 for pinned).
        pinned: int32 [N]. vertex_scene: int32 [N]. vertex_stiffness: s in [0, 1] [N]
        (differentiable). stiffness_scale: [scene_count] (differentiable).
        elem_idx: vec4i [M], one element per edge: (p1, p2, p3, p4) for an interior edge p1-p2
        with its hinge, (p1, p2, -1, -1) for a boundary edge; sorted by (colour, scene).
        elem_rest: (l0 [m], theta0 [rad]) vec2 [M]. scene_elem_idx, scene_elem_rest: the same for one
        scene's M1 = M / scene_count elements with scene-local vertex indices, colour-major;
        colour_start: int32 [colour_count + 1], where colour k starts among them (element t of
        colour k of scene b is element colour_start[k] * scene_count + b * n_k + t - colour_start[k]
        of the model, n_k = colour_start[k + 1] - colour_start[k]).
        edge_count, bend_count: constraints. heads: per-head host dicts
        (V, F, offset) of scene 0. faces: int32 [scene_count * F_total, 3] of all scenes.
    """

    def __init__(self, builder: SceneBuilder, device, requires_grad: bool):
        self.device = device
        self.requires_grad = requires_grad
        B = builder._replicas or 1
        n = builder._vertex_count
        self.scene_count = B
        self.scene_vertex_count = n
        self.vertex_count = B * n
        self.gravity = wp.vec3(*builder.gravity)
        self.heads = [dict(V=h["V"], F=h["F"], offset=h["offset"]) for h in builder._heads]
        cat = lambda key: np.concatenate([h[key] for h in builder._heads])  # noqa: E731
        rest1 = cat("V")
        pinned1 = cat("pinned")
        inv_mass1 = np.where(pinned1, 0.0, 1.0 / cat("mass"))
        track_c1 = np.concatenate([np.full(len(h["V"]), h["track_compliance"]) for h in builder._heads])
        self.default_track_weight = np.tile(cat("track_weight"), B).astype(np.float32)
        faces1 = np.concatenate([h["F"] + h["offset"] for h in builder._heads])
        self.faces = np.concatenate([faces1 + b * n for b in range(B)]).astype(np.int32)

        # elements of one scene: one per edge, carrying the hinge of its two triangles when
        # interior; coloured once (replicas are identical)
        idx, rest, logs = [], [], []
        for h in builder._heads:
            o = h["offset"]
            e = h["edges"]
            el = np.stack([e[:, 0], e[:, 1], -np.ones(len(e), np.int64), -np.ones(len(e), np.int64)], 1)
            r = np.stack([h["l0"], np.zeros(len(e))], 1)
            if len(h["bends"]):
                key = np.sort(h["bends"][:, :2], axis=1)
                where = np.searchsorted(e[:, 0] * (len(h["V"]) + 1) + e[:, 1], key[:, 0] * (len(h["V"]) + 1) + key[:, 1])
                el[where] = h["bends"]
                r[where, 1] = h["theta0"]
            idx.append(el + np.where(el >= 0, o, 0))
            rest.append(r)
            logs.append(np.tile(np.concatenate([h["stretch_log"], h["bend_log"]]), (len(e), 1)))
        idx1 = np.concatenate(idx)
        rest1e = np.concatenate(rest)
        logs1 = np.concatenate(logs)
        self.edge_count = int(sum(len(h["edges"]) for h in builder._heads)) * B
        self.bend_count = int(sum(len(h["bends"]) for h in builder._heads)) * B
        padded = np.where(idx1 < 0, idx1[:, :1], idx1)
        colours = balance_colours(padded, color_constraints(padded, n), COLOUR_LANES)
        order, offsets1 = color_order(colours)
        C = len(offsets1) - 1
        self.colour_count = C
        m1 = len(idx1)
        # global order: colour-major, then scene, then the within-colour order of one scene
        g_idx, g_rest, g_logs, g_scene = [], [], [], []
        seg = [0]
        for k in range(C):
            sel = order[offsets1[k]:offsets1[k + 1]]
            for b in range(B):
                shifted = idx1[sel] + b * n
                g_idx.append(np.where(idx1[sel] < 0, -1, shifted))
                g_rest.append(rest1e[sel])
                g_logs.append(logs1[sel])
                g_scene.append(np.full(len(sel), b))
                seg.append(seg[-1] + len(sel))
        self.element_count = m1 * B
        elem_idx = np.concatenate(g_idx).astype(np.int32) if m1 else np.zeros((0, 4), np.int32)
        self.elem_idx_host = elem_idx
        self.colour_offsets = [int(offsets1[k]) * B for k in range(C + 1)]
        count = np.zeros(self.vertex_count)
        for col in range(4):
            v = elem_idx[:, col]
            np.add.at(count, v[v >= 0], 1.0)

        dev = device
        f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=dev)  # noqa: E731
        i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        rg = requires_grad
        self.rest_q = wp.array(np.tile(rest1, (B, 1)).astype(np.float32), dtype=wp.vec3, device=dev)
        self.inv_mass = f32(np.tile(inv_mass1, B))
        self.pinned = i32(np.tile(pinned1, B))
        self.vertex_scene = i32(np.repeat(np.arange(B), n))
        self.scene_vertex_start = i32(np.arange(B + 1) * n)
        self.track_compliance = f32(np.tile(track_c1, B))
        self.vertex_stiffness = wp.array(np.tile(cat("stiffness"), B).astype(np.float32), dtype=float, device=dev, requires_grad=rg)
        self.stiffness_scale = wp.array(np.ones(B, np.float32), dtype=float, device=dev, requires_grad=rg)
        self.inv_count = f32(1.0 / np.maximum(count, 1.0))
        # Jacobi's element passes (mass splitting): w_i times the elements at vertex i
        self.split_inv_mass = f32(np.tile(inv_mass1, B) * np.maximum(count, 1.0))
        self.elem_idx = wp.array(elem_idx, dtype=wp.vec4i, device=dev)
        self.elem_rest = wp.array(np.concatenate(g_rest).astype(np.float32) if m1 else np.zeros((0, 2), np.float32), dtype=wp.vec2, device=dev)
        self.elem_log_alpha = wp.array(np.concatenate(g_logs).astype(np.float32) if m1 else np.zeros((0, 4), np.float32), dtype=wp.vec4, device=dev)
        self.elem_scene = i32(np.concatenate(g_scene) if m1 else np.zeros(0))
        self.seg_start = i32(np.asarray(seg))
        # one scene's elements (every scene's: replicas are identical), scene-local vertex indices,
        # colour-major: the CUDA block kernel reads them from L2 for all scenes
        self.colour_start = i32(np.asarray(offsets1))
        self.scene_elem_idx = wp.array(idx1[order].astype(np.int32).reshape(-1, 4), dtype=wp.vec4i, device=dev)
        self.scene_elem_rest = wp.array(rest1e[order].astype(np.float32).reshape(-1, 2), dtype=wp.vec2, device=dev)

        # hands: capsules of scene b at [b * capsules_per_scene, ...)
        H1 = len(builder._hands)
        cps = builder._capsule_count
        self.hand_count = H1 * B
        self.scene_capsule_count = cps
        self.capsule_count = cps * B
        self.scene_hand_start = i32(np.arange(B) * H1)
        self.scene_hand_count = i32(np.full(B, H1))
        hs = builder._hands
        self.hand_capsule_start = i32([h["start"] + b * cps for b in range(B) for h in hs] or [0])
        self.hand_capsule_count = i32([h["count"] for b in range(B) for h in hs] or [0])
        self.hand_smooth = f32([h["smooth"] for b in range(B) for h in hs] or [1.0])
        self.hand_thickness = f32([h["thickness"] for b in range(B) for h in hs] or [0.0])
        self.hand_mu_static = f32([h["mu_s"] for b in range(B) for h in hs] or [0.0])
        self.hand_mu_kinetic = f32([h["mu_k"] for b in range(B) for h in hs] or [0.0])

        # mesh colliders (static, merged, world space)
        self.mesh = None
        self.mesh_id = wp.uint64(0)
        self.mesh_thickness = 0.0
        self.mesh_max_dist = 0.0
        self.mesh_mu_static = 0.0
        self.mesh_mu_kinetic = 0.0
        if builder._meshes:
            Vs, Fs, off = [], [], 0
            for mc in builder._meshes:
                Vs.append(mc["V"])
                Fs.append(mc["F"] + off)
                off += len(mc["V"])
            self.mesh = wp.Mesh(
                points=wp.array(np.concatenate(Vs).astype(np.float32), dtype=wp.vec3, device=dev),
                indices=wp.array(np.concatenate(Fs).astype(np.int32).reshape(-1), dtype=wp.int32, device=dev),
            )
            self.mesh_id = self.mesh.id
            first = builder._meshes[0]
            self.mesh_thickness = first["thickness"]
            self.mesh_max_dist = max(mc["max_dist"] for mc in builder._meshes)
            self.mesh_mu_static = first["mu_s"]
            self.mesh_mu_kinetic = first["mu_k"]
        # per-vertex clearance of the rest pose: the solver skips collider queries for vertices
        # that have moved less than it (see kernels.mesh_clearance)
        self.mesh_rest = wp.clone(self.rest_q, requires_grad=False)
        self.mesh_clearance = wp.zeros(self.vertex_count, dtype=float, device=dev)
        if self.mesh is not None:
            wp.launch(kmc.mesh_clearance, dim=self.vertex_count, device=dev,
                      inputs=[self.mesh_id, self.mesh_rest, float(self.mesh_thickness)], outputs=[self.mesh_clearance])

    def state(self) -> "State":
        """A new State at the rest pose with zero velocity."""
        return State(self)

    def control(self) -> "Control":
        """A new Control: hands parked far away, pins at rest, tracking at the defaults."""
        return Control(self)


class State:
    """Time-varying arrays: q positions [m] vec3 [N], qd velocities [m/s] vec3 [N],
    contact [N] float (1 where a vertex touched a collider during the last step, else 0);
    multipliers vec2 [elements] (stretch, bend) and track_multipliers [N]: the XPBD multipliers at
    the end of the last step, kept only by a warm-starting solver (``SolverXPBD(warm_start=True)``),
    else zero (8 B per element and 4 B per vertex: 0.14 MB for the default head)."""

    def __init__(self, model: Model):
        rg = model.requires_grad
        self.q = wp.clone(model.rest_q, requires_grad=rg)
        self.qd = wp.zeros(model.vertex_count, dtype=wp.vec3, device=model.device, requires_grad=rg)
        self.contact = wp.zeros(model.vertex_count, dtype=float, device=model.device)
        self.multipliers = wp.zeros(max(model.element_count, 1), dtype=wp.vec2, device=model.device, requires_grad=rg)
        self.track_multipliers = wp.zeros(model.vertex_count, dtype=float, device=model.device, requires_grad=rg)

    def assign(self, other: "State"):
        """Copy q, qd, contact and the multipliers from ``other`` (no allocation)."""
        wp.copy(self.q, other.q)
        wp.copy(self.qd, other.qd)
        wp.copy(self.contact, other.contact)
        wp.copy(self.multipliers, other.multipliers)
        wp.copy(self.track_multipliers, other.track_multipliers)
