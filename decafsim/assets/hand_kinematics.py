"""Batched, differentiable hand posing on the device: FK, LBS, keypoints and SDF capsules.

``HandKinematics(model, batch_size=B)`` owns device copies of a
:class:`~decafsim.assets.hand.HandModel` and every buffer; :meth:`HandKinematics.update`
launches five kernels of :mod:`decafsim.kernels.hand_fk` and allocates nothing, so it can
be recorded by ``wp.Tape`` (``requires_grad=True``) or captured in a CUDA graph.

Outputs are flat and contiguous per hand (hand ``b`` owns ``[b*n, (b+1)*n)`` of
``vertices`` and ``[b*C, (b+1)*C)`` of the capsules), exactly what
``hand_sdf(p, capsule_a, capsule_b, capsule_radius, start=b*C, count=C, smooth)`` reads.
"""

import numpy as np
import warp as wp

from ..errors import ShapeError
from ..kernels import hand_fk
from .hand import KEYPOINT_SOURCE, HandModel

__all__ = ["HandKinematics"]


class HandKinematics:
    """Device evaluation of a hand model for ``batch_size`` hands.

    Args:
        model: the hand (embedded or MANO).
        batch_size: number of hands B evaluated per :meth:`update`.
        device: Warp device (default: Warp's current device).
        requires_grad: allocate gradients so ``wp.Tape`` can differentiate the outputs
            with respect to ``pose``, ``shape``, ``rotation`` and ``translation``.
        keypoints_only: :meth:`update` evaluates only what ``joints`` needs: FK and the fingertip vertices (the
            keypoints' skin tips); the other vertices and the capsules are not written (inverse kinematics on
            keypoints: 5 of the embedded hand's 1,500 vertices skinned).

    Attributes (inputs, write them before :meth:`update`; :meth:`set_parameters` helps):
        pose: float32 [B, 45] axis-angle [rad]. shape: float32 [B, shape_count].
        rotation: vec3 [B] axis-angle [rad] about the wrist. translation: vec3 [B] [m].

    Attributes (outputs):
        vertices: vec3 [B * vertex_count] [m]. joints: vec3 [B * 21] MediaPipe keypoints [m].
        capsule_a, capsule_b: vec3 [B * capsule_count] [m]. capsule_radius: vec2 [B * capsule_count] [m].
        joint_position: vec3 [B * 16] MANO joints [m]. joint_rotation: mat33 [B * 16] world rotations.
        capsule_count, vertex_count, sdf_smooth (the model's soft-minimum width [m]).
    """

    def __init__(self, model: HandModel, *, batch_size: int = 1, device=None, requires_grad: bool = False,
                 keypoints_only: bool = False):
        if int(batch_size) < 1:
            raise ShapeError(f"HandKinematics: batch_size is {batch_size}, expected >= 1.")
        self.model = model
        self.batch_size = B = int(batch_size)
        self.device = wp.get_device(device)
        self.vertex_count = n = model.vertex_count
        self.capsule_count = C = model.capsule_count
        self.shape_count = S = model.shape_count
        self.sdf_smooth = float(model.sdf_smooth)
        self.keypoints_only = bool(keypoints_only)
        d = self.device
        g = bool(requires_grad)

        def arr(x, dtype):
            return wp.array(np.ascontiguousarray(x), dtype=dtype, device=d)

        # model (static)
        self._joints_rest = arr(model.joints_rest, wp.vec3)
        self._joint_shapedirs = arr(np.transpose(model.joint_shapedirs, (0, 2, 1)), wp.vec3)
        self._joint_chain = arr(model.joint_chain, wp.int32)
        self._v_template = arr(model.v_template, wp.vec3)
        self._shapedirs = arr(np.transpose(model.shapedirs, (0, 2, 1)), wp.vec3)
        if model.posedirs is not None:
            self._posedirs = arr(np.transpose(model.posedirs, (0, 2, 1)), wp.vec3)
            self._posedir_count = model.posedirs.shape[2]
        else:
            self._posedirs = wp.zeros((1, 1), dtype=wp.vec3, device=d)
            self._posedir_count = 0
        self._weights = arr(model.weights, wp.float32)
        self._keypoint_source = arr(KEYPOINT_SOURCE, wp.int32)
        self._tip_vertex_ids = arr(model.tip_vertex_ids, wp.int32)
        self._pairs = arr(model.capsule_joint_pairs, wp.int32)
        self._radius = arr(model.capsule_radius, wp.vec2)
        self._radius_dirs = arr(np.transpose(model.capsule_radius_shapedirs, (0, 2, 1)), wp.vec2)
        if S == 0:
            self._joint_shapedirs = wp.zeros((16, 1), dtype=wp.vec3, device=d)
            self._shapedirs = wp.zeros((n, 1), dtype=wp.vec3, device=d)
            self._radius_dirs = wp.zeros((C, 1), dtype=wp.vec2, device=d)

        # inputs
        self.pose = wp.zeros((B, 45), dtype=wp.float32, device=d, requires_grad=g)
        self.shape = wp.zeros((B, max(S, 1)), dtype=wp.float32, device=d, requires_grad=g)
        self.rotation = wp.zeros(B, dtype=wp.vec3, device=d, requires_grad=g)
        self.translation = wp.zeros(B, dtype=wp.vec3, device=d, requires_grad=g)
        # outputs / intermediates
        self.joints_shaped = wp.zeros(B * 16, dtype=wp.vec3, device=d, requires_grad=g)
        self.joint_rotation = wp.zeros(B * 16, dtype=wp.mat33, device=d, requires_grad=g)
        self.joint_local_rotation = wp.zeros(B * 16, dtype=wp.mat33, device=d, requires_grad=g)
        self.joint_position = wp.zeros(B * 16, dtype=wp.vec3, device=d, requires_grad=g)
        self.skin_translation = wp.zeros(B * 16, dtype=wp.vec3, device=d, requires_grad=g)
        self.vertices = wp.zeros(B * n, dtype=wp.vec3, device=d, requires_grad=g)
        self.joints = wp.zeros(B * 21, dtype=wp.vec3, device=d, requires_grad=g)
        self.capsule_a = wp.zeros(B * C, dtype=wp.vec3, device=d, requires_grad=g)
        self.capsule_b = wp.zeros(B * C, dtype=wp.vec3, device=d, requires_grad=g)
        self.capsule_radius = wp.zeros(B * C, dtype=wp.vec2, device=d, requires_grad=g)

    def set_parameters(self, pose=None, shape=None, rotation=None, translation=None):
        """Copy host parameters into the input arrays (None leaves an input unchanged).

        Args:
            pose: [B, 45] or [45] (broadcast to every hand) [rad].
            shape: [B, <= shape_count] or [<= shape_count] (zero-padded).
            rotation, translation: [B, 3] or [3] ([rad], [m]).

        Raises:
            ShapeError: a parameter has the wrong size or non-finite values.
        """
        B = self.batch_size
        S = self.shape.shape[1]

        def fit(name, x, width, pad=False):
            a = np.asarray(x, np.float32)
            a = np.broadcast_to(a, (B,) + a.shape) if a.ndim == 1 else a
            if a.ndim != 2 or a.shape[0] != B or (a.shape[1] > width if pad else a.shape[1] != width):
                raise ShapeError(f"HandKinematics.set_parameters: {name} has shape {list(np.shape(x))}, expected "
                                 f"[{B}, {width}] or [{width}]" + (" (at most)" if pad else ""))
            if not np.isfinite(a).all():
                raise ShapeError(f"HandKinematics.set_parameters: {name} holds non-finite values.")
            if pad:
                a = np.concatenate([a, np.zeros((B, width - a.shape[1]), np.float32)], axis=1)
            return np.ascontiguousarray(a)

        if pose is not None:
            self.pose.assign(fit("pose", pose, 45))
        if shape is not None:
            self.shape.assign(fit("shape", shape, S, pad=True))
        if rotation is not None:
            self.rotation.assign(fit("rotation", rotation, 3))
        if translation is not None:
            self.translation.assign(fit("translation", translation, 3))

    def update(self):
        """Evaluate shape, FK, skinning, keypoints and capsules for every hand (no allocation); with
        ``keypoints_only`` the skinning of the fingertip vertices alone and no capsules."""
        B, n, C, d = self.batch_size, self.vertex_count, self.capsule_count, self.device
        S = self.shape_count
        wp.launch(hand_fk.hand_shape_joints, B * 16, device=d,
                  inputs=[self._joints_rest, self._joint_shapedirs, 16, S, self.shape],
                  outputs=[self.joints_shaped])
        wp.launch(hand_fk.hand_forward_kinematics, B * 16, device=d,
                  inputs=[self._joint_chain, 16, self.joints_shaped, self.pose, self.rotation, self.translation],
                  outputs=[self.joint_rotation, self.joint_local_rotation, self.joint_position, self.skin_translation])
        if self.keypoints_only:
            wp.launch(hand_fk.hand_skin_tips, B * self._tip_vertex_ids.shape[0], device=d,
                      inputs=[self._v_template, self._shapedirs, self._posedirs, self._weights, self._tip_vertex_ids,
                              n, 16, S, self._posedir_count, self.shape, self.joint_rotation, self.joint_local_rotation,
                              self.skin_translation],
                      outputs=[self.vertices])
        else:
            wp.launch(hand_fk.hand_skin_vertices, B * n, device=d,
                      inputs=[self._v_template, self._shapedirs, self._posedirs, self._weights, n, 16, S,
                              self._posedir_count, self.shape, self.joint_rotation, self.joint_local_rotation,
                              self.skin_translation],
                      outputs=[self.vertices])
        wp.launch(hand_fk.hand_keypoints, B * 21, device=d,
                  inputs=[self._keypoint_source, self._tip_vertex_ids, 16, n, self.joint_position, self.vertices],
                  outputs=[self.joints])
        if not self.keypoints_only:
            wp.launch(hand_fk.hand_capsules, B * C, device=d,
                      inputs=[self._pairs, self._radius, self._radius_dirs, C, S, self.shape, self.joints],
                      outputs=[self.capsule_a, self.capsule_b, self.capsule_radius])

    def numpy(self, b: int = 0):
        """Hand ``b``'s outputs as a :class:`~decafsim.assets.hand.HandPose` (host copy, float32)."""
        from .hand import HandPose

        n, C = self.vertex_count, self.capsule_count
        return HandPose(
            vertices=self.vertices.numpy()[b * n:(b + 1) * n],
            joints=self.joints.numpy()[b * 21:(b + 1) * 21],
            capsule_a=self.capsule_a.numpy()[b * C:(b + 1) * C],
            capsule_b=self.capsule_b.numpy()[b * C:(b + 1) * C],
            capsule_radius=self.capsule_radius.numpy()[b * C:(b + 1) * C],
        )
