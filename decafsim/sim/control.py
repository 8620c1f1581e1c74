"""What the user drives per frame (:class:`Control`: hand capsules, pin and tracking targets) and the checked hand
entries that the surface and the volumetric scene builders share (:func:`hand_spec`)."""

import numpy as np
import warp as wp

from ..errors import SceneError, ShapeError
from ..kernels import xpbd_misc

__all__ = ["Control", "PARKED", "check_contact", "hand_spec"]

PARKED = 1.0e3  # [m] where capsules sit until the first set_hand: far from every head


def check_contact(where, friction_static, friction_kinetic, thickness):
    """Collider parameters: Coulomb coefficients finite and >= 0, thickness [m] finite and >= 0 (NaN fails every
    comparison, so it is named here rather than left to give full friction or no contact)."""
    for name, value in (("friction_static", friction_static), ("friction_kinetic", friction_kinetic),
                        ("thickness", thickness)):
        if not (np.isfinite(value) and value >= 0.0):
            raise SceneError(f"{where}: {name} must be finite and >= 0, got {value}")


def hand_spec(capsule_count, friction_static, friction_kinetic, smooth, thickness, *, start):
    """A checked hand entry of ``SceneBuilder.add_hand`` (and the volumetric builder's): ``capsule_count`` is a
    count or a hand model (its ``capsule_count``, and its ``sdf_smooth`` where ``smooth`` is None)."""
    if hasattr(capsule_count, "capsule_count"):
        hand = capsule_count
        capsule_count = hand.capsule_count
        if smooth is None:
            smooth = float(getattr(hand, "sdf_smooth", 1.0e-3))
    if smooth is None:
        smooth = 1.0e-3
    if isinstance(capsule_count, bool) or not isinstance(capsule_count, (int, np.integer)):
        raise ShapeError(f"add_hand: capsule_count must be an int or a hand model with capsule_count, "
                         f"got {type(capsule_count).__name__}")
    if int(capsule_count) < 1:
        raise SceneError(f"capsule_count must be >= 1, got {capsule_count}")
    check_contact("add_hand", friction_static, friction_kinetic, thickness)
    if not (smooth > 0.0 and np.isfinite(smooth)):
        raise SceneError(f"smooth must be finite and > 0 [m], got {smooth}")
    return dict(start=int(start), count=int(capsule_count), mu_s=float(friction_static), mu_k=float(friction_kinetic),
                smooth=float(smooth), thickness=float(thickness))


