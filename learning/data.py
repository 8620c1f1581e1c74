"""Torch datasets over a decafsim dataset folder (docs/dataset.md) for DefConNet and DePriNet.

:class:`FrameDataset` gives one item per frame, read through ``decafsim.data.dataset.open(path)``:

``network="defconnet"`` (Sec. 3.2)::

    face_image     float32 [3, P, P]  face crop (``face_crop``) / 255, in [0, 1]
    hand_image     float32 [3, P, P]  hand crop (``hand_crop``) / 255
    displacement   float32 [V, 3]     ``head_displacement``, canonical head frame [m]
    face_contact   float32 [V]        ``head_contact`` as 0 / 1
    hand_contact   float32 [Vh]       ``hand_contact`` as 0 / 1

``network="deprinet"`` (Sec. 3.3, Eq. 12)::

    condition      float32 [273]      Theta, :func:`conditioning_vector` of the detector's keypoints and
                                      confidences (:class:`~decafsim.learning.detector.DetectorModel`)
    hand_joints    float32 [21, 3]    hand joints in the canonical face frame [m], :func:`canonical_hand_joints`

and ``episode`` (episode id) and ``frame`` (t) as int64 in both; DefConNet items also carry ``flipped`` (bool).

Left hands (paper Sec. 5.1, :mod:`decafsim.learning.flip`): DefConNet is a right-hand network. A left-hand
episode's DefConNet items are mirrored into the right-hand frame (``flip_left=True``, the default): both crops
flipped horizontally, ``displacement`` and ``face_contact`` carried through the head's mirror map
(:func:`~decafsim.learning.flip.flip_prediction`), ``hand_contact`` through the hand's (the identity), and
``flipped`` True. DePriNet's items are never flipped. P is the stored crop size S unless
``image_size`` asks for another (bilinear resampling with antialiasing, ``torch.nn.functional.interpolate``).

Frame windows (Sec. 3.1: DefConNet reads T = 5 successive frames): with ``sequence_length=T > 1`` the
item of frame t holds the crops of the causal window t-T+1 .. t of the same episode, oldest first
(``face_image`` / ``hand_image`` float32 [T, 3, P, P], the target frame t last), plus ``window``
int64 [T], the frame index of each slot. Frames before the episode's start repeat its first frame
(slot j shows frame max(t - T + 1 + j, 0)), so every frame of an episode, the first ones included,
is a training sample. The labels (``displacement``, contacts) are frame t's only. T = 1 gives the
single-frame items above, unchanged (no ``window``).

The format stores no hand joints in a head frame; they are computed from what it stores (see
:func:`canonical_hand_joints`): the canonical face frame is the head's canonical (FLAME) frame with
its origin moved to the centroid of the undeformed head, J* = R^T (J - mean_v head_rest), R from
``head_param_rotation``.
"""

import hashlib
import json
import numbers
import os
from collections import OrderedDict

import numpy as np

from decafsim._optional import require
from decafsim.errors import DatasetError

from .flip import episode_hand_side, episode_mirror, flip_image, flip_prediction

torch = require("torch")

__all__ = ["FrameDataset", "EpisodeBlockSampler", "conditioning_vector", "canonical_hand_joints", "rotation_6d",
           "head_rotation_in_camera", "split_episodes", "manifest_digest", "FACE_ROOT_INDEX", "CONDITION_DIM",
           "NETWORKS", "check_sequence_length", "window_frames"]

NETWORKS = ("defconnet", "deprinet")
FACE_ROOT_INDEX = 30  # iBUG-68 nose tip: the root of the face-root relative keypoints
FACE_KEYPOINTS, HAND_KEYPOINTS = 68, 21
CONDITION_DIM = 3 * FACE_KEYPOINTS + 3 * HAND_KEYPOINTS + 6  # (u, v, visibility) per keypoint + 6D rotation


def check_sequence_length(sequence_length, *, where: str) -> int:
    """``sequence_length`` as an int >= 1 (bools and non-integral numbers are refused); ValueError otherwise."""
    T = sequence_length
    ok = not isinstance(T, bool) and isinstance(T, numbers.Real) and float(T).is_integer() and T >= 1
    if not ok:
        raise ValueError(f"{where}: sequence_length {T!r} must be an integer >= 1 (frames per window; 5 in the paper, "
                         "1 for single frames)")
    return int(T)



