"""Stable Neo-Hookean tet constraints (Macklin & Mueller 2021): closed-form checks on one tet."""

import numpy as np
import pytest
import warp as wp

from decafsim.kernels.xpbd_tet import (
    polar_rotation,
    solve_tets_sequential,
    svd_rotation,
    tet_corotated_correction,
    tet_neohookean_correction,
)

REST = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], np.float64)
E, NU, RHO = 15e3, 0.45, 1000.0  # Pa, -, kg/m^3 (facial soft tissue scale)


def _lame(E, nu):
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def _volume(x):
    return np.linalg.det(np.stack([x[1] - x[0], x[2] - x[0], x[3] - x[0]], axis=1)) / 6.0


def _simulate(x_start, *, steps=200, substeps=10, iterations=5, dt=0.02, pinned=(0,)):
    """Quasi-static XPBD: predict with damped velocity, project, update (no gravity)."""
    mu, lam = _lame(E, NU)
    v0 = _volume(REST)
    dm_inv = np.linalg.inv(np.stack([REST[1] - REST[0], REST[2] - REST[0], REST[3] - REST[0]], axis=1))
    inv_mass = np.full(4, 1.0 / (RHO * v0 / 4))
    inv_mass[list(pinned)] = 0.0
    tets = wp.array([wp.vec4i(0, 1, 2, 3)], dtype=wp.vec4i, device="cpu")
    dm = wp.array([dm_inv.astype(np.float32)], dtype=wp.mat33, device="cpu")
    vol = wp.array([v0], dtype=float, device="cpu")
    mu_a = wp.array([mu], dtype=float, device="cpu")
    lam_a = wp.array([lam], dtype=float, device="cpu")
    w = wp.array(inv_mass.astype(np.float32), dtype=float, device="cpu")
    lh = wp.zeros(1, dtype=float, device="cpu")
    ld = wp.zeros(1, dtype=float, device="cpu")
    x = x_start.astype(np.float64).copy()
    vel = np.zeros_like(x)
    h = dt / substeps
    for _ in range(steps):
        for _ in range(substeps):
            pred = x + h * vel * 0.98
            q = wp.array(pred.astype(np.float32), dtype=wp.vec3, device="cpu")
            lh.zero_()
            ld.zero_()
            for _ in range(iterations):
                wp.launch(solve_tets_sequential, dim=1, inputs=[tets, dm, vol, mu_a, lam_a, w, 1.0 / (h * h), q, lh, ld],
                          device="cpu")
            new = q.numpy().astype(np.float64)
            vel = (new - x) / h
            x = new
    return x


def test_compressed_tet_recovers_its_volume():
    v0 = _volume(REST)
    squashed = REST.copy()
    squashed[1:] *= 0.7  # volume 0.343 V0
    x = _simulate(squashed)
    ratio = _volume(x) / v0
    assert abs(ratio - 1.0) < 0.01, f"volume after recovery {ratio:.4f} V0 (started at {0.7**3:.3f} V0)"
    edges = [np.linalg.norm(x[i] - x[j]) / np.linalg.norm(REST[i] - REST[j]) for i in range(4) for j in range(i + 1, 4)]
    assert max(abs(e - 1.0) for e in edges) < 0.02, f"edge length ratios {np.round(edges, 4)}"


def test_rest_state_stays_at_rest():
    x = _simulate(REST, steps=20)
    drift = np.abs(x - REST).max()
    assert drift < 1e-4 * 0.01, f"rest tet drifted {drift:.3e} m (stable Neo-Hookean rest is force-free)"


