"""The capture benchmark's data: a held-out test split and its ground-truth files (:mod:`.benchmark`).

- :func:`make_split`: generates a training and a test dataset with different run seeds (no episode
  seed in common: episode i of run S is ``SeedSequence(S, spawn_key=(i,))``), or splits an existing
  dataset (``--data``) by episode, and in both cases drops any training episode whose subject (head
  shape or hand shape vector) appears in the test split. With ``full_coverage`` the test split holds
  every action x expression x cheek side (8 x 3 x 2, :mod:`decafsim.data.actions`): the test episodes are
  generated with alternating cheek sides (``SimConfig(cheek_sides="alternate")``), so 48 hold each of the 48
  combinations once; more are generated (resume) only while one is missing (a dataset of fewer episodes),
  then one episode per combination is kept.
- Hand sides (paper Sec. 5.1: left hands through the right-hand DefConNet by flipping, :mod:`.flip`): a generated
  episode i has a left hand where :func:`is_left_hand` says so for the preset's ``left_hand_share`` s, an evenly
  spaced rule on j = i + floor(i / 8): episode i is left iff floor((j + 1) s) > floor(j s). The shift by one per
  cycle of the 8 actions gives each action both sides (at s = 0.5 the odd episodes of even cycles and the even
  ones of odd cycles are left). Training and test split follow the same rule on their own indices, so both hold
  left hands; episodes generated with a user's MANO file keep the file's side (s ignored: a MANO file is one hand).
  A dataset given with ``--data`` keeps its own sides. The coverage counts the test split's hand sides
  (``hand_sides``) and the training split's (``train_hand_sides``).
- A Decaf release (``--data DecafDataset``, :mod:`decafsim.io.decaf`) is split by its own folders: training
  episodes from ``train/`` (subjects S2, S4, S5, S7, S8), test episodes from ``test/`` (S1, S3, S6), the paper's
  split of 5 training and 3 unseen test subjects; the subject id is the subject key, so a subject found in both
  folders is dropped from training. The preset's ``train_episodes`` / ``test_episodes`` cap how many episodes
  are taken, spread evenly over each split's subjects and, within a subject, over its cameras and segments.
  The release labels no action, expression or cheek side per episode: its coverage is recorded as not
  applicable.
- :func:`ground_truth_arrays`: one test episode's ground truth in the layout of
  :data:`decafsim.capture.predictions.GROUND_TRUTH` (camera frame, the neck unscored).
"""

import dataclasses
import json
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from decafsim.data.actions import ACTIONS, EXPRESSIONS
from decafsim.errors import DatasetError

__all__ = ["Split", "episode_facts", "is_left_hand", "hand_side_counts", "make_split", "read_split", "ground_truth_arrays", "to_camera",
           "SPLIT_FILE", "COVERAGE_STEP"]

SPLIT_FILE = "split.json"
COVERAGE_STEP = len(ACTIONS) * len(EXPRESSIONS)  # episodes the generator needs to cycle once through Table 1
SIDES = (-1, 1)


@dataclass
class Split:
    """Training and test episodes: dataset folders and episode indices (positions in id order) in each.

    Attributes also record the test episodes' ids, the coverage of (action, expression, side) in the test split
    (``{"applicable": False, ...}`` on a Decaf release) with the hand sides of both splits (``hand_sides``,
    ``train_hand_sides``: {"right": n, "left": m}), the training episodes dropped for a shared subject, the
    source (``"decaf-release"`` or ``"dataset"``) and, on a release, the subject ids of each side
    (``{"train": [...], "test": [...]}``).
    """

    train_root: str
    train_episodes: list
    test_root: str
    test_episodes: list
    test_ids: list
    coverage: dict
    subjects_dropped: int = 0
    source: str = "dataset"
    subjects: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def episode_facts(episode) -> dict:
    """What the split needs of an episode: id, action, expression, cheek side, subject vectors, hand side, subject.

    A generated episode's facts come from its generator parameters (``subject`` None: its head and hand shape
    vectors identify the subject). A Decaf release episode has no generator parameters: ``subject`` is its subject
    id (e.g. ``"S1"``), action, expression and side are None and the shape vectors empty.
    """
    from decafsim.io.decaf import is_release_episode

    if is_release_episode(episode):
        return {"id": int(episode.id), "action": None, "expression": None, "side": None, "head_shape": (),
                "hand_shape": (), "hand_side": episode.meta.get("hand_side", "right"), "subject": str(episode.subject)}
    p = episode.meta.get("params", {})
    q = p.get("params", {})
    return {"id": int(episode.id), "action": p.get("action", q.get("action")),
            "expression": p.get("expression", q.get("expression")), "side": int(q.get("side", 0)),
            "head_shape": tuple(np.round(np.asarray(q.get("head_shape", []), np.float64), 9)),
            "hand_shape": tuple(np.round(np.asarray(q.get("hand_shape", []), np.float64), 9)),
            "hand_side": q.get("hand_side", "right"), "subject": None}


