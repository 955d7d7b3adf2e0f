"""The XDMF file beside a results file: ParaView opens the particle snapshots as a time series.

For ``study.h5`` it writes ``study.xdmf`` (XDMF 3): one temporal collection per run group that
holds ``snapshots``, one uniform grid per snapshot with the particles as a Polyvertex point
cloud (positions in m) and their velocity (m/s), spin (rad/s), species, radius (m) and id as
point data, every array a reference into the HDF5 file (nothing is copied). Open the .xdmf in
ParaView (reader "Xdmf3ReaderS" or "XDMF Reader"), then e.g. the Glyph filter, sphere glyphs
scaled by ``radius``. Snapshots with no particle in the chute are left out of the XDMF (an
empty grid is not valid XDMF); they stay in the HDF5 file.

Host-side (h5py only).
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import h5py

__all__ = ["write_xdmf", "xdmf_path"]

POINT_DATA = {  # dataset -> XDMF attribute type
    "velocity": "Vector",
    "spin": "Vector",
    "species": "Scalar",
    "radius": "Scalar",
    "id": "Scalar",
}


def xdmf_path(h5_path) -> Path:
    """The XDMF file that belongs to a results file: the same name with the suffix .xdmf."""
    return Path(h5_path).with_suffix(".xdmf")


def _data_item(h5_name, dataset) -> str:
    kind = "Float" if dataset.dtype.kind == "f" else "Int"
    dims = " ".join(str(d) for d in dataset.shape)
    return (
        f'<DataItem Dimensions="{dims}" NumberType="{kind}" Precision="{dataset.dtype.itemsize}" '
        f'Format="HDF">{escape(f"{h5_name}:{dataset.name}")}</DataItem>'
    )


def _frame_grid(h5_name, run, key, frame) -> list[str]:
    position = frame["position"]
    n = position.shape[0]
    lines = [
        f'      <Grid Name={quoteattr(f"run_{run}_{key}")} GridType="Uniform">',
        f'        <Time Value="{float(frame.attrs["time"]):.9g}"/>',
        f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>',
        '        <Geometry GeometryType="XYZ">',
        f"          {_data_item(h5_name, position)}",
        "        </Geometry>",
    ]
    for name, kind in POINT_DATA.items():
        if name in frame:
            lines += [
                f'        <Attribute Name="{name}" AttributeType="{kind}" Center="Node">',
                f"          {_data_item(h5_name, frame[name])}",
                "        </Attribute>",
            ]
    return lines + ["      </Grid>"]


def write_xdmf(h5_path) -> Path | None:
    """Write the XDMF file of `h5_path`'s snapshots beside it (atomically); None, and nothing
    written, when no run holds snapshots."""
    h5_path = Path(h5_path)
    h5_name = h5_path.name  # relative: the pair can be moved together
    body = []
    with h5py.File(h5_path, "r") as f:
        for run in sorted(f.get("runs", {})):
            group = f["runs"][run]
            if "snapshots" not in group:
                continue
            snapshots = group["snapshots"]
            frames = [
                (k, snapshots[k])
                for k in sorted(snapshots)
                if isinstance(snapshots[k], h5py.Group) and snapshots[k]["position"].shape[0] > 0
            ]
            if not frames:
                continue
            label = f"run_{run} angle {float(group.attrs['angle_deg']):g} deg seed {int(group.attrs['seed'])}"
            body.append(f'    <Grid Name={quoteattr(label)} GridType="Collection" CollectionType="Temporal">')
            for key, frame in frames:
                body += _frame_grid(h5_name, run, key, frame)
            body.append("    </Grid>")
    if not body:
        return None
    text = "\n".join(
        ['<?xml version="1.0" ?>', '<Xdmf Version="3.0">', "  <Domain>", *body, "  </Domain>", "</Xdmf>", ""]
    )
    path = xdmf_path(h5_path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path
