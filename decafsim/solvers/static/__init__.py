"""The quasi-static solver (:class:`SolverStatic`): the equilibrium of the XPBD energy (paper Sec. 4.3, Eq. 17-20)
with the contacts (Eq. 19) as constraints, on CPU and CUDA, batched over a model's scenes; :func:`solve_equilibrium`
times one for benchmarks (the float64 oracle is :mod:`decafsim.solvers.reference`).

```python
solver = SolverStatic(model)                     # method="newton"; increments=K for a deep press from rest
stats = solver.solve(state, control)             # state.q <- the equilibrium for control (from state.q)
result = solve_equilibrium(model, control, hand_path=poses)   # x float64 [N, 3], seconds, stats per pose
grad = equilibrium_vjp(model, control, state.q.numpy(), dL_dx)  # dL/d(stiffness, scale, targets, capsules)
```

Which method (measured on this 2-core CPU beside other work, one process per row, so ratios count; 1 % = max over
vertices of |x - x_ref| against 1 % of the reference's peak displacement):

| problem | Newton (defaults) | VBD sweeps to 1 % (rho_scale 3) | + Chebyshev 0.95 |
| --- | --- | --- | --- |
| 30 mm sphere 4 mm into an 11 x 11 sheet, k_s 200, k_b 0.05 | 23 its, 136 CG, 3-7 ms, 0.05 % | 600, 77 ms | diverges |
| the same, stiffest SSD tissue (k_s 1e4 N/m, k_b 0.1 N m) | 7 its, 40 CG, 1-5 ms, 0.04 % | 20, 1.6 ms | diverges |
| that sheet sagging under gravity (no contact) | 5 its, 1.1 ms, 0.01 % | 1,000, 117 ms | 300, 38 ms |
| default head, the finger 13.6 -> 15 mm into the cheek | 14 its, 338 CG, 250 ms, 0.02 % | ~100, 640 ms | - |

Vertex block descent (Chen et al. 2024; its contacts as augmented-Lagrangian terms updated every sweep, as
Augmented VBD does) converges like Gauss-Seidel: fast where the contact dictates the shape (the stiff sheet), slowly
where stiffness couples far (soft tissue, gravity), and Chebyshev acceleration diverged once the multipliers move
between sweeps. Inexact Newton with block-Jacobi conjugate gradients is the default; kernels/static_newton.py says
how it is globalised and what made it fast (the colliders' curvature in the contact blocks: ~0.97 per iteration
became quadratic on the head; float64 energies in the line search; a Lipschitz bound that skips the hand's distance
far from it; scattered Hessian products on the CPU: 3.5 -> 0.4 ms per CG iteration on the head, loaded machine).

A deep press from rest needs a path (the energy is not convex: pushed 15 mm at once, vertices are projected to the
finger's side and the tissue finds another minimum, 85 % off): ``increments`` inside one solve, or a ``hand_path``
of poses, each ~4-5 mm of the finger's advance (10 mm steps failed), reaches the reference's minimum.
"""

from .adjoint import EquilibriumGradient, equilibrium_vjp
from .equilibrium import StaticEquilibrium, solve_equilibrium
from .solver import METHODS, SolverStatic, StaticStats

__all__ = ["METHODS", "EquilibriumGradient", "SolverStatic", "StaticEquilibrium", "StaticStats", "equilibrium_vjp",
           "solve_equilibrium"]