def window_frames(t: int, sequence_length: int) -> np.ndarray:
    """Frame indices int64 [T] of the causal window ending at frame t: max(t - T + 1 + j, 0), j = 0 .. T-1
    (oldest first, t last; frames before the episode's start repeat frame 0)."""
    return np.maximum(np.arange(int(t) - int(sequence_length) + 1, int(t) + 1, dtype=np.int64), 0)


def rotation_6d(R) -> np.ndarray:
    """6D rotation representation of Zhou et al. 2019: the first two columns of R, [..., 3, 3] -> [..., 6]
    ordered (R00, R10, R20, R01, R11, R21)."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def head_rotation_in_camera(head_rotation, world_to_camera) -> np.ndarray:
    """The head's rotation in the camera frame, float64 [T, 3, 3]: R_cam = R_world_to_camera @ R_head.

    Args:
        head_rotation: ``head_param_rotation``, axis-angle [T, 3] [rad] (world = R_head canonical + t).
        world_to_camera: ``camera_world_to_camera`` [T, 4, 4].
    """
    from decafsim.assets.head_model import axis_angle_to_matrix

    return np.asarray(world_to_camera, np.float64)[..., :3, :3] @ axis_angle_to_matrix(head_rotation)


def canonical_hand_joints(hand_joints3d, head_rest, head_rotation) -> np.ndarray:
    """Hand joints in the canonical face frame [m], float32 [T, 21, 3]: J* = R^T (J - c).

    The dataset stores the undeformed head in the world, head_rest = R V_c + t (V_c the canonical
    head, rigidly posed), but not t. With c = mean over vertices of head_rest, R^T (x - c) is the
    canonical frame translated by -mean(V_c), which is constant over an episode (shape, expression
    and jaw are per episode): a head-fixed frame, exactly recoverable from the stored arrays.

    Args:
        hand_joints3d: [T, 21, 3] world [m]; head_rest: [T, V, 3] world [m];
        head_rotation: ``head_param_rotation`` axis-angle [T, 3] [rad].
    """
    from decafsim.assets.head_model import axis_angle_to_matrix

    R = axis_angle_to_matrix(np.asarray(head_rotation, np.float64))
    c = np.asarray(head_rest, np.float64).mean(axis=-2)
    J = np.asarray(hand_joints3d, np.float64) - c[..., None, :]
    return np.einsum("tji,tkj->tki", R, J).astype(np.float32)


def conditioning_vector(face_keypoints2d, face_confidence, hand_keypoints2d, hand_confidence, image_size,
                        head_rotation_camera, *, root_index: int = FACE_ROOT_INDEX) -> np.ndarray:
    """DePriNet's conditioning vector Theta (Sec. 3.3), float32 [T, 273].

    Layout: 68 face then 21 hand keypoints as (u, v, confidence), u and v relative to the face root
    (landmark ``root_index``, the nose tip) and divided by the image width and height; then the
    head rotation in the camera frame in the 6D representation (:func:`rotation_6d`). The
    confidences are a detector's (:class:`decafsim.learning.detector.DetectorModel`, the same in
    training and at fitting time); a keypoint without a pixel (NaN: not reported) is written as (0, 0, 0).

    Args:
        face_keypoints2d: [T, 68, 2] px; face_confidence: [T, 68] in [0, 1] (bool visibility works too);
        hand_keypoints2d: [T, 21, 2] px; hand_confidence: [T, 21]; image_size: (W, H) px;
        head_rotation_camera: [T, 3, 3].
    """
    W, H = (float(s) for s in image_size)
    scale = np.array([W, H])
    fk = np.asarray(face_keypoints2d, np.float64)
    hk = np.asarray(hand_keypoints2d, np.float64)
    root = np.nan_to_num(fk[:, root_index : root_index + 1, :], nan=0.0)
    parts = []
    for kp, c in ((fk, face_confidence), (hk, hand_confidence)):
        rel = (kp - root) / scale
        ok = np.isfinite(rel).all(axis=-1)
        conf = np.where(ok, np.clip(np.asarray(c, np.float64), 0.0, 1.0), 0.0)
        rel = np.where(ok[..., None], rel, 0.0)
        parts.append(np.concatenate([rel, conf[..., None]], axis=-1).reshape(len(kp), -1))
    parts.append(rotation_6d(np.asarray(head_rotation_camera, np.float64)))
    return np.concatenate(parts, axis=1).astype(np.float32)


def manifest_digest(root) -> str:
    """sha256 (hex) of a dataset's identity: format, version, generator parameters and the episode list
    with every file's checksum, from manifest.json (its timestamps are left out)."""
    from decafsim.data.dataset import read_manifest
    from decafsim.io.decaf import is_decaf_release, open_release

    if is_decaf_release(root):  # a Decaf release: its episode list and file sizes
        return open_release(root, check_videos=False).digest()
    m = read_manifest(root)
    key = {k: m.get(k) for k in ("format", "version", "generator", "episodes")}
    return hashlib.sha256(json.dumps(key, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def split_episodes(episode_count: int, *, val_fraction: float = 0.2, seed: int = 0):
    """Train / validation split by episode: (train indices, validation indices), sorted lists of
    episode indices (positions in id order). round(val_fraction * N) episodes, at least 1 when
    val_fraction > 0 and N >= 2, go to validation; chosen by a permutation seeded with ``seed``."""
    n = int(episode_count)
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ValueError(f"val_fraction {val_fraction} must be in [0, 1)")
    k = 0 if val_fraction == 0 or n < 2 else min(n - 1, max(1, int(round(val_fraction * n))))
    perm = np.random.default_rng(int(seed)).permutation(n)
    return sorted(int(i) for i in perm[k:]), sorted(int(i) for i in perm[:k])


class FrameDataset(torch.utils.data.Dataset):
    """One item per frame of the chosen episodes (see the module docstring for the items; with
    ``sequence_length`` T > 1 a DefConNet item holds the window of T frames ending at it).

    Args:
        root: dataset folder (holding manifest.json).
        network: "defconnet" or "deprinet" (which items to build).
        episodes: episode indices (positions in id order) to use; None = all.
        image_size: crop side P [px] of the images given to DefConNet; None = the stored crop size.
        cache_episodes: how many episodes' arrays to keep in memory (least recently used go first);
            use :class:`EpisodeBlockSampler` so that shuffling stays within cached episodes.
        sequence_length: frames T per DefConNet item (1): the causal window t-T+1 .. t of frame t's
            episode, images [T, 3, P, P], frames before the start repeat frame 0 (module docstring).
        detector: the :class:`~decafsim.learning.detector.DetectorModel` whose keypoints and confidences
            make DePriNet's Theta, seeded per episode id (:func:`~decafsim.learning.train.train` passes
            ``DetectorModel(scale=config.detector_noise)``, the model the fit uses); None: the stored exact
            keypoints with the visibility (0 / 1) as confidence, the raw labels.
        flip_left: mirror left-hand episodes' DefConNet items into the right-hand frame (module docstring);
            False gives them as stored.

    Attributes:
        face_vertex_count V, hand_vertex_count Vh, crop_size S, image_size P, manifest_sha256,
        episode_ids (ids of the chosen episodes), index (int64 [N, 2]: episode position, frame),
        sequence_length T, hand_sides ("right" / "left" per chosen episode), flip_left.

    Raises:
        DatasetError: no dataset at ``root`` (or a foreign / unsupported one), no episode chosen,
            episodes whose vertex counts or crop sizes differ, or arrays DePriNet needs that are missing.
        ValueError: an unknown network, ``image_size`` < 32, ``sequence_length`` not an integer >= 1, or
            ``sequence_length`` > 1 for DePriNet (it reads one frame's Theta).
    """

    def __init__(self, root, *, network: str = "defconnet", episodes=None, image_size: int | None = None,
                 cache_episodes: int = 8, sequence_length: int = 1, detector=None, flip_left: bool = True):
        import decafsim.data.dataset


        if network not in NETWORKS:
            raise ValueError(f"network {network!r} must be one of {NETWORKS}")
        self.sequence_length = check_sequence_length(sequence_length, where="FrameDataset")
        if network != "defconnet" and self.sequence_length != 1:
            raise ValueError(f"FrameDataset: sequence_length {self.sequence_length} is for DefConNet; {network} reads "
                             "one frame per item (sequence_length=1)")
        self.root, self.network = os.fspath(root), network
        self.detector = detector
        self._ds = decafsim.data.dataset.open(self.root)
        n = len(self._ds)
        chosen = list(range(n)) if episodes is None else [int(i) for i in episodes]
        if not chosen:
            raise DatasetError(f"{self.root}: no episodes to train on ({n} in the dataset); generate some with "
                               "`decafsim generate` or choose other episodes")
        bad = [i for i in chosen if not 0 <= i < n]
        if bad:
            raise DatasetError(f"{self.root}: episode indices {bad} out of range for {n} episodes")
        self.episodes = chosen
        self._entries = [self._ds.episode(i) for i in chosen]
        self.episode_ids = [e.id for e in self._entries]
        self.hand_sides = [episode_hand_side(e) for e in self._entries]
        self.flip_left = bool(flip_left)
        self.manifest_sha256 = manifest_digest(self.root)
        self.index = np.array([(k, t) for k, e in enumerate(self._entries) for t in range(e.frames)], np.int64)
        if len(self.index) == 0:
            raise DatasetError(f"{self.root}: the chosen episodes {self.episode_ids} have no frames")
        self._cache = OrderedDict()
        self.cache_episodes = max(1, int(cache_episodes))
        first = self._episode(0)
        self.face_vertex_count, self.hand_vertex_count = first["_counts"]
        self.crop_size = first["_crop"]
        self.image_size = int(image_size) if image_size else self.crop_size
        if network == "defconnet" and self.image_size < 32:
            raise ValueError(f"image_size {self.image_size} px must be >= 32 (ResNet-18 downsamples 32x)")

    def __len__(self) -> int:
        return len(self.index)

    def _episode(self, k: int) -> dict:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        ep = self._entries[k]
        L = ep.labels
        counts = (L["head_displacement"].shape[1], L["hand_contact"].shape[1])
        crop = int(ep.images("face_crop").shape[1]) if self.network == "defconnet" else int(ep.meta.get("crop_size", 0))
        if hasattr(self, "face_vertex_count"):
            if counts != (self.face_vertex_count, self.hand_vertex_count):
                raise DatasetError(
                    f"{ep.path}: episode {ep.id} has {counts[0]} head / {counts[1]} hand vertices, the first episode "
                    f"{self.episode_ids[0]} {self.face_vertex_count} / {self.hand_vertex_count}; one network needs one "
                    "topology: train on episodes of one head and hand")
            if self.network == "defconnet" and crop != self.crop_size:
                raise DatasetError(f"{ep.path}: episode {ep.id} has {crop} px crops, the first episode {self.crop_size} px; "
                                   "regenerate with one crop size")
        if self.network == "defconnet":
            arrays = {"face_crop": ep.images("face_crop"), "hand_crop": ep.images("hand_crop"),
                      "displacement": L["head_displacement"], "face_contact": L["head_contact"],
                      "hand_contact": L["hand_contact"]}
            if self.flipped(k):
                m = episode_mirror(ep, *counts)
                arrays.update(flip_prediction(arrays, m), face_crop=flip_image(arrays["face_crop"]),
                              hand_crop=flip_image(arrays["hand_crop"]))
        else:
            if "head_param_rotation" not in L:
                raise DatasetError(f"{ep.path}/labels.npz: no 'head_param_rotation' (the head's axis-angle rotation); "
                                   "DePriNet needs it for the canonical face frame and Theta; regenerate with "
                                   "`decafsim generate`")
            W, H = ep.meta.get("image_size", (None, None))
            if not W or not H:
                raise DatasetError(f"{ep.path}/episode.json: no image_size [W, H]; run `decafsim dataset-check`")
            rot_cam = head_rotation_in_camera(L["head_param_rotation"], L["camera_world_to_camera"])
            obs = (L["face_keypoints2d"], L["face_keypoints_visible"], L["hand_keypoints2d"], L["hand_keypoints_visible"])
            if self.detector is not None:
                d = self.detector.detect(*obs, (W, H), key=(ep.id,))
                obs = (d.face_keypoints2d, d.face_confidence, d.hand_keypoints2d, d.hand_confidence)
            arrays = {"condition": conditioning_vector(*obs, (W, H), rot_cam),
                      "hand_joints": canonical_hand_joints(L["hand_joints3d"], L["head_rest"], L["head_param_rotation"])}
        arrays["_counts"], arrays["_crop"] = counts, crop
        ep.forget()  # the cache below holds what is needed: without this the episode kept every decoded stack
        self._cache[k] = arrays
        while len(self._cache) > self.cache_episodes:
            self._cache.popitem(last=False)
        return arrays

    def flipped(self, k: int) -> bool:
        """Whether the DefConNet items of chosen episode ``k`` (a position in ``episode_ids``) are mirrored."""
        return self.network == "defconnet" and self.flip_left and self.hand_sides[int(k)] == "left"

    def mirror(self, k: int):
        """The :class:`~decafsim.learning.flip.MirrorMap` of chosen episode ``k``: maps its mirrored items' labels
        and a network's predictions on them back to the episode (:func:`~decafsim.learning.flip.flip_prediction`)."""
        return episode_mirror(self._entries[int(k)], self.face_vertex_count, self.hand_vertex_count)

    def _image(self, crop):
        x = torch.from_numpy(np.ascontiguousarray(crop)).permute(2, 0, 1).to(torch.float32) / 255.0
        if self.image_size != x.shape[-1]:
            x = torch.nn.functional.interpolate(x[None], size=(self.image_size, self.image_size), mode="bilinear",
                                                align_corners=False, antialias=True)[0]
        return x

    def __getitem__(self, i: int) -> dict:
        k, t = (int(v) for v in self.index[int(i)])
        a = self._episode(k)
        out = {"episode": torch.tensor(self.episode_ids[k]), "frame": torch.tensor(t)}
        if self.network == "defconnet":
            if self.sequence_length == 1:
                out["face_image"] = self._image(a["face_crop"][t])
                out["hand_image"] = self._image(a["hand_crop"][t])
            else:
                w = window_frames(t, self.sequence_length)
                out["window"] = torch.from_numpy(w)
                out["face_image"] = torch.stack([self._image(a["face_crop"][j]) for j in w])
                out["hand_image"] = torch.stack([self._image(a["hand_crop"][j]) for j in w])
            out["displacement"] = torch.from_numpy(np.array(a["displacement"][t], np.float32))
            out["face_contact"] = torch.from_numpy(a["face_contact"][t].astype(np.float32))
            out["hand_contact"] = torch.from_numpy(a["hand_contact"][t].astype(np.float32))
            out["flipped"] = torch.tensor(self.flipped(k))
        else:
            out["condition"] = torch.from_numpy(a["condition"][t].copy())
            out["hand_joints"] = torch.from_numpy(a["hand_joints"][t].copy())
        return out

    def batch(self, indices, device=None) -> dict:
        """The items ``indices`` stacked as ``torch.utils.data.default_collate`` stacks them, built faster.

        A DefConNet batch gathers the stored uint8 crops of every window with one index per episode and
        converts them to float32 / 255 (and resamples to ``image_size``) on ``device`` (None: the host), so
        the host moves a quarter of the bytes and converts nothing; on the CPU the result is bitwise the
        collated items'. A DePriNet batch stacks its rows of Theta and joints the same way. For a CUDA device every
        array goes through pinned host memory and is copied without waiting: a copy from pageable memory would
        wait for the GPU's queued work, and the host could not batch the next step while the GPU runs this one.
        """
        idx = [int(i) for i in indices]
        dev = torch.device("cpu") if device is None else torch.device(device)
        move = _mover(dev)
        kt = self.index[idx]
        if self.network != "defconnet":
            rows = [(self._episode(int(k)), int(t)) for k, t in kt]
            out = {"episode": torch.tensor([self.episode_ids[k] for k in kt[:, 0]]),
                   "frame": torch.from_numpy(kt[:, 1].copy()),
                   "condition": torch.from_numpy(np.stack([a["condition"][t] for a, t in rows])),
                   "hand_joints": torch.from_numpy(np.stack([a["hand_joints"][t] for a, t in rows]))}
            return {k: move(v) for k, v in out.items()}
        T = self.sequence_length
        windows = np.stack([window_frames(t, T) for t in kt[:, 1]])
        crops = {"face_image": [], "hand_image": []}
        labels = {"displacement": [], "face_contact": [], "hand_contact": []}
        for k, t, w in zip(kt[:, 0], kt[:, 1], windows):
            a = self._episode(int(k))
            crops["face_image"].append(a["face_crop"][w])
            crops["hand_image"].append(a["hand_crop"][w])
            labels["displacement"].append(np.asarray(a["displacement"][t], np.float32))
            labels["face_contact"].append(a["face_contact"][t].astype(np.float32))
            labels["hand_contact"].append(a["hand_contact"][t].astype(np.float32))
        out = {"episode": torch.tensor([self.episode_ids[k] for k in kt[:, 0]]), "frame": torch.from_numpy(kt[:, 1].copy())}
        if T > 1:
            out["window"] = torch.from_numpy(windows)
        out = {k: move(v) for k, v in out.items()}
        B, P = len(idx), self.image_size
        for name, stack in crops.items():
            x = move(torch.from_numpy(np.stack(stack)))  # uint8 [B, T, S, S, 3]
            x = x.permute(0, 1, 4, 2, 3).to(torch.float32) / 255.0
            if P != x.shape[-1]:
                x = torch.nn.functional.interpolate(x.reshape(B * T, 3, *x.shape[-2:]), size=(P, P), mode="bilinear",
                                                    align_corners=False, antialias=True).reshape(B, T, 3, P, P)
            out[name] = x if T > 1 else x[:, 0]
        for name, rows in labels.items():
            out[name] = move(torch.from_numpy(np.stack(rows)))
        out["flipped"] = move(torch.tensor([self.flipped(k) for k in kt[:, 0]]))
        return out

    def contact_rates(self):
        """Each vertex's contact frequency over every frame of the chosen episodes, as the network sees them
        (left-hand episodes mirrored when :meth:`flipped`): (face float64 [V], hand float64 [Vh]) in [0, 1].
        Reads the labels only (no crops)."""
        from .flip import flip_face_contact, flip_hand_contact

        face, hand, n = np.zeros(self.face_vertex_count), np.zeros(self.hand_vertex_count), 0
        for k, ep in enumerate(self._entries):
            fc, hc = np.asarray(ep.labels["head_contact"]) > 0, np.asarray(ep.labels["hand_contact"]) > 0
            if self.flipped(k):
                m = self.mirror(k)
                fc, hc = flip_face_contact(fc, m), flip_hand_contact(hc, m)
            face += fc.sum(axis=0)
            hand += hc.sum(axis=0)
            n += len(fc)
            ep.forget()
        return face / max(n, 1), hand / max(n, 1)

    def episode_frames(self) -> list:
        """Dataset item indices per chosen episode: list of int arrays."""
        return [np.flatnonzero(self.index[:, 0] == k) for k in range(len(self._entries))]


def episodes_in_memory(dataset, fraction: float = 0.25) -> int:
    """How many episodes of a DefConNet :class:`FrameDataset` fit, decompressed (both crops and the labels, for the
    longest episode), in ``fraction`` of this machine's physical memory; 0 where that memory is not known."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return 0
    frames = max((len(g) for g in dataset.episode_frames()), default=0)
    S, V, Vh = dataset.crop_size, dataset.face_vertex_count, dataset.hand_vertex_count
    per_episode = frames * (2 * S * S * 3 + 3 * 4 * V + V + Vh)
    return int(total * float(fraction) // max(per_episode, 1))


def _mover(dev):
    """host tensor -> the same on ``dev``: itself on the CPU, else through pinned memory without waiting (torch's
    pinned-memory cache keeps a buffer until its copy has run)."""
    if dev.type == "cpu":
        return lambda t: t
    return lambda t: t.pin_memory().to(dev, non_blocking=True)


class EpisodeBlockSampler(torch.utils.data.Sampler):
    """Shuffles episodes, then frames within blocks of ``block_episodes`` episodes, so a
    :class:`FrameDataset` with ``cache_episodes >= block_episodes`` decompresses each episode once per epoch.

    Args:
        dataset: a :class:`FrameDataset`; block_episodes: episodes mixed together (>= 1);
        shuffle: False keeps the stored order; seed: the permutation of epoch e uses seed + e
            (:meth:`set_epoch`), so every run with the same seed sees the same order.
    """

    def __init__(self, dataset, *, block_episodes: int = 8, shuffle: bool = True, seed: int = 0):
        self.groups = dataset.episode_frames()
        self.block, self.shuffle, self.seed, self.epoch = max(1, int(block_episodes)), bool(shuffle), int(seed), 0

    def set_epoch(self, epoch: int):
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return sum(len(g) for g in self.groups)

    def __iter__(self):
        if not self.shuffle:
            yield from (int(i) for g in self.groups for i in g)
            return
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.groups))
        for s in range(0, len(order), self.block):
            idx = np.concatenate([self.groups[j] for j in order[s : s + self.block]])
            yield from (int(i) for i in idx[rng.permutation(len(idx))])
