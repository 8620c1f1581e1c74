"""Where a surface-solver frame went non-finite: the constraint kind, substep, iteration and vertex."""

import numpy as np
import warp as wp

__all__ = ["diagnose_nonfinite"]


def diagnose_nonfinite(solver, state_in, state_out, control, dt) -> str:
    """The message of a frame that produced NaN/inf: the frame is re-run from ``state_in`` on the per-pass launches
    with a check after every pass, to find the first constraint kind (and vertex) that produced a non-finite value.

    ``solver``: the :class:`~decafsim.solvers.xpbd.SolverXPBD` whose step failed (its buffers are reused).
    """
    frame = solver.frame - 1
    qin = state_in.q.numpy()
    if not np.isfinite(qin).all() or not np.isfinite(state_in.qd.numpy()).all():
        v = int(np.flatnonzero(~np.isfinite(qin).all(axis=1))[0]) if not np.isfinite(qin).all() else -1
        return f"non-finite input state at frame {frame} (vertex {v}): the state passed to step() already holds NaN/inf"
    m = solver.model
    found = {}
    prev = {"bad": np.zeros(m.vertex_count, bool)}
    zero_w = wp.zeros(m.vertex_count, dtype=float, device=m.device)

    def diagnose(phase, s, it, k):
        if found:
            return
        q = state_out.q.numpy()
        bad = ~np.isfinite(q).all(axis=1)
        if phase == "setup":
            comp = solver._compliance.numpy()
            if not np.isfinite(comp).all():
                c, j = (int(x[0]) for x in np.nonzero(~np.isfinite(comp)))
                kind = "stretch" if j == 0 else "bend"
                found.update(s=-1, it=-1, kind=f"{kind} compliance (vertex_stiffness or stiffness_scale)", v=int(m.elem_idx_host[c, 0]))
            return
        if not bad.any():
            return
        new = np.flatnonzero(bad & ~prev["bad"])
        v = int(new[0]) if new.size else int(np.flatnonzero(bad)[0])
        if phase == "integration":
            kind = "integration (velocity or pin target)"
        elif phase == "elements":
            e = m.elem_idx_host
            if k is not None:
                off, cnt = solver._colours[k]
                e = e[off:off + cnt]
            rows = np.flatnonzero((np.isin(e, new) & (e >= 0)).any(axis=1))
            kind = "stretch"
            if len(rows):
                off = solver._colours[k][0] if k is not None else 0
                rest = m.elem_rest.numpy()[off + rows]
                comp = solver._compliance.numpy()[off + rows]
                bad_s = ~np.isfinite(rest[:, 0]) | ~np.isfinite(comp[:, 0])
                bad_b = (~np.isfinite(rest[:, 1]) | ~np.isfinite(comp[:, 1])) & (e[rows, 2] >= 0)
                if not bad_s.any() and (bad_b.any() or (e[rows, 2] >= 0).all()):
                    kind = "bend"
        elif phase == "vertices":
            # re-run this vertex pass without tracking: still bad -> collision
            wp.copy(state_out.q, solver._diag_q)
            wp.copy(solver._acc, solver._diag_acc)
            solver._vertices(control, solver._lo, solver._hi, 1.0 / (dt / solver.substeps) ** 2, (s + 1) / solver.substeps,
                           *((state_out.q, solver._acc, solver._src, solver._lam_track) * 2), (solver._plane, solver._plane_mode),
                           track_weight=zero_w)
            still = not np.isfinite(state_out.q.numpy()).all()
            kind = "contact" if still else "tracking"
        else:
            kind = "friction"
        found.update(s=s, it=it, kind=kind, v=v)

    def snap(phase, s, it, k):
        diagnose(phase, s, it, k)
        if not found:
            prev["bad"] = ~np.isfinite(state_out.q.numpy()).all(axis=1)
            wp.copy(solver._diag_q, state_out.q)
            wp.copy(solver._diag_acc, solver._acc)

    solver._diag_q = wp.zeros_like(state_out.q, requires_grad=False)
    solver._diag_acc = wp.zeros_like(solver._acc, requires_grad=False)
    solver._step_fast(state_in, state_out, control, dt, diagnose=snap)
    if not found:
        if getattr(solver, "warm_start", False):
            return (f"non-finite values at frame {frame} with warm-started multipliers (the diagnostic re-run, which "
                    f"restarts them, stayed finite): lower warm_start_gain ({solver.warm_start_gain:g}) or use "
                    f"warm_start=False")
        return f"non-finite values at frame {frame}, but a diagnostic re-run stayed finite (non-deterministic input?)"
    where = f"frame {frame}, substep {found['s']}" + (f", iteration {found['it']}" if found["it"] >= 0 else "")
    return (f"non-finite position at {where}, constraint kind '{found['kind']}' (vertex {found['v']}); "
            "check that kind's inputs (rest state, stiffness, targets, hand capsules) for NaN/inf, or reduce dt")
