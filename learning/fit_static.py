"""The capture fit's deformation from the quasi-static solve (``FitConfig(deformation="static")``): after the
optimisation, the fitted head (F(Phi_f) per frame) pressed by the fitted hand (its capsules per frame) is solved
to its equilibrium frame by frame (:func:`decafsim.data.equilibria.frame_equilibria`: SSD stiffness, the neck
pinned, skull-backing tracking and the hand's friction, as the generator's scenes), and that equilibrium replaces
the refined p: the deformation is the material's answer to the fitted motion, with no substep count and no
L_regDef weighting in it. Eq. 10-11 still shape the fitted poses during the optimisation."""

import dataclasses

import numpy as np
import torch

from decafsim.errors import ShapeError

from .fitting_terms import axis_angle_to_matrix_torch

__all__ = ["check_head", "static_deformation"]


def check_head(asset):
    """Raise :class:`ShapeError` unless ``asset`` has a skull (SSD stiffness) and a neck region (the pins)."""
    if not hasattr(asset, "skull_V") or "neck" not in getattr(asset, "regions", {}):
        raise ShapeError("fit deformation 'static' needs a head asset with a skull and a neck region "
                         "(decafsim.assets.default_head()), to solve the tissue with SSD stiffness and pinned neck")


def _capsules(hand_model, params):
    """The fitted hand's capsules per frame, world [m]: (a [T, C, 3], b [T, C, 3], radius [T, C, 2])."""
    from decafsim.assets.hand_kinematics import HandKinematics

    T = params.frame_count
    kin = HandKinematics(hand_model, batch_size=T, device="cpu")
    kin.set_parameters(pose=params.hand_pose, shape=params.hand_shape, rotation=params.hand_rotation,
                       translation=params.hand_translation)
    kin.update()
    C = kin.capsule_count
    return (kin.capsule_a.numpy().reshape(T, C, 3), kin.capsule_b.numpy().reshape(T, C, 3),
            kin.capsule_radius.numpy().reshape(T, C, 2))


def static_deformation(result, asset, hand_model, *, friction=0.5, stiffness=None, progress=False):
    """``result`` (a :class:`~decafsim.learning.fitting.FitResult`) with p and the deformed head replaced by each
    frame's quasi-static equilibrium under the fitted hand: head_vertices = x_f, p_f = R_f^T (x_f - F(Phi_f)).
    ``history``, ``final`` and ``collision_count`` stay the optimisation's (before the replacement).

    Args:
        asset: the fit's head, a :class:`decafsim.assets.head.HeadAsset` (its skull gives the SSD stiffness, its
            neck region the pins). hand_model: the fit's hand. friction: the hand's Coulomb coefficient.
        stiffness: the head's SSD map when the caller has it (None: computed from the asset).

    Raises:
        ShapeError: a head without a skull or a neck region (no stiffness map or pins to solve with).
    """
    from decafsim.data.equilibria import frame_equilibria
    from decafsim.sim.simulation import skull_backing_weights
    from decafsim.stiffness import ssd_stiffness

    check_head(asset)
    smap = stiffness if stiffness is not None else ssd_stiffness(asset.V, asset.F, asset.skull_V, asset.skull_F,
                                                                 device="cpu")
    a, b, r = _capsules(hand_model, result.params)
    rest = np.asarray(result.head_rest, np.float64)
    eq = frame_equilibria(rest, result.head_faces, a, b, r, stiffness=smap, pinned=asset.regions["neck"],
                          track_weight=skull_backing_weights(smap), hand_smooth=hand_model.sdf_smooth,
                          friction=friction, progress=progress)
    R = axis_angle_to_matrix_torch(torch.from_numpy(np.asarray(result.params.head_rotation, np.float64))).numpy()
    p = np.einsum("tji,tvj->tvi", R, eq.displacement.astype(np.float64))  # R^T (x - F(Phi))
    params = dataclasses.replace(result.params, displacement=p)
    return dataclasses.replace(result, params=params, head_vertices=eq.positions.astype(np.float32))