class Control:
    """What the user drives per frame.

    Attributes:
        capsule_a0, capsule_b0 / capsule_a1, capsule_b1: capsule end points [m] at frame start /
            end, vec3 [scene_count * capsules_per_scene]. capsule_radius0/1: (ra, rb) [m] vec2.
            The substeps sweep each capsule linearly from 0 to 1.
        pin_target0 / pin_target1: targets [m] of pinned vertices at frame start / end, vec3 [N].
        track_target: reference positions [m] of Eq. 20, vec3 [N]. track_weight: [N] >= 0.
    """

    def __init__(self, model):
        self.model = model
        dev, rg = model.device, model.requires_grad
        C = max(model.capsule_count, 1)
        park = np.tile(np.float32([0.0, PARKED, 0.0]), (C, 1))
        rad = np.full((C, 2), 1.0e-2, np.float32)
        v3 = lambda a: wp.array(a, dtype=wp.vec3, device=dev, requires_grad=rg)  # noqa: E731
        self.capsule_a0, self.capsule_b0 = v3(park), v3(park)
        self.capsule_a1, self.capsule_b1 = v3(park), v3(park)
        self.capsule_radius0 = wp.array(rad, dtype=wp.vec2, device=dev, requires_grad=rg)
        self.capsule_radius1 = wp.array(rad, dtype=wp.vec2, device=dev, requires_grad=rg)
        self.pin_target0 = wp.clone(model.rest_q, requires_grad=rg)
        self.pin_target1 = wp.clone(model.rest_q, requires_grad=rg)
        self.track_target = wp.clone(model.rest_q, requires_grad=rg)
        self.track_weight = wp.array(model.default_track_weight, dtype=float, device=dev, requires_grad=rg)
        self._hand_set = np.zeros(model.scene_count, bool)

    def _rows(self, arr, per_scene, scene, width, name):
        a = np.asarray(arr, dtype=np.float32)
        B = self.model.scene_count
        if scene is None and a.shape == (B * per_scene, width):
            return a, slice(0, B * per_scene), np.arange(B)
        if a.shape != (per_scene, width):
            raise ShapeError(f"{name} must have shape [{per_scene}, {width}] (one scene) or [{B * per_scene}, {width}], got {a.shape}")
        if scene is None:
            return np.tile(a, (B, 1)), slice(0, B * per_scene), np.arange(B)
        if not 0 <= int(scene) < B:
            raise SceneError(f"scene {scene} out of range [0, {B})")
        b = int(scene)
        return a, slice(b * per_scene, (b + 1) * per_scene), np.array([b])

    def set_hand(self, capsule_a, capsule_b, capsule_radius=None, *, scene=None, teleport=False):
        """Start a new frame of hand motion (host helper, numpy in, one copy per array).

        The frame-end pose becomes the frame-start pose and (capsule_a, capsule_b [m],
        [capsules_per_scene, 3] for one or every scene, or [scene_count * capsules_per_scene, 3])
        the new end; the substeps of the next step sweep between them. The first call per
        scene (or ``teleport=True``) sets start = end, so the hand does not sweep in from
        where it was parked. ``capsule_radius`` (ra, rb) [m] [.., 2]: None keeps the radii.
        For captured replay write ``capsule_a1`` etc. directly on the device instead.
        """
        cps = self.model.scene_capsule_count
        if cps == 0:
            raise SceneError("set_hand: the scene has no hand; call SceneBuilder.add_hand first")
        a, rows, scenes = self._rows(capsule_a, cps, scene, 3, "capsule_a")
        b, _, _ = self._rows(capsule_b, cps, scene, 3, "capsule_b")
        fresh = teleport or not self._hand_set[scenes].all()
        pairs = [(self.capsule_a0, self.capsule_a1, a, 3), (self.capsule_b0, self.capsule_b1, b, 3)]
        if capsule_radius is not None:
            r, _, _ = self._rows(capsule_radius, cps, scene, 2, "capsule_radius")
            if not np.all(r > 0.0):
                raise SceneError("capsule_radius must be > 0 [m]")
            pairs.append((self.capsule_radius0, self.capsule_radius1, r, 2))
        for start, end, new, width in pairs:
            s_np, e_np = start.numpy(), end.numpy()
            s_np[rows] = new if fresh else e_np[rows]
            e_np[rows] = new
            start.assign(s_np)
            end.assign(e_np)
        if capsule_radius is None and fresh:
            self.capsule_radius0.assign(self.capsule_radius1.numpy())
        self._hand_set[scenes] = True

    def advance_hand(self, capsule_a, capsule_b):
        """Start a new frame of hand motion on the device, capturable: the frame-end capsule ends become the
        frame-start ones and ``capsule_a``, ``capsule_b`` (wp.array of vec3 [m], [scene_count * capsules_per_scene],
        on the model's device) the new end, in one launch (:meth:`set_hand`'s sweep without its host copies;
        radii kept). For replaying a trajectory in a CUDA graph. After a first :meth:`set_hand` of every scene
        (which places the hand); forward only (it overwrites ``capsule_a1`` in place: not for taped rollouts)."""
        C = self.model.capsule_count
        if C == 0:
            raise SceneError("advance_hand: the scene has no hand; call SceneBuilder.add_hand first")
        if self.model.requires_grad:
            raise SceneError("advance_hand overwrites capsule_a1 / capsule_b1 in place, which a wp.Tape cannot replay: "
                             "use set_hand (or write fresh arrays) in a differentiable rollout")
        if not self._hand_set.all():
            raise SceneError("advance_hand: call set_hand once for every scene first (it places the hand)")
        for name, x in (("capsule_a", capsule_a), ("capsule_b", capsule_b)):
            if not isinstance(x, wp.array) or x.dtype != wp.vec3 or x.shape != (C,) or x.device != self.model.device:
                got = f"{x.dtype.__name__} {x.shape} on {x.device}" if isinstance(x, wp.array) else type(x).__name__
                raise ShapeError(f"advance_hand: {name} must be a wp.array of vec3 [{C}] on {self.model.device}, got {got}")
        wp.launch(xpbd_misc.advance_hand, dim=C, device=self.model.device, inputs=[capsule_a, capsule_b],
                  outputs=[self.capsule_a0, self.capsule_a1, self.capsule_b0, self.capsule_b1], record_tape=False)

    def set_pin_targets(self, targets, *, scene=None, teleport=False):
        """New frame-end targets [m] of pinned vertices ([n, 3] per scene or [N, 3]); old end -> start."""
        n = self.model.scene_vertex_count
        t, rows, _ = self._rows(targets, n, scene, 3, "targets")
        s_np, e_np = self.pin_target0.numpy(), self.pin_target1.numpy()
        s_np[rows] = t if teleport else e_np[rows]
        e_np[rows] = t
        self.pin_target0.assign(s_np)
        self.pin_target1.assign(e_np)

    def set_head_transform(self, rotation, translation, *, scene=None, teleport=False):
        """Pinned vertices follow the head's rigid motion: target = R rest + t (R [3, 3], t [m] [3])."""
        R = np.asarray(rotation, np.float64).reshape(3, 3)
        t = np.asarray(translation, np.float64).reshape(3)
        n = self.model.scene_vertex_count
        rest = self.model.rest_q.numpy()[:n].astype(np.float64)
        self.set_pin_targets(rest @ R.T + t, scene=scene, teleport=teleport)

    def set_track_targets(self, targets, weights=None, *, scene=None):
        """Tracking references [m] (Eq. 20), [n, 3] per scene or [N, 3]; weights [n] / [N] / scalar >= 0."""
        n = self.model.scene_vertex_count
        t, rows, _ = self._rows(targets, n, scene, 3, "targets")
        tt = self.track_target.numpy()
        tt[rows] = t
        self.track_target.assign(tt)
        if weights is not None:
            w = np.asarray(weights, np.float32)
            if w.ndim == 0:
                w = np.full(rows.stop - rows.start, float(w), np.float32)
            elif w.shape == (n,) and rows.stop - rows.start != n:
                w = np.tile(w, (rows.stop - rows.start) // n)
            if w.shape != (rows.stop - rows.start,) or not np.all(np.isfinite(w)) or w.min() < 0.0:
                raise SceneError(f"weights must be finite, >= 0, scalar or [{n}] / [{self.model.vertex_count}], got shape {w.shape}")
            tw = self.track_weight.numpy()
            tw[rows] = w
            self.track_weight.assign(tw)
