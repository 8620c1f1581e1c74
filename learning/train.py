"""Training DefConNet and DePriNet on a decafsim dataset (CPU, deterministic).

``train(data, out, TrainConfig(network="defconnet"))``: Adam with lr 3e-4 (paper Sec. 5.1
implementation and training details), a train / validation split by episode, metrics per epoch, checkpoints and a
metrics JSON under ``out``. Same seed, same data, same torch build and thread count -> bitwise
the same weights (``torch.use_deterministic_algorithms`` is on while training).

Losses: DefConNet L = L_labels (Eq. 1) + deformation_weight * L_def (Eq. 2-3, lengths in
``displacement_unit``); DePriNet L_vae (Eq. 12, lengths in ``joint_unit``).

Metrics (validation episodes; the training episodes when there is no validation split):
``defe_mm`` mean |p - p_hat| over all vertices and frames [mm] (DefE), ``defe_moved_mm`` the same
over vertices with |p_hat| > 1 mm, ``face_f1`` / ``face_iou`` / ``hand_f1`` / ``hand_iou`` of
contacts sigmoid > 0.5, micro-averaged over all (frame, vertex) pairs; DePriNet ``mpjpe_recon_mm``
(decoder at z = mu), ``mpjpe_prior_mm`` (decoder at z = 0) [mm], ``kl``.

A checkpoint (``torch.save`` of plain types) holds: format ``decafsim-checkpoint``, version, the
network name and its constructor arguments, the :class:`TrainConfig`, the ``state_dict``, the epoch
and its metrics, and the dataset: folder, manifest digest
(:func:`decafsim.learning.data.manifest_digest`), vertex counts, crop and image size, sequence length
T, the train and validation episode ids, the ids of the left-hand ones (a DefConNet learns them flipped into the
right-hand frame, :mod:`decafsim.learning.flip`). :func:`load_checkpoint` restores the network in evaluation
mode. DefConNet's T (``sequence_length``) is in the network arguments and the config; a checkpoint
written before T existed loads as T = 1 (single frames).
"""

import dataclasses
import json
import math
import os
from dataclasses import dataclass

from decafsim._optional import require
from decafsim.errors import CheckpointError, DatasetError, TrainingError

from . import losses as L
from .data import (CONDITION_DIM, NETWORKS, EpisodeBlockSampler, FrameDataset, check_sequence_length,
                   episodes_in_memory, manifest_digest, split_episodes)
from .detector import DetectorModel
from .networks import DefConNet, DePriNet, load_encoder_weights

torch = require("torch")

