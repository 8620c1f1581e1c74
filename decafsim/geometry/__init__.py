"""Mesh tools the assets, the scene and the solvers share: edges and hinges (:mod:`.topology`), mesh checks
(:mod:`.validate`), constraint colouring (:mod:`.coloring`) and the tetrahedral tissue between skin and skull
(:mod:`.tetra`, with the default head's shipped tet mesh)."""
