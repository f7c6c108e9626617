"""One GLB per tile (pygltflib): positions in the tile's ENU frame, glTF y-up, with
``EXT_mesh_features`` (a feature id per vertex, ``_FEATURE_ID_0``) and
``EXT_structural_metadata`` (one property table of buildings; feature id = row).

Layout: one mesh, one primitive (TRIANGLES, uint32 indices), POSITION/NORMAL float32,
``_FEATURE_ID_0`` float32 (exact up to 2**24 features; the glTF core forbids UNSIGNED_INT for
custom attributes and 1- or 2-byte vertex elements would need padding strides). Property table
buffer views start on 8-byte boundaries (EXT_structural_metadata). The tile origin (lon, lat,
ellipsoidal h) is in ``asset.extras``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pygltflib as g

from pipeline.export.enu import TileFrame, gltf_from_enu
from pipeline.export.mesh import TileMesh
from pipeline.export.metadata import BUILDING_PROPERTIES, schema

_NUMPY = {"FLOAT32": np.float32, "FLOAT64": np.float64, "UINT32": np.uint32}


class _Blob:
    """Binary buffer with aligned buffer views."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[g.BufferView] = []

    def add(self, data: bytes, *, target: int | None = None, align: int = 8) -> int:
        pad = (-self.size) % align
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        self.views.append(
            g.BufferView(buffer=0, byteOffset=self.size, byteLength=len(data), target=target)
        )
        self.parts.append(data)
        self.size += len(data)
        return len(self.views) - 1

    def bytes(self) -> bytes:
        out = b"".join(self.parts)
        return out + b"\0" * ((-len(out)) % 4)


def _strings(blob: _Blob, values: list[str]) -> dict[str, Any]:
    enc = [v.encode("utf-8") for v in values]
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in enc])]).astype(np.uint32)
    # A zero-length buffer view is invalid glTF: an all-empty column gets one pad byte that no
    # offset reaches.
    data = b"".join(enc) or b"\0"
    return {
        "values": blob.add(data),
        "stringOffsets": blob.add(offsets.tobytes()),
        "stringOffsetType": "UINT32",
    }


def property_table(blob: _Blob, table: dict[str, list]) -> dict[str, Any]:
    """Property table JSON for ``building`` rows; columns as in BUILDING_PROPERTIES."""
    count = len(table["id"])
    props: dict[str, Any] = {}
    for name, (typ, comp, _) in BUILDING_PROPERTIES.items():
        col = table[name]
        if typ == "STRING":
            props[name] = _strings(blob, [str(v) for v in col])
        else:
            arr = np.asarray(col, dtype=_NUMPY[str(comp)])
            props[name] = {"values": blob.add(arr.tobytes())}
    return {"name": "buildings", "class": "building", "count": count, "properties": props}


def glb_bytes(
    mesh: TileMesh, table: dict[str, list], frame: TileFrame, *, tile_id: str, extras: dict
) -> bytes:
    """Encode a tile mesh and its building table as GLB bytes.

    Parameters
    ----------
    mesh:
        Non-empty mesh in the tile's ENU frame (metres); feature ids index ``table`` rows.
    table:
        Column name -> values, one per building (see ``metadata.BUILDING_PROPERTIES``).
    frame:
        Tile frame; its origin goes into ``asset.extras``.
    """
    if mesh.empty:
        raise ValueError("empty mesh: tiles without meshes get no GLB")
    blob = _Blob()
    accessors = _mesh_accessors(blob, mesh)
    ptable = property_table(blob, table)
    gltf = g.GLTF2(
        asset=g.Asset(
            version="2.0",
            generator="twin-pipeline export",
            extras={
                "tile_id": tile_id,
                "frame": "local ENU, glTF y-up: (x, y, z) = (east, up, -north), metres",
                "origin": {"longitude": frame.lon, "latitude": frame.lat, "height": frame.h},
                **extras,
            },
        ),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(mesh=0, name=f"tile {tile_id}")],
        meshes=[g.Mesh(primitives=[_primitive(len(table["id"]))], name="buildings")],
        materials=[
            g.Material(
                name="building",
                pbrMetallicRoughness=g.PbrMetallicRoughness(
                    baseColorFactor=[0.85, 0.85, 0.82, 1.0], metallicFactor=0.0, roughnessFactor=0.9
                ),
            )
        ],
        accessors=accessors,
        bufferViews=blob.views,
        buffers=[g.Buffer(byteLength=0)],
        extensionsUsed=["EXT_mesh_features", "EXT_structural_metadata"],
        extensions={
            "EXT_structural_metadata": {
                "schema": schema(with_tiles=False),
                "propertyTables": [ptable],
            }
        },
    )
    data = blob.bytes()
    gltf.buffers[0].byteLength = len(data)
    gltf.set_binary_blob(data)
    return b"".join(gltf.save_to_bytes())


def _mesh_accessors(blob: _Blob, mesh: TileMesh) -> list[g.Accessor]:
    """The mesh's indices, positions, normals and feature ids (accessors 0-3, in glTF's
    y-up frame) added to ``blob``."""
    pos = gltf_from_enu(mesh.positions).astype(np.float32)
    nrm = gltf_from_enu(mesh.normals).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    fid = mesh.feature_ids.astype(np.float32)
    idx = mesh.indices.astype(np.uint32).reshape(-1)
    v_idx = blob.add(idx.tobytes(), target=g.ELEMENT_ARRAY_BUFFER, align=4)
    v_pos = blob.add(pos.tobytes(), target=g.ARRAY_BUFFER, align=4)
    v_nrm = blob.add(nrm.tobytes(), target=g.ARRAY_BUFFER, align=4)
    v_fid = blob.add(fid.tobytes(), target=g.ARRAY_BUFFER, align=4)
    return [
        g.Accessor(
            bufferView=v_idx,
            componentType=g.UNSIGNED_INT,
            count=int(idx.size),
            type=g.SCALAR,
            min=[int(idx.min())],
            max=[int(idx.max())],
        ),
        g.Accessor(
            bufferView=v_pos,
            componentType=g.FLOAT,
            count=len(pos),
            type=g.VEC3,
            min=pos.min(axis=0).astype(float).tolist(),
            max=pos.max(axis=0).astype(float).tolist(),
        ),
        g.Accessor(bufferView=v_nrm, componentType=g.FLOAT, count=len(nrm), type=g.VEC3),
        g.Accessor(
            bufferView=v_fid,
            componentType=g.FLOAT,
            count=len(fid),
            type=g.SCALAR,
            min=[float(fid.min())],
            max=[float(fid.max())],
        ),
    ]


def _primitive(n_features: int) -> g.Primitive:
    """The buildings' triangles over accessors 0-3; their ``n_features`` feature ids
    (EXT_mesh_features) index the rows of property table 0."""
    return g.Primitive(
        attributes=g.Attributes(POSITION=1, NORMAL=2, _FEATURE_ID_0=3),
        indices=0,
        material=0,
        mode=g.TRIANGLES,
        extensions={
            "EXT_mesh_features": {
                "featureIds": [
                    {
                        "featureCount": n_features,
                        "attribute": 0,
                        "propertyTable": 0,
                        "label": "building",
                    }
                ]
            }
        },
    )