def is_left_hand(index: int, share: float) -> bool:
    """Whether generated episode ``index`` has a left hand at left-hand share ``share`` in [0, 1] (module docstring:
    j = index + floor(index / 8), left iff floor((j + 1) share) > floor(j share); exact for share 0, 0.5 and 1)."""
    s = float(share)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"left_hand_share {share} must lie in [0, 1]")
    j = int(index) + int(index) // len(ACTIONS)
    return int(np.floor((j + 1) * s + 1e-9)) > int(np.floor(j * s + 1e-9))


def hand_side_counts(facts) -> dict:
    """{"right": n, "left": m}: the hand sides of episodes' :func:`episode_facts`."""
    sides = [f.get("hand_side") or "right" for f in facts]
    return {"right": sides.count("right"), "left": sides.count("left")}


def _generate_sides(root, *, episodes, seed, share, config, device, progress, models, resume, workers=1):
    """Episodes 0 .. episodes-1 of run ``seed`` into ``root``, the left-hand ones (:func:`is_left_hand`) first (in this
    process), then the rest (right hands) by :func:`decafsim.data.generate.generate` in ``workers`` processes;
    complete episodes on disk are kept. On CUDA each solve takes a batch of episodes
    (:func:`~decafsim.data.generate.default_batch` for the side's count over the workers); the episodes do not
    depend on the workers or the batch."""
    from decafsim.data.dataset.writer import EpisodeWriter
    from decafsim.data.generate import default_batch, generate, generator_params, write_episodes

    left = [i for i in range(int(episodes)) if is_left_hand(i, share)] if models is None else []
    if left:
        from tqdm import tqdm

        with EpisodeWriter(root, generator_params=generator_params(seed, config, models=models),
                           contact_sheet=False) as writer:
            todo = [i for i in left if not writer.has_episode(i)]
            bar = tqdm(total=len(todo) * config.frames, unit="frame", desc="generate left hands",
                       disable=not (progress and todo), dynamic_ncols=True)
            if todo:
                batch = default_batch(None, device, episodes=len(todo))
                writer.add_episodes(write_episodes(root, int(seed), todo, config, batch, device, "left", contact_sheet=False,
                                                   generator=writer.manifest["generator"], models=models,
                                                   on_written=lambda e: bar.update(config.frames)))
            bar.close()
        resume = True  # the folder holds the left-hand episodes: generate() completes it
    right = int(episodes) - len(left)
    generate(root, episodes=int(episodes), seed=int(seed), config=config, workers=max(1, min(int(workers), right)),
             device=device, batch_size=default_batch(None, device, episodes=right, workers=workers),
             progress=progress, contact_sheet=False, models=models, resume=resume)


def _facts(root):
    import decafsim.data.dataset

    ds = decafsim.data.dataset.open(root)
    return [episode_facts(ds.episode(i)) for i in range(len(ds))]


def _coverage(facts) -> dict:
    combos = {(a, e, s) for a in ACTIONS for e in EXPRESSIONS for s in SIDES}
    have = {(f["action"], f["expression"], f["side"]) for f in facts}
    missing = sorted(combos - have)
    return {"combinations": len(combos), "covered": len(combos & have),
            "missing": [f"{a}/{e}/{'left' if s > 0 else 'right'}" for a, e, s in missing],
            "hand_sides": hand_side_counts(facts)}


def _pick_covering(facts, count):
    """Indices: one episode per (action, expression, side) first, then the rest in order, up to ``count``."""
    first, seen = [], set()
    for i, f in enumerate(facts):
        key = (f["action"], f["expression"], f["side"])
        if key not in seen:
            seen.add(key)
            first.append(i)
    rest = [i for i in range(len(facts)) if i not in set(first)]
    return sorted((first + rest)[: max(int(count), 0)]) if count else sorted(first)


def _subject_keys(facts) -> set:
    """The keys that identify an episode's subject: its subject id, else its head and its hand shape vectors."""
    if facts.get("subject") is not None:
        return {("subject", facts["subject"])}
    return {("head", facts["head_shape"]), ("hand", facts["hand_shape"])}