def test_constraint_gradients_match_finite_differences():
    """With w = 1, lambda = 0 and the other constraint's compliance huge, the coupled step is
    -C grad / |grad|^2 of one constraint: compare with central differences of C."""
    rng = np.random.default_rng(1)
    x = REST + rng.normal(scale=1e-3, size=REST.shape)
    dm_inv = np.linalg.inv(np.stack([REST[1] - REST[0], REST[2] - REST[0], REST[3] - REST[0]], axis=1))
    gamma = 1.2

    def c_h(y):
        F = np.stack([y[1] - y[0], y[2] - y[0], y[3] - y[0]], axis=1) @ dm_inv
        return np.linalg.det(F) - gamma

    def c_d(y):
        F = np.stack([y[1] - y[0], y[2] - y[0], y[3] - y[0]], axis=1) @ dm_inv
        return np.sqrt(np.sum(F * F))

    @wp.kernel
    def probe(xs: wp.array[wp.vec3], dm: wp.mat33, gamma: float, out: wp.array[wp.vec3], out_c: wp.array[float]):
        a0, a1, a2, a3, la, _x = tet_neohookean_correction(xs[0], xs[1], xs[2], xs[3], 1.0, 1.0, 1.0, 1.0, dm, gamma,
                                                           0.0, 1.0e20, 0.0, 0.0)
        b0, b1, b2, b3, _y, lb = tet_neohookean_correction(xs[0], xs[1], xs[2], xs[3], 1.0, 1.0, 1.0, 1.0, dm, gamma,
                                                           1.0e20, 0.0, 0.0, 0.0)
        out[0] = a0
        out[1] = a1
        out[2] = a2
        out[3] = a3
        out[4] = b0
        out[5] = b1
        out[6] = b2
        out[7] = b3
        out_c[0] = la
        out_c[1] = lb

    xs = wp.array(x.astype(np.float32), dtype=wp.vec3, device="cpu")
    out = wp.zeros(8, dtype=wp.vec3, device="cpu")
    out_c = wp.zeros(2, dtype=float, device="cpu")
    wp.launch(probe, dim=1, inputs=[xs, wp.mat33(dm_inv.astype(np.float32)), gamma, out, out_c], device="cpu")
    dx = out.numpy().astype(np.float64)
    dlam = out_c.numpy().astype(np.float64)
    for k, (c, name) in enumerate(((c_h, "hydrostatic"), (c_d, "deviatoric"))):
        grad = np.zeros((4, 3))
        eps = 1e-7
        for i in range(4):
            for d in range(3):
                p, m = x.copy(), x.copy()
                p[i, d] += eps
                m[i, d] -= eps
                grad[i, d] = (c(p) - c(m)) / (2 * eps)
        # dx_i = grad_i C * dlambda with dlambda = -C / |grad|^2
        expected = grad * (-c(x) / np.sum(grad * grad))
        got = dx[4 * k: 4 * k + 4]
        err = np.abs(got - expected).max() / np.abs(expected).max()
        assert err < 2e-3, f"{name} correction differs from the FD gradient by {err:.2e} (relative)"
        assert dlam[k] == pytest.approx(-c(x) / np.sum(grad * grad), rel=2e-3)


# ---------------------------------------------------------------------------------------------
# rotation extraction of the corotated pair (polar_rotation vs wp.svd3 vs numpy)


@wp.kernel
def _rotations_kernel(f: wp.array[wp.mat33], r_polar: wp.array[wp.mat33], r_svd: wp.array[wp.mat33]):
    i = wp.tid()
    r_polar[i] = polar_rotation(f[i])
    r_svd[i] = svd_rotation(f[i])


def _rotations(f):
    fa = wp.array(f.astype(np.float32), dtype=wp.mat33, device="cpu")
    rp = wp.zeros(len(f), dtype=wp.mat33, device="cpu")
    rs = wp.zeros(len(f), dtype=wp.mat33, device="cpu")
    wp.launch(_rotations_kernel, dim=len(f), inputs=[fa, rp, rs], device="cpu")
    return rp.numpy().astype(np.float64), rs.numpy().astype(np.float64)


def _random_rotations(rng, n):
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1.0
    return q


def _closest_rotation(f):
    """Closest proper rotation (numpy float64): U diag(1, 1, det(U V^T)) V^T."""
    u, _, vt = np.linalg.svd(f)
    d = np.ones((len(f), 3))
    d[:, 2] = np.sign(np.linalg.det(u @ vt))
    return (u * d[:, None, :]) @ vt


def test_polar_rotation_matches_the_svd_polar_rotation_on_random_f():
    rng = np.random.default_rng(7)
    n = 2000
    # near-rest tets (small strain on a large rotation), moderate and strongly stretched ones
    small = _random_rotations(rng, n) @ (np.eye(3) + rng.normal(scale=0.02, size=(n, 3, 3)))
    gauss = np.eye(3) + rng.normal(scale=0.4, size=(n, 3, 3))
    gauss = gauss[np.linalg.det(gauss) > 0.05]
    sig = np.exp(rng.uniform(np.log(0.2), np.log(5.0), size=(n, 3)))
    spd = _random_rotations(rng, n) @ (sig[:, :, None] * np.transpose(_random_rotations(rng, n), (0, 2, 1)))
    f = np.concatenate([small, gauss, spd])
    rp, rs = _rotations(f)
    ref = _closest_rotation(f)
    err_p = np.abs(rp - ref).max(axis=(1, 2))
    err_s = np.abs(rs - ref).max(axis=(1, 2))
    orth = np.abs(np.transpose(rp, (0, 2, 1)) @ rp - np.eye(3)).max()
    assert err_p.max() < 1e-5, f"polar_rotation vs numpy polar rotation: max |dR| {err_p.max():.2e} (F #{err_p.argmax()})"
    # wp.svd3 (float32 Jacobi) is itself off by up to ~1e-2 on stretched F (3e-5 near rest):
    # the Newton rotation is at least as close to the float64 polar rotation on every F
    worse = err_p - err_s
    assert worse.max() < 1e-6, (f"polar_rotation less accurate than wp.svd3 by {worse.max():.2e} on F #{worse.argmax()} "
                                f"(svd3 max error {err_s.max():.2e})")
    assert orth < 1e-5 and np.all(np.linalg.det(rp) > 0.999), f"R^T R - I {orth:.2e}, min det {np.linalg.det(rp).min()}"


