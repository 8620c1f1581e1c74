"""Volumetric episodes (``decafsim generate --volumetric``): the skull-backed tet head instead of the surface shell.

:class:`VolumetricEpisodeRunner` is an :class:`decafsim.data.episode.EpisodeRunner` whose solve is the
volumetric head of :mod:`decafsim.sim.volumetric`: the default head's tissue (the tet mesh shipped with
decafsim, :func:`decafsim.geometry.tetra.packaged_tissue`: 26,177 tets, 6,637 nodes, the skull nodes
kinematic, the pinned neck's tets too), replicated ``batch_size`` times in one
:class:`~decafsim.sim.volumetric.ModelVolumetric` and stepped by :class:`~decafsim.solvers.SolverVolumetric`
(one thread per scene on the CPU, AUTO's SEQUENTIAL; the Jacobi launches on CUDA; corotated tets).

Per episode:

- rest shape: the episode's skin (``Reference.head_canonical``) carried into the tissue by
  :class:`decafsim.sim.volumetric_rest.RestExtension` (skin nodes from the skin, the rest harmonic, untangled
  where the skin folds; the skin embedded again in the moved tets), written per scene by
  :func:`~decafsim.sim.volumetric_rest.set_volumetric_rest`; the episode's meta records its smallest tet volume
  ratio and untangling rounds (``volumetric_rest``);
- material: the default head's SSD map on the skin, each tet taking the stiffness of the skin vertex nearest its
  centroid, E log-linear between :data:`decafsim.sim.volumetric.DEFAULT_YOUNGS_MODULUS` (as
  ``VolumetricHead.from_surface``), the same in every scene as the surface path's map (carried by vertex
  correspondence);
- frames: the hand's capsules driven exactly as the surface path drives them (all frames uploaded once,
  device copies per frame, the solve in the head's canonical frame); after each frame the embedded skin
  (``ModelVolumetric.skin_positions``) is written into a frame slot on the device;
- labels and images: :meth:`EpisodeRunner.label` of the skin in the surface topology, ``head_canonical +
  (skin_t - skin_rest)``, so the rest head is exactly the reference and the episode files have the surface
  episode's schema.

Determinism: on the CPU each scene is one thread that reads and writes only its own nodes, so an episode is
bitwise the same alone or in any batch (tested); CUDA's Jacobi sums with atomics and is not bitwise reproducible.
"""

import numpy as np

from .episode import EpisodeRunner
from ..errors import SceneError

__all__ = ["VolumetricEpisodeRunner", "volumetric_head", "prepare_volumetric"]


def volumetric_head(head, stiffness):
    """The volumetric head of ``head`` (a :class:`decafsim.assets.head.HeadAsset`) with the SSD ``stiffness``
    (:class:`decafsim.stiffness.StiffnessMap` of its skin) -> (VolumetricHead, TissueMesh).

    The default head at ``VolumetricHead.from_surface``'s default options takes the shipped tet mesh (any other
    goes through fTetWild, cached); the material is ``from_surface``'s, computed without SciPy (the nearest skin
    vertex of each tet centroid by brute force), so it runs where only warp and numpy are installed.
    """
    from ..sim.volumetric import VolumetricHead, _skin_stiffness, _tissue_cached
    from ..sim.volumetric_rest import nearest_points

    tissue = _tissue_cached(head.V, head.F, head.skull_V, head.skull_F, edge_length=0.010, epsilon=3.0e-3,
                            optimize=True, cache=True)
    V = np.asarray(head.V, np.float64)
    s = _skin_stiffness(stiffness, len(V), head.F)
    nearest = nearest_points(tissue.nodes.astype(np.float64)[tissue.tets].mean(axis=1), V, k=1)[:, 0]
    kin = tissue.skull_nodes.astype(bool).copy()
    kin[tissue.tets[tissue.skin_tet[np.asarray(head.regions["neck"]).astype(bool)]].reshape(-1)] = True
    vhead = VolumetricHead.from_tets(tissue.nodes, tissue.tets, kinematic=kin, skin_V=V, skin_F=head.F,
                                     skin_tet=tissue.skin_tet, skin_weights=tissue.skin_weights, tet_stiffness=s[nearest],
                                     quality=tissue.quality)
    return vhead, tissue


