"""Memory-bandwidth roofline of one XPBD frame from the bytes an iteration must move.

Byte counts follow decafsim.sim.scene's layout (structure of arrays, float32 / int32):

- element (stretch edge or bending hinge, one fused kernel per colour): index vec4i 16 B,
  rest value 4 B, log-compliance pair vec2 8 B, scene id 4 B, multiplier read + write 8 B
  (40 B of its own), plus per touched vertex: position read + write 24 B, inverse mass 4 B,
  stiffness s 4 B (2 vertices for an edge, 4 for a hinge), plus the scene's stiffness scale.
- contact (Eq. 19, every vertex every iteration): inverse mass 4, scene id 4, position
  read + write 24, accumulated penetration read + write 8 = 40 B (capsules stay in cache).
- tracking (Eq. 20, every vertex every iteration): inverse mass 4, compliance 4, weight 4,
  target 12, position read + write 24, multiplier read + write 8 = 56 B.

Three bounds, from loose to tight:

``streamed``      every access above goes to DRAM (no reuse at all): what a kernel pays when
                  the working set is far larger than L2 and vertices are scattered.
``vertex_once``   an element streams its own 40 B, and vertex data (position r/w, inverse mass,
                  stiffness: 32 B) is paid once per colour-pass set, i.e. once per iteration:
                  perfect reuse of vertices in L2 within an iteration.
``state_only``    replicated scenes share topology, rest values and compliances (read once,
                  cached), so only per-scene state moves: multipliers 8 B per element and
                  position r/w 24 B + 8 B contact + 8 B tracking multipliers per vertex.

Frame bytes = substeps * iterations * bytes per iteration (+ per-substep integration,
56 B per vertex: position/velocity read and write, previous position write). Time at
bandwidth BW is bytes / BW; a single ~5k-vertex head (~2 MB of data) lives in the 50 MB
L2 of an H100, so for it the launch floor (launches per frame * time per dependent
launch in a graph), not DRAM, bounds the frame.
"""

__all__ = ["bytes_per_iteration", "roofline", "H100_HBM3_BYTES_PER_S"]

H100_HBM3_BYTES_PER_S = 3.35e12
"""NVIDIA H100 SXM5 80 GB HBM3 peak bandwidth (datasheet)."""

ELEMENT_OWN = 40
VERTEX_IN_ELEMENT = 24 + 4 + 4
CONTACT = 40
TRACK = 56
INTEGRATE = 56


def bytes_per_iteration(*, edges, bends, vertices, contact=True, track=True):
    """Bytes one solver iteration moves under each bound, for the given (batched) counts."""
    per_vertex_extra = (CONTACT if contact else 0) + (TRACK if track else 0)
    streamed = edges * (ELEMENT_OWN + 2 * VERTEX_IN_ELEMENT) + bends * (ELEMENT_OWN + 4 * VERTEX_IN_ELEMENT)
    streamed += vertices * per_vertex_extra
    vertex_once = (edges + bends) * ELEMENT_OWN + vertices * (VERTEX_IN_ELEMENT + per_vertex_extra)
    state_only = (edges + bends) * 8 + vertices * (24 + (8 if contact else 0) + (8 if track else 0))
    return {"streamed": streamed, "vertex_once": vertex_once, "state_only": state_only}


def roofline(*, edges, bends, vertices, substeps, iterations, scenes=1, bandwidth=H100_HBM3_BYTES_PER_S,
             launches_per_frame=None, seconds_per_launch=None, contact=True, track=True):
    """Lower bounds on the time of one frame of ``scenes`` scenes (counts are per scene).

    Returns a dict: bytes per iteration and per frame, ms per frame and scene-frames per
    second at ``bandwidth`` [B/s] for each bound, and the launch floor [ms] when
    ``launches_per_frame`` and ``seconds_per_launch`` are given.
    """
    it = bytes_per_iteration(edges=edges * scenes, bends=bends * scenes, vertices=vertices * scenes,
                             contact=contact, track=track)
    per_substep = INTEGRATE * vertices * scenes
    out = {"bandwidth_bytes_per_s": bandwidth, "bytes_per_iteration": it}
    for name, b in it.items():
        frame = substeps * (iterations * b + per_substep)
        ms = frame / bandwidth * 1e3
        out[name] = {"bytes_per_frame": frame, "ms_per_frame": ms, "scene_frames_per_s": scenes / ms * 1e3}
    projections = substeps * iterations * scenes * (edges + bends + (vertices if contact else 0) + (vertices if track else 0))
    out["projections_per_frame"] = projections
    if launches_per_frame is not None and seconds_per_launch is not None:
        out["launch_floor_ms"] = launches_per_frame * seconds_per_launch * 1e3
    return out


def main():
    import argparse

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--edges", type=int, default=15000)
    p.add_argument("--bends", type=int, default=15000)
    p.add_argument("--vertices", type=int, default=5000)
    p.add_argument("--substeps", type=int, default=10)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--scenes", type=str, default="1,64,256,1024")
    p.add_argument("--bandwidth", type=float, default=H100_HBM3_BYTES_PER_S)
    a = p.parse_args()
    for B in [int(s) for s in a.scenes.split(",")]:
        r = roofline(edges=a.edges, bends=a.bends, vertices=a.vertices, substeps=a.substeps,
                     iterations=a.iterations, scenes=B, bandwidth=a.bandwidth)
        print(f"scenes {B:5d}: " + ", ".join(
            f"{k} {r[k]['ms_per_frame']:.3f} ms ({r[k]['scene_frames_per_s']:.0f} scene-frames/s)"
            for k in ("streamed", "vertex_once", "state_only")))


if __name__ == "__main__":
    main()
