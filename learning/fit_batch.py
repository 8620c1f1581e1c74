"""Several sequences in one global fit (:func:`decafsim.learning.fitting.fit_sequences`): stacking and splitting.

B sequences of T frames each become one fit of B x T frames whose objective is the sum of the B sequences'
objectives: no parameter is shared between sequences (each has its own head and hand shape), the temporal terms
stay inside each sequence and every per-frame mean stays a mean over its own T frames. Each sequence's gradient is
then the gradient of its own fit, and Adam's element-wise steps are the ones it would take alone (up to the float
rounding of the batched products). What one optimiser step costs in launches is paid once for the batch.
"""

import dataclasses

import numpy as np

from decafsim.errors import ShapeError

from .fit_inputs import FitInputs
from .fit_params import FitParams

__all__ = ["stack_inputs", "stack_params", "split_params", "SHARED_FIELDS"]

#: FitParams fields held once per sequence (the others have one row per frame).
SHARED_FIELDS = ("head_shape", "hand_shape")

_PER_FRAME_INPUTS = ("face_keypoints2d", "face_confidence", "hand_keypoints2d", "hand_confidence", "camera_K",
                     "world_to_camera", "face_contact", "hand_contact", "displacement0")


def stack_inputs(inputs: list) -> FitInputs:
    """One :class:`FitInputs` of B x T frames from B sequences of T frames (sequence b holds frames b T .. b T + T - 1).

    Raises:
        ShapeError: no sequence, sequences of different frame counts, image sizes or landmark vertices.
    """
    if not inputs:
        raise ShapeError("fit_sequences: no sequences given")
    first = inputs[0]
    if len(inputs) == 1:
        return first
    for k, x in enumerate(inputs[1:], 1):
        if x.frame_count != first.frame_count:
            raise ShapeError(f"fit_sequences: sequence {k} ({x.source}) has {x.frame_count} frames, sequence 0 "
                             f"{first.frame_count}; a batch fits sequences of one length")
        if tuple(x.image_size) != tuple(first.image_size):
            raise ShapeError(f"fit_sequences: sequence {k} has image size {tuple(x.image_size)}, sequence 0 "
                             f"{tuple(first.image_size)}")
        if not np.array_equal(x.face_landmark_indices, first.face_landmark_indices):
            raise ShapeError(f"fit_sequences: sequence {k} has other face landmark vertices than sequence 0")
    cat = {name: np.concatenate([np.asarray(getattr(x, name)) for x in inputs]) for name in _PER_FRAME_INPUTS}
    k3 = [x.hand_keypoints3d for x in inputs]
    # a known identity stays with its sequence (fit_sequences reads each sequence's own)
    return dataclasses.replace(first, **cat, ground_truth=None, rgb=None, head_shape=None, hand_shape=None,
                               hand_keypoints3d=None if any(k is None for k in k3) else np.concatenate(k3),
                               source=f"{len(inputs)} sequences: " + "; ".join(x.source for x in inputs))


def stack_params(params: list) -> dict:
    """Field -> array of B :class:`FitParams` of T frames each: per-frame fields concatenated ([B T, ...]), the shared
    ones as they are for one sequence ([S]) and stacked ([B, S]) for several."""
    out = {}
    for f in dataclasses.fields(FitParams):
        arrays = [getattr(p, f.name) for p in params]
        if f.name in SHARED_FIELDS:
            out[f.name] = arrays[0] if len(arrays) == 1 else np.stack(arrays)
        else:
            out[f.name] = np.concatenate(arrays)
    return out


def split_params(arrays: dict, count: int, frames: int) -> list:
    """The inverse of :func:`stack_params`: ``count`` :class:`FitParams` of ``frames`` frames each."""
    out = []
    for b in range(count):
        rows = slice(b * frames, (b + 1) * frames)
        out.append(FitParams(**{name: (a if count == 1 else a[b]) if name in SHARED_FIELDS else a[rows]
                                for name, a in arrays.items()}))
    return out
