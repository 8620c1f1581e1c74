"""Small meshes that the solver tests and the GPU check scripts share (numpy only).

``grid``: a flat triangle sheet; ``box``: a closed box mesh; ``sheet_over_box``: a sheet above a box collider; ``tet_block``: a structured tetrahedral tissue block on a
rigid base; ``check_block``: the one block the volumetric checks share; ``colour_conflicts``: checks a constraint colouring;
``tracked_vertex_sheet`` / ``normal_tangential``: the static friction checks' one free vertex and its contact force. Imported as
``from shapes import ...`` (pytest puts tests/ on sys.path; the scripts in benchmarks/gpu
insert it).
"""

import numpy as np


def grid(nx, ny, d):
    """Flat grid in the XZ plane (y = 0), nx * ny vertices spaced d [m], faces with +Y normals."""
    xs, zs = np.meshgrid(np.arange(nx) * d, np.arange(ny) * d, indexing="ij")
    V = np.stack([xs.ravel(), np.zeros(nx * ny), zs.ravel()], 1)
    F = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b = i * ny + j, (i + 1) * ny + j
            F += [[a, a + 1, b], [b, a + 1, b + 1]]
    return V, np.array(F)


def box(lo, hi):
    """Closed axis-aligned box from corner ``lo`` to ``hi`` [m]: 8 vertices, 12 outward-facing triangles."""
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def sheet_over_box(lift):
    """A 5 x 5 sheet (4 mm spacing, 16 mm square) ``lift`` [m] above the top (y = 0) of a 20 mm box mesh collider
    (x, z in [0, 20] mm, y in [-20, 0] mm), inset 2 mm from its sides: (V, F, box V, box F)."""
    V, F = grid(5, 5, 0.004)
    bx, bf = box((0.0, -0.02, 0.0), (0.02, 0.0, 0.02))
    return V + [0.002, lift, 0.002], F, bx, bf


def tet_block(nx, ny, nz, length, width, thickness):
    """Structured tet block on z = 0 (6 tets per cell, Kuhn split along each cell's diagonal).

    ``thickness`` [m]: a number (flat top) or a function of x (the top at z = thickness(x)).
    Returns nodes [m], tets, the base mask (z = 0) and the indices of the top nodes (the skin).
    """
    xs, ys = np.linspace(0, length, nx + 1), np.linspace(0, width, ny + 1)
    top_of = thickness if callable(thickness) else (lambda x: thickness)
    zs = None if callable(thickness) else np.linspace(0, thickness, nz + 1)
    idx = lambda i, j, k: (i * (ny + 1) + j) * (nz + 1) + k  # noqa: E731
    P = np.array([[x, y, thickness(x) * k / nz if zs is None else zs[k]] for x in xs for y in ys for k in range(nz + 1)])
    T = []
    corners = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [idx(i + a, j + b, k + d) for a, b, d in corners]
                for a, b in [(1, 2), (2, 3), (3, 7), (7, 4), (4, 5), (5, 1)]:
                    T.append([c[0], c[a], c[b], c[6]])
    top = np.flatnonzero(np.isclose(P[:, 2], [top_of(x) for x in P[:, 0]]))
    return P, np.array(T), P[:, 2] < 1e-9, top


CHECK_BLOCK_YOUNGS = (4e3, 12e3)
"""Young's modulus [Pa] of :func:`check_block`'s tets at stiffness 0 and 1."""


def check_block():
    """The 40 x 30 x 12 mm block of 864 tets (5 mm cells) that benchmarks/gpu/check_volumetric.py presses,
    benchmarks/probe_volumetric_rest.py leaves under gravity and tests/test_volumetric.py's Neo-Hookean step test
    uses: :func:`tet_block`'s (nodes, tets, base, top) and a seeded stiffness in [0, 1) per tet."""
    P, T, base, top = tet_block(8, 6, 3, 0.04, 0.03, 0.012)
    return P, T, base, top, np.random.default_rng(3).random(len(T))


def colour_conflicts(idx, colours):
    """Vertex repeats inside a colour of constraints ``idx`` [M, k] coloured ``colours`` [M] (0: valid)."""
    bad = 0
    for k in np.unique(colours):
        v = np.concatenate([np.unique(r) for r in idx[colours == k]])
        bad += len(v) - len(np.unique(v))
    return bad


def tracked_vertex_sheet():
    """A 5 x 5 sheet of 4 mm edges pinned but for its centre vertex, which only its tracking spring holds (the static
    friction checks): (V, F, centre index, pinned bool [N], track weight [N])."""
    V, F = grid(5, 5, 0.004)
    centre = len(V) // 2
    pinned = np.ones(len(V), bool)
    pinned[centre] = False
    weight = np.zeros(len(V))
    weight[centre] = 1.0
    return V, F, centre, pinned, weight


def normal_tangential(force, x, centre):
    """(normal, tangential) parts [N] of a contact ``force`` on a point ``x`` of a sphere centred at ``centre``."""
    n = (x - centre) / np.linalg.norm(x - centre)
    normal = float(force @ n)
    return normal, float(np.linalg.norm(force - normal * n))


def finger_press(head, schedule, frames=12):
    """Two scenes of the check block, each pressed 2 mm deep by its own three-capsule finger (soft minimum of
    2 mm, friction 0.5) that slides 2 mm along x while it presses: (solver, node positions [2 N, 3] float64,
    contact flags [2, S])."""
    from decafsim.sim.volumetric import VolumetricBuilder
    from decafsim.solvers import SolverVolumetric

    b = VolumetricBuilder()
    b.add_head(head)
    b.add_hand(3, friction_static=0.5, friction_kinetic=0.5, smooth=0.002)
    b.replicate(2)
    m = b.finalize("cpu")
    solver = SolverVolumetric(m, substeps=10, iterations=10, damping=10.0, schedule=schedule)
    sa, sb, c = m.state(), m.state(), m.control()
    r = 0.004
    centres = np.array([[0.015, 0.015], [0.026, 0.012]])
    x_off = np.array([-0.006, 0.0, 0.006])
    for f in range(frames):
        s = min(1.0, (f + 1) / 8)
        a, bb = [], []
        for cx, cy in centres:
            for dx in x_off:
                p = np.array([cx + dx + 0.002 * s, cy, 0.012 + r - 0.002 * s])
                a.append(p - [0.002, 0.0, 0.0])
                bb.append(p + [0.002, 0.0, 0.0])
        c.set_hand(np.array(a, np.float32), np.array(bb, np.float32), np.full((6, 2), r, np.float32))
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return solver, sa.q.numpy().astype(np.float64), sa.contact.numpy().reshape(2, -1)
