"""Batched scenes in one Model: the same cheek poke on four heads of different tissue stiffness.

Run:  .venv/bin/python examples/batched_stiffness.py [--frames 30] [--device cpu|cuda]

Every scene is a copy of the embedded head with its SSD stiffness map, scaled per scene by
``model.stiffness_scale`` (compliance / scale, see decafsim.sim.scene); the same finger presses
each left cheek 10 mm deep. One ``solver.step`` advances all four. It prints, per scene, how
many vertices moved more than 1 mm at the deepest frame: stiffer tissue spreads the dent
wider, softer tissue keeps it local.
"""

import argparse

import numpy as np

from decafsim.assets import align_fingertip, default_hand, default_head, pointing_pose
from decafsim.sim.scene import SceneBuilder
from decafsim.sim.simulation import skull_backing_weights
from decafsim.solvers import SolverXPBD
from decafsim.stiffness import ssd_stiffness
from decafsim.geometry.topology import vertex_normals

SCALES = [0.25, 1.0, 4.0, 16.0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)

    head, hand = default_head(), default_hand()
    smap = ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, device=args.device)
    builder = SceneBuilder()
    builder.add_head(head.V, head.F, stiffness=smap, pinned=head.regions["neck"], track_weight=skull_backing_weights(smap))
    builder.add_mesh_collider(head.skull_V, head.skull_F, thickness=0.001)
    builder.add_hand(capsule_count=len(hand.capsule_joint_pairs), smooth=hand.sdf_smooth)
    builder.replicate(len(SCALES))
    model = builder.finalize(device=args.device)
    model.stiffness_scale.assign(np.asarray(SCALES, np.float32))
    state_a, state_b, control = model.state(), model.state(), model.control()
    solver = SolverXPBD(model, substeps=10, iterations=10)

    vid = head.named_points["left_cheek"]
    n = vertex_normals(head.V, head.F)[vid]
    pose = pointing_pose()
    deepest = np.zeros(len(SCALES), int)
    for f in range(args.frames):
        depth = -0.01 + 0.02 * np.sin(np.pi * f / max(args.frames - 1, 1))  # -10 mm -> +10 mm -> -10 mm
        rot, trans = align_fingertip(hand, pose, finger="index", target=head.V[vid] - depth * n, direction=-n)
        p = hand.forward(pose, rotation=rot, translation=trans)
        control.set_hand(p.capsule_a, p.capsule_b, p.capsule_radius)  # the same hand in every scene
        solver.step(state_a, state_b, control, 1.0 / 50.0)
        state_a, state_b = state_b, state_a
        if f == args.frames // 2:
            q = state_a.q.numpy().reshape(len(SCALES), -1, 3)
            moved = np.linalg.norm(q - head.V[None], axis=2)
            deepest = (moved > 1e-3).sum(axis=1)
            dent = moved[:, vid]
    for s, count, d in zip(SCALES, deepest, dent):
        print(f"stiffness scale {s:5.2f}: cheek point moved {d * 1e3:5.2f} mm, {count:4d} vertices moved > 1 mm")


if __name__ == "__main__":
    main()
