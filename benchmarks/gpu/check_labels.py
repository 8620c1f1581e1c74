"""Labels on CUDA vs CPU and one frame per launch vs many: run on the GPU machine (benchmarks/gpu/README.md).

One episode of the default head (the solver on the CPU, so both devices label the same deformed
frames) is labelled by a FrameLabeller on CUDA with 1 frame slot (a launch per frame) and with one
slot per frame (one launch per episode), and by one on the CPU. Writes ``$OUT/check_labels_gpu.json``:
per array the largest difference between the CUDA runs (depth, mask and signed distances must be
bitwise equal; rgb may differ by the rounding of the normals' atomic sums) and between CUDA and CPU
(their BVH builders differ, the queries are exact: only ties may differ).
"""

import json
import os
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
sys.path.insert(0, "benchmarks")

from decafsim.data.actions import sample_episode  # noqa: E402
from decafsim.data.episode import EpisodeRunner, SimConfig, episode_camera, episode_light  # noqa: E402
from decafsim.data.labels import FrameLabeller  # noqa: E402

OUT = os.environ.get("OUT", "/tmp")
GPU = os.environ.get("CHECK_DEVICE", "cuda:0")


def main():
    t0 = time.time()
    cfg = SimConfig(frames=int(os.environ.get("FRAMES", 30)), resolution=224, crop_size=224, substeps=4, iterations=4)
    runner = EpisodeRunner(cfg, device="cpu")
    p = sample_episode(0, int(os.environ.get("EPISODE", 3)))
    ref = runner.references([p])[0]
    deformed = runner.simulate([ref])[0]
    R, t = ref.head_to_world_R, ref.head_to_world_t
    Rt = np.ascontiguousarray(np.swapaxes(R, 1, 2))
    head_w = deformed.astype(np.float64) @ Rt + t[:, None]
    rest_w = ref.head_canonical.astype(np.float64) @ Rt + t[:, None]
    camera = episode_camera(p, ref, resolution=cfg.resolution)
    light = episode_light(p, camera)
    h = runner.head
    runs = {}
    for name, device, slots in (("cuda_1", GPU, 1), ("cuda_all", GPU, cfg.frames), ("cpu", "cpu", cfg.frames)):
        lab = FrameLabeller(camera, head_vertices=h.V, head_faces=h.F, hand_vertices=runner.hand.v_template,
                            hand_faces=runner.hand.faces, face_landmark_indices=h.landmarks, crop_size=cfg.crop_size,
                            head_albedo=p.skin_albedo, hand_albedo=p.hand_albedo, device=device, frames=slots)
        labels, images = lab.label_frames(head_vertices=head_w, head_rest=rest_w, hand_vertices=ref.hand_vertices,
                                          hand_joints=ref.hand_joints, head_rotation=R, light=light)
        runs[name] = {**labels, **images}
    R_ = {"device": wp.get_device(GPU).name, "frames": cfg.frames,
          "head_contacts": int(runs["cpu"]["head_contact"].sum()), "hand_contacts": int(runs["cpu"]["hand_contact"].sum())}
    for a, b in (("cuda_1", "cuda_all"), ("cpu", "cuda_all")):
        for k in ("rgb", "depth", "mask", "face_crop", "hand_crop", "head_signed_distance", "hand_signed_distance",
                  "head_contact", "hand_contact", "face_keypoints_visible", "hand_keypoints_visible"):
            x, y = runs[a][k], runs[b][k]
            fin = np.isfinite(x.astype(np.float64)) & np.isfinite(y.astype(np.float64))
            same_inf = bool(np.array_equal(~np.isfinite(x.astype(np.float64)), ~np.isfinite(y.astype(np.float64))))
            d = np.abs(x.astype(np.float64) - y.astype(np.float64))[fin]
            R_[f"{a}_vs_{b}_{k}"] = {"max": float(d.max()) if d.size else 0.0, "differing": int((d > 0).sum()),
                                     "of": int(x.size), "same_inf": same_inf}
    R_["seconds"] = time.time() - t0
    with open(os.path.join(OUT, "check_labels_gpu.json"), "w") as f:
        json.dump(R_, f, indent=1)
    print(json.dumps(R_, indent=1))


if __name__ == "__main__":
    main()
