"""The warm start's launches for SolverXPBD's COLOURED and JACOBI schedules, forward and taped (kernels/xpbd_warm.py):
the frame's per-vertex scales, and each substep's move by the multipliers' forces with its contact pass. The element
terms are launched colour by colour, so their sums are deterministic on CUDA. SEQUENTIAL and BLOCK do the same inside
their one launch."""

import warp as wp

from ...kernels import xpbd_warm as kw

__all__ = ["warm_frame_start", "warm_substep_start"]


def warm_frame_start(solver, control, q, inv_h2: float, compliance, diag, scale) -> None:
    """Each vertex's scale s_i of the warm start's move into ``scale`` [N] (``diag`` [N]: scratch, D_i), from the
    frame's start positions ``q`` [m] and element compliances ``compliance`` (the frame setup's)."""
    m, dev, gain = solver.model, solver.model.device, solver.warm_start_gain
    wp.launch(kw.warm_scale_start, dim=m.vertex_count, device=dev,
              inputs=[control.track_weight, m.track_compliance, inv_h2, gain], outputs=[diag])
    for off, cnt in solver._colours:  # colour by colour: no two adds meet, the sequential kernel's order
        wp.launch(kw.warm_scale_elements, dim=cnt, device=dev, inputs=[off, m.elem_idx, compliance, inv_h2, q],
                  outputs=[diag])
    # Jacobi's mass splitting: each element sees w_i n_i (n_i elements at vertex i), and so does the scale
    wp.launch(kw.warm_scale_finish, dim=m.vertex_count, device=dev, inputs=[solver._elem_inv_mass, gain, diag],
              outputs=[scale])


def warm_substep_start(solver, control, h: float, s: float, x_prev, lam, lam_track, scale, planes, move, q_in, acc_in,
                       src_in, q_out, acc_out, src_out, held, *, lo, hi, cull: bool) -> None:
    """The substep's warm start after the prediction and the contact planes: every vertex moved by its multipliers'
    forces at the substep's start ``x_prev`` (``lam``, ``lam_track``; ``move`` [N] is zeroed and summed into), then
    one contact pass (kernels/xpbd_solve.py's ``warm_vertices``), from ``q_in``, ``acc_in``, ``src_in`` into the outputs (the same arrays in the forward passes),
    ``held`` [N] the normal push each scale held back. ``cull``: the hands' contact from this substep's
    ``solver._capsule_now`` (forward), else the capsules swept to frame fraction ``s`` (taped)."""
    m, dev = solver.model, solver.model.device
    move.zero_()
    for off, cnt in solver._colours:
        wp.launch(kw.warm_forces, dim=cnt, device=dev, inputs=[off, m.elem_idx, x_prev, m.inv_mass, lam],
                  outputs=[move])
    wp.launch(solver._kv.warm_vertices, dim=m.vertex_count, device=dev,
              inputs=solver._vertex_model(0.0, s)[:-2] + [m.gravity, h, s, int(cull), solver._capsule_now]
              + solver._vertex_control(control, lo, hi) + [move, x_prev, lam_track, scale, planes[0], planes[1], q_in,
                                                          acc_in, src_in],
              outputs=[q_out, acc_out, src_out, held])