def _disjoint_subjects(train_idx, train_facts, test_facts):
    """Training indices sharing no subject key (:func:`_subject_keys`) with a test episode; how many were dropped."""
    test_keys = set().union(*(_subject_keys(f) for f in test_facts))
    keep = [i for i in train_idx if not _subject_keys(train_facts[i]) & test_keys]
    return keep, len(train_idx) - len(keep)


def _spread(facts, count) -> list:
    """Up to ``count`` indices (all when 0 or more than there are), shared round-robin between the subjects and, within
    a subject, evenly spaced over its episodes in id order (camera-major: over its cameras and segments)."""
    groups = {}
    for i, f in enumerate(facts):
        groups.setdefault(f["subject"], []).append(i)
    n = len(facts) if not count or count >= len(facts) else int(count)
    quota, names, k = dict.fromkeys(groups, 0), list(groups), 0
    while sum(quota.values()) < n:
        name = names[k % len(names)]
        if quota[name] < len(groups[name]):
            quota[name] += 1
        k += 1
    picked = []
    for name, idx in groups.items():
        if quota[name]:
            picked += [idx[j] for j in np.round(np.linspace(0, len(idx) - 1, quota[name])).astype(int)]
    return sorted(picked)


def _release_split(data, preset) -> "Split":
    """The split of a Decaf release folder by its train/ and test/ folders (module docstring)."""
    from decafsim.io.decaf import find_release

    root, modes = find_release(data)
    if sorted(modes) != ["test", "train"]:
        raise DatasetError(f"{data}: the {modes[0]}/ folder of a Decaf release; the benchmark trains on the release's "
                           f"train/ subjects and tests on its test/ subjects: give the release folder {root}")
    roots = {m: os.path.join(root, m) for m in ("train", "test")}
    train_facts, test_facts = _facts(roots["train"]), _facts(roots["test"])
    test_idx = _spread(test_facts, preset.test_episodes)
    train_idx, dropped = _disjoint_subjects(_spread(train_facts, preset.train_episodes), train_facts, test_facts)
    subjects = {"train": sorted({train_facts[i]["subject"] for i in train_idx}),
                "test": sorted({test_facts[i]["subject"] for i in test_idx})}
    coverage = {"applicable": False, "reason": "a Decaf release labels no action, expression or cheek side per episode",
                "hand_sides": hand_side_counts([test_facts[i] for i in test_idx]),
                "train_hand_sides": hand_side_counts([train_facts[i] for i in train_idx])}
    return Split(train_root=roots["train"], train_episodes=train_idx, test_root=roots["test"], test_episodes=test_idx,
                 test_ids=[test_facts[i]["id"] for i in test_idx], coverage=coverage, subjects_dropped=dropped,
                 source="decaf-release", subjects=subjects)


