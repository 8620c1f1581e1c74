"""What the commands ask of torch, kept inside learning/: the thread count, DefConNet's predictions for an episode."""

import torch

__all__ = ["set_torch_threads", "defconnet_predictions"]


def set_torch_threads(threads) -> None:
    """torch's CPU thread count (None: leave torch's choice)."""
    if threads is not None:
        torch.set_num_threads(int(threads))


def defconnet_predictions(checkpoint, root, episode_index: int, frames=None) -> dict:
    """DefConNet's displacement [T, V, 3] [m] and contact probabilities (sigmoid of the logits) for one episode.

    A left-hand episode is seen mirrored (:class:`~decafsim.learning.data.FrameDataset` flips its crops) and the
    predictions are mapped back to the episode's own frame (:func:`~decafsim.learning.flip.flip_prediction`).

    Args:
        checkpoint: a DefConNet checkpoint path. root: the dataset folder. episode_index: the episode's position in
            the dataset (id order). frames: frame indices (None: all); windows of the network's T frames end at each.

    Raises:
        CheckpointError: the checkpoint is not a DefConNet.
    """
    from decafsim.errors import CheckpointError

    from .data import FrameDataset
    from .flip import flip_prediction
    from .train import load_checkpoint

    ck = load_checkpoint(checkpoint, dataset=root)
    if ck.network != "defconnet":
        raise CheckpointError(f"{checkpoint}: a {ck.network} checkpoint, --defconnet needs a DefConNet")
    ds = FrameDataset(root, episodes=[int(episode_index)], image_size=ck.dataset.get("image_size") or ck.config.image_size,
                      sequence_length=ck.model.sequence_length)
    sel = range(len(ds)) if frames is None else frames
    items = [ds[int(i)] for i in sel]
    with torch.no_grad():
        out = ck.model(torch.stack([it["face_image"] for it in items]), torch.stack([it["hand_image"] for it in items]))
    pred = {"displacement": out["displacement"].double().numpy(),
            "face_contact": torch.sigmoid(out["face_contact_logits"]).double().numpy(),
            "hand_contact": torch.sigmoid(out["hand_contact_logits"]).double().numpy()}
    return flip_prediction(pred, ds.mirror(0)) if ds.flipped(0) else pred
