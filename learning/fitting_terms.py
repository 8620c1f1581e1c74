"""Pieces of the global fitting (paper Sec. 3.3): the head model in torch and the Warp <-> torch bridges.

- :class:`TorchHeadModel`: :class:`decafsim.assets.head_model.HeadModel` (linear blendshapes + LBS)
  written in torch, batched over frames, float64 (equal to the NumPy model to float32 rounding).
- :class:`HandFK`: ``torch.autograd.Function`` around :class:`decafsim.assets.hand_kinematics.HandKinematics`
  (Warp FK + LBS recorded on a ``wp.Tape``; the backward runs ``tape.backward``).
- :class:`GeometryTerms`: owns the Warp buffers, the per-frame head meshes and the contact sets, and
  evaluates Eq. 9 (touch), Eq. 10 (collision) and Eq. 11 (regDef) with :mod:`decafsim.kernels.fitting`;
  :meth:`GeometryTerms.apply` is the autograd entry point (a ``torch.autograd.Function`` whose
  backward runs ``tape.backward``).
- :func:`fit_metrics` (errors of a fit); the start from the keypoints alone is :mod:`.fit_init`.

Tensors cross the boundary as float32 copies into torch views of the Warp buffers (``wp.to_torch``, the same
memory), on the CPU or a CUDA device; on CUDA the caller runs Warp on torch's stream
(:func:`decafsim.learning.fitting.fit_sequence` does), so the copies and the launches stay in order. Buffers are
allocated once per fit; one evaluation records one tape, and its backward must run before the next evaluation
(what one optimiser step does).
"""

import numpy as np
import torch
import warp as wp

from decafsim.errors import DecafsimError, ShapeError
from decafsim.kernels import fitting as kf

__all__ = ["TorchHeadModel", "axis_angle_to_matrix_torch", "project_points", "HandFK", "GeometryTerms",
           "TemporalSmoothness", "TERM_SLOTS", "fit_metrics"]

#: Slots of the loss array :class:`GeometryTerms` returns.
TERM_SLOTS = ("touch_face_to_hand", "touch_hand_to_face", "collision", "regdef_edge", "regdef_bend",
              "regdef_displacement")


