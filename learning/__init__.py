"""decafsim.learning: DefConNet and DePriNet (paper Sec. 3.2-3.4) trained on decafsim datasets (torch).

The only part of decafsim that imports torch. ``import decafsim`` does not import this package.

- :mod:`.data`: :class:`FrameDataset` (per-frame crops, displacements, contacts; Theta and canonical
  hand joints for DePriNet), :class:`EpisodeBlockSampler`, :func:`split_episodes`.
- :mod:`.networks`: :class:`ResNet18Encoder`, :class:`DefConNet`, :class:`DePriNet`, :func:`sample_weights`.
- :mod:`.losses`: Eq. 1 (:func:`contact_loss`), Eq. 2-3 (:func:`deformation_loss`), Eq. 12 (:func:`cvae_loss`).
- :mod:`.train`: :class:`TrainConfig`, :func:`train`, :func:`evaluate`, :func:`load_checkpoint`.
- :mod:`.evaluation`: :func:`evaluate_checkpoint` (a checkpoint on a dataset, totals and per episode),
  :func:`write_evaluation`, :func:`plot_deformation`, :func:`plot_hand_joints`.
- :mod:`.fitting`: the global fitting of Sec. 3.3 (Eq. 4-11, 13): :func:`fit_sequence`, :class:`FitConfig`,
  :class:`FitInputs`, :class:`FitResult`; its geometric terms run in Warp kernels on wp.Tape (:mod:`.fitting_terms`).
- :mod:`.inference`: :func:`defconnet_predictions` for an episode, :func:`set_torch_threads` (what the commands need).
- :mod:`.flip`: left hands through the right-hand DefConNet by mirroring (paper Sec. 5.1), NumPy only.

See docs/learning.md, docs/fitting.md and docs/capture.md.
"""

from .data import (CONDITION_DIM, EpisodeBlockSampler, FrameDataset, canonical_hand_joints, conditioning_vector,
                   head_rotation_in_camera, manifest_digest, rotation_6d, split_episodes)
from .losses import contact_loss, cvae_loss, deformation_loss, kl_standard_normal
from .networks import DefConNet, DePriNet, MLPDecoder, ResNet18Encoder, sample_weights
from .train import (Checkpoint, CheckpointError, TrainingError, TrainConfig, TrainResult, build_network, compute_loss, evaluate,
                    load_checkpoint, plot_loss_curve, save_checkpoint, train)
from .evaluation import evaluate_checkpoint, plot_deformation, plot_hand_joints, write_evaluation
from .fitting import DepthPriorSamples, FitConfig, FitInputs, FitParams, FitResult, fit_metrics, fit_sequence
from .inference import defconnet_predictions, set_torch_threads

__all__ = [
    "FrameDataset", "EpisodeBlockSampler", "split_episodes", "conditioning_vector", "canonical_hand_joints",
    "head_rotation_in_camera", "rotation_6d", "manifest_digest", "CONDITION_DIM",
    "ResNet18Encoder", "MLPDecoder", "DefConNet", "DePriNet", "sample_weights",
    "contact_loss", "deformation_loss", "kl_standard_normal", "cvae_loss",
    "TrainConfig", "TrainResult", "Checkpoint", "CheckpointError", "TrainingError", "build_network", "compute_loss", "evaluate",
    "train", "save_checkpoint", "load_checkpoint", "plot_loss_curve",
    "evaluate_checkpoint", "write_evaluation", "plot_deformation", "plot_hand_joints",
    "FitConfig", "FitInputs", "FitParams", "FitResult", "DepthPriorSamples", "fit_sequence", "fit_metrics",
    "set_torch_threads", "defconnet_predictions",
]
