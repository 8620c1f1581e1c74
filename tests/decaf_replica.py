"""A tiny replica of the Decaf dataset release, written in exactly the release's layout (tests/test_decaf_reader.py,
tests/test_capture_benchmark_release.py, tests/test_flame_generate.py).

Subjects S1 (test split, 8 frames, cut into 3 segments) and S2 (train split, 6 frames, no cut), cameras 084 and 100,
32 x 24 videos encoded losslessly with PyAV (libx264rgb, crf 0), a FLAME-format model (protocol-2 pickle with a
chumpy-like ``shapedirs``, 30 vertices, random bases) and a MANO-format one (the embedded hand's mesh, random pose
correctives), DECA's landmark file with torch tensors for the dynamic contour. S1 frame 1 is a quarter turn about z
(zero shape / expression / jaw), frame 2 a quarter turn about x with one deformed vertex (and a neck vertex whose
deformation the reader zeroes); the face detector failed at S1 camera 084 stream frame 4. Writing it needs PyAV and
torch (a test imports this module after ``pytest.importorskip("av")``).
"""

import pickle
from pathlib import Path

import numpy as np

from test_io_mano import _Ch, _dump as _dump_chumpy  # pickles _Ch as chumpy.ch.Ch, as FLAME / MANO files are

W, H = 32, 24
CAMS = ("084", "100")
FRAMES = {"S1": 8, "S2": 6}
SPLIT = {"S1": "test", "S2": "train"}
CUTS = {"S1": [(2, 3), (5, 6)], "S2": []}
NECK_DEFORM, NECK_CONTACT = [0, 1], [2, 3]
N_HEAD = 30


def flame_arrays(rng):
    """A FLAME-format model's arrays: N_HEAD vertices, 40 random faces, random bases (400 shape components)."""
    V = rng.normal(0, 0.05, (N_HEAD, 3)) + np.array([0.0, 0.02, 0.01])
    F = np.array([rng.choice(N_HEAD, 3, replace=False) for _ in range(40)], np.uint32)
    J = np.zeros((5, N_HEAD))
    for j in range(5):
        idx = rng.choice(N_HEAD, 4, replace=False)
        J[j, idx] = 0.25
    Wt = rng.random((N_HEAD, 5))
    return {"v_template": V, "f": F, "shapedirs": _Ch(rng.normal(0, 1e-3, (N_HEAD, 3, 400))),
            "posedirs": rng.normal(0, 1e-3, (N_HEAD, 3, 36)), "J_regressor": J, "weights": Wt / Wt.sum(1, keepdims=True),
            "kintree_table": np.array([[2**32 - 1, 0, 1, 1, 1], [0, 1, 2, 3, 4]], np.int64), "bs_style": "lbs"}


def mano_arrays(rng):
    """A MANO-format model's arrays: the embedded hand's mesh and skinning, random pose correctives."""
    from decafsim.assets.hand import default_hand

    hand = default_hand()
    V = hand.v_template.astype(np.float64)
    J = np.zeros((16, len(V)))
    for j in range(16):
        J[j, np.argsort(np.linalg.norm(V - hand.joints_rest[j], axis=1))[:6]] = 1 / 6
    kintree = np.stack([np.where(hand.parents < 0, 2**32 - 1, hand.parents), np.arange(16)]).astype(np.int64)
    return {"v_template": V, "f": hand.faces.astype(np.uint32), "weights": hand.weights.astype(np.float64),
            "kintree_table": kintree, "J_regressor": J, "shapedirs": _Ch(hand.shapedirs.astype(np.float64)),
            "posedirs": rng.normal(0, 1e-4, (len(V), 3, 135)), "hands_components": np.eye(45), "hands_mean": np.zeros(45)}


