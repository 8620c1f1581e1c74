"""Optional volumetric, skull-backed head: tet tissue between skin and skull, XPBD stable Neo-Hookean.

The surface head (``decafsim.sim.scene``) is a shell held by tracking springs that stand in for
the skull. Here the tissue between the skin and the skull is tetrahedralised
(:func:`decafsim.geometry.tetra.tetrahedralize_tissue`, fTetWild); nodes on the skull are kinematic
and follow the head's rigid transform; every tet carries the stable Neo-Hookean material of
Macklin & Mueller 2021 (``kernels/xpbd_tet.py``) with Young's modulus E [Pa] and Poisson
ratio nu; the visible skin (the head mesh users, USD and labels see) is embedded in the tets
by barycentric coordinates, and the hand's capsule SDF acts on those embedded points, so it
is the visible skin that is pushed out. Same API shape as the surface solver
(the solver is :class:`decafsim.solvers.SolverVolumetric`)::

    head = VolumetricHead.from_surface(V, F, skull_V, skull_F, stiffness=smap, pinned=neck)
    builder = VolumetricBuilder()
    builder.add_head(head)
    builder.add_hand(capsule_count=C, smooth=hand.sdf_smooth)
    builder.replicate(8)                        # optional batch
    model = builder.finalize(device="cpu")
    state_a, state_b, control = model.state(), model.state(), model.control()
    solver = SolverVolumetric(model, substeps=10, iterations=10)
    control.set_hand(a, b, r)                   # the surface Control, same semantics
    solver.step(state_a, state_b, control, dt)
    skin = model.skin_positions(state_b)        # [scene_count * skin_vertex_count, 3] numpy

Differentiable like the surface model: ``finalize(requires_grad=True)`` and
``SolverVolumetric(model, tape_frames=K)`` record pure launches on a ``wp.Tape``; gradients of
a loss on the nodes or the embedded skin reach ``model.tet_mu`` / ``tet_lambda``
(:meth:`ModelVolumetric.youngs_modulus_grad`), the capsules, the pin targets and the initial
state (docs/volumetric.md, "Gradients", for how, what is checked and the limitations).

Material defaults (facial soft tissue; see docs/volumetric.md for the sources and how sure
they are): E from 3 kPa (s = 0, thick soft tissue) to 15 kPa (s = 1, thin tissue over bone),
log-linear in the SSD stiffness s like the surface compliances; nu = 0.45; density
1050 kg/m^3.
"""

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from .._optional import require
from ..geometry.coloring import color_constraints, color_order
from ..errors import MeshError, SceneError, ShapeError, SolverError, StiffnessError
from .control import hand_spec

__all__ = [
    "DEFAULT_YOUNGS_MODULUS", "DEFAULT_POISSON_RATIO", "DEFAULT_DENSITY", "lame_parameters",
    "VolumetricHead", "VolumetricBuilder", "ModelVolumetric", "StateVolumetric",
]

DEFAULT_YOUNGS_MODULUS = (3.0e3, 15.0e3)
"""(E at s = 0, E at s = 1) [Pa]: soft fat-rich tissue to thin tissue over bone (uncertain, see docs)."""
DEFAULT_POISSON_RATIO = 0.45
"""Nearly incompressible soft tissue (literature: 0.45-0.49)."""
DEFAULT_DENSITY = 1050.0
"""Soft-tissue density [kg/m^3] (literature: 1000-1100)."""