__all__ = ["TrainConfig", "TrainResult", "Checkpoint", "CheckpointError", "TrainingError", "build_network", "compute_loss",
           "training_device",
           "evaluate", "train", "save_checkpoint", "load_checkpoint", "plot_loss_curve",
           "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "DEFAULT_SEQUENCE_LENGTH", "DEFAULT_CONTACT_POS_WEIGHT"]

CHECKPOINT_FORMAT = "decafsim-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_FILE, BEST_FILE, METRICS_FILE, CURVE_FILE = "checkpoint.pt", "best.pt", "metrics.json", "loss_curve.png"
DEFAULT_SEQUENCE_LENGTH = 5
"""DefConNet's default window T: "T = 5 frames" (paper Sec. 3.1)."""
LR_SCHEDULES = ("constant", "cosine")
DEFAULT_CONTACT_POS_WEIGHT = 4.0
"""DefConNet's default weight of the contact class in Eq. 1's BCE (the paper weighs both classes 1). Eq. 1 with weight
w puts the metrics' decision sigmoid > 0.5 at a contact probability of 1 / (1 + w) = 0.2, near the F1-optimal
threshold of calibrated probabilities (F1 / 2: 0.2 at F1 0.4); unweighted, contacts (~1 % of the head's vertices, ~2 %
of the hand's) are predicted where their probability exceeds 1/2, which few vertices reach."""
RESUME_FILE = "resume.pt"
"""After every epoch: the network, Adam's state, the random generator, the history so far (``train(resume=True)``)."""


@dataclass
class TrainConfig:
    """Training settings (all stored in the checkpoint).

    Attributes:
        network: "defconnet" or "deprinet". epochs >= 1; batch_size >= 2 (batch norm);
        lr: Adam learning rate (3e-4, paper); seed: weights, shuffling, split and CVAE noise.
        image_size: crop side [px] fed to DefConNet (None: the stored crop size; 224 in the paper).
        val_fraction: share of the episodes held out for validation (by episode).
        decoder_hidden: DefConNet decoder width (1024); cvae_hidden, latent: DePriNet (128, 50).
        displacement_unit [m]: DefConNet output unit and length unit of Eq. 2 (1e-3: mm).
        joint_unit [m]: DePriNet joint unit and length unit of Eq. 12 (0.1: 10 cm), which sets how much the KL
            term weighs against the reconstruction (the paper does not state its units); chosen by the validation
            MPJPE of prior samples (benchmarks/probe_depth_prior.py: 40 mm at 0.1 m, 76 mm at 1 cm).
        deformation_weight: factor on L_def.
        contact_pos_weight: DefConNet: BCE positive-class weight (:data:`DEFAULT_CONTACT_POS_WEIGHT`, 4; None or 1:
            the paper's unweighted Eq. 1; None for DePriNet).
        contact_prior_init: DefConNet: start the contact decoders' output biases at logit of each vertex's contact
            rate over the training frames (:meth:`~decafsim.learning.networks.DefConNet.init_contact_bias`; False:
            torch's initialisation, every vertex near 1/2).
        lr_schedule: "constant" (``lr`` throughout, the paper's) or "cosine" (step s of S: lr (1 + cos(pi s / S)) / 2).
        kl_weight: factor on the KL term of Eq. 12 (1).
        rest_tolerance [m]: |p_hat| at most this counts as undeformed in Eq. 3.
        cache_episodes: episodes shuffled together (64). DefConNet's training keeps at least as many episodes
            decompressed in memory, and every training episode where they fit in a quarter of the machine's memory
            (:func:`~decafsim.learning.data.episodes_in_memory`; ~11 MB an episode of 30 frames with 224 px crops
            on the default head), so each is read once per run. Blocks of few episodes see few actions at a time,
            and the decoders drift to them between blocks: with one-hot action features in place of the encoders,
            blocks of 8 episodes left the validation contact F1 0.01-0.03 below a full shuffle after 1,000-3,000
            steps and 0.2 below after 300.
        sequence_length: DefConNet's frames per prediction T (None: the paper's 5 for DefConNet, Sec. 3.1; 1
            for DePriNet, which takes 1 only): the causal window t-T+1 .. t of
            :class:`~decafsim.learning.data.FrameDataset`.
        detector_noise: DePriNet: ``scale`` of the :class:`~decafsim.learning.detector.DetectorModel` whose
            keypoints and confidences make Theta (1: published detector errors; the fit uses the same model).
        encoder_weights: DefConNet: a local ResNet-18 state dict (torchvision layout, e.g. ImageNet
            weights) loaded into both encoders before training (None: random initialisation; nothing is
            downloaded).
    """

    network: str = "defconnet"
    epochs: int = 10
    batch_size: int = 8
    lr: float = 3e-4
    seed: int = 0
    image_size: int | None = None
    val_fraction: float = 0.2
    decoder_hidden: int = 1024
    cvae_hidden: int = 128
    latent: int = 50
    displacement_unit: float = 1e-3
    joint_unit: float = 0.1
    deformation_weight: float = 1.0
    contact_pos_weight: float | None = DEFAULT_CONTACT_POS_WEIGHT
    kl_weight: float = 1.0
    rest_tolerance: float = L.REST_TOLERANCE
    cache_episodes: int = 64
    sequence_length: int | None = None
    detector_noise: float = 1.0
    encoder_weights: str | None = None
    contact_prior_init: bool = True
    lr_schedule: str = "constant"

    def __post_init__(self):
        if self.network not in NETWORKS:
            raise ValueError(f"TrainConfig: network {self.network!r} must be one of {NETWORKS}")
        if int(self.epochs) < 1 or int(self.batch_size) < 2 or not self.lr > 0:
            raise ValueError(f"TrainConfig: epochs {self.epochs} >= 1, batch_size {self.batch_size} >= 2 (batch norm) "
                             f"and lr {self.lr} > 0 are required")
        if not 0.0 <= float(self.val_fraction) < 1.0:
            raise ValueError(f"TrainConfig: val_fraction {self.val_fraction} must be in [0, 1)")
        if self.contact_pos_weight is not None and not (math.isfinite(float(self.contact_pos_weight))
                                                        and float(self.contact_pos_weight) > 0):
            raise ValueError(f"TrainConfig: contact_pos_weight {self.contact_pos_weight} must be finite and > 0 (or None)")
        if self.image_size is not None and int(self.image_size) < 32:
            raise ValueError(f"TrainConfig: image_size {self.image_size} px must be >= 32")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig: lr_schedule {self.lr_schedule!r} must be one of {LR_SCHEDULES}")
        if self.network != "defconnet":
            self.contact_pos_weight = None  # DePriNet has no contact term
        if self.sequence_length is None:
            self.sequence_length = DEFAULT_SEQUENCE_LENGTH if self.network == "defconnet" else 1
        self.sequence_length = check_sequence_length(self.sequence_length, where="TrainConfig")
        if self.network != "defconnet" and self.sequence_length != 1:
            raise ValueError(f"TrainConfig: sequence_length {self.sequence_length} is for DefConNet; {self.network} "
                             "reads one frame (sequence_length=1)")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TrainResult:
    """What :func:`train` returns: the trained network (evaluation mode), per-epoch metrics
    (list of dicts), per-step training losses, and the files written (None without ``out``)."""

    model: object
    history: list
    step_losses: list
    checkpoint: str | None
    best: str | None
    metrics_path: str | None


@dataclass
class Checkpoint:
    """A loaded checkpoint: ``model`` (evaluation mode), ``network`` name, ``config``
    (:class:`TrainConfig`), ``dataset`` (dict, see the module docstring), ``epoch``, ``metrics``.

    A DefConNet is called ``model(face, hand)`` with crops float [B, T, 3, P, P] (T =
    ``model.sequence_length`` = ``config.sequence_length``, frames oldest first, the predicted frame
    last), or [B, 3, P, P] when T = 1: ``FrameDataset(..., sequence_length=model.sequence_length)``
    builds such items."""

    model: object
    network: str
    config: TrainConfig
    dataset: dict
    epoch: int
    metrics: dict


def _network_args(config: TrainConfig, face_vertex_count: int, hand_vertex_count: int) -> dict:
    if config.network == "defconnet":
        return {"face_vertex_count": int(face_vertex_count), "hand_vertex_count": int(hand_vertex_count),
                "hidden": int(config.decoder_hidden), "displacement_unit": float(config.displacement_unit),
                "sequence_length": int(config.sequence_length)}
    return {"condition_dim": CONDITION_DIM, "joint_count": 21, "hidden": int(config.cvae_hidden),
            "latent": int(config.latent), "joint_unit": float(config.joint_unit)}


def _make(network: str, args: dict):
    return DefConNet(**args) if network == "defconnet" else DePriNet(**args)


def build_network(config: TrainConfig, *, face_vertex_count: int, hand_vertex_count: int):
    """The network ``config.network`` for V head and Vh hand vertices, initialised from ``config.seed``."""
    torch.manual_seed(int(config.seed))
    model = _make(config.network, _network_args(config, face_vertex_count, hand_vertex_count))
    if config.network == "defconnet" and config.encoder_weights:
        load_encoder_weights(model, config.encoder_weights)
    return model


def compute_loss(model, batch: dict, config: TrainConfig, *, generator=None, with_parts: bool = True):
    """Training loss of one batch (items of :class:`FrameDataset`, stacked): (scalar tensor, dict of
    float parts, the network's output dict), DefConNet Eq. 1 + Eq. 2, DePriNet Eq. 12 (``generator``
    drives the CVAE noise). ``with_parts`` False leaves the dict empty: reading the parts back waits for the
    device, which a training step on CUDA should not (:func:`train`)."""
    if config.network == "defconnet":
        out = model(batch["face_image"], batch["hand_image"])
        lab = L.contact_loss(out["face_contact_logits"], batch["face_contact"], out["hand_contact_logits"],
                             batch["hand_contact"], pos_weight=config.contact_pos_weight)
        dfm = L.deformation_loss(out["displacement"], batch["displacement"], length_unit=config.displacement_unit,
                                 rest_tolerance=config.rest_tolerance)
        return lab + config.deformation_weight * dfm, (
            {"labels": lab.item(), "deformation": dfm.item()} if with_parts else {}), out
    out = model(batch["hand_joints"], batch["condition"], generator=generator)
    total, recon, kl = L.cvae_loss(out["joints"], batch["hand_joints"], out["mu"], out["logvar"],
                                   length_unit=config.joint_unit, kl_weight=config.kl_weight)
    return total, (
        {"reconstruction": recon.item(), "kl": kl.item()} if with_parts else {}), out


LOSS_READ_EVERY = {"cpu": 1, "cuda": 50}
"""Training steps between reads of their losses back to the host, by device type (1 where not listed). On a GPU a
read waits for the device, so reading every step would serialise the host's batching of the next step with the GPU's
work on this one; a non-finite loss is still reported with its own step, at most this many steps later. On the CPU
every step is read before its update, as a non-finite loss then changes nothing."""


def _read_losses(pending, step_losses, tot, n, *, epoch, lr, bar):
    """The losses of ``pending`` steps read back in one wait: each checked, appended to ``step_losses`` and summed,
    weighted by its batch size, into (``tot``, ``n``), which are returned; ``pending`` is emptied."""
    if not pending:
        return tot, n
    values = torch.stack([loss for loss, _ in pending]).tolist()
    for (_, b), lv in zip(pending, values):
        if not math.isfinite(lv):
            raise TrainingError(f"train: non-finite loss {lv} at epoch {epoch}, step {len(step_losses) + 1}; "
                                f"lower the learning rate ({lr})")
        tot, n = tot + lv * b, n + b
        step_losses.append(lv)
    if bar is not None:
        bar.update(len(values))
        bar.set_postfix(loss=f"{values[-1]:.4g}")
    pending.clear()
    return tot, n


def _batches(dataset, indices, batch_size, *, drop_single, device=None):
    idx = list(indices)
    for s in range(0, len(idx), batch_size):
        chunk = idx[s : s + batch_size]
        if drop_single and len(chunk) < 2:
            continue  # batch norm cannot train on one sample
        yield dataset.batch(chunk, device)


def training_device(device=None):
    """The ``torch.device`` to train on: None or "cpu" (the default), "cuda" / "cuda:N".

    On CUDA, deterministic algorithms (which :func:`train` turns on) need cuBLAS's fixed workspace: the
    ``CUBLAS_WORKSPACE_CONFIG`` environment variable is set to ":4096:8" unless the user set it.

    Raises:
        TrainingError: an unknown device string, or CUDA asked for where torch sees no GPU.
    """
    try:
        dev = torch.device("cpu" if device is None else device)
    except (RuntimeError, TypeError) as exc:
        raise TrainingError(f"device {device!r}: not a torch device ({exc}); use cpu or cuda[:N]") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainingError(f"device {device!r}: torch {torch.__version__} sees no CUDA GPU here; train on cpu")
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    elif dev.type != "cpu":
        raise TrainingError(f"device {device!r}: training runs on cpu or cuda[:N]")
    return dev


@torch.no_grad()
def evaluate(model, dataset, config: TrainConfig) -> dict:
    """Loss and metrics (module docstring) of ``model`` over every frame of ``dataset``, in evaluation mode."""
    was = model.training
    model.eval()
    dev = next(model.parameters()).device
    gen = torch.Generator(device=dev).manual_seed(int(config.seed) + 7)
    sums, frames = {}, 0
    cnt = {"face": [0, 0, 0], "hand": [0, 0, 0]}
    de = [0.0, 0, 0.0, 0]
    jerr = {"recon": 0.0, "prior": 0.0, "n": 0}
    try:
        sampler = EpisodeBlockSampler(dataset, block_episodes=config.cache_episodes, shuffle=False)
        for batch in _batches(dataset, sampler, config.batch_size, drop_single=False, device=dev):
            b = len(batch["episode"])
            loss, parts, out = compute_loss(model, batch, config, generator=gen)
            for k, v in {"loss": loss.item(), **parts}.items():
                sums[k] = sums.get(k, 0.0) + v * b
            frames += b
            if config.network == "defconnet":
                for i, v in enumerate(L.deformation_error_mm(out["displacement"], batch["displacement"])):
                    de[i] += v
                for side, key in (("face", "face_contact"), ("hand", "hand_contact")):
                    for i, v in enumerate(L.contact_counts(out[f"{side}_contact_logits"], batch[key])):
                        cnt[side][i] += v
            else:
                mu, _ = model.encode(batch["hand_joints"], batch["condition"])
                for name, z in (("recon", mu), ("prior", torch.zeros_like(mu))):
                    err = torch.linalg.vector_norm(model.decode(z, batch["condition"]) - batch["hand_joints"], dim=-1)
                    jerr[name] += float(err.sum()) * 1e3
                jerr["n"] += int(batch["hand_joints"].shape[0] * batch["hand_joints"].shape[1])
    finally:
        model.train(was)
    m = {k: v / max(frames, 1) for k, v in sums.items()}
    if config.network == "defconnet":
        m["defe_mm"] = de[0] / max(de[1], 1)
        m["defe_moved_mm"] = de[2] / de[3] if de[3] else None
        for side in ("face", "hand"):
            m[f"{side}_f1"], m[f"{side}_iou"] = L.f1_iou(*cnt[side])
    else:
        m["mpjpe_recon_mm"] = jerr["recon"] / max(jerr["n"], 1)
        m["mpjpe_prior_mm"] = jerr["prior"] / max(jerr["n"], 1)
    return m


def _progress(total, enabled):
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="batch", desc="train", disable=not enabled, dynamic_ncols=True)


