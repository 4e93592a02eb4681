"""Probe: the mesh's fast largest part (``mesh_extract.largest_component``) against trimesh's split-everything
twin on real reconstructions: the shipped model on the first 1 and 4 views of every object of a dataset folder,
the TSDF mesh extracted with all its parts, both functions applied; prints how many of the meshes came out
identical (same face count, same vertices).

    python docs/probes/mesh_largest_part_check.py data/eval
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from polysense.model.reconstruction.mesh_extract import MeshConfig, largest_component, largest_component_reference
from polysense.model.reconstruction.reconstructor import Reconstructor
from polysense.model.reconstruction.result import result_mesh


def main(root: Path) -> None:
    torch.set_num_threads(1)
    rec = Reconstructor()
    same = total = 0
    for od in sorted(p for p in root.iterdir() if (p / "rgb").is_dir()):
        for k in (1, 4):
            res = rec.reconstruct(sorted((od / "rgb").glob("*.png"))[:k])
            mesh = result_mesh(res, MeshConfig(keep_largest_component=False))
            a, b = largest_component(mesh), largest_component_reference(mesh)
            same += len(a.faces) == len(b.faces) and np.allclose(np.sort(a.vertices, 0), np.sort(b.vertices, 0))
            total += 1
    print(f"identical: {same} of {total}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