def write_video(path, frames):
    """Encode uint8 frames [F, H, W, 3] losslessly (libx264rgb, crf 0) into ``path`` with PyAV."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb", rate=30)
        s.width, s.height, s.pix_fmt, s.options = W, H, "rgb24", {"crf": "0", "preset": "ultrafast"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def save(path, obj):
    """``obj`` as .npy (by suffix) or a protocol-4 pickle at ``path`` (folders created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npy":
        np.save(path, obj)
    else:
        with open(path, "wb") as fh:
            pickle.dump(obj, fh, protocol=4)


def release_params(rng, F):
    """params_smoothed.pkl's dict of F frames: {frame: {"head": {...}, "right_hand": {...}}} with random values."""
    out = {}
    for f in range(F):
        out[f] = {"head": {"transl": rng.normal(0, 0.01, 3), "global_orient": rng.normal(0, 0.2, 3),
                           "shape_params": rng.normal(0, 1, 100), "pose_params": np.r_[np.zeros(3), rng.normal(0, 0.1, 3)],
                           "expression_params": rng.normal(0, 1, 50)},
                  "right_hand": {"betas": np.full(10, 0.3), "global_orient": rng.normal(0, 0.3, 3),
                                 "hand_pose": rng.normal(0, 0.2, 45), "transl": np.array([0.05, 0.0, 0.1]) + rng.normal(0, 0.01, 3)}}
    return out


def write_replica(root):
    """Write the replica (module docstring) into the folder ``root`` (created; named like the release,
    ``DecafDataset``); returns (root, dict of what was written: the FLAME arrays, landmark embedding, frames, params,
    deformations and boxes, for hand-computed checks)."""
    import torch  # DECA's landmark file holds torch tensors

    rng = np.random.default_rng(0)
    root = Path(root)
    assets = root / "assets"
    assets.mkdir(parents=True)
    flame = flame_arrays(rng)
    _dump_chumpy(assets / "generic_model.pkl", flame)
    (assets / "mano_v1_2" / "models").mkdir(parents=True)
    _dump_chumpy(assets / "mano_v1_2" / "models" / "MANO_RIGHT.pkl", mano_arrays(rng))
    np.save(assets / "FLAME_neck_idx.npy", np.array(NECK_DEFORM))
    np.save(assets / "neck_idx.npy", np.array(NECK_CONTACT))
    lmk_faces, lmk_bary = rng.integers(0, 40, (1, 68)), rng.dirichlet(np.ones(3), (1, 68))
    np.save(assets / "landmark_embedding.npy", {"full_lmk_faces_idx": lmk_faces, "full_lmk_bary_coords": lmk_bary,
                                                "static_lmk_faces_idx": lmk_faces[0, 17:],
                                                "dynamic_lmk_faces_idx": torch.zeros(79, 17, dtype=torch.long),
                                                "dynamic_lmk_bary_coords": torch.ones(79, 17, 3)}, allow_pickle=True)
    written = {"flame": flame, "lmk_faces": lmk_faces[0], "lmk_bary": lmk_bary[0], "images": {}, "params": {}}
    K = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])
    for subject, F in FRAMES.items():
        mode = SPLIT[subject]
        params = release_params(rng, F)
        if subject == "S1":  # frame 1: a quarter turn about z, zero shape / expression / jaw; frame 2: about x
            params[1]["head"].update(global_orient=np.array([0, 0, np.pi / 2]), transl=np.array([0.01, -0.02, 0.5]),
                                     shape_params=np.zeros(100), expression_params=np.zeros(50), pose_params=np.zeros(6))
            params[2]["head"].update(global_orient=np.array([np.pi / 2, 0, 0]))
        written["params"][subject] = params
        save(root / mode / "params" / subject / "params_smoothed.pkl", params)
        save(root / mode / "cutIDs" / f"{subject}.pkl", CUTS[subject])
        deforms = rng.normal(0, 1e-3, (F, N_HEAD, 3)).astype(np.float32)
        if subject == "S1":
            deforms[2] = 0.0
            deforms[2, 5] = (0.0, 0.0, 0.002)
            deforms[2, 0] = (0.003, 0.0, 0.0)  # a neck vertex: forced to zero
        written[f"deforms_{subject}"] = deforms
        save(root / mode / "deformations" / subject / "deforms.npy", deforms)
        save(root / mode / "contacts" / subject / "contacts_head.npy", np.ones((F, N_HEAD), np.float32))
        save(root / mode / "contacts" / subject / "contacts_rh.npy", (rng.random((F, 1500)) < 0.1).astype(np.float32))
        cams = {}
        for c, cam in enumerate(CAMS):
            E = np.eye(4)
            E[:3, 3] = (0.01 * c, 0.0, 0.4)
            cams[cam] = {"intrinsic": K, "extrinsic": E, "distortion": np.zeros(5)}
            frames = rng.integers(0, 256, (F, H, W, 3), dtype=np.uint8)
            written["images"][(subject, cam)] = frames
            write_video(root / mode / "videos" / subject / f"{cam}.mp4", frames)
            keys = np.concatenate([rng.uniform(0, W, (F, 68, 1)), rng.uniform(0, H, (F, 68, 1)), rng.uniform(0.5, 1, (F, 68, 1))], -1)
            hand = np.concatenate([rng.uniform(0, W, (F, 21, 1)), rng.uniform(0, H, (F, 21, 1)), rng.uniform(0.5, 1, (F, 21, 1))], -1)
            boxes = np.tile([4.0, 3.0, 20.0, 18.0], (F, 1)) + rng.uniform(0, 2, (F, 4))
            hboxes = np.tile([10.0, 8.0, 26.0, 22.0], (F, 1))
            if (subject, cam) == ("S1", "084"):
                boxes[4] = -1.0  # the face detector failed at stream frame 4
            written[("boxes", subject, cam)] = boxes
            for name, a in (("head_keys", keys), ("right_hand_keys", hand), ("head_bbs", boxes), ("right_hand_bbs", hboxes)):
                save(root / mode / name / subject / f"{cam}.npy", a.astype(np.float32))
        save(root / mode / "cameras" / subject / "cameras.pkl", cams)
    return root, written
