"""Object-to-world alignment on the CPU (issue 7; paper sections 3.2.2, 3.2.3, 4, 5).

- `target`: one instance's observation (compare view, mask, depth, points, priors).
- `objective`: the loss terms (L_MASK, single-directional Chamfer, depth, contacts).
- `hypotheses`, `fit`: initial placements and batched Adam on soft-render poses.
- `render_compare`: the default aligner; `opt`: the paper's OPT baseline; `icp`: its
  ICP baseline.
- `placement`: trying the generator's top k candidates and keeping the best placement.
- `refine`: coarse-to-fine refinement (C2F) with the refiner interface.
"""
