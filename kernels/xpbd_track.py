"""Tracking constraint of the paper's Eq. 20, C = |p - p_ref|, with a per-vertex weight.

XPBD with compliance alpha = track_compliance / weight (weight 0 switches it off):
dlambda = (-C - at lambda) / (w + at), dp = w dlambda (p - p_ref) / C, at = alpha / h^2.
"""

import warp as wp


@wp.func
def track_correction(p: wp.vec3, w: float, target: wp.vec3, weight: float, compliance: float, inv_h2: float, lam: float):
    """Pull ``p`` toward ``target`` (Eq. 20): returns (p, lambda)."""
    if w > 0.0 and weight > 0.0:
        d = p - target
        c2 = wp.dot(d, d)
        # on target (most vertices, most of the time) neither the square root of 0 nor the divisions run:
        # on CUDA such operands send them down slow subroutines (ncu saw one taken by 78 % of the shared
        # kernel's vertex lanes before this guard; see kernels/xpbd_element.element_correction)
        if not (c2 <= 1.0e-24):  # |d| > 1e-12 m; NaN targets propagate (and are reported), never skipped
            c = wp.sqrt(c2)
            at = compliance * (1.0 / weight) * inv_h2
            dlam = (-c - at * lam) * (1.0 / (w + at))
            p = p + d * (w * dlam * (1.0 / c))
            lam = lam + dlam
    return p, lam