def test_polar_rotation_of_inverted_and_flat_tets_is_the_closest_rotation():
    rng = np.random.default_rng(3)
    n = 300
    sig = np.exp(rng.uniform(np.log(0.3), np.log(3.0), size=(n, 3)))
    sig[:, 2] *= -1.0  # one axis inverted, det F < 0
    f = _random_rotations(rng, n) @ (sig[:, :, None] * np.transpose(_random_rotations(rng, n), (0, 2, 1)))
    flat = _random_rotations(rng, 20) @ np.diag([1.2, 0.9, 0.0])  # det F = 0
    f = np.concatenate([f, flat])
    rp, _ = _rotations(f)
    dets = np.linalg.det(rp)
    assert np.all(np.abs(dets - 1.0) < 1e-4), f"det R of inverted/flat F: min {dets.min():.6f}, max {dets.max():.6f}"
    # closest rotation when the smallest singular value is unique (always for the inverted set here
    # unless two |sigma| tie; compare the objective, which is unique even then)
    ref = _closest_rotation(f)
    obj_p = np.linalg.norm(f - rp, axis=(1, 2))
    obj_r = np.linalg.norm(f - ref, axis=(1, 2))
    assert np.all(obj_p <= obj_r + 1e-5), f"||F - R|| above the optimum by {np.max(obj_p - obj_r):.2e}"


@wp.kernel
def _corotated_iterate(x: wp.array[wp.vec3], dm_inv: wp.mat33, w: float, alpha_h: float, alpha_d: float, iters: int):
    lh = float(0.0)
    ld = float(0.0)
    for _ in range(iters):
        d0, d1, d2, d3, dlh, dld = tet_corotated_correction(x[0], x[1], x[2], x[3], 0.0, w, w, w, dm_inv,
                                                            alpha_h, alpha_d, lh, ld)
        x[0] = x[0] + d0
        x[1] = x[1] + d1
        x[2] = x[2] + d2
        x[3] = x[3] + d3
        lh = lh + dlh
        ld = ld + dld


def _corotated_run(x_start, iters, *, compliant=True):
    mu, lam = _lame(E, NU)
    v0 = _volume(REST)
    dm_inv = np.linalg.inv(np.stack([REST[1] - REST[0], REST[2] - REST[0], REST[3] - REST[0]], axis=1))
    h = 0.002
    x = wp.array(x_start.astype(np.float32), dtype=wp.vec3, device="cpu")
    wp.launch(_corotated_iterate, dim=1, device="cpu",
              inputs=[x, wp.mat33(*dm_inv.astype(np.float32).ravel()), float(1.0 / (RHO * v0 / 4)),
                      float(compliant) / (h * h * lam * v0), float(compliant) / (h * h * 2 * mu * v0), iters])
    return x.numpy().astype(np.float64)


def test_corotated_rest_tet_stays_at_rest_and_a_stretched_one_returns_to_a_rotation():
    rot = _random_rotations(np.random.default_rng(5), 1)[0]
    rest = REST @ rot.T + np.array([0.1, -0.2, 0.05])
    x = _corotated_run(rest, 50)
    drift = np.abs(x - rest).max()
    assert drift < 1e-8, f"rotated rest tet drifted {drift:.3e} m under the corotated pair"
    stretched = rest.copy()
    stretched[1:] = rest[0] + (rest[1:] - rest[0]) @ np.diag([1.3, 0.8, 1.1])
    x = _corotated_run(stretched, 400, compliant=False)  # hard constraints: F -> a rotation
    ds = np.stack([x[1] - x[0], x[2] - x[0], x[3] - x[0]], axis=1)
    dm_inv = np.linalg.inv(np.stack([REST[1] - REST[0], REST[2] - REST[0], REST[3] - REST[0]], axis=1))
    f = ds @ dm_inv
    sv = np.linalg.svd(f, compute_uv=False)
    assert np.abs(sv - 1.0).max() < 2e-3, f"singular values of F after 400 hard corotated projections {np.round(sv, 5)}"