def prepare_volumetric(head=None) -> None:
    """Build (or find) the cached operators of the volumetric rest shapes of ``head`` (default: the default head)
    once, before worker processes start, so they do not all compute them at once (~5 s each on 2 cores)."""
    from ..assets import default_head
    from ..sim.volumetric_rest import RestExtension

    h = head if head is not None else default_head()
    vhead, tissue = volumetric_head(h, None)  # the material does not enter the operators
    RestExtension(vhead, tissue.skull_nodes, pinned_skin=h.regions["neck"])


class VolumetricEpisodeRunner(EpisodeRunner):
    """:class:`~decafsim.data.episode.EpisodeRunner` with the volumetric head (module docstring); same arguments.

    ``config.substeps`` / ``iterations`` / ``damping`` go to SolverVolumetric; ``track_scale`` does not apply (the
    skull holds the tissue). ``head`` must carry a skull (``skull_V``, ``skull_F``) and regions; heads other than
    the default one are tetrahedralised by fTetWild (pytetwild) on first use.
    """

    def _build_scene(self):
        from ..sim.volumetric import VolumetricBuilder
        from ..sim.volumetric_rest import RestExtension
        from ..solvers import SolverVolumetric

        c = self.config
        self.volumetric_head, tissue = volumetric_head(self.head, self.stiffness)
        self.extension = RestExtension(self.volumetric_head, tissue.skull_nodes, pinned_skin=self.head.regions["neck"])
        builder = VolumetricBuilder()
        builder.add_head(self.volumetric_head)
        builder.add_hand(capsule_count=self.hand.capsule_count, smooth=self.hand.sdf_smooth)
        if self.batch_size > 1:
            builder.replicate(self.batch_size)
        self.model = builder.finalize(device=self.device)
        # on CUDA BLOCK (a block per scene, block barriers), never the whole-grid persistent kernel AUTO takes for
        # one head: generation workers share the GPU, and grid-barrier kernels of several processes can each hold
        # SMs the others' blocks wait for
        schedule = "block" if self.model.device.is_cuda else "auto"
        self.solver = SolverVolumetric(self.model, substeps=c.substeps, iterations=c.iterations, damping=c.damping,
                                       schedule=schedule)
        self._rest = []  # RestShape of each episode of the last simulate()

    def rest_shapes(self, refs) -> list:
        """The volumetric rest shape of each reference (:meth:`RestExtension.rest` of its ``head_canonical``).

        Raises:
            SceneError: an episode whose skin inverts a tet even after the untangling (one line, naming it).
        """
        return [self.extension.rest(r.head_canonical, name=f"episode {r.params.index}") for r in refs]

    def simulate(self, refs) -> np.ndarray:
        """Volumetric solve of up to ``batch_size`` references in one ModelVolumetric.

        Returns:
            deformed skins in each episode's canonical head frame [m], float32 [len(refs), T, Vh, 3]:
            ``head_canonical + (embedded skin at frame t - embedded skin at rest)``.
        """
        import warp as wp

        from ..sim.volumetric_rest import set_volumetric_rest
        from .episode import hand_ends, set_frame_hand

        B, m = self.batch_size, self.model
        padded, T = self._padded(refs)
        rest = self.rest_shapes(refs)
        set_volumetric_rest(m, rest + [rest[0]] * (B - len(refs)))
        self._rest = rest
        state_in, state_out = m.state(), m.state()
        control = m.control()
        hand, ends = self._hand_frames(padded), hand_ends(control)
        skin = wp.empty((T + 1, m.skin_count), dtype=wp.vec3, device=m.device)  # frame slots, then the rest skin
        m.skin_positions(state_in, out=skin[T])
        dt = 1.0 / self.config.fps
        for f in range(T):
            set_frame_hand(ends, hand, f)
            self.solver.step(state_in, state_out, control, dt)
            state_in, state_out = state_out, state_in
            m.skin_positions(state_in, out=skin[f])
        S = m.scene_skin_count
        out = skin.numpy().reshape(T + 1, B, S, 3)[:, : len(refs)]
        moved = out[:T] - out[T][None]  # exactly 0 where the nodes did not move
        canonical = np.stack([r.head_canonical for r in refs]).astype(np.float32)
        deformed = canonical[:, None] + moved.transpose(1, 0, 2, 3)
        if not np.isfinite(deformed).all():
            raise SceneError("VolumetricEpisodeRunner.simulate: non-finite skin positions")
        return np.ascontiguousarray(deformed)

    def _solve_meta(self, k: int):
        return {"volumetric_rest": self._rest[k].summary()} if k < len(self._rest) else None
