"""Training losses of DefConNet (Eq. 1-3) and DePriNet (Eq. 12), and the evaluation metrics.

All lengths come in metres; ``length_unit`` [m] expresses them in another unit before the loss is
taken (e.g. ``1e-3``: the loss of Eq. 2 in mm^2 and mm, with psi = 0.1 m = 100 mm). The paper does
not say in which unit it takes its losses; ``length_unit=1`` is Eq. 2 in metres literally.
"""

from decafsim._optional import require

torch = require("torch")
F = torch.nn.functional

__all__ = ["contact_loss", "deformation_loss", "deformation_weights", "kl_standard_normal", "cvae_loss",
           "deformation_error_mm", "contact_counts", "f1_iou"]

W_DEF_REST = 0.3  # Eq. 3: weight of vertices without ground-truth deformation
W_DEF_MOVED = 1.0
PSI = 0.1  # Eq. 3: [m] predicted displacements longer than this are penalised
REST_TOLERANCE = 1e-6  # [m] |p_hat| <= this counts as "= 0" in Eq. 3 (simulated rest vertices move ~1e-9 m)


def contact_loss(face_logits, face_labels, hand_logits, hand_labels, *, pos_weight=None):
    """Eq. 1: L_labels = BCE(c_f, c_f_hat) + BCE(c_h, c_h_hat), each the mean over vertices and batch.

    Args:
        face_logits, face_labels: float [B, V] (labels 0/1); hand_logits, hand_labels: float [B, Vh].
        pos_weight: optional weight of the positive (contact) class, as ``BCEWithLogitsLoss``; None
            (the paper) weighs both classes 1.
    Returns: scalar tensor.
    """
    pw = None if pos_weight is None else torch.as_tensor(float(pos_weight), dtype=face_logits.dtype,
                                                    device=face_logits.device)
    return (F.binary_cross_entropy_with_logits(face_logits, face_labels.to(face_logits.dtype), pos_weight=pw)
            + F.binary_cross_entropy_with_logits(hand_logits, hand_labels.to(hand_logits.dtype), pos_weight=pw))


def deformation_weights(target, *, rest_tolerance: float = REST_TOLERANCE):
    """Eq. 3, w_def per vertex: 0.3 where |p_hat| <= rest_tolerance (undeformed), 1.0 otherwise.

    Args: target: ground-truth displacements p_hat float [B, V, 3] [m]. Returns float [B, V].
    """
    moved = torch.linalg.vector_norm(target, dim=-1) > rest_tolerance
    return torch.where(moved, torch.full_like(target[..., 0], W_DEF_MOVED), torch.full_like(target[..., 0], W_DEF_REST))


def deformation_loss(pred, target, *, length_unit: float = 1.0, rest_tolerance: float = REST_TOLERANCE,
                     psi: float = PSI):
    """Eq. 2: L_def = 1/M sum_m (w_def^m |p_m - p_hat_m|^2 + b_def^m |p_m|), averaged over the batch.

    w_def from :func:`deformation_weights` and b_def^m = 1 where |p_m| > psi (Eq. 3; the indicator is
    not differentiated, |p_m| is).

    Args:
        pred, target: predicted p and ground-truth p_hat displacements float [B, V, 3] [m].
        length_unit: [m]; lengths are divided by it first (1e-3: the loss in mm^2 + mm).
        rest_tolerance: [m], see :func:`deformation_weights`; psi: [m] (0.1).
    Returns: scalar tensor.
    """
    w = deformation_weights(target, rest_tolerance=rest_tolerance)
    p, p_hat = pred / length_unit, target / length_unit
    err2 = ((p - p_hat) ** 2).sum(dim=-1)
    norm = torch.linalg.vector_norm(p, dim=-1)
    b = (norm > psi / length_unit).to(p.dtype)
    return (w * err2 + b * norm).mean()


def kl_standard_normal(mu, logvar):
    """KL(N(mu, diag(exp(logvar))) || N(0, I)) per sample = 0.5 sum(mu^2 + sigma^2 - log sigma^2 - 1).

    Args: mu, logvar: float [B, latent]. Returns float [B] [nats].
    """
    return 0.5 * (mu ** 2 + logvar.exp() - logvar - 1.0).sum(dim=-1)


def cvae_loss(pred_joints, target_joints, mu, logvar, *, length_unit: float = 1.0, kl_weight: float = 1.0):
    """Eq. 12: L_vae = |J* - J*_hat|^2 + KL(q(Z | J*_hat, Theta) || N(0, I)), batch means.

    The squared norm is summed over the Kh x 3 joint coordinates (expressed in ``length_unit`` [m]).

    Args:
        pred_joints, target_joints: float [B, Kh, 3] [m]; mu, logvar: float [B, latent].
        kl_weight: factor on the KL term (1 in Eq. 12).
    Returns: (total, reconstruction, kl) scalar tensors.
    """
    recon = (((pred_joints - target_joints) / length_unit) ** 2).sum(dim=(-2, -1)).mean()
    kl = kl_standard_normal(mu, logvar).mean()
    return recon + kl_weight * kl, recon, kl


@torch.no_grad()
def deformation_error_mm(pred, target, *, moved_threshold: float = 1e-3):
    """Per-vertex deformation error sums for DefE: (sum |p - p_hat| over all vertices [mm], count,
    sum over vertices with |p_hat| > moved_threshold [m] [mm], their count), as Python numbers.

    Args: pred, target: float [B, V, 3] [m].
    """
    err = torch.linalg.vector_norm(pred - target, dim=-1) * 1e3
    moved = torch.linalg.vector_norm(target, dim=-1) > moved_threshold
    return float(err.sum()), int(err.numel()), float(err[moved].sum()), int(moved.sum())


@torch.no_grad()
def contact_counts(logits, labels):
    """(TP, FP, FN) of contact predictions sigmoid(logit) > 0.5 against 0/1 labels, any shape."""
    pred = logits > 0.0
    true = labels > 0.5
    return int((pred & true).sum()), int((pred & ~true).sum()), int((~pred & true).sum())


def f1_iou(tp: int, fp: int, fn: int):
    """(F1, IoU) = (2TP / (2TP + FP + FN), TP / (TP + FP + FN)); both 1.0 when there is no contact
    in either the labels or the predictions (nothing to find and nothing found)."""
    if tp + fp + fn == 0:
        return 1.0, 1.0
    return 2.0 * tp / (2.0 * tp + fp + fn), tp / (tp + fp + fn)