def make_split(out, preset, *, data=None, device=None, resume=False, progress=True, models=None, workers=1) -> Split:
    """Generate (or split ``data``) into the benchmark's training and test episodes; writes ``out/split.json``.

    Args:
        out: the benchmark folder (datasets go to ``out/data/train`` and ``out/data/test``).
        preset: a :class:`~decafsim.learning.benchmark.Preset` (counts, seeds, simulation settings).
        data: an existing dataset folder to split instead of generating, or a Decaf release folder (split by its
            train/ and test/ folders, module docstring).
        device: Warp device of the generator; resume: finish interrupted generation; workers: the generator's
            processes for the right-hand episodes (the same episodes with any count).
        models: None, or a :class:`decafsim.io.UserModels` whose FLAME / MANO topologies the generated episodes take
            (ignored with ``data``).

    Raises:
        DatasetError: too few episodes for a training and a test split; one split folder of a release.
    """
    from decafsim.data.episode import SimConfig
    from decafsim.io.decaf import is_decaf_release

    if data is not None and is_decaf_release(data):
        split = _release_split(data, preset)
    elif data is not None:
        facts = _facts(data)
        if len(facts) < 2:
            raise DatasetError(f"{data}: {len(facts)} episode(s); the benchmark needs at least one to train and one to test")
        n_test = max(1, min(len(facts) - 1, int(preset.test_episodes)))
        test_idx = _pick_covering(facts, n_test)[: len(facts) - 1]
        train_idx = [i for i in range(len(facts)) if i not in set(test_idx)]
        train_idx, dropped = _disjoint_subjects(train_idx, facts, [facts[i] for i in test_idx])
        coverage = _coverage([facts[i] for i in test_idx])
        coverage["train_hand_sides"] = hand_side_counts([facts[i] for i in train_idx])
        split = Split(train_root=os.path.abspath(data), train_episodes=train_idx, test_root=os.path.abspath(data),
                      test_episodes=test_idx, test_ids=[facts[i]["id"] for i in test_idx], coverage=coverage,
                      subjects_dropped=dropped)
    else:
        cfg = SimConfig(frames=preset.frames, fps=30.0, resolution=preset.resolution, crop_size=preset.crop_size,
                        substeps=preset.sim_substeps, iterations=preset.sim_iterations)
        roots = {k: os.path.join(os.fspath(out), "data", k) for k in ("train", "test")}
        share = float(getattr(preset, "left_hand_share", 0.0))
        common = dict(config=cfg, device=device, progress=progress, models=models, share=share, workers=workers)
        _generate_sides(roots["train"], episodes=preset.train_episodes, seed=preset.train_seed, resume=resume, **common)
        if preset.full_coverage:  # cheek sides alternate per 24 episodes: the first 48 hold every combination once
            common["config"] = dataclasses.replace(cfg, cheek_sides="alternate")
        n = int(preset.test_episodes)
        resume_test = resume
        while True:
            _generate_sides(roots["test"], episodes=n, seed=preset.test_seed, resume=resume_test, **common)
            facts = _facts(roots["test"])
            cov = _coverage(facts)
            if not preset.full_coverage or not cov["missing"] or n >= preset.max_test_episodes:
                break
            n, resume_test = min(n + COVERAGE_STEP, preset.max_test_episodes), True
        test_idx = _pick_covering(facts, 0 if preset.full_coverage else n)
        train_facts = _facts(roots["train"])
        train_idx, dropped = _disjoint_subjects(list(range(len(train_facts))), train_facts, [facts[i] for i in test_idx])
        coverage = _coverage([facts[i] for i in test_idx])
        coverage["train_hand_sides"] = hand_side_counts([train_facts[i] for i in train_idx])
        split = Split(train_root=roots["train"], train_episodes=train_idx, test_root=roots["test"], test_episodes=test_idx,
                      test_ids=[facts[i]["id"] for i in test_idx], coverage=coverage, subjects_dropped=dropped,
                      source="generated")
    if not split.train_episodes or not split.test_episodes:
        raise DatasetError(f"benchmark split: {len(split.train_episodes)} training and {len(split.test_episodes)} test "
                           "episodes; both must be at least 1 (generate more episodes or give a larger --data)")
    path = os.path.join(os.fspath(out), SPLIT_FILE)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(split.to_dict(), f, indent=1)
    os.replace(tmp, path)
    return split


def read_split(out) -> Split:
    """``out/split.json`` written by :func:`make_split`."""
    path = os.path.join(os.fspath(out), SPLIT_FILE)
    try:
        with open(path) as f:
            return Split(**json.load(f))
    except (OSError, ValueError, TypeError) as exc:
        raise DatasetError(f"{path}: missing or unreadable ({exc}); rerun without --resume") from exc


def to_camera(points, world_to_camera) -> np.ndarray:
    """World points [T, N, 3] [m] -> camera frame with the per-frame extrinsics [T, 4, 4]: R X + t."""
    E = np.asarray(world_to_camera, np.float64)
    return np.asarray(points, np.float64) @ np.swapaxes(E[:, :3, :3], 1, 2) + E[:, None, :3, 3]


def ground_truth_arrays(episode, frames, face_mask) -> dict:
    """One test episode's ground truth for ``DIR/predictions/ground_truth/`` (frames ``frames``; ``face_mask`` [V]
    False on the vertices not scored, the neck)."""
    L = episode.labels
    sel = np.asarray(frames, np.int64)
    E = np.asarray(L["camera_world_to_camera"])[sel]
    return {"face_vertices": to_camera(L["head_vertices"][sel], E), "hand_vertices": to_camera(L["hand_vertices"][sel], E),
            "face_contact": np.asarray(L["head_contact"])[sel] > 0.5, "hand_contact": np.asarray(L["hand_contact"])[sel] > 0.5,
            "displacement": np.asarray(L["head_displacement"])[sel], "face_faces": np.asarray(L["head_faces"]),
            "hand_faces": np.asarray(L["hand_faces"]), "frames": sel,
            "face_occlusion": 1.0 - np.asarray(L["face_keypoints_visible"])[sel].mean(1),
            "hand_occlusion": 1.0 - np.asarray(L["hand_keypoints_visible"])[sel].mean(1),
            "face_mask": np.asarray(face_mask, bool)}
