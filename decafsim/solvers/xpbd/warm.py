"""The warm start's launches for SolverXPBD's COLOURED and JACOBI schedules (kernels/xpbd_warm.py): the frame's
per-vertex scales, and each substep's move by the multipliers' forces with its contact pass. SEQUENTIAL and BLOCK do
the same inside their one launch."""

import warp as wp

from ...kernels import xpbd_misc as km
from ...kernels import xpbd_warm as kw

__all__ = ["warm_frame_start", "warm_substep_start"]


def warm_frame_start(solver, control, q, inv_h2: float) -> None:
    """Each vertex's scale s_i of the warm start's move into ``solver._warm_scale``, from the frame's start positions
    ``q`` [m] and the frame's element compliances (``solver._compliance``, written by the frame setup)."""
    m, dev, gain = solver.model, solver.model.device, solver.warm_start_gain
    wp.launch(kw.warm_scale_start, dim=m.vertex_count, device=dev,
              inputs=[control.track_weight, m.track_compliance, inv_h2, gain], outputs=[solver._warm_scale])
    if m.element_count:
        wp.launch(kw.warm_scale_elements, dim=m.element_count, device=dev,
                  inputs=[m.elem_idx, solver._compliance, inv_h2, q], outputs=[solver._warm_scale])
    # Jacobi's mass splitting: each element sees w_i n_i (n_i elements at vertex i), and so does the scale
    wp.launch(kw.warm_scale_finish, dim=m.vertex_count, device=dev, inputs=[solver._elem_inv_mass, gain],
              outputs=[solver._warm_scale])


def warm_substep_start(solver, control, h: float, x_prev, q, lam, lam_track) -> None:
    """The substep's warm start after the prediction and the contact planes: every vertex moved by its multipliers'
    forces at the substep's start ``x_prev`` (``lam``, ``lam_track``), then one contact pass, in place in ``q`` and
    the solver's contact accumulators (the culled contact of this substep's ``solver._capsule_now``)."""
    m, dev = solver.model, solver.model.device
    move = solver._warm_move
    wp.launch(km.fill_vec3, dim=m.vertex_count, outputs=[move], device=dev)
    if m.element_count:
        wp.launch(kw.warm_forces, dim=m.element_count, device=dev, inputs=[m.elem_idx, x_prev, m.inv_mass, lam],
                  outputs=[move])
    wp.launch(kw.warm_vertices, dim=m.vertex_count, device=dev,
              inputs=[m.inv_mass, m.vertex_scene, m.scene_hand_start, m.scene_hand_count, m.hand_capsule_start,
                      m.hand_capsule_count, m.hand_smooth, m.hand_thickness, m.mesh_id, float(m.mesh_thickness),
                      float(m.mesh_max_dist), m.mesh_rest, m.mesh_clearance, m.gravity, h, control.track_weight,
                      control.track_target, solver._lo, solver._hi, solver._capsule_now, move, x_prev, lam_track,
                      solver._warm_scale, solver._plane, solver._plane_mode],
              outputs=[q, solver._acc, solver._src, solver._warm_held])
