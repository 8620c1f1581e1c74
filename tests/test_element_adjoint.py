"""The hand-written adjoint of the element correction (kernels/xpbd_element.py) against Warp's own.

The oracle is Warp's generated reverse of the same forward function: a copy of
``element_correction`` registered without the custom gradient. Both are launched as kernel adjoints
on a perturbed sheet whose elements cover every branch: interior hinges, boundary edges, a
degenerate (zero-area) hinge, a zero-length edge and a pinned vertex. Central differences of whole
rollouts are in tests/test_solver_grad.py.
"""

import numpy as np
import warp as wp
from shapes import grid

from decafsim.kernels import xpbd_element
from decafsim.sim.scene import SceneBuilder

generated_correction = wp.func(xpbd_element.element_correction.func, name="generated_element_correction", module=__name__)


def _kernel(correction):
    def corrections(
        elem_idx: wp.array[wp.vec4i],
        elem_rest: wp.array[wp.vec2],
        alpha_t: wp.array[wp.vec2],
        inv_mass: wp.array[float],
        q: wp.array[wp.vec3],
        lam: wp.array[wp.vec2],
        d_out: wp.array[wp.vec3],
        dl_out: wp.array[wp.vec2],
    ):
        c = wp.tid()
        e = elem_idx[c]
        i3 = wp.max(e[2], 0)
        i4 = wp.max(e[3], 0)
        d1, d2, d3, d4, dl = wp.static(correction)(
            e, q[e[0]], q[e[1]], q[i3], q[i4], inv_mass[e[0]], inv_mass[e[1]], inv_mass[i3], inv_mass[i4],
            elem_rest[c], alpha_t[c], lam[c],
        )
        d_out[4 * c] = d1
        d_out[4 * c + 1] = d2
        d_out[4 * c + 2] = d3
        d_out[4 * c + 3] = d4
        dl_out[c] = dl

    return wp.kernel(corrections, module="unique")


GENERATED = _kernel(generated_correction)
HAND_WRITTEN = _kernel(xpbd_element.element_correction)


def _elements(rng):
    V, F = grid(7, 7, 0.005)
    V = V + rng.normal(scale=1.5e-3, size=V.shape)
    V[24] = V[25]  # a zero-length edge: both constraints return zero there
    V[4] = 0.5 * (V[3] + V[10])  # triangle (3, 4, 10) without area: its hinges are skipped by MIN_AREA2
    pin = np.zeros(len(V), bool)
    pin[0] = True
    b = SceneBuilder()
    b.add_head(grid(7, 7, 0.005)[0], F, stiffness=rng.random(len(V)), pinned=pin)
    return b.finalize("cpu"), V


def _adjoints(kernel, model, q_host, lam_host, alpha_host, adj_d, adj_dl):
    M = model.element_count
    q = wp.array(q_host, dtype=wp.vec3, requires_grad=True)
    lam = wp.array(lam_host, dtype=wp.vec2, requires_grad=True)
    alpha = wp.array(alpha_host, dtype=wp.vec2, requires_grad=True)
    d_out = wp.zeros(4 * M, dtype=wp.vec3, requires_grad=True)
    dl_out = wp.zeros(M, dtype=wp.vec2, requires_grad=True)
    inputs = [model.elem_idx, model.elem_rest, alpha, model.inv_mass, q, lam]
    tape = wp.Tape()
    with tape:
        wp.launch(kernel, dim=M, inputs=inputs, outputs=[d_out, dl_out])
    tape.backward(grads={d_out: wp.array(adj_d, dtype=wp.vec3), dl_out: wp.array(adj_dl, dtype=wp.vec2)})
    return d_out.numpy(), q.grad.numpy(), lam.grad.numpy(), alpha.grad.numpy()


def test_element_adjoint_matches_warps_generated_reverse():
    rng = np.random.default_rng(11)
    model, V = _elements(rng)
    M = model.element_count
    idx = model.elem_idx.numpy()
    assert (idx[:, 2] < 0).any() and (idx[:, 2] >= 0).any(), "the sheet should have boundary and interior elements"
    q = V.astype(np.float32)
    lam = rng.normal(scale=1e-3, size=(M, 2)).astype(np.float32)
    # compliance / h^2 over the tissue's range, and at 0 (rigid) for a few elements
    alpha = (10.0 ** rng.uniform(-4.0, 0.0, size=(M, 2))).astype(np.float32)
    alpha[::7] = 0.0
    adj_d = rng.normal(size=(4 * M, 3)).astype(np.float32)
    adj_dl = rng.normal(size=(M, 2)).astype(np.float32)
    ref = _adjoints(GENERATED, model, q, lam, alpha, adj_d, adj_dl)
    got = _adjoints(HAND_WRITTEN, model, q, lam, alpha, adj_d, adj_dl)
    assert np.array_equal(ref[0], got[0]), "the forward corrections of the two copies differ"
    hinged = np.abs(ref[0][2::4]).max(axis=1) > 0
    assert hinged.sum() > 20 and (~hinged & (idx[:, 2] >= 0)).any(), (
        f"expected active and skipped hinges, got {hinged.sum()} active of {(idx[:, 2] >= 0).sum()}")
    for name, r, g in zip(("positions", "multipliers", "compliances"), ref[1:], got[1:]):
        assert np.isfinite(g).all(), f"hand-written adjoint of the {name} is not finite at {np.argwhere(~np.isfinite(g))[:4]}"
        # Warp's generated reverse differentiates sqrt at the zero-length edge (0 * inf = NaN there); the forward is
        # zero around it, and so is the hand-written adjoint
        ok = np.isfinite(r).all(axis=1)
        assert (~ok).sum() <= 2, f"generated adjoint of the {name} is non-finite at {np.flatnonzero(~ok)}"
        scale = np.abs(r[ok]).max()
        err = np.abs(r[ok] - g[ok]).max()
        assert scale > 0 and err <= 2e-5 * scale, (
            f"adjoint of the {name}: hand-written differs from Warp's generated reverse by {err:.3e} "
            f"(largest entry {scale:.3e}, relative {err / scale:.2e})")