def lame_parameters(youngs_modulus, poisson_ratio):
    """(mu, lambda) [Pa] from Young's modulus E [Pa] and Poisson ratio nu in (0, 0.5)."""
    E = np.asarray(youngs_modulus, np.float64)
    nu = float(poisson_ratio)
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def _tet_volumes(nodes, tets):
    a, b, c, d = (np.asarray(nodes, np.float64)[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def _cache_root() -> Path:
    return Path(os.environ.get("DECAFSIM_CACHE", Path.home() / ".cache" / "decafsim")) / "tetra"


def _tissue_cached(V, F, skull_V, skull_F, *, edge_length, epsilon, optimize, cache):
    """The shipped mesh for the default head (:func:`decafsim.geometry.tetra.packaged_tissue`), else tetrahedralize_tissue,
    memoised on disk by a hash of the inputs (fTetWild takes 10-60 s)."""
    from ..geometry.tetra import TissueMesh, packaged_tissue, tetrahedralize_tissue

    shipped = packaged_tissue(V, F, skull_V, skull_F, edge_length=edge_length, epsilon=epsilon, optimize=optimize)
    if shipped is not None:
        return shipped
    h = hashlib.sha1()
    for a in (np.asarray(V, np.float32), np.asarray(F, np.int32), np.asarray(skull_V, np.float32),
              np.asarray(skull_F, np.int32)):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(f"{edge_length:.6e}/{epsilon:.6e}/{optimize}".encode())
    path = _cache_root() / f"tissue-{h.hexdigest()[:16]}.npz"
    if cache and path.exists():
        with np.load(path) as z:
            return TissueMesh(nodes=z["nodes"], tets=z["tets"], skull_nodes=z["skull_nodes"], skin_tet=z["skin_tet"],
                              skin_weights=z["skin_weights"], quality=json.loads(str(z["quality_json"])))
    tissue = tetrahedralize_tissue(V, F, skull_V, skull_F, edge_length=edge_length, epsilon=epsilon, optimize=optimize)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.npz")
        tissue.save(tmp)
        os.replace(tmp, path)  # atomic: no half-written cache file
    return tissue


@dataclass
class VolumetricHead:
    """Host data of one volumetric head (one scene's worth).

    Attributes:
        nodes: rest node positions [m], float32 [node_count, 3].
        tets: int32 [tet_count, 4], positive signed volume.
        kinematic: bool [node_count]: skull-attached (and pinned) nodes, inverse mass 0; they
            follow ``Control.pin_target`` (``set_head_transform``).
        skin_V: rest skin vertices [m], float32 [skin_vertex_count, 3]; skin_F: int32 [f, 3].
        skin_tet: int32 [skin_vertex_count]; skin_weights: float32 [skin_vertex_count, 4]
            barycentric coordinates (may be slightly outside [0, 1] for points just outside).
        youngs_modulus: per-tet E [Pa], float64 [tet_count]. poisson_ratio: nu.
        density: [kg/m^3]. node_mass: lumped mass [kg], float64 [node_count].
        quality: tet_count, node_count, min_dihedral_deg, ... (from tetra.py when built from a surface).
    """

    nodes: np.ndarray
    tets: np.ndarray
    kinematic: np.ndarray
    skin_V: np.ndarray
    skin_F: np.ndarray
    skin_tet: np.ndarray
    skin_weights: np.ndarray
    youngs_modulus: np.ndarray
    poisson_ratio: float = DEFAULT_POISSON_RATIO
    density: float = DEFAULT_DENSITY
    node_mass: np.ndarray = field(default=None, repr=False)
    quality: dict = field(default_factory=dict)

    @property
    def node_count(self) -> int:
        return len(self.nodes)

    @property
    def tet_count(self) -> int:
        return len(self.tets)

    @property
    def skin_vertex_count(self) -> int:
        return len(self.skin_V)

    def embed(self, nodes) -> np.ndarray:
        """Skin vertices [m] for node positions [node_count, 3] -> float32 [skin_vertex_count, 3]."""
        corners = np.asarray(nodes, np.float64)[self.tets[self.skin_tet]]
        return np.einsum("nk,nkd->nd", self.skin_weights.astype(np.float64), corners).astype(np.float32)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_tets(cls, nodes, tets, *, kinematic, skin_V, skin_F, skin_tet=None, skin_weights=None, tet_stiffness=None,
                  youngs_modulus=DEFAULT_YOUNGS_MODULUS, poisson_ratio=DEFAULT_POISSON_RATIO, density=DEFAULT_DENSITY,
                  quality=None) -> "VolumetricHead":
        """Any tet mesh with an embedded skin (tests, blocks, user meshes).

        Args:
            nodes: [m] float [n, 3]. tets: int [t, 4] (positive volume; negative ones are
                reordered, zero-volume ones raise). kinematic: bool [n].
            skin_V, skin_F: the visible surface [m]; skin_tet / skin_weights: its embedding
                (computed with the nearest containing tet when None).
            tet_stiffness: s in [0, 1] per tet (None: 1), mapped to E log-linearly between
                ``youngs_modulus`` = (E at s = 0, E at s = 1) [Pa]; a scalar E is uniform.
            poisson_ratio: nu in (0, 0.5). density: [kg/m^3] > 0.

        Raises:
            ShapeError, MeshError (bad indices, degenerate tets), SceneError (material).
        """
        nodes = np.asarray(nodes, np.float64)
        tets = np.asarray(tets)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) == 0:
            raise ShapeError(f"nodes must have shape [node_count > 0, 3], got {nodes.shape}")
        if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0 or not np.issubdtype(tets.dtype, np.integer):
            raise ShapeError(f"tets must be integer with shape [tet_count > 0, 4], got {tets.shape} {tets.dtype}")
        n = len(nodes)
        if tets.min() < 0 or tets.max() >= n:
            t = int(np.flatnonzero((tets < 0).any(axis=1) | (tets >= n).any(axis=1))[0])
            raise MeshError(f"tet {t} = {tets[t].tolist()} indexes outside [0, {n}); fix the tet mesh")
        tets = tets.astype(np.int64)
        vol = _tet_volumes(nodes, tets)
        scale = np.abs(vol).max()
        flat = np.flatnonzero(np.abs(vol) <= 1e-9 * scale)
        if flat.size:
            raise MeshError(f"tet {int(flat[0])} = {tets[flat[0]].tolist()} has (near) zero volume {vol[flat[0]]:.3e} m^3; "
                            "remesh (decafsim tetra) or drop it")
        tets = np.where((vol < 0)[:, None], tets[:, [0, 2, 1, 3]], tets)
        vol = np.abs(vol)
        kin = np.asarray(kinematic).astype(bool)
        if kin.shape != (n,):
            raise ShapeError(f"kinematic must be a bool mask of shape [{n}], got {kin.shape}")
        if kin.all():
            raise SceneError("every node is kinematic: nothing to simulate")
        skin_V = np.asarray(skin_V, np.float64)
        skin_F = np.asarray(skin_F, np.int64)
        if skin_V.ndim != 2 or skin_V.shape[1] != 3 or skin_F.ndim != 2 or skin_F.shape[1] != 3:
            raise ShapeError(f"skin needs V [n, 3] and F [f, 3], got {skin_V.shape} and {skin_F.shape}")
        if skin_tet is None or skin_weights is None:
            from ..geometry.tetra import _embed_points

            skin_tet, skin_weights, _ = _embed_points(skin_V, nodes, tets)
        skin_tet = np.asarray(skin_tet, np.int64)
        skin_weights = np.asarray(skin_weights, np.float64)
        if skin_tet.shape != (len(skin_V),) or skin_weights.shape != (len(skin_V), 4):
            raise ShapeError(f"skin_tet [{len(skin_V)}] and skin_weights [{len(skin_V)}, 4] expected, "
                             f"got {skin_tet.shape} and {skin_weights.shape}")
        if not np.isfinite(poisson_ratio) or not 0.0 < poisson_ratio < 0.5:
            raise SceneError(f"poisson_ratio must lie in (0, 0.5) (0.5 is incompressible, not representable), got {poisson_ratio}")
        if not (np.isfinite(density) and density > 0.0):
            raise SceneError(f"density must be finite and > 0 [kg/m^3], got {density}")
        E = _youngs_per_tet(youngs_modulus, tet_stiffness, len(tets))
        mass = np.zeros(n)
        for k in range(4):
            np.add.at(mass, tets[:, k], density * vol / 4.0)
        orphan = np.flatnonzero((mass <= 0.0) & ~kin)
        if orphan.size:
            raise MeshError(f"node {int(orphan[0])} belongs to no tet and is not kinematic; drop unused nodes")
        return cls(nodes=nodes.astype(np.float32), tets=tets.astype(np.int32), kinematic=kin,
                   skin_V=skin_V.astype(np.float32), skin_F=skin_F.astype(np.int32), skin_tet=skin_tet.astype(np.int32),
                   skin_weights=skin_weights.astype(np.float32), youngs_modulus=E, poisson_ratio=float(poisson_ratio),
                   density=float(density), node_mass=mass, quality=dict(quality or {}))

    @classmethod
    def from_surface(cls, V, F, skull_V, skull_F, *, stiffness=None, pinned=None, youngs_modulus=DEFAULT_YOUNGS_MODULUS,
                     poisson_ratio=DEFAULT_POISSON_RATIO, density=DEFAULT_DENSITY, edge_length=0.010, epsilon=3.0e-3,
                     optimize=True, cache=True) -> "VolumetricHead":
        """Tetrahedralise the tissue between skin (V, F) and skull and set up the material.

        Args:
            V, F: skin [m] (the head mesh; it stays the visible surface, embedded in the tets).
            skull_V, skull_F: the skull, inside the skin.
            stiffness: None (s = 1), a StiffnessMap of (V, F) or per-vertex s [n] in [0, 1];
                each tet takes s of the skin vertex nearest its centroid, then E log-linearly
                between ``youngs_modulus`` = (E at s = 0, E at s = 1) [Pa] (scalar: uniform).
            pinned: bool [n] skin vertices held kinematic (neck): all 4 nodes of their tets
                become kinematic, so those vertices follow the pin targets exactly.
            edge_length: target tet edge [m]; epsilon: fTetWild envelope (relative to the
                bounding-box diagonal; 3e-3 is ~1 mm on the default head, coarser and 3x faster
                than tetra.py's default). cache: memoise the tet mesh under
                ``$DECAFSIM_CACHE/tetra`` (fTetWild takes 10-60 s on 2 cores). The default head
                at the default edge_length, epsilon and optimize takes the tet mesh shipped with
                decafsim instead (:func:`decafsim.geometry.tetra.packaged_tissue`): the same on every machine.

        Raises:
            MeshError (skull not inside the skin), StiffnessError, ShapeError, SceneError.
        """
        V = np.asarray(V, np.float64)
        F = np.asarray(F)
        n = len(V)
        s = _skin_stiffness(stiffness, n, F)
        pin = np.zeros(n, bool) if pinned is None else np.asarray(pinned).astype(bool)
        if pin.shape != (n,):
            raise ShapeError(f"pinned must be a bool mask of shape [{n}], got {pin.shape}")
        tissue = _tissue_cached(V, F, skull_V, skull_F, edge_length=float(edge_length), epsilon=float(epsilon),
                                optimize=bool(optimize), cache=bool(cache))
        return cls.from_tissue(tissue, V, F, stiffness=s, pinned=pin, youngs_modulus=youngs_modulus,
                               poisson_ratio=poisson_ratio, density=density)

    @classmethod
    def from_tissue(cls, tissue, V, F, *, stiffness=None, pinned=None, youngs_modulus=DEFAULT_YOUNGS_MODULUS,
                    poisson_ratio=DEFAULT_POISSON_RATIO, density=DEFAULT_DENSITY) -> "VolumetricHead":
        """As :meth:`from_surface` from an existing :class:`decafsim.geometry.tetra.TissueMesh` of (V, F)."""
        V = np.asarray(V, np.float64)
        n = len(V)
        if tissue.skin_tet.shape != (n,):
            raise ShapeError(f"the tissue mesh embeds {tissue.skin_tet.shape[0]} skin vertices, the skin has {n}")
        s = _skin_stiffness(stiffness, n, F)
        spatial = require("scipy.spatial")
        centroids = tissue.nodes.astype(np.float64)[tissue.tets].mean(axis=1)
        _, nearest = spatial.cKDTree(V).query(centroids)
        kin = tissue.skull_nodes.astype(bool).copy()
        if pinned is not None:
            pin = np.asarray(pinned).astype(bool)
            if pin.shape != (n,):
                raise ShapeError(f"pinned must be a bool mask of shape [{n}], got {pin.shape}")
            kin[tissue.tets[tissue.skin_tet[pin]].reshape(-1)] = True
        return cls.from_tets(tissue.nodes, tissue.tets, kinematic=kin, skin_V=V, skin_F=F, skin_tet=tissue.skin_tet,
                             skin_weights=tissue.skin_weights, tet_stiffness=s[nearest], youngs_modulus=youngs_modulus,
                             poisson_ratio=poisson_ratio, density=density, quality=tissue.quality)


def _skin_stiffness(stiffness, n, F):
    if stiffness is None:
        return np.ones(n)
    if hasattr(stiffness, "stiffness") and hasattr(stiffness, "validate"):
        stiffness.validate(vertex_count=n, F=np.asarray(F))
        s = np.asarray(stiffness.stiffness, np.float64)
    else:
        s = np.asarray(stiffness, np.float64)
        if s.ndim == 0:
            s = np.full(n, float(s))
    if s.shape != (n,):
        raise ShapeError(f"stiffness must be a scalar or have shape [{n}] (one per skin vertex), got {s.shape}")
    bad = np.flatnonzero(~((s >= 0.0) & (s <= 1.0)))
    if bad.size:
        raise StiffnessError(f"stiffness must lie in [0, 1]; vertex indices {bad[:5].tolist()} have {s[bad[:5]].tolist()}")
    return s


def _youngs_per_tet(youngs_modulus, tet_stiffness, count):
    E = np.asarray(youngs_modulus, np.float64)
    if E.ndim == 0:
        out = np.full(count, float(E))
    elif E.shape == (2,):
        s = np.ones(count) if tet_stiffness is None else np.asarray(tet_stiffness, np.float64)
        if s.shape != (count,):
            raise ShapeError(f"tet_stiffness must have shape [{count}], got {s.shape}")
        if not np.all((s >= 0.0) & (s <= 1.0)):
            raise StiffnessError(f"tet_stiffness must lie in [0, 1], got range [{s.min()}, {s.max()}]")
        if not np.all(E > 0.0):
            raise SceneError(f"youngs_modulus must be > 0 [Pa], got {E.tolist()}")
        out = np.exp(np.log(E[0]) * (1.0 - s) + np.log(E[1]) * s)
    elif E.shape == (count,):
        out = E.copy()
    else:
        raise ShapeError(f"youngs_modulus must be a scalar, a pair (E at s=0, E at s=1) or [{count}] per tet [Pa], got {E.shape}")
    if not np.all(np.isfinite(out)) or out.min() <= 0.0:
        raise SceneError(f"youngs_modulus must be finite and > 0 [Pa]; tet {int(np.argmin(out))} has {out.min()}")
    return out


class VolumetricBuilder:
    """One volumetric head plus kinematic hands per scene, replicated; mirrors :class:`decafsim.sim.scene.SceneBuilder`.

    Args:
        gravity: acceleration [m/s^2] (default zero, as the surface builder).
    """

    def __init__(self, *, gravity=(0.0, 0.0, 0.0)):
        self.gravity = tuple(float(g) for g in gravity)
        self._head = None
        self._hands = []
        self._capsule_count = 0
        self._replicas = None

    def add_head(self, head: VolumetricHead) -> int:
        """Add the (only) volumetric head of the scene; returns 0."""
        if self._head is not None:
            raise SceneError("a volumetric scene holds one head; build a second scene with replicate() or another builder")
        if not isinstance(head, VolumetricHead):
            raise SceneError(f"add_head expects a VolumetricHead (VolumetricHead.from_surface(...)), got {type(head).__name__}")
        self._head = head
        return 0

    def add_hand(self, capsule_count, *, friction_static=0.5, friction_kinetic=0.5, smooth=None, thickness=0.0) -> int:
        """Kinematic hand of ``capsule_count`` tapered capsules, or a hand model (as ``SceneBuilder.add_hand``)."""
        if self._replicas is not None:
            raise SceneError("add_hand after replicate(): add everything of one scene first, then replicate")
        hand = hand_spec(capsule_count, friction_static, friction_kinetic, smooth, thickness, start=self._capsule_count)
        self._hands.append(hand)
        self._capsule_count += hand["count"]
        return len(self._hands) - 1

    def replicate(self, count: int):
        """Make ``count`` independent copies of the scene (batched simulation)."""
        if int(count) < 1:
            raise SceneError(f"replicate count must be >= 1, got {count}")
        if self._replicas is not None:
            raise SceneError("replicate() was already called")
        self._replicas = int(count)

    def finalize(self, device=None, *, requires_grad: bool = False) -> "ModelVolumetric":
        """Build the static :class:`ModelVolumetric` on ``device``.

        ``requires_grad``: the model, its states and controls carry gradients (tet_mu,
        tet_lambda, the capsules, pin targets, q, qd) and :class:`SolverVolumetric` records
        pure launches a ``wp.Tape`` can reverse (docs/volumetric.md, "Gradients").

        Raises:
            SceneError: no head.
        """
        if self._head is None:
            raise SceneError("the scene has no head: call add_head(VolumetricHead.from_surface(...)) first")
        return ModelVolumetric(self, wp.get_device(device), requires_grad=bool(requires_grad))


class ModelVolumetric:
    """Static arrays of a batched volumetric scene (built by :meth:`VolumetricBuilder.finalize`).

    Attribute names follow :class:`decafsim.sim.scene.Model` so that :class:`decafsim.sim.scene.Control`
    works unchanged: its "vertices" are the tet nodes (N = vertex_count = node_count =
    scene_count * scene_node_count).

    Attributes:
        rest_q: rest node positions [m], vec3 [N]. inv_mass [1/kg] [N] (0: kinematic).
        kinematic: int32 [N]. tets: vec4i [T] sorted by (colour, scene); dm_inv: mat33 [T];
        rest_volume [m^3] [T]; tet_mu, tet_lambda: Lame parameters [Pa] [T] (editable after
        finalize, e.g. :meth:`set_youngs_modulus`: read every step; with requires_grad their
        ``.grad`` holds dL/dmu, dL/dlambda, :meth:`youngs_modulus_grad` dL/dE); colour_offsets,
        seg_start (per colour and scene). poisson_ratio: nu of tet_lambda.
        skin_nodes: vec4i [S] the 4 nodes of each skin vertex's tet; skin_weights: vec4 [S];
        skin_scene: int32 [S]; skin_count = S = scene_count * scene_skin_count.
        head: the :class:`VolumetricHead` of one scene. faces: skin triangles of all scenes.
    """

    def __init__(self, builder: VolumetricBuilder, device, *, requires_grad=False):
        self.device = device
        self.requires_grad = rg = bool(requires_grad)
        head = builder._head
        self.head = head
        B = builder._replicas or 1
        n, T1, S1 = head.node_count, head.tet_count, head.skin_vertex_count
        self.scene_count = B
        self.scene_node_count = self.scene_vertex_count = n
        self.node_count = self.vertex_count = B * n
        self.scene_tet_count, self.tet_count = T1, B * T1
        self.scene_skin_count, self.skin_count = S1, B * S1
        self.gravity = wp.vec3(*builder.gravity)
        nodes = head.nodes.astype(np.float64)
        tets1 = head.tets.astype(np.int64)
        colours = color_constraints(tets1, n)
        order, offsets1 = color_order(colours)
        C = len(offsets1) - 1
        self.colour_count = C
        g_tets, g_src, g_scene, seg = [], [], [], [0]
        for k in range(C):
            sel = order[offsets1[k]:offsets1[k + 1]]
            for b in range(B):
                g_tets.append(tets1[sel] + b * n)
                g_src.append(sel)
                g_scene.append(np.full(len(sel), b))
                seg.append(seg[-1] + len(sel))
        tets = np.concatenate(g_tets)
        src = np.concatenate(g_src)
        self.colour_offsets = [int(offsets1[k]) * B for k in range(C + 1)]
        self.tets_host = tets.astype(np.int32)
        Dm = np.stack([nodes[tets1[:, i]] - nodes[tets1[:, 0]] for i in (1, 2, 3)], axis=2)  # [T1, 3, 3] columns
        dm_inv1 = np.linalg.inv(Dm)
        vol1 = np.linalg.det(Dm) / 6.0
        mu1, lam1 = lame_parameters(head.youngs_modulus, head.poisson_ratio)
        inv_mass1 = np.where(head.kinematic, 0.0, 1.0 / np.maximum(head.node_mass, 1e-30))
        dev = device
        f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=dev)  # noqa: E731
        i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        self.rest_q = wp.array(np.tile(head.nodes, (B, 1)).astype(np.float32), dtype=wp.vec3, device=dev)
        self.inv_mass = f32(np.tile(inv_mass1, B))
        # Jacobi's tet passes (mass splitting, as SolverXPBD's Jacobi): w_k times the tets at node k,
        # the count apply_delta divides by, so the multipliers reach the coloured solver's equilibrium
        tets_at = np.bincount(tets1.ravel(), minlength=n).astype(np.float64)
        self.split_inv_mass = f32(np.tile(inv_mass1 * np.maximum(tets_at, 1.0), B))
        self.kinematic = i32(np.tile(head.kinematic, B))
        self.pinned = self.kinematic
        self.default_track_weight = np.zeros(B * n, np.float32)  # Control API; tracking is not used here
        self.tets = wp.array(tets.astype(np.int32), dtype=wp.vec4i, device=dev)
        self.dm_inv = wp.array(dm_inv1[src].astype(np.float32), dtype=wp.mat33, device=dev)
        self.rest_volume = f32(vol1[src])
        self.poisson_ratio = float(head.poisson_ratio)
        self.tet_mu = wp.array(mu1[src].astype(np.float32), dtype=float, device=dev, requires_grad=rg)
        self.tet_lambda = wp.array(lam1[src].astype(np.float32), dtype=float, device=dev, requires_grad=rg)
        self.tet_source = src  # host: index in head.tets of each (global) tet, modulo scene
        self.tet_scene = np.concatenate(g_scene)  # host: scene of each (global) tet
        self.seg_start = i32(seg)
        self.scene_node_start = i32(np.arange(B + 1) * n)
        self.scene_skin_start = i32(np.arange(B + 1) * S1)
        skin_nodes1 = tets1[head.skin_tet]
        self.skin_nodes = wp.array(np.concatenate([skin_nodes1 + b * n for b in range(B)]).astype(np.int32), dtype=wp.vec4i, device=dev)
        self.skin_weights = wp.array(np.tile(head.skin_weights, (B, 1)).astype(np.float32), dtype=wp.vec4, device=dev)
        self.skin_scene = i32(np.repeat(np.arange(B), S1))
        self.faces = np.concatenate([head.skin_F + b * S1 for b in range(B)]).astype(np.int32)
        # hands (as decafsim.sim.scene.Model)
        H1 = len(builder._hands)
        cps = builder._capsule_count
        hs = builder._hands
        self.hand_count = H1 * B
        self.scene_capsule_count = cps
        self.capsule_count = cps * B
        self.scene_hand_start = i32(np.arange(B) * H1)
        self.scene_hand_count = i32(np.full(B, H1))
        self.hand_capsule_start = i32([h["start"] + b * cps for b in range(B) for h in hs] or [0])
        self.hand_capsule_count = i32([h["count"] for b in range(B) for h in hs] or [0])
        self.hand_smooth = f32([h["smooth"] for b in range(B) for h in hs] or [1.0])
        self.hand_thickness = f32([h["thickness"] for b in range(B) for h in hs] or [0.0])
        self.hand_mu_static = f32([h["mu_s"] for b in range(B) for h in hs] or [0.0])
        self.hand_mu_kinetic = f32([h["mu_k"] for b in range(B) for h in hs] or [0.0])
        self._skin_buffer = wp.zeros(self.skin_count, dtype=wp.vec3, device=dev)

    def set_youngs_modulus(self, youngs_modulus, *, poisson_ratio=None):
        """Set the material of every tet: writes tet_mu and tet_lambda (no reallocation).

        Args:
            youngs_modulus: E [Pa] > 0: a scalar, [scene_tet_count] (``head.tets`` order, every
                scene) or [scene_count, scene_tet_count].
            poisson_ratio: nu in (0, 0.5); None keeps :attr:`poisson_ratio`.

        Raises:
            ShapeError (shape), SceneError (E <= 0 or not finite, nu outside (0, 0.5)).
        """
        nu = self.poisson_ratio if poisson_ratio is None else float(poisson_ratio)
        if not np.isfinite(nu) or not 0.0 < nu < 0.5:
            raise SceneError(f"poisson_ratio must lie in (0, 0.5), got {nu}")
        E = np.asarray(youngs_modulus, np.float64)
        B, T1 = self.scene_count, self.scene_tet_count
        if E.ndim == 0:
            E = np.full((B, T1), float(E))
        elif E.shape == (T1,):
            E = np.tile(E, (B, 1))
        elif E.shape != (B, T1):
            raise ShapeError(f"youngs_modulus must be a scalar, [{T1}] or [{B}, {T1}] [Pa], got {E.shape}")
        if not np.all(np.isfinite(E)) or E.min() <= 0.0:
            raise SceneError(f"youngs_modulus must be finite and > 0 [Pa], got min {E.min()}")
        mu, lam = lame_parameters(E[self.tet_scene, self.tet_source], nu)
        self.tet_mu.assign(mu.astype(np.float32))
        self.tet_lambda.assign(lam.astype(np.float32))
        self.poisson_ratio = nu

    def youngs_modulus_grad(self) -> np.ndarray:
        """dL/dE per tet [loss / Pa] at fixed nu, from ``tet_mu.grad`` and ``tet_lambda.grad``.

        Chain rule of :func:`lame_parameters`: dL/dE = dL/dmu / (2 (1 + nu)) + dL/dlambda nu /
        ((1 + nu)(1 - 2 nu)). Returns float64 [scene_count, scene_tet_count] in ``head.tets`` order.

        Raises:
            SolverError: the model was not finalized with requires_grad (no gradients).
        """
        if not self.requires_grad or self.tet_mu.grad is None:
            raise SolverError("youngs_modulus_grad needs a model finalized with requires_grad=True and a "
                              "wp.Tape backward pass through SolverVolumetric")
        nu = self.poisson_ratio
        g = (self.tet_mu.grad.numpy().astype(np.float64) / (2.0 * (1.0 + nu))
             + self.tet_lambda.grad.numpy().astype(np.float64) * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)))
        out = np.zeros((self.scene_count, self.scene_tet_count))
        out[self.tet_scene, self.tet_source] = g
        return out

    def state(self) -> "StateVolumetric":
        """A new state at rest with zero velocity."""
        return StateVolumetric(self)

    def control(self):
        """A new :class:`decafsim.sim.scene.Control` (hands parked, kinematic nodes at rest)."""
        from .control import Control

        return Control(self)

    def skin_positions(self, state, out=None):
        """Skin vertices [m] of every scene from the nodes: numpy float32 [skin_count, 3].

        With ``out`` (a vec3 wp.array [skin_count] on the model's device) the positions are
        written there by a kernel (capturable, no host copy) and ``out`` is returned; under a
        ``wp.Tape`` with ``out.requires_grad`` this launch is differentiable (a loss on the skin).
        """
        from ..kernels import xpbd_volumetric as kv

        dst = self._skin_buffer if out is None else out
        wp.launch(kv.embed_skin, dim=self.skin_count, device=self.device,
                  inputs=[self.skin_nodes, self.skin_weights, state.q], outputs=[dst])
        return dst if out is not None else dst.numpy()


class StateVolumetric:
    """q: node positions [m] vec3 [N]; qd: node velocities [m/s] vec3 [N]; contact: float
    [skin_count], 1 where a skin vertex touched a hand during the last step."""

    def __init__(self, model: ModelVolumetric):
        rg = model.requires_grad
        self.q = wp.clone(model.rest_q, requires_grad=rg)
        self.qd = wp.zeros(model.node_count, dtype=wp.vec3, device=model.device, requires_grad=rg)
        self.contact = wp.zeros(model.skin_count, dtype=float, device=model.device)

    def assign(self, other: "StateVolumetric"):
        """Copy q, qd and contact from ``other`` (no allocation)."""
        wp.copy(self.q, other.q)
        wp.copy(self.qd, other.qd)
        wp.copy(self.contact, other.contact)

