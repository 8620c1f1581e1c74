"""The warp-wide SDF forms the shared persistent kernel uses for a substep's planes and friction
(kernels/xpbd_lanes.warp_hand_sdf, kernels/xpbd_planes.warp_plane_sums, kernels/xpbd_gather.warp_friction).

On CPU a warp is one thread, so each must give its serial form's bits: the one-lane SDF, planes and
friction. On CUDA (32 lanes, one capsule each) benchmarks/gpu/check_solver.py compares the kernel with the CPU.
"""

import numpy as np
import warp as wp

from decafsim.kernels.xpbd_contact import hand_sdf_now
from decafsim.kernels.xpbd_gather import group_friction, warp_friction
from decafsim.kernels.xpbd_lanes import warp_hand_sdf
from decafsim.kernels.xpbd_planes import hand_plane_sums, warp_plane_sums
from decafsim.scene import SceneBuilder
from decafsim.solver import SolverXPBD

wp.init()

CAPSULES = 5


@wp.kernel
def _forms(p: wp.array[wp.vec3], x: wp.array[wp.vec3], caps: wp.array[wp.vec4], hand_start: wp.array[wp.int32],
           hand_count: wp.array[wp.int32], smooth: wp.array[float], thickness: wp.array[float],
           scene_start: wp.array[wp.int32], scene_count: wp.array[wp.int32], lo: wp.array[wp.vec3],
           hi: wp.array[wp.vec3], mu_s: wp.array[float], mu_k: wp.array[float], a0: wp.array[wp.vec3],
           b0: wp.array[wp.vec3], a1: wp.array[wp.vec3], b1: wp.array[wp.vec3],
           serial: wp.array[wp.vec4], warp: wp.array[wp.vec4], plane_s: wp.array[wp.vec4], plane_w: wp.array[wp.vec4],
           fric_s: wp.array[wp.vec3], fric_w: wp.array[wp.vec3]):
    i = wp.tid()
    q = p[i]
    phi, g = hand_sdf_now(q, caps, hand_start[0], hand_count[0], smooth[0])
    serial[i] = wp.vec4(g[0], g[1], g[2], phi)
    phw, gw = warp_hand_sdf(q, 1, 0, 1, 0, hand_start, hand_count, smooth, caps)
    warp[i] = wp.vec4(gw[0], gw[1], gw[2], phw)
    ps, n, md = hand_plane_sums(q, 0, 0, 1, 0, scene_start, scene_count, hand_start, hand_count, smooth, thickness,
                                lo, hi, caps)
    plane_s[i] = ps + wp.vec4(float(n), float(md), 0.0, 0.0)
    pw, nw, mw = warp_plane_sums(q, 0, 0, 1, 1, 0, scene_start, scene_count, hand_start, hand_count, smooth,
                                 thickness, lo, hi, caps)
    plane_w[i] = pw + wp.vec4(float(nw), float(mw), 0.0, 0.0)
    acc = 0.001
    fric_s[i] = group_friction(q, x[i], acc, 0, 0, 1, hand_start, hand_count, smooth, mu_s, mu_k, wp.uint64(0), 0.0,
                               0.0, 0.0, 0.0, a0, b0, a1, b1, caps, 0, 0.0, 1.0)
    fric_w[i] = warp_friction(q, x[i], acc, 0, 1, 1, hand_start, hand_count, smooth, mu_s, mu_k, wp.uint64(0), 0.0,
                              0.0, 0.0, 0.0, a0, b0, a1, b1, caps, 0, 0.0, 1.0)


def test_warp_forms_are_the_serial_forms_on_cpu():
    rng = np.random.default_rng(5)
    b = SceneBuilder()
    b.add_head(np.eye(3) * 0.1, np.array([[0, 1, 2]]), stiffness=1.0)
    b.add_hand(CAPSULES, smooth=2e-3, thickness=2e-4)
    m = b.finalize("cpu")
    c = m.control()
    a = rng.uniform(-0.02, 0.02, (CAPSULES, 3))
    bb = a + rng.normal(size=(CAPSULES, 3)) * 0.01
    r = rng.uniform(0.004, 0.008, (CAPSULES, 2))
    c.set_hand(a, bb, r, teleport=True)
    c.set_hand(a + 0.001, bb + 0.001, r)  # moving, for the friction's surface motion
    s = SolverXPBD(m)
    s._frame_setup(c, s._compliance, s._lo, s._hi)
    s._capsules_now(c, 1.0)
    n = 200
    k, t = rng.integers(0, CAPSULES, n), rng.uniform(0.0, 1.0, n)  # around the capsules' surfaces
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on = a[k] + 0.001 + (bb[k] - a[k]) * t[:, None]
    p = wp.array(on + d * (r[k, 0] + rng.uniform(-0.002, 0.004, n))[:, None], dtype=wp.vec3)
    x = wp.array(p.numpy() + rng.normal(size=(n, 3)) * 1e-4, dtype=wp.vec3)
    outs = [wp.zeros(n, dtype=t) for t in (wp.vec4, wp.vec4, wp.vec4, wp.vec4, wp.vec3, wp.vec3)]
    wp.launch(_forms, dim=n, inputs=[p, x, s._capsule_now, m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth,
                                     m.hand_thickness, m.scene_hand_start, m.scene_hand_count, s._lo, s._hi,
                                     m.hand_mu_static, m.hand_mu_kinetic, c.capsule_a0, c.capsule_b0, c.capsule_a1,
                                     c.capsule_b1], outputs=outs)
    serial, warp, plane_s, plane_w, fric_s, fric_w = (o.numpy() for o in outs)
    planes = int((plane_s[:, 0] != 0).sum())
    moved = int((np.abs(fric_s - p.numpy()).max(1) > 0).sum())
    assert planes > 50 and moved > 50, f"the points should reach the hand: {planes} planes, {moved} moved by friction"
    for name, u, v in (("sdf", serial, warp), ("planes", plane_s, plane_w), ("friction", fric_s, fric_w)):
        bad = int((u != v).any(1).sum())
        assert bad == 0, f"{name}: {bad} of {n} points differ, max {np.abs(u - v).max():.3e}"
