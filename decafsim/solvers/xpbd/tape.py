"""SolverXPBD's differentiable path (``model.requires_grad``): COLOURED or JACOBI passes that each write a fresh
pre-allocated buffer, so a ``wp.Tape`` sees pure kernels; with ``warm_start`` the multipliers travel from substep to
substep and, through the States, from frame to frame (solvers/xpbd/warm.py)."""

import numpy as np
import warp as wp

from ...kernels import xpbd_misc as km
from .warm import warm_frame_start, warm_substep_start

__all__ = ["alloc_tape", "step_tape"]


def alloc_tape(solver, frames: int) -> None:
    """The buffers of ``frames`` taped frames (frame k uses slot k % frames), allocated once."""
    m, dev = solver.model, solver.model.device
    N, M, H = m.vertex_count, max(m.element_count, 1), max(m.hand_count, 1)
    v3 = lambda: wp.zeros(N, dtype=wp.vec3, device=dev, requires_grad=True)  # noqa: E731
    f1 = lambda n: wp.zeros(n, dtype=float, device=dev, requires_grad=True)  # noqa: E731
    f2 = lambda n: wp.zeros(n, dtype=wp.vec2, device=dev, requires_grad=True)  # noqa: E731
    i1 = lambda: wp.zeros(N, dtype=wp.int32, device=dev)  # noqa: E731
    touched = np.zeros((max(m.colour_count, 1), N), np.int32)
    for k, (off, cnt) in enumerate(solver._colours):
        e = m.elem_idx_host[off:off + cnt]
        touched[k, e[e >= 0]] = 1
    solver._touched = [wp.array(touched[k], dtype=wp.int32, device=dev) for k in range(m.colour_count)]
    solver._lam_zero = f2(M)
    gs = solver.method == "gauss_seidel"
    warm = solver.warm_start
    for _ in range(frames):
        slot = dict(compliance=f2(M), lo=wp.zeros(H, dtype=wp.vec3, device=dev), hi=wp.zeros(H, dtype=wp.vec3, device=dev),
                    sub=[])
        if warm:
            slot.update(warm_diag=f1(N), warm_scale=f1(N))
        for _ in range(solver.substeps):
            sub = dict(x_prev=v3(), q0=v3(), acc0=f1(N), src0=i1(), lt0=f1(N), q_end=v3(), qd_end=v3(), it=[],
                       plane=wp.zeros(N, dtype=wp.vec4, device=dev, requires_grad=True), mode=i1())
            if warm:  # the move's sum, the moved and contact-pushed positions, the held pushes
                sub.update(move=v3(), q_w=v3(), acc_w=f1(N), src_w=i1(), held=f1(N))
            for _ in range(solver.iterations):
                sub["it"].append(dict(q_col=[v3() for _ in solver._colours] if gs else [], delta=v3() if not gs else None,
                                      lam=f2(M), q_v=v3(), acc=f1(N), src=i1(), lt=f1(N)))
            slot["sub"].append(sub)
        solver._slots.append(slot)


def step_tape(solver, state_in, state_out, control, dt) -> None:
    """One taped frame from ``state_in`` to ``state_out`` (the frame's slot of :func:`alloc_tape`)."""
    m = solver.model
    S, I = solver.substeps, solver.iterations
    h = dt / S
    inv_h2 = 1.0 / (h * h)
    slot = solver._slots[solver.frame % len(solver._slots)]
    solver._frame_setup(control, slot["compliance"], slot["lo"], slot["hi"])
    comp, lo, hi = slot["compliance"], slot["lo"], slot["hi"]
    q, qd = state_in.q, state_in.qd
    warm = solver.warm_start
    if warm:  # the input state's multipliers start the frame; the last iteration's go to the output state
        warm_frame_start(solver, control, q, inv_h2, comp, slot["warm_diag"], slot["warm_scale"])
        lam, lt = state_in.multipliers, state_in.track_multipliers
    for s in range(S):
        s0, s1 = s / S, (s + 1) / S
        b = slot["sub"][s]
        solver._predict(control, h, s1, q, qd, b["x_prev"], b["q0"], b["acc0"], b["src0"], b["lt0"])
        q, acc, src = b["q0"], b["acc0"], b["src0"]
        if not warm:
            lam, lt = solver._lam_zero, b["lt0"]
        solver._planes(control, lo, hi, s1, q, b["plane"], b["mode"])
        planes = (b["plane"], b["mode"])
        if warm:
            warm_substep_start(solver, control, h, s1, b["x_prev"], lam, lt, slot["warm_scale"], planes, b["move"], q, acc,
                               src, b["q_w"], b["acc_w"], b["src_w"], b["held"], lo=lo, hi=hi, cull=False)
            q, acc, src = b["q_w"], b["acc_w"], b["src_w"]
        for it in range(I):
            r = b["it"][it]
            if solver.method == "gauss_seidel":
                for k in range(m.colour_count):
                    q_next = r["q_col"][k]
                    wp.launch(km.copy_untouched, dim=m.vertex_count, device=m.device,
                              inputs=[solver._touched[k], q], outputs=[q_next])
                    solver._elements(k, inv_h2, comp, q, lam, q_next, r["lam"])
                    q = q_next
                solver._vertices(control, lo, hi, inv_h2, s1, q, acc, src, lt, r["q_v"], r["acc"], r["src"], r["lt"], planes)
            else:
                r["delta"].zero_()
                solver._jacobi(control, lo, hi, inv_h2, s1, comp, q, lam, r["delta"], r["lam"], False,
                               acc, src, lt, r["q_v"], r["acc"], r["src"], r["lt"], planes)
            lam = r["lam"]
            q, acc, src, lt = r["q_v"], r["acc"], r["src"], r["lt"]
            solver._record(s * I + it, q)
        last = s == S - 1
        q_end = state_out.q if last else b["q_end"]
        qd_end = state_out.qd if last else b["qd_end"]
        if s == 0:
            wp.launch(km.fill_float, dim=m.vertex_count, inputs=[0.0], outputs=[state_out.contact], device=m.device,
                      record_tape=False)  # contact flags: labels, not differentiated
        solver._finish(control, h, s0, s1, b["x_prev"], q, acc, src, q_end, qd_end, state_out.contact)
        q, qd = q_end, qd_end
    if warm:  # (wp.copy records its adjoint on an active tape)
        wp.copy(state_out.multipliers, lam)
        wp.copy(state_out.track_multipliers, lt)