def _atomic(path, write):
    tmp = f"{path}.tmp"
    write(tmp)
    os.replace(tmp, path)


def _write_text(path, text):
    with open(path, "w") as f:
        f.write(text)


def save_checkpoint(path, model, config: TrainConfig, dataset_info: dict, *, epoch: int, metrics: dict):
    """Write a checkpoint (module docstring) to ``path`` atomically (temporary file + rename)."""
    net_args = _network_args(config, dataset_info["face_vertex_count"], dataset_info["hand_vertex_count"])
    blob = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "network": config.network,
            "network_args": net_args, "config": config.to_dict(),
            "state_dict": {k: v.detach().to("cpu") for k, v in model.state_dict().items()},
            "epoch": int(epoch), "metrics": metrics, "dataset": dataset_info, "torch_version": str(torch.__version__),
            "torch_threads": torch.get_num_threads()}
    _atomic(os.fspath(path), lambda p: torch.save(blob, p))


def load_checkpoint(path, *, dataset=None) -> Checkpoint:
    """Restore a checkpoint written by :func:`train` / :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file.
        dataset: optional :class:`FrameDataset` (or dataset folder) the network will be used on; its
            vertex counts must match the checkpoint's.

    Raises:
        CheckpointError: missing or unreadable file, not a decafsim checkpoint, another version, a
            state dict that does not fit the network, or a dataset of other vertex counts.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such checkpoint file; train one with `decafsim train`")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, pickle / zip errors, EOFError ...
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc}); it is truncated or "
                              "not a torch file: retrain or restore it") from exc
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"{path}: format {found!r} is not {CHECKPOINT_FORMAT!r}; not a decafsim checkpoint")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {blob.get('version')!r}, this decafsim reads "
                              f"{CHECKPOINT_VERSION}; retrain with this release")
    network = blob.get("network")
    if network not in NETWORKS:
        raise CheckpointError(f"{path}: unknown network {network!r}, expected one of {NETWORKS}")
    try:
        # a checkpoint from before windows stores no sequence_length: its network read single frames
        config = TrainConfig(**{"sequence_length": 1, **blob["config"]})
        model = _make(network, blob["network_args"])
        model.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: the stored network does not load ({type(exc).__name__}: {exc}); "
                              "the file is damaged or from another decafsim; retrain") from exc
    model.eval()
    info = blob.get("dataset", {})
    if dataset is not None:
        ds = dataset if isinstance(dataset, FrameDataset) else FrameDataset(dataset, network=network)
        have = (ds.face_vertex_count, ds.hand_vertex_count)
        want = (info.get("face_vertex_count"), info.get("hand_vertex_count"))
        if network == "defconnet" and have != want:
            raise CheckpointError(f"{path}: trained for {want[0]} head / {want[1]} hand vertices, the dataset "
                                  f"{ds.root} has {have[0]} / {have[1]}; use a checkpoint trained on this topology")
    return Checkpoint(model=model, network=network, config=config, dataset=info, epoch=int(blob.get("epoch", 0)),
                      metrics=blob.get("metrics", {}))


def plot_loss_curve(history: list, step_losses: list, path):
    """PNG of the training loss per step and the train / validation loss per epoch (matplotlib, Agg)."""
    require("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps_per_epoch = max(1, len(step_losses) // max(1, len(history)))
    if step_losses:
        ax.plot([(i + 1) / steps_per_epoch for i in range(len(step_losses))], step_losses, lw=0.8, alpha=0.5,
                label="train (per batch)")
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="train (epoch mean)")
    val = [h.get("val_loss") for h in history]
    if any(v is not None for v in val):
        ax.plot(ep, val, "s-", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    if all(v > 0 for v in step_losses + [h["train_loss"] for h in history]):
        ax.set_yscale("log")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    _atomic(os.fspath(path), lambda p: fig.savefig(p, format="png"))


def train(data, out=None, config: TrainConfig | None = None, *, progress: bool = True, plot: bool = True,
          log=None, episodes=None, device=None, resume: bool = False) -> TrainResult:
    """Train ``config.network`` on the dataset folder ``data``.

    Args:
        data: decafsim dataset folder; out: output folder (created) for ``checkpoint.pt`` (last epoch),
            ``best.pt`` (lowest validation loss), ``metrics.json`` and ``loss_curve.png``; None writes nothing.
        config: :class:`TrainConfig`; progress: tqdm bar (when tqdm is installed);
        plot: write the loss-curve PNG (needs matplotlib); log: callable(str) for one line per epoch.
        episodes: episode indices (positions in id order) to train and validate on (None: all); the
            validation split is drawn from these.
        device: where the network trains (:func:`training_device`: None / "cpu", "cuda[:N]"); the crops are read
            and batched on the host, checkpoints hold CPU tensors and the returned model is on the CPU.
        resume: continue after the last finished epoch in ``out/resume.pt`` (:data:`RESUME_FILE`, written after
            every epoch) when it was written with the same config, dataset and episodes: the same network as an
            uninterrupted run, bitwise on the CPU. Without the file it starts from epoch 1.

    Raises:
        DatasetError: missing / foreign dataset, mixed topologies, fewer than 2 training frames.
    """
    config = config or TrainConfig()
    dev = training_device(device)
    import decafsim.data.dataset

    pool = list(range(len(decafsim.data.dataset.open(data)))) if episodes is None else [int(i) for i in episodes]
    train_eps, val_eps = split_episodes(len(pool), val_fraction=config.val_fraction, seed=config.seed)
    train_eps, val_eps = [pool[i] for i in train_eps], [pool[i] for i in val_eps]
    # DePriNet's arrays are ~35 kB an episode: keep them all instead of running the detector model again every epoch
    # (the sampler's blocks, and so the order, stay config.cache_episodes)
    cache = len(pool) if config.network == "deprinet" else config.cache_episodes
    kw = {"network": config.network, "image_size": config.image_size, "cache_episodes": cache,
          "sequence_length": config.sequence_length, "detector": DetectorModel(scale=config.detector_noise)}
    train_ds = FrameDataset(data, episodes=train_eps, **kw) if train_eps else None
    if train_ds is None or len(train_ds) < 2:
        raise DatasetError(f"{data}: {0 if train_ds is None else len(train_ds)} training frames; batch norm needs at "
                           "least 2: generate more episodes or frames")
    if config.network == "defconnet":  # every episode decompressed once per run where they fit in memory
        train_ds.cache_episodes = max(train_ds.cache_episodes, episodes_in_memory(train_ds))
    val_ds = FrameDataset(data, episodes=val_eps, **kw) if val_eps else None
    if val_ds is not None and (val_ds.face_vertex_count, val_ds.hand_vertex_count) != (
            train_ds.face_vertex_count, train_ds.hand_vertex_count):
        raise DatasetError(f"{data}: validation episodes {val_ds.episode_ids} have another topology than the "
                           "training episodes; train on episodes of one head and hand")
    info = {"root": os.path.abspath(os.fspath(data)), "manifest_sha256": manifest_digest(data),
            "face_vertex_count": train_ds.face_vertex_count, "hand_vertex_count": train_ds.hand_vertex_count,
            "crop_size": train_ds.crop_size, "image_size": train_ds.image_size,
            "sequence_length": train_ds.sequence_length, "train_episode_ids": train_ds.episode_ids, "val_episode_ids": [] if val_ds is None else val_ds.episode_ids,
            "left_hand_episode_ids": sorted(e for d in (train_ds, val_ds) if d is not None
                                            for e, side in zip(d.episode_ids, d.hand_sides) if side == "left")}
    prev_det = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        model = build_network(config, face_vertex_count=train_ds.face_vertex_count,
                              hand_vertex_count=train_ds.hand_vertex_count)
        if config.network == "defconnet" and config.contact_prior_init:
            model.init_contact_bias(*train_ds.contact_rates())
        model.to(dev)
        model.train()
        # fused: one kernel over all parameters (on the CPU ~8x faster than the per-tensor loop on DefConNet's
        # 25-50 M parameters, where the update cost as much as the backward pass)
        opt = torch.optim.Adam(model.parameters(), lr=float(config.lr), fused=True)
        gen = torch.Generator(device=dev).manual_seed(int(config.seed) + 1)
        sampler = EpisodeBlockSampler(train_ds, block_episodes=config.cache_episodes, seed=config.seed)
        per_epoch = sum(1 for _ in range(0, len(train_ds), config.batch_size))
        bar = _progress(per_epoch * int(config.epochs), progress)
        if out is not None:
            os.makedirs(out, exist_ok=True)
        history, step_losses, best_loss = [], [], math.inf
        read_every = max(1, int(LOSS_READ_EVERY.get(dev.type, 1)))
        paths = {k: (None if out is None else os.path.join(out, f)) for k, f in
                 (("last", CHECKPOINT_FILE), ("best", BEST_FILE), ("metrics", METRICS_FILE), ("curve", CURVE_FILE),
                  ("resume", RESUME_FILE))}
        key_of_run = {"config": config.to_dict(), "dataset": info}
        first = 1
        if resume and out is not None and os.path.isfile(paths["resume"]):
            state = torch.load(paths["resume"], map_location="cpu", weights_only=False)
            if state.get("run") == key_of_run:
                model.load_state_dict(state["model"])
                opt.load_state_dict(state["optimizer"])
                gen.set_state(state["generator"])
                history, step_losses, best_loss = state["history"], state["step_losses"], float(state["best_loss"])
                first = int(state["epoch"]) + 1
                if bar is not None:
                    bar.update(per_epoch * (first - 1))
        try:
            for epoch in range(first, int(config.epochs) + 1):
                sampler.set_epoch(epoch)
                tot, n = 0.0, 0
                pending = []  # (loss on the device, batch size) of the steps not read back yet
                for batch in _batches(train_ds, sampler, config.batch_size, drop_single=True, device=dev):
                    loss, _, _ = compute_loss(model, batch, config, generator=gen, with_parts=False)
                    step = len(step_losses) + len(pending)  # this step's index in the run
                    pending.append((loss.detach(), len(batch["episode"])))
                    if len(pending) >= read_every:
                        tot, n = _read_losses(pending, step_losses, tot, n, epoch=epoch, lr=config.lr, bar=bar)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    if config.lr_schedule == "cosine":  # a function of the step: a resumed run continues it
                        for group in opt.param_groups:
                            group["lr"] = float(config.lr) * 0.5 * (1.0 + math.cos(
                                math.pi * step / (per_epoch * int(config.epochs))))
                    opt.step()
                tot, n = _read_losses(pending, step_losses, tot, n, epoch=epoch, lr=config.lr, bar=bar)
                rec = {"epoch": epoch, "train_loss": tot / max(n, 1)}
                ev = evaluate(model, val_ds if val_ds is not None else train_ds, config)
                rec["metrics_on"] = "validation" if val_ds is not None else "train"
                rec["val_loss"] = ev.pop("loss") if val_ds is not None else None
                if val_ds is None:
                    ev.pop("loss")
                rec.update(ev)
                history.append(rec)
                if log is not None:
                    log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items()))
                if out is not None:
                    save_checkpoint(paths["last"], model, config, info, epoch=epoch, metrics=rec)
                    key = rec["val_loss"] if rec["val_loss"] is not None else rec["train_loss"]
                    if key < best_loss:
                        best_loss = key
                        save_checkpoint(paths["best"], model, config, info, epoch=epoch, metrics=rec)
                    doc = {"network": config.network, "config": config.to_dict(), "dataset": info,
                           "torch_version": str(torch.__version__), "torch_threads": torch.get_num_threads(),
                           "device": str(dev),
                           "epochs": history, "step_losses": step_losses}
                    _atomic(paths["metrics"], lambda p: _write_text(p, json.dumps(doc, indent=1)))
                    state = {"run": key_of_run, "epoch": epoch, "model": {k: v.detach().to("cpu") for k, v in
                                                                          model.state_dict().items()},
                             "optimizer": opt.state_dict(), "generator": gen.get_state(), "history": history,
                             "step_losses": step_losses, "best_loss": best_loss}
                    _atomic(paths["resume"], lambda p: torch.save(state, p))
        finally:
            if bar is not None:
                bar.close()
        if out is not None and plot:
            plot_loss_curve(history, step_losses, paths["curve"])
    finally:
        torch.use_deterministic_algorithms(prev_det)
    model.to("cpu")
    model.eval()
    return TrainResult(model=model, history=history, step_losses=step_losses, checkpoint=paths["last"],
                       best=paths["best"], metrics_path=paths["metrics"])