def axis_angle_to_matrix_torch(r):
    """Rodrigues' formula, axis-angle [..., 3] [rad] -> rotation matrices [..., 3, 3] (differentiable at 0)."""
    t2 = (r * r).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = t2s.sqrt()
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(ts) / ts)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(ts)) / t2s)
    zero = torch.zeros_like(r[..., 0])
    K = torch.stack([zero, -r[..., 2], r[..., 1], r[..., 2], zero, -r[..., 0], -r[..., 1], r[..., 0], zero],
                    dim=-1).reshape(r.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


def project_points(points, K, world_to_camera):
    """OpenCV pinhole projection (docs/dataset.md): points [T, N, 3] world [m] -> ((u, v) [T, N, 2] px, z [T, N] m).

    K [T, 3, 3], world_to_camera [T, 4, 4] (camera point = R X + t).
    """
    R = world_to_camera[:, :3, :3]
    t = world_to_camera[:, :3, 3]
    xc = points @ R.transpose(1, 2) + t[:, None, :]
    uvw = xc @ K.transpose(1, 2)
    return uvw[..., :2] / uvw[..., 2:3], xc[..., 2]


class _QuadraticForm(torch.autograd.Function):
    """0.5 x^T Q x summed over the columns of x [T, N] for a symmetric Q [T, T]; the backward is the cached Q x."""

    @staticmethod
    def forward(ctx, x, Q):
        y = Q @ x
        ctx.save_for_backward(y)
        return 0.5 * (x * y).sum()

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return grad * y, None


class TemporalSmoothness:
    """The velocity and acceleration terms of Eq. 7 for T frames of N points, as one quadratic form.

    ``smoothness(x)`` for x [T, N, 3] [m] = ``velocity_weight`` mean_t sum |x_t+1 - x_t|^2 + ``acceleration_weight``
    mean_t sum |x_t+1 - 2 x_t + x_t-1|^2 [m^2] (a term with fewer than 2 / 3 frames is 0), computed as 0.5 x^T Q x
    with the banded Q = 2 (w_v / (T-1) D1^T D1 + w_a / (T-2) D2^T D2) (D1, D2 the difference operators along
    the frames): one [T, T] x [T, 3N] product forward, its cached result as the gradient (the slices of the
    direct form cost a zero-filled full-size gradient each).
    """

    def __init__(self, frame_count: int, velocity_weight: float, acceleration_weight: float, dtype=torch.float64,
                 device=None, sequences: int = 1):
        T = int(frame_count)
        self.sequences = int(sequences)  # x holds this many sequences of T frames, one after the other
        Q = np.zeros((T, T))
        for order, weight in ((1, float(velocity_weight)), (2, float(acceleration_weight))):
            if T > order and weight != 0.0:
                D = np.diff(np.eye(T), n=order, axis=0)  # [T - order, T]
                Q += 2.0 * weight / (T - order) * (D.T @ D)
        self.Q = torch.tensor(Q, dtype=dtype, device=device)
        self.active = bool(np.any(Q))

    def __call__(self, x):
        if not self.active:
            return x.new_zeros(())
        if self.sequences > 1:  # the sum over the sequences, each its own quadratic form (Q broadcast over them)
            return _QuadraticForm.apply(x.reshape(self.sequences, x.shape[0] // self.sequences, -1), self.Q.to(x))
        return _QuadraticForm.apply(x.reshape(x.shape[0], -1), self.Q.to(x))


class TorchHeadModel:
    """The decafsim head model's forward pass in torch, batched over T frames (float64, or ``dtype``; on ``device``).

    ``vertices(shape [S'], expression [T, E'], jaw [T, 3], rotation [T, 3], translation [T, 3])`` ->
    [T, V, 3] [m], the same as ``HeadModel.__call__`` per frame (S' <= shape_count, E' <=
    expression_count coefficients; the rest are zero); ``channels_first=True`` gives the same
    vertices as [T, 3, V] (contiguous; what the fit works in). ``shaped`` gives the rest mesh and
    joints before posing.

    The vertices are computed coordinate-major ([T, 3, V]): blendshapes as one [T, K] x [K, 3V]
    product each, linear blend skinning sum_j w_vj (R_j v + t_j) as one [3, 3] x [3, V] product per
    joint and frame. Products with a trailing dimension of 3 ([V, 3] x [3, 3]) run ~10x slower in
    torch on a CPU, and the per-vertex blended matrices of the textbook form cost [T, V, 3, 3].
    """

    def __init__(self, model, dtype=torch.float64, device=None):
        self.dtype = dtype
        self.model = model
        V = model.vertex_count
        as_t = lambda a: torch.tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
        self.template = as_t(model.v_template)
        self.shapedirs = as_t(model.shapedirs)
        self.exprdirs = as_t(model.exprdirs)
        self.joints = as_t(model.joints)
        self.weights = as_t(model.weights)
        self.wsum = self.weights.sum(0).clamp_min(1e-12)
        self.parents = [int(p) for p in model.parents]
        self.jaw_joint = int(model.jaw_joint)
        self.vertex_count = V
        # coordinate-major blendshapes [3V, K], and the joint regressor applied to them [3J, K]
        self._template_cm = self.template.T.contiguous()  # [3, V]
        self._shape_matrix = self.shapedirs.permute(1, 0, 2).reshape(3 * V, -1)
        self._expr_matrix = self.exprdirs.permute(1, 0, 2).reshape(3 * V, -1)
        regress = lambda d: torch.einsum("vj,vck->jck", self.weights, d) / self.wsum[:, None, None]  # noqa: E731
        self._shape_joints = regress(self.shapedirs).reshape(-1, self.shapedirs.shape[2])
        self._expr_joints = regress(self.exprdirs).reshape(-1, self.exprdirs.shape[2])
        self._skin_weights = self.weights.T.contiguous()  # [J, V]

    def _blend(self, shape, expression):
        """Coordinate-major rest vertices [T, 3, V] and joints [T, J, 3] from shape and expression."""
        V, J, T = self.vertex_count, len(self.parents), expression.shape[0]
        dv = self._template_cm.reshape(1, 3 * V)
        dj = self.joints.reshape(1, 3 * J)
        if shape is not None and shape.numel():
            if shape.shape[-1] > self.shapedirs.shape[2]:
                raise ShapeError(f"TorchHeadModel: {shape.shape[-1]} shape coefficients, the model has {self.shapedirs.shape[2]}")
            k = shape.shape[-1]
            if shape.dim() == 2:  # one shape per frame [T, S'] (several sequences in one fit)
                dv = dv + shape @ self._shape_matrix[:, :k].T
                dj = dj + shape @ self._shape_joints[:, :k].T
            else:
                dv = dv + (self._shape_matrix[:, :k] @ shape)[None]
                dj = dj + (self._shape_joints[:, :k] @ shape)[None]
        if expression.shape[-1]:
            if expression.shape[-1] > self.exprdirs.shape[2]:
                raise ShapeError(f"TorchHeadModel: {expression.shape[-1]} expression coefficients, the model has "
                                 f"{self.exprdirs.shape[2]}")
            k = expression.shape[-1]
            dv = torch.addmm(dv, expression, self._expr_matrix[:, :k].T)
            dj = torch.addmm(dj, expression, self._expr_joints[:, :k].T)
        return dv.reshape(-1, 3, V).expand(T, 3, V), dj.reshape(-1, J, 3).expand(T, J, 3)

    def shaped(self, shape, expression):
        """Blendshaped rest vertices [T, V, 3] and their joints [T, J, 3] (before posing)."""
        v, joints = self._blend(None if shape is None else shape.to(self.dtype), expression.to(self.dtype))
        return v.transpose(1, 2), joints

    def vertices(self, shape, expression, jaw, rotation, translation, *, channels_first: bool = False):
        """Posed vertices [T, V, 3] [m] ([T, 3, V] with ``channels_first``); arguments as the class docstring."""
        shape, expression, jaw, rotation, translation = (None if x is None else x.to(self.dtype) for x in (
            shape, expression, jaw, rotation, translation))
        v, joints = self._blend(shape, expression)
        T, J = expression.shape[0], len(self.parents)
        Rg, tg = [], []
        for j in range(J):
            p = self.parents[j]
            off = joints[:, j] - (joints[:, p] if p >= 0 else 0.0)
            Rl = (axis_angle_to_matrix_torch(rotation) if j == 0 else
                  axis_angle_to_matrix_torch(jaw) if j == self.jaw_joint else None)  # None: the identity
            if p < 0:
                Rg.append(Rl if Rl is not None else torch.eye(3, dtype=v.dtype, device=v.device).expand(T, 3, 3))
                tg.append(off)
            else:
                Rg.append(Rg[p] @ Rl if Rl is not None else Rg[p])
                tg.append(tg[p] + (Rg[p] @ off[..., None])[..., 0])
        out = translation[:, :, None]
        for j in range(J):  # G_j x = R_j (x - J_j) + t_j (the rest pose removed)
            tj = tg[j] - (Rg[j] @ joints[:, j, :, None])[..., 0]
            posed = torch.baddbmm(tj[:, :, None].expand(T, 3, self.vertex_count), Rg[j], v)
            out = torch.addcmul(out, posed, self._skin_weights[j])
        return out if channels_first else out.transpose(1, 2)


class HandFK(torch.autograd.Function):
    """Hand vertices and keypoints from MANO-layout parameters by :class:`~decafsim.assets.hand_kinematics.HandKinematics`.

    ``HandFK.apply(kin, pose [T, 45], shape [T, S' <= S], rotation [T, 3], translation [T, 3])`` ->
    (vertices [T, Vh, 3], keypoints [T, 21, 3]) [m], float32 tensors; ``kin`` is a HandKinematics
    built with ``batch_size=T, requires_grad=True`` on the tensors' device. Forward records ``kin.update()`` on a
    tape; backward seeds ``kin.vertices.grad`` / ``kin.joints.grad`` and runs ``tape.backward``.
    """

    @staticmethod
    def forward(ctx, kin, pose, shape, rotation, translation):
        T = kin.batch_size
        if shape.shape[1] > kin.shape_count:
            raise ShapeError(f"HandFK: {shape.shape[1]} shape coefficients, the hand model has {kin.shape_count}")
        _view(kin.pose).copy_(pose.detach())
        beta = _view(kin.shape)
        beta.zero_()
        beta[:, : shape.shape[1]] = shape.detach()
        _view(kin.rotation).copy_(rotation.detach())
        _view(kin.translation).copy_(translation.detach())
        tape = wp.Tape()
        with tape:
            kin.update()
        ctx.kin, ctx.tape, ctx.shape_width = kin, tape, shape.shape[1]
        kin._fit_generation = getattr(kin, "_fit_generation", 0) + 1
        ctx.generation = kin._fit_generation
        return _view(kin.vertices).view(T, kin.vertex_count, 3).clone(), _view(kin.joints).view(T, 21, 3).clone()

    @staticmethod
    def backward(ctx, grad_vertices, grad_joints):
        kin, tape = ctx.kin, ctx.tape
        if ctx.generation != kin._fit_generation:
            raise DecafsimError("HandFK.backward: the hand was evaluated again before this backward; run backward "
                                "once per forward (one optimiser step)")
        tape.zero()
        for a, g in ((kin.vertices, grad_vertices), (kin.joints, grad_joints)):
            if g is None:
                a.grad.zero_()
            else:
                _view(a.grad).copy_(g.reshape(-1, 3))
        tape.backward()
        g = lambda a: _view(a.grad).clone()  # noqa: E731
        gshape = g(kin.shape)[:, : ctx.shape_width]
        out = (None, g(kin.pose), gshape, g(kin.rotation), g(kin.translation))
        tape.reset()
        return out


def _view(a):
    """A torch view of a Warp array (the same memory, no autograd link)."""
    return wp.to_torch(a, requires_grad=False)


class _GeometryFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, geom, head, regdef_head, regdef_rest, displacement, hand):
        loss = geom._forward(head, regdef_head, regdef_rest, displacement, hand, needs_grad=ctx.needs_input_grad[1:])
        ctx.geom, ctx.generation = geom, geom._generation
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        return (None,) + ctx.geom._backward(grad_loss, ctx.generation)


class GeometryTerms:
    """Warp evaluation of the geometric fitting terms (Eq. 9, 10, 11) for T frames.

    Args:
        frame_count: T.
        head_faces: int [F, 3]; head_vertex_count: V.
        hand_vertex_count: Vh.
        edges: int [E, 2] (:func:`decafsim.geometry.topology.unique_edges`); edge_stiffness: [E] (s_edge).
        bends: int [B, 4] (:func:`decafsim.geometry.topology.bend_quads`); bend_stiffness: [B] (s_bend).
        face_contact: bool [T, V] effective face contacts C_f (c_f > 0.5).
        hand_contact: bool [T, Vh] effective hand contacts C_h (c_h > 0.5).
        displacement0: p0 [T, V, 3] [m] (canonical head frame, DefConNet's estimate).
        leak_distance: collision search radius [m] (5 cm, DICE's clamp).
        winding_number: inside test of Eq. 10 by the generalised winding number (as the dataset's
            labels; ~150 ms per evaluation for 4 x 1500 hand vertices on this CPU) instead of the
            closest face's normal (default; a few ms, the same answer near a smooth surface).
        device: Warp device (the CPU, or the CUDA device of the fit's tensors).
        frame_weight: each frame's weight in the slots (None: 1 / frame_count, means over the frames; 1 / T for B
            sequences of T frames in one buffer: the sum of the sequences' means).

    :meth:`apply` (differentiable) returns the loss slots :data:`TERM_SLOTS`, each the mean over frames
    of its per-frame value: the two directed Chamfer sums of Eq. 9 [m^2] (frames where C_f or C_h
    is empty add 0), Eq. 10's penetration term [m^2], Eq. 11's edge [m^2], bending [rad^2] and
    displacement [m^2] terms. After a call, :attr:`penetration` holds the penetration depth [m] of
    every hand vertex [T, Vh] and :attr:`collision_count` the colliding vertices per frame.
    """

    def __init__(self, *, frame_count, head_faces, head_vertex_count, hand_vertex_count, edges, edge_stiffness,
                 bends, bend_stiffness, face_contact, hand_contact, displacement0, leak_distance=0.05, winding_number=False, device="cpu",
                 frame_weight=None):
        T, V, Vh = int(frame_count), int(head_vertex_count), int(hand_vertex_count)
        self.T, self.V, self.Vh = T, V, Vh
        d = self.device = wp.get_device(device)
        self.leak_distance = float(leak_distance)
        self.winding_number = bool(winding_number)
        edges = np.ascontiguousarray(edges, np.int32)
        bends = np.ascontiguousarray(bends, np.int32)
        if len(edge_stiffness) != len(edges) or len(bend_stiffness) != len(bends):
            raise ShapeError(f"GeometryTerms: {len(edge_stiffness)} edge stiffnesses for {len(edges)} edges, "
                             f"{len(bend_stiffness)} bend stiffnesses for {len(bends)} bends")
        face_contact = np.asarray(face_contact, bool)
        hand_contact = np.asarray(hand_contact, bool)
        if face_contact.shape != (T, V) or hand_contact.shape != (T, Vh):
            raise ShapeError(f"GeometryTerms: face_contact {face_contact.shape} / hand_contact {hand_contact.shape}, "
                             f"expected ({T}, {V}) / ({T}, {Vh})")
        self.frame_weight = 1.0 / T if frame_weight is None else float(frame_weight)
        self._edges = wp.array(edges, dtype=int, device=d)
        self._bends = wp.array(bends, dtype=int, device=d)
        self._s_edge = wp.array(np.asarray(edge_stiffness, np.float32), dtype=float, device=d)
        self._s_bend = wp.array(np.asarray(bend_stiffness, np.float32), dtype=float, device=d)
        self.edge_count, self.bend_count = len(edges), len(bends)

        g = dict(dtype=wp.vec3, device=d, requires_grad=True)
        self.head = wp.zeros(T * V, **g)
        self.displacement = wp.zeros(T * V, **g)
        self.hand = wp.zeros(T * Vh, **g)
        # Eq. 11 is fused (energy and analytic gradient in one kernel, off the tape): no Warp gradients here,
        # but one gradient buffer per slot (edge, bending) and per input (deformed, undeformed)
        self.regdef_head = wp.zeros(T * V, dtype=wp.vec3, device=d)
        self.head_rest = wp.zeros(T * V, dtype=wp.vec3, device=d)
        self._regdef_grad = {(slot, arg): wp.zeros(T * V, dtype=wp.vec3, device=d)
                             for slot in (3, 4) for arg in ("regdef_head", "regdef_rest")}
        # the inside test's cull: the head's extent along the 13 directions of a 26-DOP, per frame
        dirs = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1],
                         [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        self._cull_directions = wp.array(dirs, dtype=wp.vec3, device=d)
        self._cull_matrix = torch.from_numpy(dirs).to(wp.device_to_torch(d))  # [13, 3]
        self._head_lower = wp.zeros((T, len(dirs)), dtype=float, device=d)
        self._head_upper = wp.zeros((T, len(dirs)), dtype=float, device=d)
        # torch views of the Warp buffers (the same memory): inputs are copied in, gradients out, in one pass each
        self._view = {name: wp.to_torch(a, requires_grad=False) for name, a in (
            ("head", self.head), ("regdef_head", self.regdef_head), ("regdef_rest", self.head_rest),
            ("displacement", self.displacement), ("hand", self.hand), ("lower", self._head_lower),
            ("upper", self._head_upper))}
        self.displacement0 = wp.array(np.ascontiguousarray(np.asarray(displacement0, np.float32).reshape(-1, 3)),
                                      dtype=wp.vec3, device=d)
        if self.displacement0.shape[0] != T * V:
            raise ShapeError(f"GeometryTerms: displacement0 has {self.displacement0.shape[0]} rows, expected T*V = {T * V}")
        self.loss = wp.zeros(len(TERM_SLOTS), dtype=float, device=d, requires_grad=True)

        # contact sets (Eq. 9): face queries -> hand targets and hand queries -> face targets
        self._touch = []
        for q_mask, t_mask, q_n, t_n in ((face_contact, hand_contact, V, Vh), (hand_contact, face_contact, Vh, V)):
            q_idx, q_frame, q_w, t_idx, t_start, t_count = [], [], [], [], [], []
            for t in range(T):
                qi, ti = np.flatnonzero(q_mask[t]), np.flatnonzero(t_mask[t])
                t_start.append(len(t_idx))
                t_count.append(len(ti))
                t_idx.extend((ti + t * t_n).tolist())
                if len(qi) and len(ti):
                    q_idx.extend((qi + t * q_n).tolist())
                    q_frame.extend([t] * len(qi))
                    q_w.extend([self.frame_weight / len(qi)] * len(qi))
            n = len(q_idx)
            ia = lambda x: wp.array(np.asarray(x if len(x) else [0], np.int32), dtype=int, device=d)  # noqa: E731
            self._touch.append(dict(n=n, q_idx=ia(q_idx), q_frame=ia(q_frame), t_idx=ia(t_idx), t_start=ia(t_start),
                                    t_count=ia(t_count),
                                    q_w=wp.array(np.asarray(q_w if n else [0.0], np.float32), dtype=float, device=d),
                                    nearest=wp.full(max(n, 1), -1, dtype=int, device=d)))
        self.face_contact_count = face_contact.sum(1)
        self.hand_contact_count = hand_contact.sum(1)

        # collision (Eq. 10): one mesh per frame over its slice of the head buffer (no copy), built at the first
        # evaluation from the head it is given and refit at the next ones (a BVH built over the zero-filled buffer is
        # degenerate: on CUDA its bottom-up refit then walks one chain, 11.7 ms a refit of the default head on an H100
        # against 0.04 ms); the winding-number data only when that inside test is used (a refit ~10x dearer)
        self._indices = wp.array(np.ascontiguousarray(np.asarray(head_faces, np.int32).reshape(-1)), dtype=wp.int32,
                                 device=d)
        self._mesh_points = [self.head[t * V:(t + 1) * V] for t in range(T)]
        self._meshes = []
        self._mesh_ids = wp.zeros(T, dtype=wp.uint64, device=d)
        self._col_nearest = wp.full(T * Vh, -1, dtype=int, device=d)
        self._penetration = wp.zeros(T * Vh, dtype=float, device=d)
        self._tape = None
        self._generation = 0

    def apply(self, head, regdef_head, regdef_rest, displacement, hand):
        """Loss slots [len(TERM_SLOTS)] (float32 tensor), differentiable w.r.t. every input.

        Args:
            head: deformed head, world [m], [T, V, 3] (Eq. 9, 10).
            regdef_head, regdef_rest: the deformed and undeformed head Eq. 11 compares [T, V, 3] [m], in any
                frame per frame (lengths and angles are rigid invariants). :func:`fit_sequence` passes
                F(Phi_f) + R p and F(Phi_f) with Phi_f detached, so L_regDef regularises the update of p only.
            displacement: p [T, V, 3] [m] (canonical frame, compared with p0); hand: [T, Vh, 3] world [m].
        """
        return _GeometryFunction.apply(self, head, regdef_head, regdef_rest, displacement, hand)

    @property
    def penetration(self) -> np.ndarray:
        """Penetration depth [m] of each hand vertex at the last evaluation, [T, Vh] (0 outside)."""
        return self._penetration.numpy().reshape(self.T, self.Vh).copy()

    @property
    def collision_count(self) -> np.ndarray:
        """Hand vertices inside the head per frame at the last evaluation, int [T]."""
        return (self._col_nearest.numpy().reshape(self.T, self.Vh) >= 0).sum(1)

    def _assign(self, name, x, rows):
        if tuple(x.shape) != (self.T, rows, 3):
            raise ShapeError(f"GeometryTerms: {name} has shape {list(x.shape)}, expected [{self.T}, {rows}, 3]")
        self._view[name].view(self.T, rows, 3).copy_(x.detach())  # one pass, any strides and float dtype

    def _forward(self, head, regdef_head, regdef_rest, displacement, hand, needs_grad=(True,) * 5):
        d, T, V, Vh = self.device, self.T, self.V, self.Vh
        for name, x, rows in (("head", head, V), ("regdef_head", regdef_head, V), ("regdef_rest", regdef_rest, V),
                              ("displacement", displacement, V), ("hand", hand, Vh)):
            self._assign(name, x, rows)
        # the bounding volumes of the inside test's cull; [13, 3] x [3, V] per frame, reduced along V (contiguous)
        extent = self._cull_matrix @ self._view["head"].view(T, V, 3).transpose(1, 2)
        torch.amin(extent, -1, out=self._view["lower"])
        torch.amax(extent, -1, out=self._view["upper"])
        if not self._meshes:
            self._meshes = [wp.Mesh(points=p, indices=self._indices, support_winding_number=self.winding_number)
                            for p in self._mesh_points]
            self._mesh_ids.assign(np.array([m.id for m in self._meshes], np.uint64))
        else:
            for mesh in self._meshes:
                mesh.refit()
        # searches: piecewise-constant indices, not on the tape
        for k, (qp, tp) in enumerate(((self.head, self.hand), (self.hand, self.head))):
            s = self._touch[k]
            if s["n"]:
                wp.launch(kf.nearest_in_set, s["n"], device=d,
                          inputs=[s["q_idx"], s["q_frame"], s["t_idx"], s["t_start"], s["t_count"], qp, tp],
                          outputs=[s["nearest"]])
        wp.launch(kf.collision_detect, T * Vh, device=d,
                  inputs=[self._mesh_ids, V, Vh, self.leak_distance, int(self.winding_number), 2.0, 0.5,
                          self._cull_directions, self._head_lower, self._head_upper, self.head, self.hand],
                  outputs=[self._col_nearest, self._penetration])
        self.loss.zero_()
        w = self.frame_weight
        # Eq. 11, fused: energies into their slots, gradients (only those asked for) into the per-slot buffers
        want_head, want_rest = int(bool(needs_grad[1])), int(bool(needs_grad[2]))
        for slot, kernel, n, topo, stiff in ((3, kf.edge_length_energy, self.edge_count, self._edges, self._s_edge),
                                             (4, kf.dihedral_energy, self.bend_count, self._bends, self._s_bend)):
            gh, gr = self._regdef_grad[(slot, "regdef_head")], self._regdef_grad[(slot, "regdef_rest")]
            if want_head:
                gh.zero_()
            if want_rest:
                gr.zero_()
            wp.launch(kernel, T * n, device=d, inputs=[topo, stiff, n, V, w, slot, want_head, want_rest, self.regdef_head,
                                                     self.head_rest], outputs=[self.loss, gh, gr])
        tape = wp.Tape()
        with tape:
            for k, (qp, tp) in enumerate(((self.head, self.hand), (self.hand, self.head))):
                s = self._touch[k]
                if s["n"]:
                    wp.launch(kf.touch_chamfer, s["n"], device=d, inputs=[s["q_idx"], s["q_w"], k, qp, tp, s["nearest"]],
                              outputs=[self.loss])
            wp.launch(kf.collision_penalty, T * Vh, device=d, inputs=[w, 2, self.hand, self.head, self._col_nearest],
                      outputs=[self.loss])
            wp.launch(kf.displacement_energy, T * V, device=d, inputs=[w, 5, self.displacement, self.displacement0],
                      outputs=[self.loss])
        self._tape = tape
        self._generation += 1
        self._needs_grad = (want_head, want_rest)
        return wp.to_torch(self.loss, requires_grad=False).clone()

    def _backward(self, grad_loss, generation):
        if generation != self._generation or self._tape is None:
            raise DecafsimError("GeometryTerms.backward: the terms were evaluated again before this backward; run "
                                "backward once per evaluation (one optimiser step)")
        tape = self._tape
        tape.zero()
        wp.to_torch(self.loss.grad, requires_grad=False).copy_(grad_loss)
        tape.backward()
        T, V, Vh = self.T, self.V, self.Vh
        g = lambda a, n: wp.to_torch(a.grad, requires_grad=False).view(T, n, 3).clone()  # noqa: E731
        regdef = []
        for arg, wanted in zip(("regdef_head", "regdef_rest"), self._needs_grad):
            if not wanted:
                regdef.append(None)
                continue
            gsum = sum(grad_loss[slot].float() * wp.to_torch(self._regdef_grad[(slot, arg)], requires_grad=False)
                       for slot in (3, 4))
            regdef.append(gsum.view(T, V, 3))
        out = (g(self.head, V), regdef[0], regdef[1], g(self.displacement, V), g(self.hand, Vh))
        tape.reset()
        self._tape = None
        return out


def fit_metrics(result, inputs) -> dict:
    """Errors of a :class:`~decafsim.learning.fitting.FitResult` on its :class:`~decafsim.learning.fitting.FitInputs` [px, mm]: 2D reprojection (mean over keypoints with confidence > 0), and with ground truth
    head vertex error (deformed, world), hand joint / vertex error, hand joints relative to the head centroid,
    DefE (mean |p - p_hat| over vertices and frames, canonical), penetration (winding-number signed distance of
    the hand vertices to the fitted deformed head: deepest, and DICE's Col. Dist. = sum of depths / Vh, mean
    over frames) and the Eq. 9 contact-set distance (RMS of the nearest distances of both sets)."""
    from decafsim.data.labels import mesh_signed_distance

    K, E = (torch.from_numpy(np.asarray(x, np.float64)) for x in (inputs.camera_K, inputs.world_to_camera))
    m = {}
    lmk = np.asarray(inputs.face_landmark_indices)
    for side, pts, kp, conf in (("face", result.head_vertices[:, lmk], inputs.face_keypoints2d, inputs.face_confidence),
                                ("hand", result.hand_joints, inputs.hand_keypoints2d, inputs.hand_confidence)):
        uv = project_points(torch.from_numpy(pts.astype(np.float64)), K, E)[0].numpy()
        ok = (np.asarray(conf) > 0) & np.isfinite(kp).all(-1)
        m[f"{side}_reprojection_px"] = float(np.linalg.norm(uv - kp, axis=-1)[ok].mean()) if ok.any() else None
    faces = result.head_faces
    gt = inputs.ground_truth or {}
    mm = 1e3
    if "head_vertices" in gt:
        m["head_vertex_error_mm"] = float(np.linalg.norm(result.head_vertices - gt["head_vertices"], axis=-1).mean() * mm)
        m["hand_joint_error_mm"] = float(np.linalg.norm(result.hand_joints - gt["hand_joints"], axis=-1).mean() * mm)
        m["hand_vertex_error_mm"] = float(np.linalg.norm(result.hand_vertices - gt["hand_vertices"], axis=-1).mean() * mm)
        rel = (result.hand_joints - result.head_rest.mean(1, keepdims=True)) - (gt["hand_joints"] - gt["head_rest"].mean(1, keepdims=True))
        m["hand_relative_error_mm"] = float(np.linalg.norm(rel, axis=-1).mean() * mm)
        m["defe_mm"] = float(np.linalg.norm(result.params.displacement - gt["displacement"], axis=-1).mean() * mm)
    if faces is not None:
        depth = np.stack([np.minimum(mesh_signed_distance(result.hand_vertices[t], result.head_vertices[t], faces), 0.0)
                          for t in range(len(result.hand_vertices))])
        depth = np.where(np.isfinite(depth) & (depth < 0.0), -depth, 0.0)
        m["penetration_max_mm"] = float(depth.max() * mm)
        m["penetration_mean_mm"] = float(depth.sum(1).mean() / depth.shape[1] * mm)
        m["collision_frames"] = int((depth.max(1) > 0.005).sum())
    fc, hc = np.asarray(inputs.face_contact) > result.config.contact_threshold, np.asarray(inputs.hand_contact) > result.config.contact_threshold
    dists = []
    for t in range(len(fc)):
        if fc[t].any() and hc[t].any():
            a, b = result.head_vertices[t][fc[t]], result.hand_vertices[t][hc[t]]
            d = np.linalg.norm(a[:, None] - b[None], axis=-1)
            dists.extend(d.min(1).tolist() + d.min(0).tolist())
    m["contact_distance_mm"] = float(np.sqrt(np.mean(np.square(dists))) * mm) if dists else None
    return m
