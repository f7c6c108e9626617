"""Reading the GLBs the export writes: one mesh, one primitive (pygltflib and numpy only).

Shared by the export's tests and the AR twin loader (``pipeline.ar.twin``), which must not import
the export stage's dependencies.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib as g
from numpy.typing import NDArray


def read_glb(path: Path) -> tuple[g.GLTF2, dict[str, NDArray]]:
    """Read a GLB written by the export: the glTF and its arrays.

    Returns the ``GLTF2`` and float32 ``POSITION`` (n, 3), ``NORMAL`` (n, 3), ``_FEATURE_ID_0``
    (n,) and uint32 ``indices`` (m, 3), views into the binary chunk (tile frame, glTF y-up).

    Raises
    ------
    ValueError
        Not a GLB.
    """
    gltf = g.GLTF2().load_binary(str(path))
    if gltf is None:
        raise ValueError("not a GLB")
    blob = gltf.binary_blob()
    prim = gltf.meshes[0].primitives[0]

    def acc(i: int, dtype: type, width: int) -> NDArray:
        a = gltf.accessors[i]
        v = gltf.bufferViews[a.bufferView]
        off = (v.byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(blob, dtype=dtype, count=a.count * width, offset=off).reshape(
            a.count, width
        )

    out = {
        "POSITION": acc(prim.attributes.POSITION, np.float32, 3),
        "NORMAL": acc(prim.attributes.NORMAL, np.float32, 3),
        "_FEATURE_ID_0": acc(prim.attributes._FEATURE_ID_0, np.float32, 1)[:, 0],
        "indices": acc(prim.indices, np.uint32, 1).reshape(-1, 3),
    }
    return gltf, out
